"""Training precision: ``auto`` resolves once per machine to a concrete precision, and every
precision trains the same losses from the same initialisation."""

from __future__ import annotations

import lightning as L
import pytest
import torch

from mmar import autoprecision
from mmar.data.datamodule import MotionDataModule
from mmar.models.motionmar import shared_with
from mmar.stages.generator import GeneratorStage
from mmar.stages.refiner import RefinerStage
from mmar.stages.tokenizer import TokenizerStage
from mmar.training import stage_precision
from tests.conftest import TINY_TOKENIZER
from tests.stages.conftest import quiet_trainer


def test_a_cpu_without_bf16_units_trains_in_float32_unmeasured(monkeypatch, tmp_path):
    monkeypatch.setattr(autoprecision, "has_bf16_units", lambda device: False)
    monkeypatch.setattr(autoprecision, "step_seconds", pytest.fail)  # never measured
    assert stage_precision({"precision": "auto"}, {}) == "32-true"
    assert stage_precision({"precision": "auto"}, {"precision": "32-true"}) == "32-true"
    assert not (tmp_path / "cache" / autoprecision.CACHE_FILE).exists()


@pytest.mark.parametrize(("bf16", "chosen"), [(0.5, "bf16-mixed"), (0.95, "32-true")])
def test_auto_measures_once_and_keeps_bf16_only_where_it_pays(monkeypatch, bf16, chosen):
    measured = []

    def seconds(precision, device):
        measured.append(precision)
        return {"fp32": 1.0, "bf16": bf16}[precision]

    monkeypatch.setattr(autoprecision, "has_bf16_units", lambda device: True)
    monkeypatch.setattr(autoprecision, "step_seconds", seconds)
    assert autoprecision.resolve("auto") == chosen
    assert autoprecision.resolve("auto") == chosen  # from the cache file
    assert sorted(measured) == ["bf16", "fp32"]
    assert autoprecision.resolve("16-mixed") == "16-mixed"  # a given precision is kept


class Losses(L.Callback):
    def __init__(self):
        self.values = []

    def on_train_batch_end(self, trainer, pl_module, outputs, *args) -> None:
        self.values.append(float(outputs["loss"]))


def losses(make_stage, store, precision: str, steps: int = 50) -> list[float]:
    torch.manual_seed(0)
    stage, recorder = make_stage(), Losses()
    L.seed_everything(0)
    if hasattr(stage, "datamodule"):  # the MRN: a clip of each of 4 training sequences a step
        data, per_epoch = stage.datamodule(store, batch_size=1, val_fraction=0.2), 4
    else:  # 4 training sequences x 40 windows: 10 steps an epoch
        data = MotionDataModule(store, batch_size=16, windows_per_sequence=40, val_fraction=0.2)
        per_epoch = 10
    trainer = quiet_trainer(devices=1, max_steps=steps, max_epochs=-(-steps // per_epoch),
                            precision=precision, callbacks=[recorder],
                            limit_val_batches=0)  # fmt: skip
    trainer.fit(stage, datamodule=data)
    return recorder.values


def tokenizer(data):
    return TokenizerStage({"model": dict(TINY_TOKENIZER)}, data)


def generator(data):
    torch.manual_seed(1)
    frozen = tokenizer(data).export()
    model = {**shared_with(frozen.config), "depth": 2, "width": 32, "heads": 4}
    return GeneratorStage({"model": model}, data, tokenizer=frozen)


def refiner(data, cache_dir):
    """The MRN on untrained upstream networks, with clips of 100 frames: 81 GRU steps a direction,
    the recurrence bf16 runs through (mmar.models.refiner)."""
    upstream = generator(data)
    config = {"model": {"hidden": 32}, "decoding": {"mode": "soft", "tau": 2.75},
              "clip_frames": 100}  # fmt: skip
    frozen = upstream.tokenizer.eval(), upstream.export().eval()
    return RefinerStage(config, data, *frozen, cache_dir=str(cache_dir))


@pytest.mark.parametrize("stage", [tokenizer, generator, refiner])
def test_bf16_trains_the_losses_of_float32(store, data, stage, one_thread, tmp_path):
    """50 steps from the same initialisation on the same batches: bf16 autocast (its 8-bit
    mantissa, 2^-8 = 0.4% per rounding) stays within 1e-2 of float32's loss at every step."""
    make = (lambda: stage(data, tmp_path)) if stage is refiner else (lambda: stage(data))
    exact = losses(make, store, "32-true")
    reduced = losses(make, store, "bf16-mixed")
    assert len(exact) == len(reduced) == 50
    for step, (a, b) in enumerate(zip(reduced, exact, strict=True)):
        assert abs(a - b) <= 1e-2 * abs(b), f"step {step}: bf16 {a} vs float32 {b}"


@pytest.mark.parametrize(("precision", "fused"), [("bf16-mixed", True), ("32-true", False)])
def test_the_optimiser_is_fused_under_bf16_and_clips_there_too(store, data, precision, fused):
    """``optim.fused: null``: torch's fused AdamW under bf16, the per-parameter loop in float32.
    Lightning's mixed-precision plugin refuses to clip for a fused optimiser; the stage clips by
    norm itself where nothing scales the gradients. A clip far below the gradients' norm leaves
    the last step's gradients at exactly that norm."""
    stage, clip = generator(data), 1e-4
    trainer = quiet_trainer(devices=1, max_steps=3, max_epochs=1, precision=precision,
                            gradient_clip_val=clip, limit_val_batches=0)  # fmt: skip
    L.seed_everything(0)
    trainer.fit(stage, datamodule=MotionDataModule(store, batch_size=16, windows_per_sequence=8))
    assert bool(trainer.optimizers[0].defaults["fused"]) is fused
    grads = [p.grad for p in stage.parameters() if p.grad is not None]
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    assert norm.item() == pytest.approx(clip, rel=1e-4)
