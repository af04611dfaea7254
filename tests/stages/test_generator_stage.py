"""The generator stage: MAN trains on a frozen tokenizer's tokens; loss, schedule, export, predictor,
and a short tokenizer-then-generator run on the synthetic set against the mean pose."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import lightning as L
import pytest
import torch
from omegaconf.errors import ConfigKeyError

from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.eval.baselines import MeanPosePredictor
from mmar.eval.evaluate import Evaluator
from mmar.models.checkpoint import ModelFileError, load_model, save_model
from mmar.models.man import MANConfig
from mmar.models.motionmar import MotionMARPredictor, shared_with
from mmar.stages.config import WarmupHoldDecayFactor
from mmar.stages.generator import GeneratorLoss, GeneratorStage, scale_means, weigh_scales
from mmar.stages.tokenizer import TokenizerStage
from tests.conftest import TINY_TOKENIZER, needs_cxx
from tests.stages.conftest import quiet_trainer

TINY_MAN = dict(depth=2, width=32, heads=4)
VARIANTS = {
    "block": ({}, {}),
    "token": ({"scales": [20]}, {"mask": "token"}),
    "continuous": ({"continuous": True}, {}),
}
DECODING = {"mode": "argmax"}
pytestmark = pytest.mark.usefixtures("one_thread")


def tokenizer_file(folder, data, variant: str = "block") -> str:
    """An untrained tiny tokenizer's ``model.pt``, written from the tokenizer stage's export."""
    stage = TokenizerStage({"model": {**TINY_TOKENIZER, **VARIANTS[variant][0]}}, data)
    return str(save_model(stage.export(), folder / f"tokenizer-{variant}.pt"))


@pytest.fixture(scope="module")
def tokenizer_paths(tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("tokenizers")
    return {variant: tokenizer_file(folder, data, variant) for variant in VARIANTS}


def make_stage(data, tokenizer_paths, variant="block", model=None, **section) -> GeneratorStage:
    """MAN on a fresh copy of the variant's frozen tokenizer (read from its file, as the pipeline
    does), the fields it shares with the tokenizer given; ``section`` the config's other keys."""
    tokenizer = load_model(tokenizer_paths[variant], "tokenizer")
    model = {**shared_with(tokenizer.config), **TINY_MAN, **VARIANTS[variant][1], **(model or {})}
    config = {"model": model, "decoding": DECODING, **section}
    return GeneratorStage(config, data, tokenizer=tokenizer)


def datamodule(store, **kwargs) -> MotionDataModule:
    options = dict(windows_per_sequence=4, batch_size=8, val_fraction=0.2, max_val_sequences=1)
    return MotionDataModule(store, **{**options, **kwargs})


def trainer(**kwargs) -> L.Trainer:
    return quiet_trainer(**{"max_epochs": 2, "gradient_clip_val": 2.0, **kwargs})


def window_batch(store, size: int = 4) -> dict[str, torch.Tensor]:
    return datamodule(store, batch_size=size).train_dataset().__getitems__(list(range(size)))


class Probe(L.Callback):
    """The learning rate of every step, and the modes the networks train in."""

    def __init__(self) -> None:
        self.lrs: list[float] = []
        self.modes: set[tuple[bool, bool]] = set()

    def on_train_batch_start(self, trainer, module, batch, batch_idx) -> None:
        self.lrs.append(trainer.optimizers[0].param_groups[0]["lr"])
        self.modes.add((module.man.training, module.tokenizer.training))


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_man_parameter_learns_and_the_tokenizer_gets_no_gradient(
    variant, store, data, tokenizer_paths
):
    stage = make_stage(data, tokenizer_paths, variant, model={"cond_dropout": 0.0})
    stage.train()
    assert not stage.tokenizer.training
    loss, terms = stage.loss_terms(window_batch(store))
    loss.backward()
    for name, p in stage.man.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None and not p.requires_grad for p in stage.tokenizer.parameters())
    scales = stage.man.config.scales
    kind = "mse" if variant == "continuous" else "ce"
    assert set(terms) >= {f"{kind}/{t}" for t in scales}


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_targets_are_the_tokenizers_own_tokens(variant, store, data, tokenizer_paths):
    """The stage encodes its targets on the fast path's float32 linears (``_target_encoder``):
    the same indices as the tokenizer's own ``encode`` on the store's windows, the weights it
    holds followed when they change; continuous latents keep the exact encoder."""
    stage = make_stage(data, tokenizer_paths, variant).train()
    windows = datamodule(store, windows_per_sequence=16).train_dataset()
    targets = windows.__getitems__(list(range(len(windows))))["targets"]

    def same_targets() -> bool:
        with torch.no_grad():
            pairs = zip(stage._target_encoder().encode(targets),
                        stage.tokenizer.encode(targets), strict=True)  # fmt: skip
            return all(torch.equal(fast, exact) for fast, exact in pairs)

    encoder = stage._target_encoder()
    assert (encoder is stage.tokenizer) == (variant == "continuous")
    assert same_targets()
    with torch.no_grad():
        stage.tokenizer.encoder.proj.weight.mul_(-1.0)  # as a load_state_dict would change it
    assert same_targets()
    if variant != "continuous":
        assert stage._target_encoder() is not encoder  # rebuilt from the new weights


@needs_cxx
def test_a_compiled_man_trains_to_the_eager_losses(store, data, tokenizer_paths):
    """``fit.compile``: ``nn.Module.compile`` of MAN in place keeps its state dict and, without
    dropout (inductor draws its own masks), trains as the eager MAN does, to rounding."""
    no_dropout = {"cond_dropout": 0.0, "drop_path": 0.0}
    eager, compiled = (make_stage(data, tokenizer_paths, model=no_dropout) for _ in range(2))
    compiled.man.load_state_dict(eager.man.state_dict())
    compiled.man.compile()
    assert compiled.man.state_dict().keys() == eager.man.state_dict().keys()
    batch = window_batch(store, size=8)
    losses = {}
    for name, stage in (("eager", eager), ("compiled", compiled)):
        stage.train()
        optimizer = torch.optim.AdamW(stage.man.parameters(), lr=1e-3)
        losses[name] = []
        for _ in range(3):
            loss = stage.loss_terms(batch)[0]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses[name].append(loss.item())
    assert losses["eager"][0] > losses["eager"][-1]  # it learns
    assert losses["compiled"] == pytest.approx(losses["eager"], rel=1e-4)


@pytest.mark.parametrize("variant", VARIANTS)
def test_fit_updates_man_only_and_follows_the_schedule(variant, store, data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths, variant, schedule={"warmup_epochs": 1})
    frozen = {k: v.clone() for k, v in stage.tokenizer.state_dict().items()}
    before = {k: v.clone() for k, v in stage.man.state_dict().items()}
    probe = Probe()
    run = trainer(callbacks=[probe])
    run.fit(stage, datamodule(store))

    assert probe.modes == {(True, False)}  # after the sanity validation too
    for key, value in stage.tokenizer.state_dict().items():
        assert torch.equal(value, frozen[key]), key
    assert any(not torch.equal(v, before[k]) for k, v in stage.man.state_dict().items())
    metrics = run.callback_metrics
    assert math.isfinite(metrics["train/loss"]) and math.isfinite(metrics["val/loss"])
    assert 0 <= metrics["val/mpjpe"] < 200 and metrics["val/jitter"] >= 0
    steps = int(run.estimated_stepping_batches)
    schedule = WarmupHoldDecayFactor(steps, steps // 2, 0.005, 0.05, 0.1)
    assert probe.lrs == pytest.approx([2e-4 * schedule(i) for i in range(steps)])


def test_scale_weightings_on_a_hand_made_example():
    per_position = torch.tensor([[2.0, 4.0, 4.0, 4.0], [0.0, 4.0, 4.0, 4.0]])
    assert [m.item() for m in scale_means(per_position, (1, 3))] == [1.0, 4.0]
    assert weigh_scales(per_position, (1, 3), "positions").item() == pytest.approx(26 / 8)
    assert weigh_scales(per_position, (1, 3), "scales").item() == pytest.approx(2.5)
    with pytest.raises(ValueError, match="scale_weighting"):
        weigh_scales(per_position, (1, 3), "tokens")


@pytest.mark.parametrize("weighting, expected", [("positions", 5 / 35), ("scales", 1 / 3)])
def test_the_stage_weighs_the_per_scale_cross_entropy(
    weighting, expected, store, data, tokenizer_paths, monkeypatch
):
    """Logits uniform at scale 5 (CE = log V) and certain at the others (CE = 0)."""
    stage = make_stage(data, tokenizer_paths, loss={"scale_weighting": weighting}).eval()
    assert stage.loss_config == GeneratorLoss(weighting)
    batch = window_batch(store)
    target = torch.cat(stage.tokenizer.encode(batch["targets"]), dim=1)
    logits = 50.0 * torch.nn.functional.one_hot(target, 16).float()
    logits[:, :5] = 0.0
    monkeypatch.setattr(stage.man, "forward", lambda trackers, inputs: logits)
    loss, terms = stage.loss_terms(batch)
    assert loss.item() == pytest.approx(expected * math.log(16), rel=1e-5)
    assert terms["ce/5"].item() == pytest.approx(math.log(16), rel=1e-5)
    assert terms["acc/10"].item() == terms["acc/20"].item() == 1.0


def test_target_tokens_are_extracted_in_float32_outside_autocast(store, data, tokenizer_paths):
    """As released: under bf16/fp16 training the tokenizer still encodes in float32."""
    stage = make_stage(data, tokenizer_paths)
    seen = []
    encode = stage.tokenizer.encode

    def spy(motion, *args):
        seen.append((motion.dtype, torch.is_autocast_enabled("cpu")))
        return encode(motion, *args)

    stage.tokenizer.encode = spy
    batch = window_batch(store)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = stage.loss_terms({k: v.bfloat16() for k, v in batch.items()})
    assert seen == [(torch.float32, False)] and torch.isfinite(loss)


def test_schedule_warms_up_holds_then_decays_linearly():
    s = WarmupHoldDecayFactor(
        total_steps=1001, warmup_steps=100, warmup_start=0.005, hold_fraction=0.1, final_factor=0.1
    )
    assert s(0) == pytest.approx(0.005) and s(50) == pytest.approx(0.5025)
    assert s(100) == s(150) == s(189) == 1.0  # hold: 10% of the 900 steps after warm-up
    assert s(1000) == pytest.approx(0.1)
    assert s(595) == pytest.approx(0.55)  # halfway down the decay
    decay = [s(i) for i in range(190, 1001)]
    assert all(a > b for a, b in itertools.pairwise(decay))


def test_weight_decay_groups_cover_man_and_exempt_its_no_decay_parameters(data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths)
    stage.trainer = SimpleNamespace(estimated_stepping_batches=100, max_epochs=10)
    optimizer = stage.configure_optimizers()["optimizer"]
    names = {id(p): n for n, p in stage.man.named_parameters()}
    decayed, exempt = ({names[id(p)] for p in g["params"]} for g in optimizer.param_groups)
    assert [g["weight_decay"] for g in optimizer.param_groups] == [0.05, 0.0]
    assert tuple(optimizer.defaults["betas"]) == (0.9, 0.95)
    assert exempt == stage.man.no_weight_decay() and decayed.isdisjoint(exempt)
    assert decayed | exempt == set(names.values())
    assert {"pos_embed", "level_embed.weight", "blocks.0.attn.q_bias"} <= exempt
    assert "blocks.0.attn.qkv.weight" in decayed


def test_man_fields_must_be_the_tokenizer_s_and_a_mismatch_fails(data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths)
    assert (stage.man.config.codebook_size, stage.man.config.code_dim) == (16, 8)
    with pytest.raises(ValueError, match="codebook_size=1024 but the tokenizer's is 16"):
        make_stage(data, tokenizer_paths, model={"codebook_size": 1024})
    tokenizer = load_model(tokenizer_paths["block"], "tokenizer")
    with pytest.raises(ValueError, match="codebook_size=1024 but the tokenizer's is 16"):
        GeneratorStage({"model": TINY_MAN}, data, tokenizer=tokenizer)  # no silent defaulting
    with pytest.raises(ValueError, match="tracked joints"):
        make_stage({**data, "tracked_joints": [0, 15, 20, 21]}, tokenizer_paths)
    with pytest.raises(ConfigKeyError, match=r"model\.layers"):
        make_stage(data, tokenizer_paths, model={"layers": 3})


def test_export_and_load_round_trip(tmp_path, data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths).eval()
    assert stage.export() is stage.man
    save_model(stage.export(), tmp_path / "model.pt")
    payload = torch.load(tmp_path / "model.pt", map_location="cpu", weights_only=True)
    assert payload["kind"] == "man"
    assert not any(k.startswith("tokenizer") for k in payload["state_dict"])
    MANConfig(**payload["config"])  # plain fields only
    man = load_model(tmp_path / "model.pt", "man")
    assert not man.training and not any(p.requires_grad for p in man.parameters())
    assert man.state_dict().keys() == stage.man.state_dict().keys()
    for key, value in stage.man.state_dict().items():
        assert torch.equal(man.state_dict()[key], value)
    trackers = torch.randn(3, 20, 3, 18)
    tokenizer = load_model(tokenizer_paths["block"], "tokenizer")
    predictor = MotionMARPredictor(tokenizer, man, DECODING)
    torch.testing.assert_close(predictor(trackers), stage.predictor(trackers))
    torch.save({"kind": "tokenizer", "config": {}, "state_dict": {}}, tmp_path / "t.pt")
    with pytest.raises(ModelFileError, match="not a man model file"):
        load_model(tmp_path / "t.pt", "man")


@pytest.mark.parametrize("decoding", [{"mode": "argmax"}, {"mode": "soft", "tau": 2.75}])
def test_predictor_shape_determinism_and_window_independence(decoding, data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths)
    predictor = MotionMARPredictor(stage.tokenizer, stage.man, decoding)
    trackers = torch.randn(5, 20, 3, 18)
    with pytest.raises(RuntimeError, match="man is in training mode"):
        predictor(trackers)  # construction leaves the live MAN as it is: training
    predictor.train()
    assert not predictor.man.training
    out = predictor(trackers)
    assert out.shape == (5, 20, 22, 6)
    assert torch.equal(out, predictor(trackers))
    torch.testing.assert_close(out[2:3], predictor(trackers[2:3]), atol=1e-5, rtol=1e-5)


def test_sampling_is_reproducible_with_a_seed(data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths, model={"adaln_gamma": 1.0, "head_scale": 1.0}).eval()
    trackers = torch.randn(8, 20, 3, 18)

    def sampled(seed):
        return MotionMARPredictor(stage.tokenizer, stage.man, {"mode": "sample"}, seed)(trackers)

    assert torch.equal(sampled(3), sampled(3)) and not torch.equal(sampled(3), sampled(4))
    with pytest.raises(TypeError, match="temp"):  # an unknown decoding key is named
        MotionMARPredictor(stage.tokenizer, stage.man, {"mode": "soft", "temp": 2.0})


def test_checkpoints_leave_the_tokenizer_out_and_resume(tmp_path, store, data, tokenizer_paths):
    stage = make_stage(data, tokenizer_paths)
    run = trainer(max_epochs=1, limit_val_batches=0)
    run.fit(stage, datamodule(store))
    run.save_checkpoint(tmp_path / "last.ckpt")
    checkpoint = torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=True)
    assert not any(k.startswith("tokenizer.") for k in checkpoint["state_dict"])
    tokenizer = load_model(tokenizer_paths["block"], "tokenizer")
    restored = GeneratorStage.load_from_checkpoint(tmp_path / "last.ckpt", tokenizer=tokenizer)
    for key, value in stage.man.state_dict().items():
        assert torch.equal(restored.man.state_dict()[key], value)
    resumed = trainer(max_epochs=2, limit_val_batches=0)
    resumed.fit(make_stage(data, tokenizer_paths), datamodule(store),
                ckpt_path=tmp_path / "last.ckpt")  # fmt: skip
    assert resumed.global_step == 2 * run.global_step


@pytest.mark.slow
def test_a_short_run_on_the_synthetic_set_beats_the_mean_pose(tmp_path):
    """Tokenizer stage, then generator stage, then the online protocol on the test split.

    At this size the decoder gets most of its pose from its tracker input (an untrained MAN scores
    about the same), so this checks the whole chain and that MAN learns the token distribution;
    what MAN adds over an untrained one only shows after minutes of training.
    """
    L.seed_everything(0)
    synthetic = {"subjects": 2, "takes_per_subject": 4, "seconds": [2.0, 3.0], "seed": 0}
    data_config = {
        "name": "synthetic", "source": "synthetic", "protocol": "synthetic",
        "tracked_joints": [15, 20, 21], "synthetic": synthetic,
    }  # fmt: skip
    store = prepare(data_config, tmp_path / "cache", workers=1, progress=False)
    rest = store.manifest["skeleton"]["rest_joints"]
    data = {"tracked_joints": [15, 20, 21], "rest_joints": rest, "fps": 60, "window": 20}
    dm = MotionDataModule(store, batch_size=16, windows_per_sequence=40, val_fraction=0)
    model = {"width": 64, "heads": 2, "enc_layers": 1, "dec_layers": 1, "code_dim": 16}
    tokenizer_model = {**model, "codebook_size": 64, "dropout": 0.0}
    tokenizer = TokenizerStage({"model": tokenizer_model, "optim": {"lr": 3e-3}}, data)
    trainer(max_epochs=20, limit_val_batches=0).fit(tokenizer, dm)  # 300 steps
    frozen = load_model(save_model(tokenizer.export(), tmp_path / "tokenizer.pt"), "tokenizer")
    config = {
        "model": {**shared_with(frozen.config), "depth": 1, "width": 32, "heads": 4},
        "optim": {"lr": 2e-3}, "schedule": {"warmup_epochs": 1},
        "decoding": {"mode": "soft", "tau": 2.75},
    }  # fmt: skip
    stage = GeneratorStage(config, data, tokenizer=frozen)
    run = trainer(max_epochs=12, limit_val_batches=0)
    run.fit(stage, dm)  # 180 steps
    assert run.callback_metrics["train/loss"] < 0.5 * math.log(64)  # chance is log V

    test = store.split("test")
    generated = Evaluator(stage.eval().predictor).evaluate(test).metrics
    mean_pose = Evaluator(MeanPosePredictor.from_split(store.split("train"))).evaluate(test).metrics
    # A 300-step tokenizer decodes the body here: 0.62 to 0.70 x the mean pose's MPJPE measured
    # over initialisations (hands 0.57 to 0.59 x), far from the quickstart's; the margins check
    # a clear gain over the mean pose and hands that follow the wrist trackers at all.
    assert generated["mpjpe"] < 0.8 * mean_pose["mpjpe"]
    assert generated["hand_pe"] < 0.75 * mean_pose["hand_pe"]
