"""Scale-Aware Control: shapes, scale alignment, the ablation modes and condition dropout."""

from __future__ import annotations

import pytest
import torch

from mmar.models.control import SACConfig, ScaleAwareControl

SCALES = (5, 10, 20)
WIDTH = 16


def make_sac(mode: str = "latent", cond_dropout: float = 0.0) -> ScaleAwareControl:
    sac = ScaleAwareControl(SACConfig(3, WIDTH, SCALES, mode, cond_dropout))
    torch.nn.init.normal_(sac.start)
    return sac.eval()


@pytest.fixture
def trackers() -> torch.Tensor:
    return torch.randn(4, 20, 3, 18)


@pytest.mark.parametrize("mode", ["latent", "raw"])
def test_per_scale_features_and_pooled_condition(mode, trackers):
    sac = make_sac(mode)
    control = sac(trackers)
    assert control.tokens.shape == (4, 35, WIDTH)
    # The condition is the start token plus the mean over all 35 positions (scales weigh 5:10:20).
    torch.testing.assert_close(control.cond, sac.start + control.tokens.mean(dim=1))


def test_latent_mode_point_samples_the_fine_features(trackers):
    tokens = make_sac("latent")(trackers).tokens
    fine = tokens[:, 15:]
    # Linear interpolation with align_corners=False: position i of 5 sits at frame 4i + 1.5, of 10
    # at 2i + 0.5, so each is the mean of two neighbouring frames, not an average over a window.
    torch.testing.assert_close(tokens[:, :5], 0.5 * (fine[:, 1::4] + fine[:, 2::4]))
    torch.testing.assert_close(tokens[:, 5:15], 0.5 * (fine[:, 0::2] + fine[:, 1::2]))


def test_raw_mode_resamples_the_signals_before_encoding(trackers):
    latent, raw = make_sac("latent"), make_sac("raw")
    raw.load_state_dict(latent.state_dict())  # same parameters: only the order of steps differs
    a, b = latent(trackers).tokens, raw(trackers).tokens
    torch.testing.assert_close(a[:, 15:], b[:, 15:])  # the finest scale is not resampled
    assert not torch.allclose(a[:, :15], b[:, :15], atol=1e-4)
    coarse = raw.encoder(trackers.flatten(2)[:, 1::4].lerp(trackers.flatten(2)[:, 2::4], 0.5))
    torch.testing.assert_close(b[:, :5], coarse)


def test_none_mode_has_no_per_scale_path(trackers):
    sac, latent = make_sac("none"), make_sac("latent")
    assert sac.align is None
    assert not any("align" in name for name, _ in sac.named_modules())
    assert sac.state_dict().keys() == latent.state_dict().keys()  # the per-scale path is param-free
    control = sac(trackers)
    assert control.tokens is None
    pooled = sac.encoder(trackers.flatten(2)).mean(dim=1)
    torch.testing.assert_close(control.cond, sac.start + pooled)


def test_features_follow_the_trackers_locally(trackers):
    """Two k3 convolutions: a change in the last two frames reaches back two frames only."""
    sac = make_sac("latent")
    changed = trackers.clone()
    changed[:, 18:] += 1.0
    a, b = sac(trackers).tokens, sac(changed).tokens
    moved = (a - b).abs().amax(dim=(0, 2)) > 1e-6
    fine, middle, coarse = moved[15:], moved[5:15], moved[:5]
    assert fine.tolist() == [i >= 16 for i in range(20)]
    assert middle.tolist() == [i >= 8 for i in range(10)]
    assert coarse.tolist() == [i == 4 for i in range(5)]


@pytest.mark.parametrize("mode", ["latent", "raw", "none"])
def test_condition_dropout_zeros_dropped_samples_only(mode):
    trackers = torch.randn(64, 20, 3, 18)
    sac = make_sac(mode, cond_dropout=0.5)
    reference = sac(trackers)
    sac.train()
    dropped = sac(trackers)
    dropped_rows = torch.isclose(dropped.cond, sac.start.expand_as(dropped.cond)).all(dim=1)
    assert 10 < dropped_rows.sum() < 54
    kept = ~dropped_rows
    torch.testing.assert_close(dropped.cond[kept], reference.cond[kept])
    if mode != "none":
        assert (dropped.tokens[dropped_rows] == 0).all()
        torch.testing.assert_close(dropped.tokens[kept], reference.tokens[kept])


def test_explicit_drop_is_deterministic_and_eval_never_drops(trackers):
    sac = make_sac("latent", cond_dropout=0.5)
    assert all(sac(trackers).tokens.abs().amax(dim=(1, 2)) > 0)  # eval: no random drop
    sac.train()
    drop = torch.tensor([True, False, True, False])
    for _ in range(3):
        tokens = sac(trackers, drop).tokens
        assert (tokens[drop] == 0).all() and (tokens[~drop].abs().amax(dim=(1, 2)) > 0).all()


def test_bad_input_is_named(trackers):
    sac = make_sac()
    with pytest.raises(ValueError, match=r"trackers must be \[B, 20, 3, 18\]"):
        sac(trackers[:, :, :2])
    with pytest.raises(ValueError, match="trackers must be"):
        sac(trackers[:, :10])
    with pytest.raises(ValueError, match="drop must be a bool tensor"):
        sac(trackers, torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="mode must be one of"):
        SACConfig(mode="global")
    with pytest.raises(ValueError, match="cond_dropout"):
        SACConfig(cond_dropout=1.0)
