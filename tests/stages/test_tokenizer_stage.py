"""TokenizerStage: a short fit on a tiny store, gradients, loss weights, the schedule, export/load,
and that a short training reconstructs far better than the mean training pose."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from omegaconf.errors import ConfigKeyError

from mmar import losses
from mmar.body import Skeleton
from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.eval.baselines import MeanPosePredictor
from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import metric_collection
from mmar.models.checkpoint import ModelFileError, load_model, save_model
from mmar.stages.tokenizer import Reconstruction, TokenizerLoss, TokenizerStage
from tests.conftest import TINY_TOKENIZER
from tests.stages.conftest import quiet_trainer

SYNTHETIC = {"subjects": 4, "takes_per_subject": 5, "seconds": [2.0, 4.0], "seed": 0}
TERMS = ("rec", "velocity", "local_joints", "hands", "vq")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    data = {
        "name": "synthetic", "source": "synthetic", "protocol": "synthetic",
        "tracked_joints": [15, 20, 21], "synthetic": SYNTHETIC,
    }  # fmt: skip
    return prepare(data, tmp_path_factory.mktemp("cache"), workers=1, progress=False)


def data_section(tracked=(15, 20, 21), rest_joints=None) -> dict:
    rest = rest_joints or Skeleton.smplh_male().rest_joints.tolist()
    return {"tracked_joints": list(tracked), "rest_joints": rest, "fps": 60, "window": 20}


def stage_for(store=None, tracked=(15, 20, 21), section=None, **model) -> TokenizerStage:
    """The tiny tokenizer's stage; ``section`` the config's other keys (loss, optim, schedule)."""
    rest = store.manifest["skeleton"]["rest_joints"] if store is not None else None
    config = {"model": {**TINY_TOKENIZER, **model}, **(section or {})}
    return TokenizerStage(config, data_section(tracked, rest))


def random_batch(size: int = 4, joints: int = 3) -> dict[str, torch.Tensor]:
    return {
        "targets": torch.randn(size, 20, 22, 6), "trackers": torch.randn(size, 20, joints, 18),
        "positions": torch.randn(size, 20, 22, 3),
    }  # fmt: skip


def trainer(**options) -> L.Trainer:
    return quiet_trainer(devices=1, **options)


def test_fit_logs_every_term_codebook_health_and_validation_metrics(store):
    dm = MotionDataModule(store, batch_size=16, windows_per_sequence=4)
    stage = stage_for(store)
    before = {k: v.clone() for k, v in stage.model.state_dict().items()}
    fit = trainer(max_epochs=1, limit_train_batches=2, limit_val_batches=1)
    fit.fit(stage, dm)
    logged = fit.callback_metrics
    expected = [f"train/{t}" for t in ("loss", *TERMS, "usage/5", "perplexity/20")]
    expected += ["val/mpjpe", "val/mpjre", "val/jitter", "val/hand_pe"]
    assert set(expected) <= set(logged)
    assert all(torch.isfinite(logged[k]) for k in expected)
    changed = [k for k, v in stage.model.state_dict().items() if not torch.equal(v, before[k])]
    assert "quantizer.codebook.weight" in changed and "decoder.proj.weight" in changed


def test_every_parameter_receives_a_gradient(store):
    stage = stage_for(store)
    batch = next(iter(MotionDataModule(store, batch_size=8).train_dataloader()))
    terms, _ = stage.loss_terms(batch)
    stage.weighted(terms).backward()
    silent = [n for n, p in stage.model.named_parameters() if p.grad is None or not p.grad.any()]
    assert not silent


def test_zero_weights_skip_their_terms(monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("a term with weight 0 was computed")

    for name in ("velocity", "local_joints", "hand_alignment", "fk_positions"):
        monkeypatch.setattr(losses, name, must_not_run)
    stage = stage_for(section={"loss": {"velocity": 0, "local_joints": 0, "hands": 0}})
    terms, _ = stage.loss_terms(random_batch())
    assert set(terms) == {"rec", "vq"}


def test_the_loss_is_the_weighted_sum_of_its_terms():
    stage = stage_for(section={"loss": {"rec": 2.0, "velocity": 0.5, "vq": 3.0}})
    assert isinstance(stage.loss_weights, TokenizerLoss)
    assert (stage.loss_weights.rec, stage.loss_weights.hands) == (2.0, 5.0)  # 5: the default
    terms = {"rec": torch.tensor(1.0), "velocity": torch.tensor(4.0), "vq": torch.tensor(0.5)}
    assert stage.weighted(terms).item() == pytest.approx(2.0 + 2.0 + 1.5)


def test_the_paper_weights_are_reachable_by_config():
    from omegaconf import OmegaConf

    from mmar.config import compose

    paper = OmegaConf.to_container(compose("train", ["recipe=paper"]).tokenizer.loss)
    # levels: the spatial hierarchy's term, at its default (the temporal tokenizer has none)
    assert paper == {"rec": 1.0, "root_weight": 1.0, "velocity": 0.0, "local_joints": 5.0,
                     "hands": 5.0, "vq": 0.25, "levels": 1.0}  # fmt: skip
    stage = stage_for(section={"loss": paper}).eval()
    batch = random_batch()
    terms, _ = stage.loss_terms(batch)
    assert set(terms) == {"rec", "local_joints", "hands", "vq"}
    recon = stage.model(batch["targets"], batch["trackers"]).recon
    unweighted = losses.rotation_reconstruction(recon, batch["targets"], root_weight=1.0)
    torch.testing.assert_close(terms["rec"], unweighted)


def test_four_trackers_set_the_model_input():
    with pytest.raises(ValueError, match="tracker_joints=3 but the data has 4"):
        stage_for(tracked=(0, 15, 20, 21))  # the model's size is given, not taken from the data
    stage = stage_for(tracked=(0, 15, 20, 21), tracker_joints=4)
    assert stage.model.config.tracker_joints == 4
    terms, _ = stage.loss_terms(random_batch(joints=4))
    assert set(terms) == set(TERMS)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"section": {"loss": {"recon": 1.0}}}, ConfigKeyError, r"loss\.recon"),
        ({"section": {"optim": {"momentum": 0.9}}}, ConfigKeyError, r"optim\.momentum"),
        ({"section": {"schedule": {"step": 3}}}, ConfigKeyError, r"schedule\.step"),
        ({"section": {"loss": {"hands": -1.0}}}, ValueError, "must be >= 0"),
        ({"tracker_joints": 4}, ValueError, "tracker_joints=4 but the data has 3"),
        ({"tracked": (15, 20), "tracker_joints": 2}, ValueError, r"do not include joints \[21\]"),
        ({"section": {"loss": dict.fromkeys(TERMS, 0)}}, ValueError, "weight 0"),
    ],
)
def test_bad_configuration_is_named(kwargs, error, message):
    with pytest.raises(error, match=message):
        stage_for(**kwargs)


def test_missing_data_keys_are_named():
    with pytest.raises(ValueError, match=r"lacks \['rest_joints'\]"):
        TokenizerStage(
            {"model": TINY_TOKENIZER}, {"tracked_joints": [15, 20, 21], "fps": 60, "window": 20}
        )


class LearningRates(L.Callback):
    def __init__(self):
        self.seen = []

    def on_train_epoch_start(self, trainer, pl_module):
        self.seen.append(trainer.optimizers[0].param_groups[0]["lr"])


def test_learning_rate_steps_at_the_milestones(store):
    optim = {"lr": 1e-2, "weight_decay": 0.1, "betas": [0.8, 0.9]}
    stage = stage_for(
        store, section={"optim": optim, "schedule": {"milestones": [1, 3], "gamma": 0.5}}
    )
    recorder = LearningRates()
    dm = MotionDataModule(store, batch_size=8, windows_per_sequence=1)
    trainer(max_epochs=4, limit_train_batches=1, limit_val_batches=0, callbacks=[recorder]).fit(
        stage, dm
    )
    assert recorder.seen == pytest.approx([1e-2, 5e-3, 5e-3, 2.5e-3])
    group = stage.configure_optimizers()["optimizer"].param_groups[0]
    assert group["weight_decay"] == 0.1 and tuple(group["betas"]) == (0.8, 0.9)


def test_export_and_load_give_the_same_tokenizer(tmp_path):
    stage = stage_for()
    with torch.no_grad():
        stage.model.quantizer.codebook.weight.normal_()  # away from the initialisation
    stage.model.quantizer.usage_ema.fill_(0.5)
    assert stage.export() is stage.model
    save_model(stage.export(), tmp_path / "model.pt")
    loaded = load_model(tmp_path / "model.pt", "tokenizer")
    assert type(loaded) is type(stage.model) and loaded.config == stage.model.config
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    assert torch.equal(loaded.quantizer.usage_ema, stage.model.quantizer.usage_ema)
    batch = random_batch()
    with torch.no_grad():
        expected = stage.model.eval()(batch["targets"], batch["trackers"])
        got = loaded(batch["targets"], batch["trackers"])
    assert torch.equal(got.recon, expected.recon)
    assert all(torch.equal(a, b) for a, b in zip(got.indices, expected.indices, strict=True))


def test_load_rejects_another_stage_file(tmp_path):
    torch.save({"kind": "refiner", "config": {}, "state_dict": {}}, tmp_path / "model.pt")
    with pytest.raises(ModelFileError, match="not a tokenizer model file"):
        load_model(tmp_path / "model.pt", "tokenizer")


def score(predictor, dm: MotionDataModule, skeleton: Skeleton) -> dict[str, float]:
    """Offline reconstruction of the held-out sequences, every published metric."""
    evaluator = Evaluator(predictor, protocol="offline", skeleton=skeleton)
    metrics = metric_collection()
    with torch.no_grad():
        for batch in dm.val_dataloader():
            evaluator.update(metrics, batch)
    return {k: float(v) for k, v in metrics.compute().items()}


def test_a_short_training_reconstructs_far_better_than_the_mean_pose(store, one_thread):
    L.seed_everything(0)
    dm = MotionDataModule(store, batch_size=32, windows_per_sequence=40, val_fraction=0.2)
    model = {"width": 64, "code_dim": 16, "codebook_size": 64, "dropout": 0.0}
    stage = stage_for(store, section={"optim": {"lr": 2e-3}}, **model)
    trainer(max_epochs=30, limit_val_batches=0).fit(stage, dm)  # about 500 steps
    skeleton = Skeleton(torch.tensor(store.manifest["skeleton"]["rest_joints"]))
    trained = score(Reconstruction(stage.model.eval()), dm, skeleton)
    mean_pose = score(MeanPosePredictor.from_split(store.split("train")), dm, skeleton)
    assert trained["mpjpe"] < 0.6 * mean_pose["mpjpe"]
    assert trained["hand_pe"] < 0.5 * mean_pose["hand_pe"]
