"""MotionMAR(Spatial): the levels partition the skeleton, a level sees only its own and coarser
joints, the tokenizer round trips, MAN is causal over levels, and the pipeline runs end to end."""

from __future__ import annotations

import math
from dataclasses import asdict

import pytest
import torch
import torch.nn.functional as F

from mmar.body import GROUPS, PARENTS
from mmar.config import compose
from mmar.models import TokenizerConfig
from mmar.models.checkpoint import load_model, model_classes, save_model
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.motionmar import MotionMARPredictor, check_compatible, shared_with
from mmar.models.spatial import (
    SpatialQuantizerConfig,
    SpatialTokenizer,
    SpatialTokenizerConfig,
    resolve_levels,
)
from mmar.pipeline import run
from mmar.stages.tokenizer import TokenizerStage
from mmar.utils import plain
from tests.conftest import TINY as TINY_RUN
from tests.conftest import TINY_TOKENIZER, job_overrides

# The issue's levels: root, torso, limbs, hands.
ISSUE_LEVELS = (
    (0,),
    (3, 6, 9, 12, 15),
    (1, 2, 4, 5, 7, 8, 10, 11, 13, 14, 16, 17, 18, 19),
    (20, 21),
)
SPAN = 20  # every level has one token per frame of the window


def make(**overrides) -> SpatialTokenizer:
    return SpatialTokenizer(SpatialTokenizerConfig(**{**TINY_TOKENIZER, **overrides}))


def window(batch: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(batch, 20, 22, 6), torch.randn(batch, 20, 3, 18)


def spatial_man() -> MotionAutoregressiveNetwork:
    # Gates and head at full scale (as tests/models/test_man.py): a leak would not hide below 1e-3.
    config = MANConfig(
        depth=2, width=32, heads=4, codebook_size=16, code_dim=8, scales=(SPAN,) * 4,
        adaln_gamma=1.0, head_scale=1.0,
    )  # fmt: skip
    return MotionAutoregressiveNetwork(config).eval()


# --- the levels ----------------------------------------------------------------------------------


def test_the_default_levels_are_root_torso_limbs_hands_and_cover_every_joint_once():
    levels = SpatialTokenizerConfig().levels
    assert levels == ISSUE_LEVELS
    assert levels[0] == GROUPS["root"] and levels[-1] == GROUPS["hands"]
    assert sorted(j for level in levels for j in level) == list(GROUPS["all"])
    # The torso is a kinematic chain hanging from the root and ending at the head.
    assert all(PARENTS[j] in (*GROUPS["root"], *levels[1]) for j in levels[1])
    assert GROUPS["head"][0] in levels[1]


def test_levels_may_name_groups_or_list_joints():
    assert resolve_levels(["lower", "upper"], 22) == (GROUPS["lower"], GROUPS["upper"])
    assert resolve_levels([[0], list(range(21, 0, -1))], 22) == ((0,), tuple(range(1, 22)))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"levels": [[0, 1], list(range(1, 22))]}, r"repeated \[1\]"),
        ({"levels": [[0], list(range(1, 21))], "scales": (20, 20)}, r"missing \[21\]"),
        ({"levels": ["root", "arms"]}, "unknown joint group 'arms'"),
        ({"levels": [list(range(22))], "scales": (20,)}, "at least 2"),
        ({"scales": (5, 10, 20, 20)}, r"need scales \[20, 20, 20, 20\]"),
        ({"levels": ["lower", "upper"]}, r"need scales \[20, 20\]"),
        ({"continuous": True}, "no continuous form"),
        ({"heads": 3}, "multiple of heads"),
        ({"hierarchy": "temporal"}, "must be 'spatial'"),
    ],
)
def test_bad_spatial_configs_are_named(overrides, match):
    with pytest.raises(ValueError, match=match):
        SpatialTokenizerConfig(**{**TINY_TOKENIZER, **overrides})


def test_the_temporal_config_and_the_stage_point_at_the_right_hierarchy():
    with pytest.raises(ValueError, match="the spatial one is"):
        TokenizerConfig(hierarchy="spatial")
    with pytest.raises(ValueError, match="hierarchy must be one of"):
        model_classes("tokenizer", "joints")
    with pytest.raises(ValueError, match="K >= 2 equal"):
        SpatialQuantizerConfig(scales=(5, 10, 20))


# --- the tokenizer -------------------------------------------------------------------------------


def test_shapes_and_per_level_statistics():
    tokenizer = make()
    out = tokenizer(*window())
    assert out.recon.shape == (2, 20, 22, 6) and out.f_hat.shape == (2, 20, 8)
    assert [index.shape for index in out.indices] == [(2, SPAN)] * 4
    assert out.vq_loss.shape == () and out.level_loss.shape == ()
    assert tokenizer.next_scale_inputs(out.indices).shape == (2, 3 * SPAN, 8)
    assert {f"usage/level{k}" for k in range(1, 5)} <= set(out.stats)


def test_encode_then_indices_to_fhat_reproduce_the_forward_pass():
    tokenizer = make().eval()
    motion, trackers = window()
    with torch.no_grad():
        out, indices = tokenizer(motion, trackers), tokenizer.encode(motion)
        f_hat = tokenizer.indices_to_fhat(indices)
        assert torch.equal(torch.stack(indices), torch.stack(out.indices))
        assert torch.equal(f_hat, out.f_hat)
        assert torch.equal(tokenizer.decode(f_hat, trackers), out.recon)


def test_every_parameter_gets_a_gradient():
    tokenizer = make().train()
    motion, trackers = window()
    out = tokenizer(motion, trackers)
    (F.smooth_l1_loss(out.recon, motion) + out.vq_loss + out.level_loss).backward()
    for name, parameter in tokenizer.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


@pytest.mark.parametrize("k", range(4))
def test_a_level_sees_only_the_joints_of_its_own_and_coarser_levels(k):
    tokenizer = make().eval()
    motion, _ = window()
    visible = torch.tensor([j in sum(ISSUE_LEVELS[: k + 1], ()) for j in range(22)])
    finer = torch.where(visible[:, None], motion, torch.randn_like(motion))
    own = motion.clone()
    own[..., ISSUE_LEVELS[k][0], :] += 1.0
    with torch.no_grad():
        targets, finer_targets, own_targets = map(tokenizer._latents, (motion, finer, own))
        indices, finer_indices = tokenizer.encode(motion), tokenizer.encode(finer)
    assert torch.equal(finer_targets[: k + 1], targets[: k + 1])  # exactly: finer joints unseen
    assert all(
        torch.equal(a, b) for a, b in zip(indices[: k + 1], finer_indices[: k + 1], strict=True)
    )
    assert torch.equal(own_targets[:k], targets[:k])
    assert not torch.allclose(own_targets[k], targets[k])
    if k < 3:  # the finer joints do reach the finer levels
        assert not torch.allclose(finer_targets[k + 1 :], targets[k + 1 :])


def test_the_level_loss_scores_each_coarse_level_on_its_own_joints_only():
    tokenizer = make().eval()
    motion, trackers = window()
    levels = tokenizer.quantizer(tokenizer._latents(motion)).levels[:-1]
    loss = tokenizer._level_loss(levels, motion, trackers)
    moved = motion.clone()
    moved[..., GROUPS["hands"], :] += 1.0  # the finest level: no coarse level is scored on them
    assert torch.equal(tokenizer._level_loss(levels, moved, trackers), loss)
    moved[..., GROUPS["root"], :] += 1.0
    assert tokenizer._level_loss(levels, moved, trackers) > loss


def test_the_stage_builds_exports_and_reloads_the_spatial_tokenizer(tmp_path, skeleton):
    data = {"tracked_joints": [15, 20, 21], "rest_joints": skeleton.rest_joints.tolist(),
            "fps": 60, "window": 20}  # fmt: skip
    model = {**TINY_TOKENIZER, "hierarchy": "spatial", "levels": ["root", "torso", "limbs", "hands"],
             "scales": [20, 20, 20, 20]}  # fmt: skip
    stage = TokenizerStage({"model": model}, data).eval()
    assert isinstance(stage.model, SpatialTokenizer)
    batch = {"targets": torch.randn(2, 20, 22, 6), "trackers": torch.randn(2, 20, 3, 18),
             "positions": torch.randn(2, 20, 22, 3)}  # fmt: skip
    terms, _ = stage.loss_terms(batch)
    assert torch.equal(terms["levels"], stage.model(batch["targets"], batch["trackers"]).level_loss)
    save_model(stage.export(), tmp_path / "model.pt")
    loaded = load_model(tmp_path / "model.pt", "tokenizer")
    assert isinstance(loaded, SpatialTokenizer) and asdict(loaded.config) == asdict(
        stage.model.config
    )
    state = stage.model.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in loaded.state_dict().items())


# --- MAN and SAC over the levels -----------------------------------------------------------------


def test_man_mask_is_block_causal_over_levels():
    man = spatial_man()
    blocks = torch.ones(4, 4, dtype=torch.bool).tril()
    assert torch.equal(man.mask, blocks.repeat_interleave(SPAN, 0).repeat_interleave(SPAN, 1))


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("position", [0, SPAN - 1])
def test_a_level_depends_on_all_its_own_and_coarser_inputs_and_no_finer_one(k, position):
    man = spatial_man()
    inputs = torch.randn(2, 3 * SPAN, 8, requires_grad=True)  # the inputs of levels 2..4
    man(torch.randn(2, 20, 3, 18), inputs)[:, k * SPAN + position].sum().backward()
    per_position = inputs.grad.abs().sum(dim=(0, 2))
    seen = k * SPAN  # level k's own inputs and the coarser levels' (level 1 is the start token)
    assert (per_position[:seen] > 0).all()
    assert (per_position[seen:] == 0).all()


def test_sac_gives_every_level_the_same_frame_features():
    control = spatial_man().sac(torch.randn(2, 20, 3, 18))
    first, *others = control.tokens.split(SPAN, dim=1)
    assert all(torch.equal(first, other) for other in others)


def test_generation_over_levels_equals_teacher_forcing_on_its_tokens():
    tokenizer, man = make().eval(), spatial_man()
    torch.nn.init.normal_(tokenizer.quantizer.codebook.weight)  # distinct codes carry signal
    trackers = torch.randn(2, 20, 3, 18)
    rollout = man.rollout(trackers, tokenizer.quantizer, mode="argmax")
    tokens = list(rollout.outputs.argmax(-1).split(SPAN, dim=1))
    torch.testing.assert_close(rollout.f_hat, tokenizer.indices_to_fhat(tokens))
    forced = man(trackers, man.teacher_inputs(tokenizer.quantizer, tokens))
    torch.testing.assert_close(forced, rollout.outputs, rtol=1e-4, atol=1e-5)
    motion = MotionMARPredictor(tokenizer, man, {"mode": "argmax"})(trackers)
    torch.testing.assert_close(motion, tokenizer.decode(rollout.f_hat, trackers))


# --- the ablation in the pipeline ----------------------------------------------------------------


def test_the_ablation_gives_man_the_level_schedule():
    cfg = compose("train", ["ablation=spatial"])
    assert cfg.meta.ablation == "spatial" and cfg.tokenizer.model.hierarchy == "spatial"
    assert list(cfg.generator.model.scales) == [20, 20, 20, 20]
    tokenizer = SpatialTokenizerConfig(**plain(cfg.tokenizer.model))
    man = MANConfig(**plain(cfg.generator.model))
    check_compatible(tokenizer, man)
    assert man.scales == (20, 20, 20, 20)
    assert {name: getattr(man, name) for name in shared_with(tokenizer)} == shared_with(tokenizer)


def test_the_spatial_pipeline_writes_a_record_with_finite_metrics(tmp_path):
    record = run(compose("train", [*TINY_RUN, "ablation=spatial", *job_overrides(tmp_path)]))
    assert record["status"] == "ok" and record["meta"]["ablation"] == "spatial"
    assert all(math.isfinite(v) for v in record["metrics"].values())
    tokenizer = load_model(f"{record['stages']['tokenizer']['path']}/model.pt", "tokenizer")
    assert isinstance(tokenizer, SpatialTokenizer)
