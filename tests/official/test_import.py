"""``mmar import-official``: the published layouts, clear errors, and evaluating without training."""

from __future__ import annotations

import json
import math
import shutil
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from mmar.config import compose
from mmar.models.transformer import sinusoidal_positions
from mmar.official import OfficialWeightsError, cli, import_official, official_entries
from mmar.official.convert import _block_causal
from mmar.pipeline import run
from tests.conftest import TINY, job_overrides

VQ, VAR, REF = "vqvae/best.pth.tar", "var/best.pth.tar", "refiner/best.pth.tar"
# The fixture's sizes (../shared/reference/official/README.md) as config overrides.
FIXTURE_SIZES = [
    "tokenizer.model.width=64", "tokenizer.model.heads=4", "tokenizer.model.enc_layers=1",
    "tokenizer.model.dec_layers=1", "tokenizer.model.code_dim=16",
    "tokenizer.model.codebook_size=64", "generator.model.depth=2", "generator.model.width=128",
    "generator.model.heads=2", "refiner.model.hidden=64",
]  # fmt: skip


@pytest.fixture(scope="module")
def official_dir(shared_dir) -> Path:
    folder = shared_dir / "reference" / "official"
    if not (folder / "S1" / VAR).is_file():
        pytest.skip(f"{folder} (official-checkpoint fixtures) not found")
    return folder


@pytest.fixture
def release(tmp_path, official_dir) -> Path:
    """A writable copy of the fixture's S1 folder."""
    return Path(shutil.copytree(official_dir / "S1", tmp_path / "outputs" / "S1"))


def edit(path: Path, change) -> None:
    """Load a release file, let ``change`` modify it in place, save it back."""
    obj = torch.load(path, weights_only=True)
    change(obj)
    torch.save(obj, path)


def count(entry) -> int:
    state = torch.load(entry.model_file, weights_only=True)["state_dict"]
    return sum(v.numel() for k, v in state.items() if "usage_ema" not in k and "unused" not in k)


# --- the published layouts ---------------------------------------------------------------------


def buffer_value(key: str, shape: list[int], scales: tuple[int, ...]) -> torch.Tensor:
    """What the release constructs for a buffer (the layouts hold no tensor data)."""
    if key.endswith("pos.0.pe"):
        return sinusoidal_positions(shape[1], shape[2])[None]
    if key == "lvl_1L":
        return torch.tensor([[k for k, t in enumerate(scales) for _ in range(t)]])
    if key == "attn_bias_for_masking":
        return _block_causal(scales)
    if key.endswith("zero_k_bias"):
        return torch.zeros(shape)
    return torch.rand(shape)  # ema_vocab_hit_SV: a statistic


def random_state(entries: list[dict], scales: tuple[int, ...]) -> OrderedDict:
    state = OrderedDict()
    for e in entries:
        if e["role"] == "buffer":
            state[e["key"]] = buffer_value(e["key"], e["shape"], scales)
        else:
            state[e["key"]] = torch.randn(e["shape"]) * 0.02
    return state


def write_layout(layout: dict, folder: Path) -> None:
    """Random weights in the release's containers at the published sizes of ``layout``."""
    setting = layout["setting"]
    files = layout["files"]
    var = files[f"{setting}/{VAR}"]["items"]
    scales = tuple(var["trainer"]["items"]["config"]["items"]["patch_nums"]["value"])
    args = {k: v["value"] for k, v in var["args"]["items"].items() if "value" in v}
    state = {name: random_state(files[f"{setting}/{name}"]["state_dict"], scales)
             for name in (VQ, REF)}  # fmt: skip
    weights = random_state(var["trainer"]["items"]["var_wo_ddp"]["state_dict"], scales)
    container = {"epoch": 500, "iter": 0, "args": args,
                 "trainer": {"config": {"patch_nums": scales}, "var_wo_ddp": weights}}  # fmt: skip
    for name, obj in ((VQ, state[VQ]), (VAR, container), (REF, state[REF])):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        torch.save(obj, folder / name)


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["s1", "s2", "s3"])
def test_published_layouts_import_with_their_parameter_counts(tmp_path, official_dir, setting):
    layout = json.loads((official_dir / f"{setting}_layout.json").read_text())
    write_layout(layout, tmp_path / "outputs" / setting.upper())
    entries = import_official(tmp_path / "outputs", setting, tmp_path / "cache")
    in_files = layout["derived"]["n_params"]
    code_dim = layout["sizes"]["Cvae"]
    unused_phi = code_dim * code_dim * 3 + code_dim  # qresi_ls.1: no scale of (5, 10, 20) uses it
    assert count(entries["tokenizer"]) == in_files["vqvae"] - unused_phi
    assert count(entries["generator"]) == in_files["var"]
    assert count(entries["refiner"]) == in_files["refiner"]
    assert entries["generator"].info["parameters"] == in_files["var"]
    if setting == "s1":  # the paper's and the figures
        assert in_files == {"vqvae": 26_361_220, "var": 40_514_624, "refiner": 1_849_476}
        assert count(entries["tokenizer"]) == 26_348_868
    tracked = {"s2": 4}.get(setting, 3)
    config = torch.load(entries["generator"].model_file, weights_only=True)["config"]
    assert (config["tracker_joints"], config["width"], config["depth"]) == (tracked, 512, 8)
    # the README's command: experiment=paper_sN describes exactly these networks
    cfg = compose("train", [f"experiment=paper_{setting}", "weights=official"])
    assert official_entries(cfg, tmp_path / "cache") == entries


# --- errors name the file and the key ----------------------------------------------------------


def import_error(release: Path, setting: str = "s1") -> str:
    """The error of importing ``release`` (an ``outputs/S1`` folder) as ``setting``."""
    with pytest.raises(OfficialWeightsError) as error:
        import_official(release, setting, release.parent / "cache")
    return str(error.value)


def test_a_missing_file(release):
    (release / REF).unlink()
    message = import_error(release)
    assert str(release / REF) in message and "not found" in message


def test_a_folder_without_the_setting(release):
    message = import_error(release.parent, "s2")  # outputs/ holds S1 only
    assert str(release.parent) in message and "no S2 folder (it holds S1)" in message


def test_a_truncated_file(release):
    data = (release / VQ).read_bytes()
    (release / VQ).write_bytes(data[: len(data) // 2])
    message = import_error(release)
    assert str(release / VQ) in message and "truncated or damaged" in message


def test_weights_of_another_setting(release):
    message = import_error(release, "s2")  # S1's three trackers imported as S2
    assert "3 trackers" in message and "S2 has 4" in message
    message = import_error(release, "s3")  # S1's training paths in the VAR's args
    assert str(release / VAR) in message and "trained as S1, imported as S3" in message


def test_s2_weights_imported_as_s1(release):
    def four_trackers(state):
        for key in ("up_sparse.weight", "cond_encoder.input_proj.weight"):
            if key in state:
                state[key] = torch.randn(state[key].shape[0], 72)

    edit(release / VQ, four_trackers)
    edit(release / VAR, lambda c: four_trackers(c["trainer"]["var_wo_ddp"]))
    message = import_error(release, "s1")
    assert "4 trackers" in message and "these are not S1 weights" in message


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda s: s.__setitem__("extra.weight", torch.zeros(3)), "unexpected key 'extra.weight'"),
        (lambda s: s.pop("reg_body.2.bias"), "key 'reg_body.2.bias' missing"),
        (lambda s: s.__setitem__("decoder_stacks.0.blocks.0.mlp.2.bias", torch.zeros(65)),
         "'decoder_stacks.0.blocks.0.mlp.2.bias' is [65], expected [64]"),
        (lambda s: s["decoder_stacks.0.pos.0.pe"].mul_(2), "does not hold the sine position table"),
        (lambda s: s["emb.weight"].__setitem__((0, 0), math.nan), "holds NaN or Inf"),
    ],
)  # fmt: skip
def test_a_damaged_state_dict(release, change, expected):
    edit(release / VQ, change)
    edit(release / VAR, lambda c: c["trainer"].pop("vae_local"))  # the copy would differ first
    message = import_error(release)
    assert str(release / VQ) in message and expected in message


def test_a_var_trained_on_another_vqvae(release):
    edit(release / VAR, lambda c: c["trainer"]["vae_local"]["emb.bias"].add_(1.0))
    message = import_error(release)
    assert str(release / VAR) in message and "differs from" in message and "'emb.bias'" in message


def test_a_var_buffer_that_is_not_the_release_construction(release):
    edit(release / VAR, lambda c: c["trainer"]["var_wo_ddp"]["blocks.1.attn.zero_k_bias"].add_(1))
    message = import_error(release)
    assert str(release / VAR) in message and "'blocks.1.attn.zero_k_bias'" in message


def test_the_command_prints_one_line_per_problem(release, capsys):
    assert cli([str(release.parent), "--setting", "s1", "--cache-dir", str(release / "c")]) == 0
    out = capsys.readouterr().out
    assert "generator" in out and "748,100 parameters" in out  # the fixture's VAR
    assert "python train.py experiment=paper_s1 weights=official" in out
    (release / VAR).unlink()
    assert cli([str(release), "--setting", "s1", "--cache-dir", str(release / "c")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(release / VAR) in err[0]


# --- evaluating the imported weights -----------------------------------------------------------


def official_overrides(tmp_path: Path, *extra: str) -> list[str]:
    return [*TINY, "weights=official", "weights.setting=s1", *FIXTURE_SIZES,
            *job_overrides(tmp_path), *extra]  # fmt: skip


@pytest.fixture
def imported(tmp_path, official_dir) -> Path:
    import_official(official_dir, "s1", tmp_path / "cache")
    return tmp_path / "cache" / "official" / "s1"


def test_train_py_evaluates_the_imported_stages_without_training(tmp_path, imported):
    record = run(compose("train", official_overrides(tmp_path)))
    assert record["status"] == "ok" and record["meta"]["model"] == "motionmar_official"
    assert all(math.isfinite(v) for v in record["metrics"].values())
    for stage, entry in record["stages"].items():
        assert entry["cached"] and entry["seconds"] == 0.0 and entry["key"] == "official-s1"
        assert Path(entry["path"]) == imported / stage
    assert record["parameters"]["counted"] == 748_100 + 59_268  # VAR + refiner (the fixture's)
    assert not (tmp_path / "cache" / "stages").exists()  # nothing trained, nothing cached


def test_a_config_that_describes_other_networks_is_refused(tmp_path, imported):
    with pytest.raises(ValueError, match=r"generator\.model\.sac='none' \(imported: 'latent'\)"):
        run(compose("train", official_overrides(tmp_path, "ablation=no_sac")))
    with pytest.raises(ValueError, match=r"tokenizer\.model\.width=32 \(imported: 64\)"):
        run(compose("train", official_overrides(tmp_path, "tokenizer.model.width=32")))


def test_weights_that_were_not_imported(tmp_path):
    with pytest.raises(ValueError, match="mmar import-official <folder> --setting s1"):
        run(compose("train", official_overrides(tmp_path)))


def test_mmar_evaluate_scores_the_imported_stages(tmp_path, imported, capsys):
    from mmar.evaluate import cli as evaluate
    from mmar.results import load_records

    overrides = official_overrides(tmp_path)
    out = tmp_path / "records"
    assert evaluate([*overrides, "--predictor", "trained", "--out", str(out), "--no-progress"]) == 0
    (record,) = load_records(out)
    assert record["predictor"] == "trained" and record["meta"]["model"] == "motionmar_official"
    assert all(math.isfinite(v) for v in record["metrics"].values())
