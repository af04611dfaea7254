"""Irregular timing: the high-frequency roughness that captured motion has and drawn curves lack.

The primitives of :mod:`~mmar.data.synthetic_motions` are smooth curves; a captured body is not
(steps land, muscles correct, fits wobble). Without this the set's ground-truth jitter was
33 m/s^3 against 54-1,930 for the shared CMU clips, with almost no velocity power above 5 Hz.

Each joint runs on a slightly irregular clock: its local rotation at frame ``t`` is the smooth one
at ``t + delta_j(t)``, with ``delta_j`` band-limited noise (:data:`TIMING_S` standard deviation,
Gaussian correlation :data:`CORRELATION_S`), most of it (:data:`SHARED`) common to the whole body
so that two planted feet stay consistent. The perturbation is the joint's angular
velocity times ``delta``, so it grows with the motion's speed as the clips' roughness does (their
jitter is about 300-1,100 times their mean joint speed), a still pose stays still, and a hinge
(knee, elbow) stays a hinge. It is applied before the feet are put on the floor, so the root's
path absorbs it through the planted foot as a captured body's does. The two constants were
calibrated on the clips; docs/synthetic.md has the comparison and the band it must stay in.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mmar.body.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle
from mmar.data.synthetic_motions import smooth_noise

TIMING_S = 0.005  # standard deviation of a joint's clock offset (0.3 frames at 60 fps)
SHARED = 0.75  # of the offsets' variance common to all joints: the legs agree in double support
CORRELATION_S = 0.02  # Gaussian correlation time of the offsets: power mostly below ~8 Hz


def irregular_timing(rng: np.random.Generator, local: Tensor, fps: float) -> Tensor:
    """``local`` ``[N, J, 3, 3]`` resampled per joint at irregular times (rotations interpolated)."""
    frames, joints = local.shape[:2]
    if frames < 2:
        return local
    sigma, scale = CORRELATION_S * fps, TIMING_S * fps
    shared = smooth_noise(rng, frames, sigma, scale * SHARED**0.5)
    own = [smooth_noise(rng, frames, sigma, scale * (1 - SHARED) ** 0.5) for _ in range(joints)]
    at = np.clip(
        np.arange(frames)[:, None] + shared[:, None] + np.stack(own, axis=1), 0, frames - 1.0
    )
    before = np.minimum(np.floor(at).astype(np.int64), frames - 2)
    fraction = torch.from_numpy(at - before).to(local.dtype)[..., None]
    joint = np.arange(joints)[None]
    start, end = local[before, joint], local[before + 1, joint]
    step = rotmat_to_axis_angle(start.transpose(-1, -2) @ end)  # the rotation between the frames
    return start @ axis_angle_to_rotmat(fraction * step)
