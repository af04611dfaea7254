"""Drawing N reconstructions (``eval.samples``): MotionMAR's recorded tokens change no number, the
draws are deterministic given the seed, SAGE draws fresh noise, the continuous AE draws nothing
new, and both entry points (``python train.py``, ``mmar evaluate``) record the same block."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from mmar import viz
from mmar.config import compose
from mmar.eval.evaluate import Evaluator
from mmar.eval.sampling import Sampler, check_samples, multimodality, sample_seeds
from mmar.evaluate import cli
from mmar.families import get_family
from mmar.models.motionmar import Decoding, MotionMARPredictor
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
from mmar.pipeline import run
from mmar.results import comparability_key, load_records
from mmar.utils import safe_stem
from tests.conftest import TINY, job_overrides
from tests.eval.test_evaluator import data, store  # noqa: F401  (the toy store fixtures)
from tests.models import test_sage
from tests.models.test_man import VARIANTS, make_man, trackers


def tiny_motionmar(variant: str = "block", decoding=None, seed=None) -> MotionMARPredictor:
    """Random tiny networks: MAN's logits are spread, so samples differ."""
    torch.manual_seed(0)
    man = make_man(**VARIANTS[variant])
    c = man.config
    tokenizer = MotionTokenizer(
        TokenizerConfig(codebook_size=c.codebook_size, code_dim=c.code_dim, scales=c.scales,
                        continuous=c.continuous, width=32, heads=2, enc_layers=1, dec_layers=1)
    ).eval()  # fmt: skip
    if tokenizer.quantizer.codebook is not None:
        torch.nn.init.normal_(tokenizer.quantizer.codebook.weight)
    return MotionMARPredictor(tokenizer, man, decoding or {"mode": "sample"}, seed)


@pytest.mark.parametrize("variant", ["block", "token"])
@pytest.mark.parametrize("mode", ["argmax", "sample", "soft"])
def test_recording_changes_no_number_and_records_the_codes_used(variant, mode):
    x = trackers(3)
    plain = tiny_motionmar(variant, {"mode": mode, "tau": 1.5}, seed=7)
    expected = plain.generate(x)
    recorder = tiny_motionmar(variant, {"mode": mode, "tau": 1.5}, seed=7)
    with recorder.recording() as sink:
        got = recorder.generate(x)
    assert torch.equal(got, expected)  # bit for bit, whatever the decoding
    if mode == "soft":  # a mixture of codes: no index was chosen
        assert recorder.token_scales == () and sink == []
        return
    scales = recorder.token_scales
    (indices,) = sink
    assert indices.shape == (3, sum(scales)) and indices.dtype == torch.long
    quantizer = recorder.tokenizer.quantizer
    rebuilt = quantizer.indices_to_fhat(list(indices.split(scales, dim=1)))
    assert torch.equal(rebuilt, expected)  # the recorded codes are the ones generated from


def test_continuous_latents_have_no_tokens_and_with_decoding_keeps_the_original():
    assert tiny_motionmar("continuous").token_scales == ()
    original = tiny_motionmar(decoding={"mode": "soft"}, seed=3)
    drawing = original.with_decoding(Decoding("sample", 2.0), seed=11)
    assert drawing.man is original.man and drawing.tokenizer is original.tokenizer
    assert (original.decoding.mode, original.seed) == ("soft", 3)
    assert (drawing.decoding.mode, drawing.decoding.tau, drawing.seed) == ("sample", 2.0, 11)


def test_seeds_are_distinct_and_reproducible_and_samples_are_checked():
    assert sample_seeds(0, 4) == sample_seeds(0, 4) and len(set(sample_seeds(0, 4))) == 4
    assert not set(sample_seeds(0, 4)) & set(sample_seeds(1, 4))
    assert check_samples(1) is False and check_samples(2) is True
    for bad in (0, -3, 2.5, True, "4"):
        with pytest.raises(ValueError, match=r"eval\.samples must be a positive integer"):
            check_samples(bad)


def _block(store, sampler, seed=0, samples=3, max_sequences=None):  # noqa: F811
    evaluator = Evaluator(tiny_motionmar(decoding={"mode": "soft"}))  # published: not used here
    return multimodality(evaluator, [sampler], store.split("test"), samples, seed, max_sequences)


def _motionmar_sampler(tau=1.0):
    decoding = Decoding("sample", tau)
    return Sampler(decoding.as_dict(), tiny_motionmar(decoding=decoding))


def _timeless(block: dict) -> dict:
    """A block without its timings, which are all that may differ between equal runs."""
    draws = [{k: v for k, v in d.items() if k != "seconds"} for d in block["draws"]]
    return {**{k: v for k, v in block.items() if k != "seconds"}, "draws": draws}


def test_draws_are_deterministic_given_the_seed_and_order_free(store):  # noqa: F811
    first = _block(store, _motionmar_sampler())
    assert _timeless(first) == _timeless(_block(store, _motionmar_sampler()))
    assert first["samples"] == 3 and first["seeds"] == sample_seeds(0, 3)
    draw = first["draws"][0]
    assert draw["settings"] == Decoding("sample", 1.0).as_dict()
    assert draw["apd"]["all"] > 1.0 and min(draw["tokens"]["differ"]) > 0.5  # random MAN
    assert draw["tokens"]["scales"] == [5, 10, 20] and draw["sequences"] == 3
    other = _block(store, _motionmar_sampler(), seed=1)["draws"][0]
    assert other["apd"]["all"] != draw["apd"]["all"]
    assert other["metrics"]["mpjpe"]["mean"] != draw["metrics"]["mpjpe"]["mean"]
    # a sequence's samples do not depend on the sequences scored before it
    alone = _block(store, _motionmar_sampler(), max_sequences=1)["draws"][0]["per_sequence"]
    assert alone == draw["per_sequence"][:1]


def test_a_hotter_temperature_draws_more_diverse_tokens(store):  # noqa: F811
    cold = _block(store, _motionmar_sampler(0.05), samples=2)["draws"][0]["tokens"]["differ"]
    hot = _block(store, _motionmar_sampler(5.0), samples=2)["draws"][0]["tokens"]["differ"]
    assert all(c < h for c, h in zip(cold, hot, strict=True))


@pytest.mark.parametrize("noise", ["fresh", "shared"])
def test_sage_draws_fresh_noise_per_sample(store, noise):  # noqa: F811
    model = test_sage.predictor(seed=None)
    model.noise = noise
    sampler = get_family("sage").samplers(model, OmegaConf.create({"eval": {}}))[0]
    assert (
        sampler.settings == {"noise": noise, "sample_steps": 5} and sampler.predictor is not model
    )
    first, again = _block(store, sampler), _block(store, sampler)
    assert first["draws"][0]["apd"]["lower"] > 0 and first["draws"][0]["tokens"] is None
    assert first["draws"][0]["per_sequence"] == again["draws"][0]["per_sequence"]


def test_continuous_latents_draw_one_reconstruction_n_times(store):  # noqa: F811
    model = tiny_motionmar("continuous", {"mode": "soft"})
    cfg = OmegaConf.create({"eval": {"sampling": {"taus": [1.0, 2.0], "top_k": 0, "top_p": 1.0}}})
    (sampler,) = get_family("motionmar").samplers(model, cfg)  # temperatures change nothing
    draw = _block(store, sampler)["draws"][0]
    assert draw["settings"] == {"mode": "continuous"} and draw["tokens"] is None
    assert all(value == 0.0 for value in draw["apd"].values())
    for metric in draw["metrics"].values():  # 3 equal values: their mean is one to rounding
        assert metric.get("best", metric["mean"]) == pytest.approx(metric["mean"], rel=1e-12)


def test_the_pipeline_and_mmar_evaluate_record_the_same_draws(tmp_path, capsys):
    overrides = [*TINY, "ablation=no_mrn", "progress=false", *job_overrides(tmp_path)]
    plain = run(compose("train", overrides))
    assert "multimodality" not in plain and "samples" in plain["config"]["eval"]
    drawn = run(compose("train", [*overrides, "eval.samples=2", "eval.sampling.taus=[1.0,3.0]"]))
    assert drawn["metrics"] == plain["metrics"]  # the published evaluation is untouched
    block = drawn["multimodality"]
    assert [d["settings"]["tau"] for d in block["draws"]] == [1.0, 3.0]
    assert block["samples"] == 2 and drawn["timings"]["multimodality"] == block["seconds"]
    # the draw settings are in the key only when there are draws
    config = plain["config"]
    without = {
        **config,
        "eval": {k: v for k, v in config["eval"].items() if k not in ("samples", "sampling")},
    }
    assert plain["comparable"] == comparability_key(without, plain["data"]["fingerprint"])
    assert drawn["comparable"] != plain["comparable"]

    out, npz = tmp_path / "evaluated", tmp_path / "npz"
    argv = ["--predictor", "trained", "--samples", "2", "--out", str(out), "--no-progress",
            "--save-samples", str(npz), *overrides, "eval.sampling.taus=[1.0,3.0]"]  # fmt: skip
    assert cli(argv) == 0 and "APD" in capsys.readouterr().out
    (record,) = load_records(out)
    assert _timeless(record["multimodality"]) == _timeless(block)
    # the files hold the bodies scored: their MPJPE against gt.npz is the record's mean and best
    row = record["multimodality"]["draws"][0]["per_sequence"][0]
    folder = npz / "mode-sample_tau-1.0_top_k-0_top_p-1.0_guidance-1.0" / safe_stem(row["name"])
    errors = [viz.mpjpe_cm(*_posed(folder / f"sample_{s}.npz", folder / "gt.npz")) for s in (0, 1)]
    means = [float(e.mean()) for e in errors]
    assert sum(means) / 2 == pytest.approx(row["mpjpe_mean"], abs=1e-3)
    assert min(means) == pytest.approx(row["mpjpe_best"], abs=1e-3)
    assert len(list(npz.rglob("gt.npz"))) == 2 * len(record["per_sequence"])  # 2 temperatures


def _posed(sample, gt):
    """World joints of the two files (float64 FK of float32 bodies: 1e-3 cm is ample)."""
    return viz.joint_positions(gt)[0], viz.joint_positions(sample)[0]


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--samples", "0"], "must be a positive integer"),
        (["--samples", "3"], "the mean_pose baseline draws nothing"),
        (["--save-samples", "x"], "--save-samples needs --samples N with N >= 2"),
    ],
)
def test_mmar_evaluate_refuses_what_cannot_draw(data, tmp_path, capsys, flags, says):  # noqa: F811
    config, cache = data
    overrides = ["data.source=folder", f"+data.root={config['root']}", "data.name=toy",
                 f"paths.cache_dir={cache}", "prepare.workers=1"]  # fmt: skip
    with pytest.raises(SystemExit) as stop:
        cli([*overrides, *flags, "--out", str(tmp_path / "runs"), "--no-progress"])
    assert stop.value.code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("samples", [0, -2])  # 1.5 fails composing (an int field)
def test_a_bad_samples_count_is_a_config_error_before_any_training(samples, tmp_path):
    from mmar.pipeline import ConfigError, check_config

    with pytest.raises(ConfigError, match=r"eval\.samples must be a positive integer"):
        check_config(compose("train", [*TINY, f"eval.samples={samples}"]))
    assert not (tmp_path / "cache" / "stages").exists()  # nothing was trained or prepared


def test_an_unknown_inference_path_is_a_config_error():
    from mmar.pipeline import ConfigError, check_config

    with pytest.raises(ConfigError, match=r"eval\.inference must be exact or one of"):
        check_config(compose("train", [*TINY, "eval.inference=int9"]))
    check_config(compose("train", [*TINY, "eval.inference=int8"]))  # a known one passes
