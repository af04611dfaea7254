"""The evaluation windows (online, offline) and the head alignment, on synthetic tensors."""

from __future__ import annotations

import pytest
import torch

from mmar.body import Skeleton
from mmar.body.rotations import axis_angle_to_6d, sixd_to_rotmat
from mmar.eval.baselines import GroundTruthPredictor
from mmar.eval.protocol import (
    PREDICT,
    body_positions,
    offline_predict,
    offline_windows,
    online_predict,
    online_windows,
)

W = 20
LENGTHS = (1, 7, 19, 20, 21, 45, 60)


def _coded(frames: int, joints: int = 3) -> torch.Tensor:
    """Trackers whose every value is the frame's index."""
    return torch.arange(frames, dtype=torch.float32)[:, None, None].expand(frames, joints, 18)


def _rotations(channels: torch.Tensor) -> torch.Tensor:
    """Broadcast ``channels [N, W, C]`` into the first C values of a [N, W, 22, 6] prediction."""
    out = torch.zeros(*channels.shape[:2], 22, 6)
    out[..., : channels.shape[-1]] = channels[:, :, None]
    return out


def echo(trackers):
    """Each window frame predicts its own input value."""
    return _rotations(trackers[:, :, 0, :1])


def window_start_and_position(trackers):
    """Channel 0: the value of the window's first frame; channel 1: the frame's place in it."""
    n, w = trackers.shape[:2]
    start = trackers[:, :1, 0, 0].expand(n, w)
    return _rotations(torch.stack([start, torch.arange(w).float().expand(n, w)], dim=-1))


def mixing(trackers):
    """Every output frame mixes every frame of its window (the future ones included)."""
    mixed = trackers.mean(dim=1, keepdim=True) + trackers.cumsum(dim=1)
    return _rotations(mixed[:, :, 0, :6])


def test_online_windows_end_at_their_frame_and_share_memory():
    x = torch.arange(30.0)[:, None].expand(30, 4).contiguous()
    windows = online_windows(x, W)
    assert windows.shape == (30, W, 4)
    for i in (0, 5, 19, 29):
        expected = torch.arange(i - W + 1, i + 1).clamp(min=0).float()
        torch.testing.assert_close(windows[i, :, 0], expected, rtol=0, atol=0)
    # A view of the padded sequence: T + W - 1 frames stored, not T * W.
    assert windows.untyped_storage().nbytes() == (30 + W - 1) * 4 * x.element_size()


@pytest.mark.parametrize("protocol", ["online", "offline"])
@pytest.mark.parametrize("frames", LENGTHS)
def test_every_frame_is_predicted_once_in_order(protocol, frames):
    pred = PREDICT[protocol](echo, _coded(frames), W)
    assert pred.shape == (frames, 22, 6)
    torch.testing.assert_close(pred[:, 0, 0], torch.arange(frames).float(), rtol=0, atol=0)


@pytest.mark.parametrize(
    ("frames", "starts"),
    [
        (45, [0] * 20 + [20] * 20 + [25] * 5),  # the tail window is the final 20 frames
        (40, [0] * 20 + [20] * 20),  # a multiple of the window: no tail window
        (7, [0] * 7),  # shorter: one window front-padded with frame 0
    ],
)
def test_offline_windows_do_not_overlap_and_end_on_the_last_frames(frames, starts):
    pred = offline_predict(window_start_and_position, _coded(frames), W)
    torch.testing.assert_close(pred[:, 0, 0], torch.tensor(starts).float(), rtol=0, atol=0)
    padding = max(0, W - frames)
    expected = torch.arange(frames) + padding - torch.tensor(starts) * (padding == 0)
    torch.testing.assert_close(pred[:, 0, 1], expected.float(), rtol=0, atol=0)
    windows, index = offline_windows(_coded(frames), W)
    assert len(windows) == -(-max(frames, W) // W) and len(set(index.tolist())) == frames


def test_online_frame_depends_only_on_past_inputs():
    g = torch.Generator().manual_seed(0)
    trackers = torch.randn(50, 3, 18, generator=g)
    before = online_predict(mixing, trackers, W)
    for last_seen in (0, 13, 30):
        changed = trackers.clone()
        changed[last_seen + 1 :] = torch.randn(50 - last_seen - 1, 3, 18, generator=g)
        after = online_predict(mixing, changed, W)
        torch.testing.assert_close(after[: last_seen + 1], before[: last_seen + 1], rtol=0, atol=0)
        assert not torch.allclose(after[last_seen + 1 :], before[last_seen + 1 :])
        # The same predictor offline does see the future of its window: the test can fail.
        offline_after = offline_predict(mixing, changed, W)
        offline_before = offline_predict(mixing, trackers, W)
        assert not torch.equal(offline_after[: last_seen + 1], offline_before[: last_seen + 1])


@pytest.mark.parametrize("protocol", ["online", "offline"])
def test_batching_windows_changes_nothing(protocol):
    trackers = torch.randn(67, 3, 18)
    one = PREDICT[protocol](mixing, trackers, W, batch_windows=1)
    for batch in (2, 7, 1024):
        torch.testing.assert_close(
            PREDICT[protocol](mixing, trackers, W, batch_windows=batch), one, rtol=0, atol=0
        )


@pytest.mark.parametrize("protocol", ["online", "offline"])
@pytest.mark.parametrize("frames", (5, 45))
def test_a_predictor_may_ask_for_the_targets(protocol, frames):
    trackers, targets = torch.randn(frames, 4, 18), torch.randn(frames, 22, 6)
    got = PREDICT[protocol](GroundTruthPredictor(), trackers, W, 8, targets=targets)
    torch.testing.assert_close(got, targets, rtol=0, atol=0)
    with pytest.raises(ValueError, match="uses the targets"):
        PREDICT[protocol](GroundTruthPredictor(), trackers, W)


def test_predictors_get_ordinary_tensors_one_batch_at_a_time():
    seen = []

    def flat(trackers):
        seen.append((len(trackers), trackers.is_contiguous()))
        return echo(trackers)

    online_predict(flat, _coded(30), W, batch_windows=8)
    assert seen == [(8, True), (8, True), (8, True), (6, True)]


def test_bad_predictor_output_and_bad_windows_are_named():
    with pytest.raises(ValueError, match=r"returned \(3, 20, 22, 3\)"):
        online_predict(lambda t: torch.zeros(*t.shape[:2], 22, 3), torch.zeros(3, 3, 18))
    with pytest.raises(ValueError, match="window must be at least 1"):
        online_windows(torch.zeros(3, 2), 0)
    with pytest.raises(ValueError, match="0 frames"):
        offline_windows(torch.zeros(0, 2), W)
    with pytest.raises(ValueError, match="5 target frames for 3 tracker frames"):
        offline_predict(GroundTruthPredictor(), _coded(3), W, targets=torch.zeros(5, 22, 6))
    with pytest.raises(ValueError, match="batch_windows"):
        online_predict(echo, _coded(3), W, batch_windows=0)


def test_head_alignment_places_the_head_and_keeps_the_body(skeleton: Skeleton):
    g = torch.Generator().manual_seed(1)
    rot6d = axis_angle_to_6d(torch.randn(9, 22, 3, generator=g))
    head = torch.randn(9, 3, generator=g)
    positions = body_positions(rot6d, head, skeleton)
    torch.testing.assert_close(positions[:, 15], head, rtol=0, atol=0)
    _, posed = skeleton.forward_kinematics(sixd_to_rotmat(rot6d), torch.zeros(9, 3))
    # a pure translation of the FK body: every joint keeps its offset from the head
    torch.testing.assert_close(
        positions - positions[:, 15:16], posed - posed[:, 15:16], rtol=0, atol=1e-6
    )
