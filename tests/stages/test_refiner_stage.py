"""The refiner stage: cached generated inputs, clips, losses, training, export and evaluation."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError
from torch import nn

from mmar import losses
from mmar.body.rotations import sixd_to_rotmat
from mmar.config import compose
from mmar.data.prepare import prepare
from mmar.data.store import StoreError
from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import metric_collection
from mmar.eval.protocol import online_predict
from mmar.models.checkpoint import ModelFileError, load_model, save_model
from mmar.models.motionmar import MotionMARPredictor, shared_with
from mmar.stages.generator import GeneratorStage
from mmar.stages.predicted_inputs import COMPLETE
from mmar.stages.refiner import RefinerStage
from mmar.stages.refiner_data import ClipDataset
from mmar.stages.tokenizer import TokenizerStage
from tests.conftest import TINY_TOKENIZER
from tests.data.helpers import write_motion
from tests.stages.conftest import quiet_trainer

TINY_MAN = dict(depth=2, width=32, heads=4)
TINY_MRN = dict(hidden=16)
DECODING = {"mode": "soft", "tau": 2.75}
CLIP = 30  # 11 refined frames per clip; the tiny store's sequences have 49 to 69 frames
WINDOW = 20


@pytest.fixture(scope="module")
def upstream(tmp_path_factory, data) -> dict[str, nn.Module]:
    """Untrained tiny tokenizer and MAN, exported by their stages and read back frozen from their
    model files, under the refiner's names for them."""
    folder = tmp_path_factory.mktemp("upstream")
    tokenizer = TokenizerStage({"model": TINY_TOKENIZER}, data).export()
    tokenizer = load_model(save_model(tokenizer, folder / "tokenizer.pt"), "tokenizer")
    man_config = {**TINY_MAN, **shared_with(tokenizer.config)}
    man = GeneratorStage({"model": man_config}, data, tokenizer=tokenizer).export()
    man = load_model(save_model(man, folder / "generator.pt"), "man")
    return {"tokenizer": tokenizer, "generator": man}


def make_stage(data, upstream, cache_dir, loss=None, model=None, clip_frames=CLIP):
    config = {
        "model": {**TINY_MRN, **(model or {})}, "loss": loss or {}, "decoding": DECODING,
        "clip_frames": clip_frames,
    }  # fmt: skip
    return RefinerStage(config, data, **upstream, cache_dir=str(cache_dir))


def frozen_predictor(upstream) -> MotionMARPredictor:
    """The predictor the refiner's inputs come from: the frozen networks, the test decoding."""
    return MotionMARPredictor(upstream["tokenizer"], upstream["generator"], DECODING)


def trainer(**kwargs) -> L.Trainer:
    return quiet_trainer(**{"max_epochs": 2, **kwargs})


def sequence(split, index: int, key: str) -> torch.Tensor:
    return torch.from_numpy(np.array(split.sequence(index)[key]))


@pytest.fixture
def predictor_calls(monkeypatch) -> list[int]:
    """The number of windows each call of any MotionMARPredictor was given."""
    calls, forward = [], MotionMARPredictor.forward

    def counted(self, trackers):
        calls.append(len(trackers))
        return forward(self, trackers)

    monkeypatch.setattr(MotionMARPredictor, "forward", counted)
    return calls


def test_inputs_are_generated_once_as_the_online_prediction_then_reused(
    tmp_path, store, data, upstream, predictor_calls
):
    stage = make_stage(data, upstream, tmp_path)
    module = stage.datamodule(store, val_fraction=0.2)
    trainer(max_epochs=1).fit(stage, module)
    train = store.split("train")
    # every frame of every train and validation sequence, through the online protocol
    assert sum(predictor_calls) == train.num_frames
    cached = stage.inputs.get(store, "train", module.train_sequences)
    predictor = frozen_predictor(upstream)
    for k, i in enumerate(module.train_sequences):
        expected = online_predict(predictor, sequence(train, i, "trackers"))
        torch.testing.assert_close(sequence(cached, k, "pred6d"), expected)

    predictor_calls.clear()
    again = make_stage(data, upstream, tmp_path)
    trainer(max_epochs=1).fit(again, again.datamodule(store, val_fraction=0.2))
    assert predictor_calls == []  # a second fit reads the cache
    other = make_stage(data, upstream, tmp_path / "elsewhere")
    other.datamodule(store, val_fraction=0.2).prepare_data()
    assert sum(predictor_calls) == train.num_frames


def test_clips_are_the_last_frames_of_unpadded_windows(tmp_path, store, data, upstream):
    module = make_stage(data, upstream, tmp_path).datamodule(store, val_fraction=0.2)
    dataset = module.train_dataset()
    train, predictor = store.split("train"), frozen_predictor(upstream)
    k = 0
    i, length = int(module.train_sequences[k]), int(train.lengths[module.train_sequences[k]])
    targets = sequence(train, i, "targets")
    firsts = set()
    for _ in range(300):
        clip = dataset.clip(k)
        assert clip["pred6d"].shape == (CLIP - WINDOW + 1, 22, 6)
        (first,) = (targets == clip["targets"][0]).all(dim=(1, 2)).nonzero()[0].tolist()
        firsts.add(first)
    # every start the release draws (0 .. length - CLIP - 1), never its last one, length - CLIP
    assert firsts == set(range(WINDOW - 1, length - (CLIP - WINDOW + 1)))

    trackers = sequence(train, i, "trackers")
    frames = range(first, first + CLIP - WINDOW + 1)
    windows = torch.stack([trackers[f - WINDOW + 1 : f + 1] for f in frames])  # no padding
    torch.testing.assert_close(clip["pred6d"], predictor(windows)[:, -1], atol=1e-5, rtol=1e-5)
    for key in ("targets", "trackers", "positions"):
        torch.testing.assert_close(clip[key], sequence(train, i, key)[first : frames.stop])


def test_sequences_of_20_frames_train_and_a_short_clip_leaves_out_the_terms_it_cannot_give(
    tmp_path, data, upstream
):
    """As released, every sequence of at least one window trains (20 frames: one refined frame)."""
    root = tmp_path / "raw"
    (root / "splits").mkdir(parents=True)
    raw_frames = {"train": (42, 44, 48), "test": (60,)}  # 120 fps: 20, 21 and 23 stored frames
    for split, frames in raw_frames.items():
        names = [f"A/{split}{i}/take_poses.npz" for i in range(len(frames))]
        for i, (name, n) in enumerate(zip(names, frames, strict=True)):
            write_motion(root / name, frames=n, seed=i)
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")
    source = {
        "name": "short",
        "source": "folder",
        "root": str(root),
        "tracked_joints": [15, 20, 21],
    }
    short = prepare(source, tmp_path / "cache", workers=1, progress=False)
    stage = make_stage(data, upstream, tmp_path)
    dataset = stage.datamodule(short, val_on_test=True).train_dataset()
    clips = sorted((dataset.clip(k) for k in range(len(dataset))), key=lambda c: len(c["pred6d"]))
    assert [len(c["pred6d"]) for c in clips] == [1, 2, 4]
    expected = (
        {"rec", "rotation", "local_joints", "hands"},
        {"rec", "rotation", "local_joints", "hands", "velocity"},
        {"rec", "rotation", "local_joints", "hands", "velocity", "velocity3", "jitter"},
    )
    for clip, names in zip(clips, expected, strict=True):
        batch = {key: value[None] for key, value in clip.items()}
        terms = stage.loss_terms(stage(batch["pred6d"]), batch)
        assert set(terms) == names
        assert all(torch.isfinite(term) for term in terms.values())


def test_short_sequences_are_whole_clips_and_batches_take_equal_clips(
    tmp_path, store, data, upstream
):
    stage = make_stage(data, upstream, tmp_path, clip_frames=55)
    module = stage.datamodule(store, val_fraction=0.2)
    lengths = store.split("train").lengths[module.train_sequences]
    dataset = module.train_dataset()
    assert len(dataset) == len(lengths)
    for k, length in enumerate(lengths):
        assert len(dataset.clip(k)["pred6d"]) == min(length, 55) - WINDOW + 1
    batched = stage.datamodule(store, val_fraction=0.2, batch_size=2).train_dataset()
    assert len(batched) == (lengths >= 55).sum() < len(lengths)  # too short for a full clip
    batch = batched.__getitems__([0, 1])
    assert batch["pred6d"].shape == (2, 55 - WINDOW + 1, 22, 6)
    assert batch["trackers"].shape == (2, 55 - WINDOW + 1, 3, 18)
    generated = stage.inputs.get(store, "train", module.train_sequences)
    with pytest.raises(StoreError, match="does not hold the sequences"):
        ClipDataset(store.split("train"), module.train_sequences[::-1], generated, 55, WINDOW)


def test_fit_trains_the_refiner_and_logs_refined_beside_unrefined_metrics(
    tmp_path, store, data, upstream
):
    stage = make_stage(data, upstream, tmp_path)
    before = {k: v.clone() for k, v in stage.model.state_dict().items()}
    module = stage.datamodule(store, val_fraction=0.2)
    run = trainer()
    run.fit(stage, module)
    assert any(not torch.equal(v, before[k]) for k, v in stage.model.state_dict().items())
    logged = run.callback_metrics
    terms = ("rec", "rotation", "velocity", "velocity3", "local_joints", "hands", "jitter")
    assert all(np.isfinite(float(logged[f"train/loss/{t}"])) for t in terms)
    assert {"train/loss", "val/loss", "val/loss/jitter", "val/mpjpe", "val/mpjre"} <= set(logged)
    assert float(logged["val/jitter"]) > 1.0  # the metric (m/s^3), not the loss term (no fps^3)

    # the unrefined numbers are the plain online evaluation of the frozen predictor
    metrics = metric_collection(fps=60)
    evaluator = Evaluator(frozen_predictor(upstream), skeleton=store.skeleton)
    for batch in module.val_dataset():
        evaluator.update(metrics, batch)
    for name in ("mpjpe", "mpjve", "jitter"):
        expected = float(metrics.compute()[name])
        assert float(logged[f"val/unrefined/{name}"]) == pytest.approx(expected, rel=1e-4)
    assert float(logged["val/mpjpe"]) != pytest.approx(float(logged["val/unrefined/mpjpe"]))


def test_loss_terms_zero_at_the_target_skip_zero_weights_and_follow_options(
    tmp_path, store, data, upstream
):
    stage = make_stage(data, upstream, tmp_path)
    batch = stage.datamodule(store, val_fraction=0.2).train_dataset().__getitems__([0])
    targets = batch["targets"]
    terms = stage.loss_terms(targets, batch)
    assert set(terms) == {
        "rec",
        "rotation",
        "velocity",
        "velocity3",
        "local_joints",
        "hands",
        "jitter",
    }
    positions = losses.fk_positions(sixd_to_rotmat(targets), stage.skeleton)
    torch.testing.assert_close(terms.pop("jitter"), losses.jitter(positions))  # not a comparison
    assert all(value < 1e-5 for value in terms.values()), terms

    pred = batch["pred6d"]
    paper_loss = OmegaConf.to_container(compose("train", ["recipe=paper"]).refiner.loss)
    paper = make_stage(data, upstream, tmp_path, loss=paper_loss)
    terms = paper.loss_terms(pred, batch)
    assert set(terms) == {"rotation", "velocity", "velocity3"}
    torch.testing.assert_close(terms["velocity3"], losses.velocity_l1(pred, targets, 3))
    geodesic = make_stage(data, upstream, tmp_path, loss={"rotation_distance": "geodesic"})
    torch.testing.assert_close(
        geodesic.loss_terms(pred, batch)["rotation"], losses.geodesic_rotation(pred, targets)
    )
    torch.testing.assert_close(
        stage.loss_terms(pred, batch)["velocity3"], losses.velocity(pred, targets, stride=3)
    )


def test_optimizer_is_adamw_stepped_down_at_epoch_15(tmp_path, data, upstream):
    stage = make_stage(data, upstream, tmp_path)
    config = stage.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    assert (
        isinstance(optimizer, torch.optim.AdamW) and config["lr_scheduler"]["interval"] == "epoch"
    )
    group = optimizer.param_groups[0]
    assert (group["lr"], group["weight_decay"], group["betas"]) == (8e-5, 1e-4, (0.9, 0.999))
    lrs = []
    for _ in range(17):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[14] == pytest.approx(8e-5) and lrs[15] == lrs[16] == pytest.approx(1.6e-5)


def test_export_loads_as_the_evaluators_refiner(tmp_path, store, data, upstream):
    stage = make_stage(data, upstream, tmp_path, model={"bidirectional": False})
    torch.nn.init.normal_(stage.model.head.weight, std=0.01)  # a visible correction
    refiner = load_model(save_model(stage.export(), tmp_path / "model.pt"), "refiner")
    assert not refiner.training and not any(p.requires_grad for p in refiner.parameters())
    assert refiner.config.causal and refiner.config.hidden == 16
    for key, value in stage.model.state_dict().items():
        assert torch.equal(refiner.state_dict()[key], value)

    predictor = frozen_predictor(upstream)
    plain = Evaluator(predictor).evaluate(store.split("test"))
    refined = Evaluator(predictor, refiner=refiner).evaluate(store.split("test"))
    assert refined.metrics["mpjpe"] != pytest.approx(plain.metrics["mpjpe"])
    save_model(upstream["generator"], tmp_path / "g.pt")
    with pytest.raises(ModelFileError, match="not a refiner"):
        load_model(tmp_path / "g.pt", "refiner")


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"loss": {"rotaton": 1.0}}, ConfigKeyError, "rotaton"),
        (
            {"loss": {"rotation_distance": "chordal"}},
            ValueError,
            "rotation_distance must be one of",
        ),
        ({"loss": {"velocity_distance": "l2"}}, ValueError, "velocity_distance must be one of"),
        ({"loss": {"jitter": -1.0}}, ValueError, "must be >= 0"),
        ({"model": {"width": 8}}, ConfigKeyError, "width"),
        ({"clip_frames": 22}, ValueError, "clip_frames=22"),
    ],
)
def test_bad_configuration_fails_clearly(kwargs, error, message, tmp_path, data, upstream):
    with pytest.raises(error, match=message):
        make_stage(data, upstream, tmp_path, **kwargs)


def test_loss_terms_run_in_float32_under_mixed_precision(tmp_path, store, data, upstream):
    stage = make_stage(data, upstream, tmp_path)
    batch = stage.datamodule(store, val_fraction=0.2).train_dataset().__getitems__([0])
    pred = batch["targets"] + 0.05 * torch.randn_like(batch["targets"])  # a real motion, off
    with torch.autocast("cpu", dtype=torch.bfloat16):  # FK in bf16 would be ~5 mm off
        mixed = stage.loss_terms(pred, batch)
    positions = losses.fk_positions(sixd_to_rotmat(pred), stage.skeleton)
    torch.testing.assert_close(mixed["jitter"], losses.jitter(positions))
    torch.testing.assert_close(
        mixed["local_joints"], losses.joint_distance(positions, batch["positions"])
    )
    assert all(value.dtype == torch.float32 for value in mixed.values())


def test_a_checkpoint_restores_the_refiner(tmp_path, store, data, upstream, predictor_calls):
    stage = make_stage(data, upstream, tmp_path)
    run = trainer(max_epochs=1, limit_val_batches=0)
    run.fit(stage, stage.datamodule(store, val_fraction=0.2))
    run.save_checkpoint(tmp_path / "last.ckpt")
    saved = torch.load(tmp_path / "last.ckpt", weights_only=False)["state_dict"]
    assert saved and all(key.startswith("model.") for key in saved)  # no upstream network
    restored = RefinerStage.load_from_checkpoint(
        tmp_path / "last.ckpt", **upstream, cache_dir=str(tmp_path)
    )
    assert restored.config == stage.config and restored.clip_frames == CLIP
    for key, value in stage.model.state_dict().items():
        assert torch.equal(restored.model.state_dict()[key], value)
    predictor_calls.clear()
    restored.datamodule(store, val_fraction=0.2).prepare_data()
    assert predictor_calls == []  # the same inputs: the restored stage reads its run's cache


def test_generating_with_a_tokenizer_of_another_window_fails_clearly(
    tmp_path, store, data, upstream
):
    # the tokenizer's window (20) and the data's (10) both named, before anything is generated
    with pytest.raises(ValueError, match=r"(?s)tokenizer.*\b20\b.*\b10\b"):
        stage = make_stage({**data, "window": 10}, upstream, tmp_path)
        stage.inputs.get(store, "test", np.arange(1))
    assert not any(tmp_path.rglob(COMPLETE))
