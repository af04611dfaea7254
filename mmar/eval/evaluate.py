"""The Evaluator: a predictor through the protocol, scored by the published metrics (the command
``mmar evaluate`` is :mod:`mmar.evaluate`).

Both bodies are posed by :func:`~mmar.eval.protocol.body_positions` from the stored head transform:
the prediction from its 6D rotations, the ground truth from the stored 6D targets. A perfect
prediction therefore scores exactly 0 on every position and velocity metric, and the ground truth so
posed equals the stored world positions to float32 rounding (~1e-6 m).

Ground-truth rotations, ``gt_rotations``:

- ``"raw"`` (default, the published protocol): the stored axis-angle of the source file. Both MPJRE
  conventions compare it component-wise with the prediction's axis-angle (roma's, angle in
  [0, pi]), so a perfect predictor is off by float32 noise (about 1e-6 deg) — and, under the AGRoL
  convention, by a real amount on frames whose file stores a rotation vector beyond pi.
- ``"targets"``: the axis-angle of the stored 6D targets, converted exactly like the prediction;
  the ground-truth predictor then scores exactly 0 on every metric.
"""

from __future__ import annotations

import contextlib
import itertools
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import Tensor, nn
from torchmetrics import MetricCollection

from mmar.body import NUM_JOINTS, Skeleton
from mmar.body.rotations import rotmat_to_axis_angle, sixd_to_rotmat
from mmar.data.store import MotionStore, StoreSplit
from mmar.eval.metrics import DEFINITIONS, metric_collection
from mmar.eval.metrics.functional import Motion
from mmar.eval.protocol import BATCH_WINDOWS, PREDICT, PROTOCOLS, Predictor, posed_at_head

GT_ROTATIONS = ("raw", "targets")
_FIELDS = ("targets", "trackers", "head", "aa")  # what scoring reads of a stored sequence


@dataclass
class EvalResult:
    """Every metric over the split (published units), one row per sequence, and the time taken."""

    metrics: dict[str, float]
    per_sequence: pd.DataFrame
    seconds: float
    frames: int


def _whole_sequence(x: Tensor, name: str, ndim: int) -> Tensor:
    """``[T, ...]`` from ``[T, ...]`` or a one-sequence batch ``[1, T, ...]``."""
    if x.ndim == ndim + 1:
        if len(x) != 1:
            raise ValueError(
                f"{name}: a whole-sequence batch holds one sequence (B = 1), got {len(x)}"
            )
        return x[0]
    if x.ndim != ndim:
        raise ValueError(
            f"{name} must be [T, ...] with {ndim} dims (or [1, T, ...]), got {tuple(x.shape)}"
        )
    return x


def _sequence_name(batch: Mapping) -> str | None:
    name = batch.get("name")
    if isinstance(name, list | tuple):
        if len(name) != 1:
            raise ValueError(f"a whole-sequence batch names one sequence, got {len(name)} names")
        name = name[0]
    return name


@contextlib.contextmanager
def _eval_mode(*modules: object) -> Iterator[None]:
    """Modules in eval mode (no dropout) for the block, then back to their own mode."""
    modules = [m for m in modules if isinstance(m, nn.Module)]
    modes = [m.training for m in modules]
    try:
        for m in modules:
            m.eval()
        yield
    finally:
        for m, mode in zip(modules, modes, strict=True):
            m.train(mode)


class Evaluator:
    """A predictor (and optionally a refiner over the whole sequence) through the protocol.

    ``refiner(pred6d [1, T, 22, 6]) -> [1, T, 22, 6]`` is any callable (the MRN). ``skeleton`` is
    only needed for :meth:`update` outside :meth:`evaluate`, which reads it from the store; given to
    both, it must be the store's. ``device`` defaults to the predictor's when it is an ``nn.Module``.
    """

    def __init__(
        self,
        predictor: Predictor,
        refiner: Callable[[Tensor], Tensor] | None = None,
        protocol: str = "online",
        window: int = 20,
        batch_windows: int = BATCH_WINDOWS,
        fps: float = 60,
        gt_rotations: str = "raw",
        skeleton: Skeleton | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}; known: {', '.join(PROTOCOLS)}")
        if gt_rotations not in GT_ROTATIONS:
            raise ValueError(
                f"gt_rotations must be one of {', '.join(GT_ROTATIONS)}, got {gt_rotations!r}"
            )
        if window < 1 or batch_windows < 1 or fps <= 0:
            raise ValueError(
                "window and batch_windows must be >= 1 and fps > 0, got "
                f"window={window}, batch_windows={batch_windows}, fps={fps}"
            )
        self.predictor, self.refiner, self.protocol = predictor, refiner, protocol
        self.window, self.batch_windows, self.fps = window, batch_windows, fps
        self.gt_rotations, self.skeleton = gt_rotations, skeleton
        self.device = torch.device(device) if device is not None else self._predictor_device()

    def using(self, predictor: Predictor) -> Evaluator:
        """This protocol, refiner and settings around another predictor (a sampling one)."""
        return Evaluator(
            predictor, self.refiner, self.protocol, self.window, self.batch_windows, self.fps,
            self.gt_rotations, self.skeleton, self.device,
        )  # fmt: skip

    def _predictor_device(self) -> torch.device:
        if isinstance(self.predictor, nn.Module):
            state = itertools.chain(self.predictor.parameters(), self.predictor.buffers())
            tensor = next(state, None)
            if tensor is not None:
                return tensor.device
        return torch.device("cpu")

    def predict(self, trackers: Tensor, targets: Tensor | None = None) -> Tensor:
        """``trackers [T, J, 18] -> [T, 22, 6]``; ``targets`` only reach a predictor that uses them."""
        pred = PREDICT[self.protocol](
            self.predictor, trackers, self.window, self.batch_windows, targets
        )
        if self.refiner is None:
            return pred
        refined = self.refiner(pred[None])
        if not isinstance(refined, Tensor) or refined.shape != (1, *pred.shape):
            got = tuple(refined.shape) if isinstance(refined, Tensor) else type(refined).__name__
            raise ValueError(
                f"the refiner returned {got}; it must keep [1, T, 22, 6] = {(1, *pred.shape)}"
            )
        return refined[0]

    def update(
        self,
        metrics: MetricCollection,
        batch: Mapping,
        pred6d: Tensor | None = None,
        skeleton: Skeleton | None = None,
    ) -> dict[str, float]:
        """Score one whole sequence into ``metrics`` (a :func:`metric_collection`); returns its values.

        ``batch`` holds ``targets``, ``head``, ``aa`` (and ``trackers`` when ``pred6d`` is not given)
        of one sequence, ``[T, ...]`` or a batch of one ``[1, T, ...]`` as a test DataLoader gives
        it, and ``name``. A LightningModule's ``test_step`` calls this with its own prediction.
        """
        values = metrics(*self.motion(batch, pred6d, skeleton), sequence_id=_sequence_name(batch))
        return {name: float(value) for name, value in values.items()}

    def motion(
        self, batch: Mapping, pred6d: Tensor | None = None, skeleton: Skeleton | None = None
    ) -> Motion:
        """One sequence as the metrics see it: both bodies posed at the head, and their rotations."""
        skeleton = skeleton or self.skeleton
        if skeleton is None:
            raise ValueError(
                "no skeleton to pose the bodies: pass skeleton=store.skeleton to the Evaluator"
            )
        targets = _whole_sequence(batch["targets"], "targets", 3)
        head_position = _whole_sequence(batch["head"], "head", 3)[:, :3, 3]
        if pred6d is None:
            pred6d = self.predict(_whole_sequence(batch["trackers"], "trackers", 3), targets)
        pred6d = _whole_sequence(pred6d, "pred6d", 3)
        if pred6d.shape != targets.shape or targets.shape[1:] != (NUM_JOINTS, 6):
            raise ValueError(
                f"pred6d {tuple(pred6d.shape)} and targets {tuple(targets.shape)} must be [T, 22, 6]"
            )
        pred_rotmats, gt_rotmats = sixd_to_rotmat(pred6d), sixd_to_rotmat(targets)
        if self.gt_rotations == "raw":
            gt_aa = _whole_sequence(batch["aa"], "aa", 3)
        else:
            gt_aa = rotmat_to_axis_angle(gt_rotmats)
        return Motion(
            posed_at_head(pred_rotmats, head_position, skeleton),
            posed_at_head(gt_rotmats, head_position, skeleton),
            rotmat_to_axis_angle(pred_rotmats),
            gt_aa,
        )

    def sequence_motion(self, split: StoreSplit, index: int) -> Motion:
        """Sequence ``index`` of ``split`` predicted and posed as :meth:`evaluate` scores it."""
        with torch.inference_mode(), _eval_mode(self.predictor, self.refiner):
            return self.motion(self._batch(split, index), skeleton=self._store_skeleton(split))

    def _batch(self, split: StoreSplit, index: int) -> dict:
        arrays = split.sequence(index)
        batch = {k: torch.from_numpy(np.array(arrays[k])).to(self.device) for k in _FIELDS}
        return batch | {"name": split.names[index]}

    def _store_skeleton(self, split: StoreSplit) -> Skeleton:
        store = MotionStore.open(split.path.parent)
        stored = store.skeleton
        if self.skeleton is not None and self.skeleton.fingerprint() != stored.fingerprint():
            raise ValueError(
                f"the Evaluator's skeleton ({self.skeleton.source}) is not the one {store.path} was "
                f"prepared with ({stored.source}); prediction and ground truth need the same one"
            )
        return stored

    def evaluate(
        self, split: StoreSplit, max_sequences: int | None = None, progress: bool = False
    ) -> EvalResult:
        """Every sequence of ``split`` (or its first ``max_sequences``), scored as published."""
        from rich.progress import Progress

        skeleton = self._store_skeleton(split)
        count = len(split) if max_sequences is None else min(max_sequences, len(split))
        if count < 1:
            raise ValueError(
                f"{split.path}: nothing to evaluate ({len(split)} sequences, max {max_sequences})"
            )
        metrics = metric_collection(fps=self.fps).to(self.device)
        rows = []
        started = time.perf_counter()
        with (
            torch.inference_mode(),
            _eval_mode(self.predictor, self.refiner),
            Progress(disable=not progress, transient=True) as bar,
        ):
            job = bar.add_task(f"evaluating {split.path.name}", total=count)
            for i in range(count):
                batch = self._batch(split, i)
                values = self.update(metrics, batch, skeleton=skeleton)
                rows.append({"name": batch["name"], "frames": len(batch["targets"]), **values})
                bar.advance(job)
        seconds = time.perf_counter() - started
        totals = {name: float(value) for name, value in metrics.compute().items()}
        table = pd.DataFrame(rows, columns=["name", "frames", *DEFINITIONS])
        return EvalResult(
            {name: totals[name] for name in DEFINITIONS}, table, seconds, int(table["frames"].sum())
        )
