"""Multimodality metrics as torchmetrics: N reconstructions of each test sequence
(docs/multimodality.md).

Each update scores the N samples of one whole sequence, ``[N, T, 22, 3]`` (positions in metres,
axis-angle), against its one ground truth ``[T, 22, 3]``. Like the published metrics
(:class:`~mmar.eval.metrics.SequenceMetric`, whose sequence keys these share) every value is a
per-sequence mean first and then the mean over sequences; the states are cat-lists of one row of
error sums and term counts per sequence, so they sync under DDP by concatenation (a sequence that
two processes both score counts once).

- :class:`SampledMetric`: a published metric over the samples. ``mean``: the mean over samples of
  the sequence's value; ``best`` (best-of-N, error metrics only): the lowest of them, chosen per
  sequence and per metric (the oracle convention of stochastic motion prediction).
- :class:`PairwiseDistance` (APD): the mean over frames and over sample pairs ``i < j`` of the mean
  joint-position distance (cm) over a joint group; 0 when every sample is the same.
- :class:`TokenDiversity`: per scale, the share of token positions of the online windows where not
  all samples chose the same code.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor
from torchmetrics import Metric, MetricCollection

from mmar.body import GROUPS
from mmar.eval.metrics import (
    _NO_SEQUENCE,
    DEFINITIONS,
    ERROR_METRICS,
    _sequence_key,
    definition_at,
    sums_per_sequence,
)
from mmar.eval.metrics.functional import CENTIMETRES, Definition, Motion

APD_GROUPS = ("all", "lower", "hands", "root")


def _samples(x: Tensor, name: str, at_least: int = 1) -> Tensor:
    if not isinstance(x, Tensor) or x.ndim != 4:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name} must be the samples of one sequence [N, T, 22, 3], got {shape}")
    if len(x) < at_least:
        raise ValueError(
            f"{name}: a diversity measure needs at least {at_least} samples of a sequence, "
            f"got {len(x)}"
        )
    return x


class _PerSequence(Metric):
    """A row of error sums and term counts per sequence (one update scores a whole sequence)."""

    is_differentiable = False
    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("sequence", default=[], dist_reduce_fx="cat")
        self.add_state("total", default=[], dist_reduce_fx="cat")
        self.add_state("count", default=[], dist_reduce_fx="cat")
        self._seen: set[int] = set()  # local only: a repeated sequence is a caller's mistake
        self._last = None  # the values of the latest update, which forward returns

    def _add(self, sequence_id: int | str | None, total: Tensor, count: Tensor) -> Tensor:
        """Record one sequence's row; returns its means (NaN where it has no term)."""
        key = _sequence_key(sequence_id)
        if key in self._seen:
            raise ValueError(
                f"sequence {sequence_id!r} was scored twice; one update holds all the samples of "
                "a whole sequence"
            )
        if key != _NO_SEQUENCE:
            self._seen.add(key)
        self.sequence.append(torch.tensor([key], device=self.device))
        self.total.append(total.to(torch.float64).reshape(1, -1))
        self.count.append(count.reshape(1, -1))
        return self.total[-1][0] / self.count[-1][0]

    def _means(self) -> Tensor:
        """Per-sequence means ``[sequences, columns]``; rows of one key (two processes scored the
        same sequence) are merged."""
        totals, counts = sums_per_sequence(self.sequence, self.total, self.count)
        return totals / counts

    def forward(self, *args, **kwargs):
        """Accumulate like ``update``; return this sequence's own values. (torchmetrics' own
        forward resets the metric around the update, which would forget the sequences seen.)"""
        self.update(*args, **kwargs)
        return self._last

    def _nan(self) -> Tensor:
        return torch.tensor(float("nan"), dtype=torch.float64, device=self.device)

    def reset(self) -> None:
        super().reset()
        self._seen = set()


class SampledMetric(_PerSequence):
    """A published metric (a :class:`Definition` or its name) over the N samples of each sequence:
    ``{"mean": ..., "best": ...}`` (``best`` for error metrics only; jitter is no error)."""

    higher_is_better = False

    def __init__(self, definition: Definition | str, fps: float = 60, **kwargs) -> None:
        super().__init__(**kwargs)
        self.definition, self.fps = definition_at(definition, fps), fps
        self.has_best = self.definition.name in ERROR_METRICS

    def update(
        self,
        pred_positions: Tensor,
        gt_positions: Tensor,
        pred_aa: Tensor,
        gt_aa: Tensor,
        sequence_id: int | str | None = None,
    ) -> None:
        pred_positions = _samples(pred_positions, "pred_positions")
        pred_aa = _samples(pred_aa, "pred_aa")
        if len(pred_aa) != len(pred_positions):
            raise ValueError(
                f"{len(pred_positions)} samples of positions but {len(pred_aa)} of rotations"
            )
        errors = [
            self.definition.errors(Motion.of(p, gt_positions, a, gt_aa), self.fps).detach()
            for p, a in zip(pred_positions, pred_aa, strict=True)
        ]
        total = torch.stack([e.sum(dtype=torch.float64) for e in errors])
        count = torch.tensor([e.numel() for e in errors], device=self.device)
        self._last = self._reduce(self._add(sequence_id, total, count)[None])

    def _reduce(self, means: Tensor) -> dict[str, Tensor]:
        """Per-sequence means ``[sequences, N]`` -> the mean over sequences of their mean (best)."""
        scored = means[~means.isnan().any(dim=1)]  # too short for a single term: no value
        if len(scored) == 0:
            nan = self._nan()
            return {"mean": nan, "best": nan} if self.has_best else {"mean": nan}
        values = {"mean": scored.mean(dim=1).mean()}
        if self.has_best:
            values["best"] = scored.min(dim=1).values.mean()
        return values

    def compute(self) -> dict[str, Tensor]:
        if len(self.count) == 0:
            return self._reduce(torch.empty(0, 1, dtype=torch.float64, device=self.device))
        return self._reduce(self._means())


class PairwiseDistance(_PerSequence):
    """APD over a joint group of :data:`mmar.body.GROUPS` (cm): how far apart the samples are."""

    higher_is_better = None  # diversity: neither better nor worse by itself

    def __init__(self, group: str = "all", **kwargs) -> None:
        super().__init__(**kwargs)
        if group not in GROUPS:
            raise ValueError(f"unknown joint group {group!r}; known: {', '.join(GROUPS)}")
        self.group = group

    def update(self, pred_positions: Tensor, sequence_id: int | str | None = None) -> None:
        samples = _samples(pred_positions, "pred_positions", at_least=2)[:, :, GROUPS[self.group]]
        total = samples.new_zeros((), dtype=torch.float64)
        count = 0
        for i in range(len(samples) - 1):  # not all N^2 / 2 differences of a long sequence at once
            distances = (samples[i + 1 :] - samples[i]).norm(dim=-1) * CENTIMETRES
            total += distances.sum(dtype=torch.float64)
            count += distances.numel()
        self._last = self._add(sequence_id, total, torch.tensor([count], device=self.device))[0]

    def compute(self) -> Tensor:
        if len(self.count) == 0:
            return self._nan()
        return self._means()[:, 0].nanmean()  # a sequence of 0 frames has no value


class TokenDiversity(_PerSequence):
    """Per scale (``scales``: token positions per scale, coarse first), the share of positions
    where the N samples did not all choose the same code: ``[len(scales)]``, in [0, 1]."""

    higher_is_better = None

    def __init__(self, scales: tuple[int, ...] | list[int], **kwargs) -> None:
        super().__init__(**kwargs)
        self.scales = tuple(int(s) for s in scales)
        if not self.scales or min(self.scales) < 1:
            raise ValueError(f"scales must be positive token counts, got {scales!r}")

    def update(self, indices: Tensor, sequence_id: int | str | None = None) -> None:
        """``indices [N, windows, sum(scales)]``: each sample's code at each window position."""
        expected = sum(self.scales)
        if not isinstance(indices, Tensor) or indices.ndim != 3 or indices.shape[-1] != expected:
            shape = tuple(indices.shape) if isinstance(indices, Tensor) else type(indices).__name__
            raise ValueError(
                f"indices must be [N, windows, {expected}] (scales {self.scales}), got {shape}"
            )
        if indices.dtype.is_floating_point:
            raise TypeError(f"indices must be integer code indices, got {indices.dtype}")
        if len(indices) < 2:
            raise ValueError(
                f"indices: a diversity measure needs at least 2 samples of a sequence, "
                f"got {len(indices)}"
            )
        differ = (indices != indices[:1]).any(dim=0)  # [windows, positions]
        ends = list(itertools.accumulate(self.scales))
        parts = differ.tensor_split(ends[:-1], dim=1)
        total = torch.stack([p.sum(dtype=torch.float64) for p in parts])
        count = torch.tensor([p.numel() for p in parts], device=self.device)
        self._last = self._add(sequence_id, total, count)

    def compute(self) -> Tensor:
        """``[len(scales)]`` (torchmetrics hands a single scale's share back as a 0-d tensor)."""
        if len(self.count) == 0:
            return self._nan().expand(len(self.scales))
        return self._means().nanmean(dim=0)


def multimodality_collection(fps: float = 60) -> MetricCollection:
    """Every published metric's ``<name>_mean`` (and ``_best``) and ``apd_<group>`` for
    :data:`APD_GROUPS`; update with keyword arguments (each metric takes the ones it reads)."""
    metrics: dict[str, Metric] = {name: SampledMetric(name, fps=fps) for name in DEFINITIONS}
    metrics |= {f"apd_{group}": PairwiseDistance(group) for group in APD_GROUPS}
    # the states share names; compute groups would fuse metrics that agree on the first sequence
    return MetricCollection(metrics, compute_groups=False)
