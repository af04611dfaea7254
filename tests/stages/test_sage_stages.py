"""The SAGE stages: each trains a step, they chain through their model files into a predictor for
the Evaluator, checkpoints stay strict, and the whole pipeline runs as ``model=sage``."""

from __future__ import annotations

import math

import lightning as L
import numpy as np
import pytest
import torch
from omegaconf.errors import ConfigKeyError

from mmar import losses
from mmar.body.rotations import sixd_to_rotmat
from mmar.config import compose
from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.eval.baselines import MeanPosePredictor
from mmar.eval.evaluate import Evaluator
from mmar.eval.protocol import online_predict
from mmar.models.checkpoint import load_model, save_model
from mmar.models.sage.decoder import SagePredictor
from mmar.models.sage.vqvae import PARTS
from mmar.pipeline import run
from mmar.stages.sage.decoder import SageDecoderStage
from mmar.stages.sage.diffusion import SageDiffusionStage
from mmar.stages.sage.refiner import SageRefinerStage
from mmar.stages.sage.vqvae import SageVQVAEStage
from tests.conftest import job_overrides
from tests.stages.conftest import quiet_trainer

C = 8
# the model sections; the sizes the upstream network fixes (latent_dim) are given, as the YAML
# interpolates them. No dead-code restart (SAGE's default is 100 steps): a training-mode forward
# pass of the shared tokenizers then changes none of their buffers, so the tests may share them.
TINY = {
    "vqvae": dict(
        width=16, heads=2, enc_layers=1, dec_layers=1, code_dim=C, codebook_size=16, restart_after=0
    ),
    "denoiser": dict(latent_dim=C, width=16, depth=1, heads=2),
    "decoder": dict(latent_dim=C, width=16, heads=2, layers=1),
    "refiner": dict(hidden=8, bidirectional=False),
}
STEPS = 5
KINDS = {"vqvae": "sage_tokenizers", "upper": "sage_denoiser", "lower": "sage_denoiser",
         "decoder": "sage_decoder", "refiner": "refiner"}  # fmt: skip
# experiment=smoke at plumbing sizes: a few seconds per stage
PIPELINE_TINY = [
    "model=sage", "experiment=smoke", "data.synthetic.subjects=2", "data.synthetic.takes_per_subject=3",
    "data.synthetic.seconds=[1.0,1.5]", "prepare.workers=1", "eval.max_sequences=1",
    *(f"{stage}.fit.epochs=1" for stage in ("sage_vqvae", "sage_diffusion", "sage_decoder", "sage_refiner")),
    *(f"{stage}.fit.windows_per_sequence=4" for stage in ("sage_vqvae", "sage_diffusion", "sage_decoder")),
]  # fmt: skip
pytestmark = pytest.mark.usefixtures("one_thread")


def windows(store) -> MotionDataModule:
    return MotionDataModule(store, windows_per_sequence=4, batch_size=8, val_fraction=0.2)


def fit_one_step(stage: L.LightningModule, datamodule) -> L.Trainer:
    trainer = quiet_trainer(max_epochs=1, limit_train_batches=1, limit_val_batches=1)
    trainer.fit(stage, datamodule)
    return trainer


def trained(stage: L.LightningModule, datamodule, path) -> dict:
    """One step of ``stage``: its logged values, whether its weights moved, its model file."""
    before = {k: v.clone() for k, v in stage.state_dict().items()}
    logged = dict(fit_one_step(stage, datamodule).callback_metrics)
    moved = any(not torch.equal(v, before[k]) for k, v in stage.state_dict().items())
    save_model(stage.export(), path)
    return {"stage": stage, "logged": logged, "moved": moved, "path": str(path)}


def network(chain: dict, name: str) -> torch.nn.Module:
    """The frozen network of ``chain``'s model file ``name``, as the pipeline hands it on."""
    return load_model(chain[name]["path"], KINDS[name])


def predictor(chain: dict, **options) -> SagePredictor:
    networks = (network(chain, name) for name in ("upper", "lower", "decoder"))
    return SagePredictor(*networks, STEPS, **options)


def diffusion(data, part: str, chain: dict) -> SageDiffusionStage:
    upper = network(chain, "upper") if part == "lower" else None
    section = {"model": TINY["denoiser"], "part": part}
    return SageDiffusionStage(section, data, sage_vqvae=network(chain, "vqvae"), sage_upper=upper)


def decoder_upstream(chain: dict) -> dict[str, torch.nn.Module]:
    names = {"sage_vqvae": "vqvae", "sage_upper": "upper", "sage_lower": "lower"}
    return {stage: network(chain, name) for stage, name in names.items()}


def decoder(data, chain: dict, latents: str = "sampled") -> SageDecoderStage:
    section = {"model": TINY["decoder"], "latents": latents, "sample_steps": STEPS}
    return SageDecoderStage(section, data, **decoder_upstream(chain))


@pytest.fixture(scope="module")
def chain(tmp_path_factory, store, data) -> dict:
    """The four network stages trained one step each, in the pipeline's order."""
    folder, chain = tmp_path_factory.mktemp("stages"), {}
    vqvae = SageVQVAEStage({"model": TINY["vqvae"], "stats_batches": 2}, data)
    chain["vqvae"] = trained(vqvae, windows(store), folder / "vqvae.pt")
    for part in ("upper", "lower"):
        chain[part] = trained(diffusion(data, part, chain), windows(store), folder / f"{part}.pt")
    chain["decoder"] = trained(decoder(data, chain), windows(store), folder / "decoder.pt")
    return chain


def test_each_stage_trains_a_step_and_logs_its_terms(chain):
    assert all(chain[name]["moved"] for name in ("vqvae", "upper", "lower", "decoder"))
    expected = {
        "vqvae": {"train/loss", "train/upper/rec", "train/lower/vq", "train/upper/perplexity",
                  "train/upper/hands", "train/lower/local_joints", "val/upper/rec",
                  "val/lower/rec", "val/mpjpe"},
        "upper": {"train/loss", "val/loss", "val/sample_mse"},
        "lower": {"train/loss", "val/loss", "val/sample_mse", "val/chained_mse"},
        "decoder": {"train/loss", "train/loss/hands", "val/loss", "val/mpjpe", "val/jitter"},
    }  # fmt: skip
    for name, keys in expected.items():
        logged = chain[name]["logged"]
        assert keys <= set(logged), (name, keys - set(logged))
        assert all(math.isfinite(float(logged[k])) for k in keys), name


def test_the_vqvae_loss_places_each_part_by_its_own_rotations(chain, store):
    stage = chain["vqvae"]["stage"]
    batch = next(iter(windows(store).train_dataloader()))
    terms, _ = stage.loss_terms(batch)
    parts = {"rec", "velocity", "local_joints", "vq"}
    assert set(terms) == {f"{p}/{t}" for p in ("upper", "lower") for t in parts} | {"upper/hands"}
    assert all(torch.isfinite(v) for v in terms.values())
    # why the other part may stay the ground truth in its FK: it moves none of this part's joints
    targets = batch["targets"]
    for part, other in (("upper", "lower"), ("lower", "upper")):
        changed = targets.clone()
        moved = [j for j in PARTS[other] if j not in PARTS[part]]
        changed[..., moved, :] = torch.randn_like(changed[..., moved, :])
        joints = list(PARTS[part])
        place = [losses.fk_positions(sixd_to_rotmat(x), stage.skeleton) for x in (targets, changed)]
        torch.testing.assert_close(place[0][..., joints, :], place[1][..., joints, :])


def test_the_vqvae_stage_measures_and_exports_the_latent_statistics(chain, store):
    stage = chain["vqvae"]["stage"]
    loaded = network(chain, "vqvae")
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    for key, value in stage.model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert not torch.equal(loaded.upper.latent_std, torch.ones(C))  # measured, not the default

    batches = list(windows(store).train_dataloader())[:2]
    stage.model.train()
    stage.measure_latents(batches)
    assert stage.model.training  # measured without dropout, then back to training
    stage.model.eval()
    with torch.no_grad():
        raw = torch.cat([stage.model.lower(b["targets"], b["trackers"]).f_hat for b in batches])
        latents = torch.cat(
            [stage.model.lower.latent(b["targets"], b["trackers"]) for b in batches]
        )
    lower, frames = stage.model.lower, raw.flatten(0, 1).double()
    torch.testing.assert_close(lower.latent_mean, frames.mean(0).float())
    torch.testing.assert_close(
        lower.latent_std, frames.std(0, correction=0).float(), rtol=1e-3, atol=0
    )
    torch.testing.assert_close(latents, (raw - lower.latent_mean) / lower.latent_std)


def test_the_lower_denoiser_is_conditioned_on_the_upper_latent(chain, store):
    upper, lower = network(chain, "upper"), network(chain, "lower")
    assert (upper.config.cond_latent_dim, lower.config.cond_latent_dim) == (0, C)
    stage = chain["lower"]["stage"]
    assert stage.frozen == ("tokenizers", "upper") and not stage.upper.training
    batch = next(iter(windows(store).train_dataloader()))
    x0, gt_upper = stage.latents(batch)
    tokenizers = network(chain, "vqvae")
    with torch.no_grad():  # training sees the ground-truth upper latent
        torch.testing.assert_close(
            gt_upper, tokenizers.upper.latent(batch["targets"], batch["trackers"])
        )
        torch.testing.assert_close(x0, tokenizers.lower.latent(batch["targets"], batch["trackers"]))


def test_the_decoder_trains_on_sampled_or_encoded_latents(chain, data, store):
    batch = next(iter(windows(store).train_dataloader()))
    sage = predictor(chain)  # no seed: fresh noise from the global RNG
    torch.manual_seed(3)
    upper, lower = chain["decoder"]["stage"].latents(batch)
    torch.manual_seed(3)
    expected = sage.latents(batch["trackers"])
    torch.testing.assert_close(upper, expected[0])
    torch.testing.assert_close(lower, expected[1])
    assert not torch.allclose(chain["decoder"]["stage"].latents(batch)[0], upper)

    encoded = decoder(data, chain, latents="encoded")
    tokenizers = network(chain, "vqvae")
    with torch.no_grad():
        target = tokenizers.lower.latent(batch["targets"], batch["trackers"])
    torch.testing.assert_close(encoded.latents(batch)[1], target)


def test_the_trained_stages_compose_into_a_predictor_for_the_evaluator(chain, store):
    sage = predictor(chain, seed=0)
    trackers = torch.from_numpy(np.array(store.split("test").sequence(0)["trackers"]))
    with torch.inference_mode():
        windows_out = sage(trackers[:20][None].expand(4, -1, -1, -1))
    assert windows_out.shape == (4, 20, 22, 6) and torch.isfinite(windows_out).all()
    sage.reseed()
    result = Evaluator(sage).evaluate(store.split("test"))
    assert all(math.isfinite(v) for v in result.metrics.values())
    again = Evaluator(predictor(chain, seed=0)).evaluate(store.split("test"))
    assert again.metrics == result.metrics  # the seed fixes every draw


def test_the_refiner_trains_on_the_cached_online_sage_prediction(chain, data, store, tmp_path):
    section = {"model": TINY["refiner"], "sample_steps": STEPS, "seed": 5, "clip_frames": 30}
    upstream = {f"sage_{name}": network(chain, name) for name in ("upper", "lower", "decoder")}
    stage = SageRefinerStage(section, data, **upstream, cache_dir=str(tmp_path))
    module = stage.datamodule(store, val_fraction=0.2)
    result = trained(stage, module, tmp_path / "refiner.pt")
    assert result["moved"] and {"train/loss", "val/mpjpe", "val/unrefined/mpjpe"} <= set(
        result["logged"]
    )
    cached = stage.inputs.get(store, "train", module.train_sequences)
    first = int(module.train_sequences[0])  # the generator starts from the seed on this one
    trackers = torch.from_numpy(np.array(store.split("train").sequence(first)["trackers"]))
    with torch.inference_mode():
        expected = online_predict(predictor(chain, seed=5), trackers)
    torch.testing.assert_close(torch.from_numpy(np.array(cached.sequence(0)["pred6d"])), expected)
    refiner = load_model(result["path"], "refiner")
    assert refiner.config.causal and refiner.config.hidden == 8


def test_checkpoints_leave_the_frozen_networks_out_and_restore_them(chain, tmp_path):
    stage = chain["decoder"]["stage"]
    stage.trainer.save_checkpoint(tmp_path / "last.ckpt")
    state = torch.load(tmp_path / "last.ckpt", weights_only=True)["state_dict"]
    assert state and all(key.startswith("decoder.") for key in state)
    restored = SageDecoderStage.load_from_checkpoint(
        tmp_path / "last.ckpt", **decoder_upstream(chain)
    )
    for key, value in stage.state_dict().items():
        assert torch.equal(restored.state_dict()[key], value), key


@pytest.mark.parametrize(
    "config, upstream, message",
    [
        ({"part": "middle"}, {}, "part must be one of"),
        ({"part": "upper"}, {"sage_upper": "upper"}, "the upper body on none"),
        ({"part": "upper", "sample_steps": 0}, {}, "1 <= steps <= 1000"),
    ],
)
def test_bad_diffusion_configuration_fails_clearly(chain, data, config, upstream, message):
    tokenizers = network(chain, "vqvae")
    upstream = {stage: network(chain, name) for stage, name in upstream.items()}
    with pytest.raises(ValueError, match=message):
        SageDiffusionStage({"model": TINY["denoiser"], **config}, data, tokenizers, **upstream)


def test_bad_configuration_fails_clearly(chain, data):
    tokenizers = network(chain, "vqvae")
    with pytest.raises(ValueError, match="the lower body conditions on the upper denoiser"):
        SageDiffusionStage({"model": TINY["denoiser"], "part": "lower"}, data, tokenizers)
    with pytest.raises(ConfigKeyError, match=r"Key 'layers' not in 'DenoiserConfig'"):
        SageDiffusionStage({"model": {"layers": 2}, "part": "upper"}, data, tokenizers)
    with pytest.raises(ValueError, match=r"model\.latent_dim=16 but the upstream network has 8"):
        wide = {**TINY["denoiser"], "latent_dim": 2 * C}
        SageDiffusionStage({"model": wide, "part": "upper"}, data, tokenizers)
    with pytest.raises(ValueError, match="latents must be one of"):
        decoder(data, chain, latents="noise")
    with pytest.raises(ValueError, match=r"model\.tracker_joints=4 but the data has 3"):
        SageVQVAEStage({"model": {**TINY["vqvae"], "tracker_joints": 4}}, data)
    with pytest.raises(ValueError, match="every loss term has weight 0"):
        zero = dict.fromkeys(("rec", "velocity", "local_joints", "hands", "vq"), 0.0)
        SageVQVAEStage({"model": TINY["vqvae"], "loss": zero}, data)


def test_the_pipeline_runs_sage_and_records_it(tmp_path):
    cfg = compose("train", [*PIPELINE_TINY, *job_overrides(tmp_path)])
    record = run(cfg)
    assert record["status"] == "ok" and record["meta"]["model"] == "sage"
    assert all(math.isfinite(v) for v in record["metrics"].values())
    stages = ["sage_vqvae", "sage_upper", "sage_lower", "sage_decoder", "sage_refiner"]
    assert list(record["stages"]) == stages
    assert record["parameters"]["counted"] == sum(record["parameters"][s] for s in stages)


def test_shared_noise_retrains_only_the_refiner_and_steadies_the_test_motion(tmp_path):
    fresh = run(compose("train", [*PIPELINE_TINY, *job_overrides(tmp_path)]))
    cfg = compose("train", [*PIPELINE_TINY, "eval.noise=shared", *job_overrides(tmp_path)])
    shared = run(cfg)
    assert [s for s, e in shared["stages"].items() if not e["cached"]] == ["sage_refiner"]
    assert shared["metrics"]["jitter"] < fresh["metrics"]["jitter"]


def test_sage_tmt_runs_the_same_pipeline_on_tmt_part_tokenizers(tmp_path):
    cfg = compose("train", [*PIPELINE_TINY, "ablation=sage_tmt", *job_overrides(tmp_path)])
    assert (cfg.meta.model, cfg.meta.ablation, cfg.sage_vqvae.model.tokenizer) == (
        "sage", "sage_tmt", "tmt",
    )  # fmt: skip
    record = run(cfg)
    assert all(math.isfinite(v) for v in record["metrics"].values())
    path = f"{record['stages']['sage_vqvae']['path']}/model.pt"
    tokenizers = load_model(path, "sage_tokenizers")
    assert tokenizers.upper.net.config.scales == (5, 10, 20)


@pytest.mark.slow
def test_the_smoke_experiment_beats_the_mean_pose(tmp_path):
    cfg = compose("train", ["model=sage", "experiment=smoke", *job_overrides(tmp_path)])
    record = run(cfg)
    assert all(math.isfinite(v) for v in record["metrics"].values())
    store = prepare(cfg.data, cfg.paths.cache_dir, 1, progress=False)
    mean_pose = MeanPosePredictor.from_split(store.split("train"))
    baseline = Evaluator(mean_pose).evaluate(store.split("test")).metrics
    for metric in ("mpjpe", "mpjre", "hand_pe"):
        assert record["metrics"][metric] < baseline[metric], metric
