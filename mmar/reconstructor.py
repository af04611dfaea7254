"""A trained model on new tracker input: a whole recording (:meth:`Reconstructor.reconstruct`) or live
frames (:meth:`Reconstructor.stream`), with the evaluation's online protocol.

Input is the tracked joints' 60 fps poses (:class:`mmar.data.recording.TrackerPoses`, from a
recording or a body). Their features are the ones preparation computes (docs/conventions.md), so a
pose's first frame only primes the velocities: recording frame ``t >= 1`` gives output frame
``t``. Output frame ``t`` sees only frames up to ``t`` (the online protocol's windows, front-padded
with copies of the first feature frame). The body is placed so that its head joint lands on the
head tracker, as the evaluation places it.

The refiner decides what streaming costs:

- none (``no_mrn``) or causal (``causal_gru``, SAGE's GRU): :meth:`Stream.step` returns frame ``t``
  when frame ``t`` arrives, equal to :meth:`Reconstructor.reconstruct` frame by frame (a causal GRU
  runs one step at a time on its state);
- bidirectional (the released MRN): its backward direction reads the future. The stream returns
  frame ``t - lookahead`` when frame ``t`` arrives (a latency of ``lookahead`` frames, 1/60 s
  each), refined over the last ``context`` frames before it and the ``lookahead`` after it;
  :meth:`Stream.flush` returns the last ``lookahead`` frames at the end of a recording.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mmar.body.rotations import rotmat_to_axis_angle, sixd_to_rotmat
from mmar.body.skeleton import Skeleton
from mmar.data.amass import save_sequence
from mmar.data.device import with_mask
from mmar.data.features import tracker_features
from mmar.data.recording import TrackerPoses, TrackerRecording, pose_features
from mmar.eval.protocol import online_predict, posed_at_head
from mmar.layout import HEAD, TRACKER_DIM

LOOKAHEAD = 10  # frames the bidirectional MRN waits for by default (167 ms at 60 fps)
CONTEXT = 50  # past frames it refines over (the released MRN trains on whole sequences)


@dataclass
class Reconstruction:
    """A reconstructed body at ``fps``: local 6D ``rotations [T, 22, 6]``, axis-angle ``poses
    [T, 22, 3]`` (joint 0 = root orientation), root ``trans [T, 3]`` (pelvis = J_0 + trans), world
    ``positions [T, 22, 3]``, and ``model``: what made it."""

    rotations: np.ndarray
    poses: np.ndarray
    trans: np.ndarray
    positions: np.ndarray
    fps: float
    model: str

    def __len__(self) -> int:
        return len(self.poses)

    def save(self, path: str | Path, source: str = "") -> Path:
        """An AMASS-format npz, atomically, with ``model`` (what made it) and ``source`` fields."""
        save_sequence(
            path, self.poses, self.trans, self.fps, metadata={"model": self.model, "source": source}
        )
        return Path(path)


@dataclass
class Reconstructor:
    """A family's predictor (and refiner) with what its inputs must look like.

    ``tracked_joints`` are the joints the trackers stand for (S1: head and wrists, S2: the pelvis
    too); ``tracker_dim`` 19 appends each tracker's observed flag (device-trained models).
    ``precision`` sets the predictor's inference path (:meth:`set_precision`; None: as it is).
    """

    predictor: nn.Module
    refiner: nn.Module | None
    tracked_joints: tuple[int, ...]
    skeleton: Skeleton = field(default_factory=Skeleton.smplh_male)
    window: int = 20
    fps: float = 60.0
    tracker_dim: int = TRACKER_DIM
    model: str = ""
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    offsets: dict | None = None  # per tracker name, a device's rigid offset (mmar.data.calibration)
    precision: str | None = None

    def __post_init__(self) -> None:
        self.predictor.eval().to(self.device)
        if self.refiner is not None:
            self.refiner.eval().to(self.device)
        if self.precision is not None:
            self.set_precision(self.precision)

    def set_precision(self, precision: str) -> Reconstructor:
        """``exact`` (MAN's exact path, as evaluated) or MAN's fast path in ``auto`` | ``fp32`` |
        ``bf16`` | ``int8`` (docs/speed.md); a predictor without a fast path runs only ``exact``."""
        switch = getattr(self.predictor, "set_inference", None)
        if precision != "exact" and switch is None:
            raise ValueError(
                f"{type(self.predictor).__name__} has no fast path: precision must be 'exact', "
                f"got {precision!r}"
            )
        if switch is not None:
            switch(
                exact=precision == "exact", precision="fp32" if precision == "exact" else precision
            )
        self.precision = precision
        return self

    @property
    def causal(self) -> bool:
        """Whether every output frame depends only on the frames up to it (no lookahead)."""
        return self.refiner is None or bool(getattr(self.refiner.config, "causal", False))

    def _check(self, poses: TrackerPoses) -> None:
        if tuple(poses.joints) != tuple(self.tracked_joints):
            raise ValueError(
                f"the model reads trackers for joints {list(self.tracked_joints)}, "
                f"the input has {list(poses.joints)}"
            )
        if len(poses.rotation) < 2:
            raise ValueError("a reconstruction needs at least 2 frames (the first primes velocity)")

    def _inputs(self, trackers: Tensor, mask: Tensor) -> Tensor:
        if self.tracker_dim == TRACKER_DIM + 1:
            trackers = with_mask({"trackers": trackers, "tracker_mask": mask}, self.tracker_dim)
        return trackers.to(self.device, torch.float32)

    def poses(self, recording: TrackerRecording) -> TrackerPoses:
        """A recording's trackers as this model reads them: its joints, at its rate, calibrated."""
        return recording.at_fps(self.tracked_joints, self.fps, self.offsets)

    @torch.inference_mode()
    def reconstruct(self, poses: TrackerPoses | TrackerRecording) -> Reconstruction:
        """The whole recording at once; output frame 0 repeats frame 1 (it has no velocity)."""
        if isinstance(poses, TrackerRecording):
            poses = self.poses(poses)
        self._check(poses)
        trackers, head, mask = (torch.as_tensor(x) for x in pose_features(poses))
        predicted = online_predict(self.predictor, self._inputs(trackers, mask), self.window)
        if self.refiner is not None:
            predicted = self.refiner(predicted[None])[0]
        predicted = torch.cat([predicted[:1], predicted])
        head_position = torch.cat([head[:1], head])[:, :3, 3]
        return self._bodies(predicted, head_position)

    def _bodies(self, rot6d: Tensor, head_position: Tensor) -> Reconstruction:
        rotmats = sixd_to_rotmat(rot6d.double().cpu())
        positions = posed_at_head(rotmats, head_position.double(), self.skeleton)
        trans = positions[:, 0] - self.skeleton.rest_joints[0].to(positions)
        return Reconstruction(
            rotations=rot6d.float().cpu().numpy(),
            poses=rotmat_to_axis_angle(rotmats).numpy(),
            trans=trans.numpy(),
            positions=positions.numpy(),
            fps=self.fps,
            model=self.model,
        )

    def stream(self, lookahead: int | None = None, context: int = CONTEXT) -> Stream:
        """A live stream of frames; ``lookahead`` (bidirectional refiner only, default
        :data:`LOOKAHEAD`) is its latency in frames."""
        return Stream(self, LOOKAHEAD if lookahead is None else lookahead, context)


@dataclass
class Pose:
    """One output frame: its index in the input (``frame``) and the body, as in a Reconstruction."""

    frame: int
    rotations: np.ndarray
    poses: np.ndarray
    trans: np.ndarray
    positions: np.ndarray


class Stream:
    """Frames in, body poses out: :meth:`step` per frame of tracker poses, :meth:`flush` at the end.

    A ring buffer holds the last ``window`` feature frames the predictor reads; a causal refiner
    keeps its GRU state, a bidirectional one the last ``context + 1 + lookahead`` predicted frames.
    """

    def __init__(self, model: Reconstructor, lookahead: int, context: int):
        if lookahead < 0 or context < 0:
            raise ValueError(f"lookahead and context must be >= 0, got {lookahead}, {context}")
        self.model, self.frame = model, -1
        self.lookahead = 0 if model.causal else lookahead
        self.context = context
        self._previous: tuple[Tensor, Tensor] | None = None
        self._window: deque[Tensor] = deque(maxlen=model.window)
        self._state: Tensor | None = None  # the causal refiner's GRU state
        span = context + 1 + self.lookahead
        self._pending: deque[tuple[int, Tensor, Tensor]] = deque(maxlen=span)

    @property
    def latency(self) -> int:
        """Frames between a frame's arrival and its pose (0 unless the refiner is bidirectional)."""
        return self.lookahead

    @torch.inference_mode()
    def step(
        self, rotation: np.ndarray | Tensor, position: np.ndarray | Tensor, observed=None
    ) -> Pose | None:
        """One frame: the tracked joints' world ``rotation [J, 3, 3]`` and ``position [J, 3]``
        (``observed [J]``: False where a tracker was filled in). Returns the pose of frame
        ``self.frame - latency``, or None while the stream primes or waits for the lookahead."""
        model = self.model
        rotation = torch.as_tensor(rotation, dtype=torch.float64)
        position = torch.as_tensor(position, dtype=torch.float64)
        expected = (len(model.tracked_joints), 3)
        if tuple(rotation.shape) != (*expected, 3) or tuple(position.shape) != expected:
            raise ValueError(
                f"a frame is rotation [J, 3, 3] and position [J, 3] with J = {expected[0]}, got "
                f"{tuple(rotation.shape)} and {tuple(position.shape)}"
            )
        self.frame += 1
        previous, self._previous = self._previous, (rotation, position)
        if previous is None:
            return None
        features = tracker_features(
            torch.stack([previous[0], rotation]), torch.stack([previous[1], position])
        )
        mask = torch.ones(1, expected[0]) if observed is None else torch.as_tensor(observed)[None]
        features = model._inputs(features.float(), mask.float())[0]
        while len(self._window) < model.window:  # the online protocol's front padding
            self._window.append(features)
        self._window.append(features)
        predicted = model.predictor(torch.stack(list(self._window))[None])[0, -1]
        head = position[model.tracked_joints.index(HEAD)]
        return self._refined(predicted, head)

    def _refined(self, predicted: Tensor, head: Tensor) -> Pose | None:
        refiner = self.model.refiner
        if refiner is None:
            return self._pose(self.frame, predicted, head)
        if self.model.causal:
            refined, self._state = refiner.step(predicted[None], self._state)
            return self._pose(self.frame, refined[0], head)
        self._pending.append((self.frame, predicted, head))
        if self._pending[-1][0] - self.lookahead < 1:
            return None
        return self._bidirectional(self._pending[-1][0] - self.lookahead)

    def _bidirectional(self, frame: int) -> Pose:
        """Frame ``frame`` refined over the pending frames (its context and what follows it)."""
        frames = [f for f, _, _ in self._pending]
        sequence = torch.stack([p for _, p, _ in self._pending])
        at = frames.index(frame)
        refined = self.model.refiner.frame(sequence[None], at)[0]
        return self._pose(frame, refined, self._pending[at][2])

    @torch.inference_mode()
    def flush(self) -> list[Pose]:
        """The frames still waiting for their lookahead, refined with the future there is."""
        if self.model.causal or not self._pending:
            return []
        last = self._pending[-1][0]
        return [self._bidirectional(f) for f in range(max(1, last - self.lookahead + 1), last + 1)]

    def _pose(self, frame: int, rot6d: Tensor, head: Tensor) -> Pose:
        body = self.model._bodies(rot6d[None], head[None])
        return Pose(frame, body.rotations[0], body.poses[0], body.trans[0], body.positions[0])
