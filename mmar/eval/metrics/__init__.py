"""The published evaluation metrics as torchmetrics, aggregated the published way.

The published number is the mean over test sequences of each sequence's mean error (docs/conventions.md),
not a mean over all frames, so every update is tied to a sequence. The states are cat-lists of one
``(sequence key, error sum, term count)`` per update and :meth:`SequenceMetric.compute` groups them
by sequence: they sync under DDP by plain concatenation, provided each sequence is scored by one
process (a sequence that a distributed sampler repeats on two processes is even counted once).
"""

from __future__ import annotations

import hashlib
import operator

import torch
from torch import Tensor
from torchmetrics import Metric, MetricCollection
from torchmetrics.utilities import dim_zero_cat

from mmar.eval.metrics.functional import DEFINITIONS, ERROR_METRICS, Definition, Motion

__all__ = [
    "DEFINITIONS",
    "ERROR_METRICS",
    "SequenceMetric",
    "metric_collection",
    "sums_per_sequence",
]

_NO_SEQUENCE = -1  # the key of an update without sequence_id: a sequence of its own


def _sequence_key(sequence_id: int | str | None) -> int:
    """A non-negative int64 key; strings are hashed stably, so keys agree across processes."""
    if sequence_id is None:
        return _NO_SEQUENCE
    if isinstance(sequence_id, str):
        digest = hashlib.blake2b(sequence_id.encode(), digest_size=8).digest()
        return int.from_bytes(digest, "little") >> 1
    try:
        key = operator.index(sequence_id)
    except TypeError:
        raise TypeError(f"sequence_id must be an int or a str, got {sequence_id!r}") from None
    if key < 0:
        raise ValueError(f"sequence_id must be non-negative, got {key}")
    return key


def _one_sequence(tensor: Tensor) -> Tensor:
    """Validation batches hold one whole sequence, ``[1, T, 22, 3]``."""
    is_batch = isinstance(tensor, Tensor) and tensor.ndim == 4 and len(tensor) == 1
    return tensor[0] if is_batch else tensor


def sums_per_sequence(keys: list, totals: list, counts: list) -> tuple[Tensor, Tensor]:
    """The cat-list states' error sums and term counts summed per sequence key (the rows of a
    sequence that several updates or processes scored become one); rows ``[n, ...]``."""
    keys, totals, counts = map(dim_zero_cat, (keys, totals, counts))
    # updates without sequence_id get keys of their own, negative and so unlike any given id
    distinct = -1 - torch.arange(len(keys), device=keys.device)
    keys = torch.where(keys == _NO_SEQUENCE, distinct, keys)
    unique, group = torch.unique(keys, return_inverse=True)
    totals = totals.new_zeros(len(unique), *totals.shape[1:]).index_add_(0, group, totals)
    counts = counts.new_zeros(len(unique), *counts.shape[1:]).index_add_(0, group, counts)
    return totals, counts


def definition_at(definition: Definition | str, fps: float) -> Definition:
    """The :class:`Definition` (or the one of that name) of a metric scored at ``fps``."""
    if isinstance(definition, str):
        if definition not in DEFINITIONS:
            raise ValueError(f"unknown metric {definition!r}; known: {', '.join(DEFINITIONS)}")
        definition = DEFINITIONS[definition]
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return definition


class SequenceMetric(Metric):
    """One published metric (a :class:`Definition` or its name), averaged per sequence.

    ``update`` takes the frames of one sequence, ``[T, 22, 3]`` each (or ``[1, T, 22, 3]``), or a
    chunk of it named by ``sequence_id`` (int or str); chunks of a sequence arrive in order and
    back to back. The terms that straddle two chunks (velocity, jerk) are scored from the last
    ``context`` frames kept of the open sequence, so any split gives the result of a single call.
    Without ``sequence_id`` every call is a sequence of its own. A sequence too short to hold a
    single term (jitter needs 4 frames) has no value and is left out of the mean.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False
    plot_lower_bound = 0.0

    def __init__(self, definition: Definition | str, fps: float = 60, **kwargs) -> None:
        super().__init__(**kwargs)
        self.definition, self.fps = definition_at(definition, fps), fps
        self.add_state("sequence", default=[], dist_reduce_fx="cat")
        self.add_state("total", default=[], dist_reduce_fx="cat")
        self.add_state("count", default=[], dist_reduce_fx="cat")
        # Bridging chunks only; compute() never reads these, so they need no syncing.
        self._open: tuple[int, Motion] | None = None
        self._seen: set[int] = set()

    def update(
        self,
        pred_positions: Tensor,
        gt_positions: Tensor,
        pred_aa: Tensor,
        gt_aa: Tensor,
        sequence_id: int | str | None = None,
    ) -> None:
        tensors = (pred_positions, gt_positions, pred_aa, gt_aa)
        motion = Motion.of(*map(_one_sequence, tensors))
        key = _sequence_key(sequence_id)
        continues = key != _NO_SEQUENCE and self._open is not None and self._open[0] == key
        if continues:
            motion = Motion(*map(torch.cat, zip(self._open[1], motion, strict=True)))
        elif key in self._seen:
            raise ValueError(
                f"sequence {sequence_id!r} arrived again after another sequence; the chunks of "
                "a sequence must arrive back to back"
            )
        errors = self.definition.errors(motion, self.fps).detach()
        start = max(0, len(motion.pred_positions) - self.definition.context)
        self._open = (key, Motion(*(x[start:].detach() for x in motion)))
        if key != _NO_SEQUENCE:
            self._seen.add(key)
        self.sequence.append(torch.tensor([key], device=self.device))
        self.total.append(errors.sum(dtype=torch.float64).reshape(1))
        self.count.append(torch.tensor([errors.numel()], device=self.device))

    def compute(self) -> Tensor:
        if len(self.count) == 0:
            return torch.tensor(float("nan"), dtype=torch.float64, device=self.device)
        totals, counts = sums_per_sequence(self.sequence, self.total, self.count)
        scored = counts > 0
        return (totals[scored] / counts[scored]).mean()

    def forward(self, *args, **kwargs) -> Tensor:
        """Accumulate like :meth:`update`; return the mean of the terms this call added.

        torchmetrics' own forward resets the states around a batch, which would drop the tail
        that bridges two chunks of a sequence.
        """
        self.update(*args, **kwargs)
        self._forward_cache = (self.total[-1] / self.count[-1]).squeeze(0)
        return self._forward_cache

    def reset(self) -> None:
        super().reset()
        self._open = None
        self._seen = set()


def metric_collection(fps: float = 60, prefix: str = "") -> MetricCollection:
    """Every published metric, keyed by its name (``mpjre``, ``mpjpe``, ..., ``gt_jitter``)."""
    metrics = {name: SequenceMetric(name, fps=fps) for name in DEFINITIONS}
    # The metrics share state names; compute groups would fuse any two that happen to agree on
    # the first batch (jitter and gt_jitter when pred == gt) for the rest of the run.
    return MetricCollection(metrics, prefix=prefix or None, compute_groups=False)
