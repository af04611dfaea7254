"""The evaluation protocol: windows over a test sequence, and root translation from the head.

A *predictor* is any callable ``predictor(trackers_windows [N, W, J, 18]) -> [N, W, 22, 6]`` (6D local
rotations); a real method only ever sees the trackers. A predictor with ``uses_targets = True`` is
called as ``predictor(trackers_windows, targets_windows)``: that is how the ground-truth baseline
checks the protocol end to end (:mod:`mmar.eval.baselines`).

- **Online** (MotionMAR, SAGE; docs/conventions.md): the sequence is front-padded with ``W - 1`` copies of
  frame 0 and output frame ``i`` is the last frame of the window that ends at input frame ``i``, so
  it never sees a later frame, whatever the predictor does inside its window.
- **Offline** (AGRoL): consecutive non-overlapping windows; the last window is the final ``W``
  frames and only its frames not already covered are kept. A sequence shorter than ``W`` is
  front-padded with copies of frame 0 and the padding is dropped from the output.

Predicted bodies are posed by FK of the predicted rotations with zero translation and then shifted
so that the head (joint 15) lands on the observed head position (:func:`body_positions`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from mmar.body import NUM_JOINTS, Skeleton
from mmar.body.rotations import sixd_to_rotmat
from mmar.layout import HEAD

Predictor = Callable[..., Tensor]
PROTOCOLS = ("online", "offline")
BATCH_WINDOWS = 1024  # windows per forward pass: memory, not results


def _front_padded(x: Tensor, frames: int) -> Tensor:
    """``x`` with ``frames`` copies of its first frame in front."""
    return torch.cat([x[:1].expand(frames, *x.shape[1:]), x])


def online_windows(x: Tensor, window: int = 20) -> Tensor:
    """``[T, ...] -> [T, window, ...]``: window ``i`` holds padded frames ``i .. i + window - 1``,
    i.e. it ends at input frame ``i``. A view of the padded sequence (one copy, not ``window``)."""
    _check(x, window)
    return _front_padded(x, window - 1).unfold(0, window, 1).movedim(-1, 1)


def offline_windows(x: Tensor, window: int = 20) -> tuple[Tensor, Tensor]:
    """Non-overlapping windows ``[N, window, ...]`` and, for each of the ``T`` output frames, the
    index into the flattened ``[N * window]`` window frames that predicts it."""
    _check(x, window)
    pad = max(0, window - len(x))
    padded = _front_padded(x, pad)
    frames = len(padded)
    starts = torch.arange(0, frames - window + 1, window, device=x.device)
    if starts[-1] + window < frames:  # the tail window: the final `window` frames
        starts = torch.cat([starts, starts.new_tensor([frames - window])])
    windows = padded[starts[:, None] + torch.arange(window, device=x.device)]
    t = torch.arange(pad, frames, device=x.device)
    k = (t // window).clamp(max=len(starts) - 1)
    return windows, k * window + t - starts[k]


def _check(x: Tensor, window: int) -> None:
    if window < 1:
        raise ValueError(f"window must be at least 1 frame, got {window}")
    if len(x) == 0:
        raise ValueError("cannot make windows over a sequence of 0 frames")


def _wants_targets(predictor: Predictor, trackers: Tensor, targets: Tensor | None) -> bool:
    wants = bool(getattr(predictor, "uses_targets", False))
    if wants and targets is None:
        raise ValueError(f"{type(predictor).__name__} uses the targets, but none were given")
    if wants and len(targets) != len(trackers):
        raise ValueError(f"{len(targets)} target frames for {len(trackers)} tracker frames")
    return wants


def _run(
    predictor: Predictor,
    trackers: Tensor,
    targets: Tensor | None,
    batch_windows: int,
    keep: Callable[[Tensor], Tensor],
) -> Tensor:
    """``keep(predictor(windows))`` over batches of ``batch_windows`` windows, concatenated."""
    if batch_windows < 1:
        raise ValueError(f"batch_windows must be at least 1, got {batch_windows}")
    outputs = []
    for start in range(0, len(trackers), batch_windows):
        # Online windows are overlapping views; a predictor gets an ordinary tensor, one batch big.
        args = [trackers[start : start + batch_windows].contiguous()]
        if targets is not None:
            args.append(targets[start : start + batch_windows].contiguous())
        out = predictor(*args)
        expected = (*args[0].shape[:2], NUM_JOINTS, 6)
        if not isinstance(out, Tensor) or tuple(out.shape) != expected:
            got = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise ValueError(
                f"{type(predictor).__name__} returned {got}; a predictor maps windows "
                f"[N, W, J, 18] to 6D rotations [N, W, {NUM_JOINTS}, 6], here {expected}"
            )
        outputs.append(keep(out))
    return torch.cat(outputs)


def online_predict(
    predictor: Predictor,
    trackers: Tensor,
    window: int = 20,
    batch_windows: int = BATCH_WINDOWS,
    targets: Tensor | None = None,
) -> Tensor:
    """``trackers [T, J, 18] -> [T, 22, 6]``: the last frame of each online window's prediction."""
    uses_targets = _wants_targets(predictor, trackers, targets)
    target_windows = online_windows(targets, window) if uses_targets else None
    windows = online_windows(trackers, window)
    return _run(predictor, windows, target_windows, batch_windows, keep=lambda out: out[:, -1])


def offline_predict(
    predictor: Predictor,
    trackers: Tensor,
    window: int = 20,
    batch_windows: int = BATCH_WINDOWS,
    targets: Tensor | None = None,
) -> Tensor:
    """``trackers [T, J, 18] -> [T, 22, 6]``: each frame from the one offline window that keeps it."""
    uses_targets = _wants_targets(predictor, trackers, targets)
    target_windows = offline_windows(targets, window)[0] if uses_targets else None
    windows, index = offline_windows(trackers, window)
    predicted = _run(predictor, windows, target_windows, batch_windows, keep=lambda out: out)
    return predicted.flatten(0, 1)[index.to(predicted.device)]


PREDICT: dict[str, Callable[..., Tensor]] = {"online": online_predict, "offline": offline_predict}


def body_positions(rot6d: Tensor, head_position: Tensor, skeleton: Skeleton) -> Tensor:
    """World joints ``[..., 22, 3]`` of 6D local rotations ``[..., 22, 6]``: FK with zero
    translation, shifted so the head joint lands on ``head_position [..., 3]``.

    Ground truth goes through this same function (with the stored 6D targets), so a perfect
    prediction scores exactly 0; it equals the stored world positions to float32 rounding.
    """
    return posed_at_head(sixd_to_rotmat(rot6d), head_position, skeleton)


def posed_at_head(rotmats: Tensor, head_position: Tensor, skeleton: Skeleton) -> Tensor:
    """:func:`body_positions` of local rotation matrices ``[..., 22, 3, 3]``."""
    _, positions = skeleton.forward_kinematics(rotmats, rotmats.new_zeros(*rotmats.shape[:-3], 3))
    # Relative to the head first: its own offset is then exactly 0 and it lands exactly on target.
    return positions - positions[..., HEAD : HEAD + 1, :] + head_position.unsqueeze(-2)
