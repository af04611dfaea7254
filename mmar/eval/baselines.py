"""Reference predictors that bracket every method: the mean training pose and the ground truth.

The mean pose is the floor a method must clear (it ignores the trackers); the ground truth is not a
method but a check of the protocol itself: through the Evaluator it must score 0.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from mmar.body import NUM_JOINTS
from mmar.body.rotations import rotmat_to_6d, sixd_to_rotmat
from mmar.data.store import MotionStore, StoreSplit

_CHUNK = 1 << 16  # frames summed at a time: the training targets stay memory-mapped


class MeanPosePredictor(nn.Module):
    """The same pose for every frame: per joint the mean training 6D, re-orthonormalised."""

    def __init__(self, pose: Tensor) -> None:
        super().__init__()
        if tuple(pose.shape) != (NUM_JOINTS, 6):
            raise ValueError(
                f"a mean pose is [{NUM_JOINTS}, 6] 6D rotations, got {tuple(pose.shape)}"
            )
        self.register_buffer("pose", pose.to(torch.float32))

    @classmethod
    def from_split(cls, split: StoreSplit) -> MeanPosePredictor:
        targets = split.fields["targets"]
        if len(targets) == 0:
            raise ValueError(f"{split.path}: no training frames to average")
        total = np.zeros(targets.shape[1:], dtype=np.float64)
        for start in range(0, len(targets), _CHUNK):
            total += targets[start : start + _CHUNK].sum(axis=0, dtype=np.float64)
        mean = torch.from_numpy(total / len(targets))
        # A mean of rotation columns is no rotation; Gram-Schmidt reads it back as one, exactly as
        # a network's 6D output is read.
        return cls(rotmat_to_6d(sixd_to_rotmat(mean)))

    def forward(self, trackers: Tensor) -> Tensor:
        pose = self.pose.to(device=trackers.device, dtype=trackers.dtype)
        return pose.expand(*trackers.shape[:2], NUM_JOINTS, 6)


class GroundTruthPredictor:
    """Returns the target windows it is handed: the protocol's zero, never a method.

    ``uses_targets`` asks the Evaluator for the targets; real predictors see only the trackers.
    """

    uses_targets = True

    def __call__(self, trackers: Tensor, targets: Tensor) -> Tensor:
        return targets


PREDICTORS: dict[str, Callable[[MotionStore], Callable[..., Tensor]]] = {
    "mean_pose": lambda store: MeanPosePredictor.from_split(store.split("train")),
    "ground_truth": lambda store: GroundTruthPredictor(),
}


def build_predictor(name: str, store: MotionStore) -> Callable[..., Tensor]:
    """A baseline by name, fitted on the store's training split where it needs fitting."""
    if name not in PREDICTORS:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(PREDICTORS)}")
    return PREDICTORS[name](store)
