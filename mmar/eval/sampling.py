"""``eval.samples > 1``: N reconstructions of every test sequence, scored by the multimodality
metrics (:mod:`mmar.eval.multimodality`; docs/multimodality.md).

A :class:`Sampler` is how a family draws: the settings the record states (MotionMAR: sample
decoding at one temperature; SAGE: its diffusion noise) and a predictor with a ``seed`` and a
``reseed()``. Sample ``s`` of *every* sequence starts from ``seeds[s]`` (:func:`sample_seeds`, from
the run's seed), so a sequence's samples do not depend on which sequences were scored before it:
the same seed gives the same numbers, on any subset, in any order.

The published metrics of a record stay those of the single configured evaluation; the draws are
a block of their own (:func:`multimodality`), one entry per sampler.
"""

from __future__ import annotations

import contextlib
import hashlib
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from torch import Tensor

from mmar.body import Skeleton
from mmar.data.amass import save_sequence
from mmar.data.store import StoreSplit
from mmar.eval.evaluate import Evaluator, _eval_mode
from mmar.eval.metrics import DEFINITIONS
from mmar.eval.metrics.functional import Motion
from mmar.eval.multimodality import APD_GROUPS, TokenDiversity, multimodality_collection
from mmar.utils import safe_stem

SEEDING = "sample s of every sequence draws from seeds[s], whatever was scored before it"
BEST = "per sequence and per metric: the lowest of the N samples' values of that sequence"


@dataclass(frozen=True)
class Sampler:
    """How a family draws: recorded ``settings``; a ``predictor`` with ``seed``, ``reseed()``."""

    settings: Mapping[str, Any]
    predictor: Any


def check_samples(samples: int) -> bool:
    """Whether ``eval.samples`` asks for draws: 1 is the single evaluation, >= 2 adds the draws
    (diversity needs two samples to compare); anything else is refused."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(
            f"eval.samples must be a positive integer (1: one evaluation; N >= 2: also N draws "
            f"per test sequence), got {samples!r}"
        )
    return samples >= 2


def sample_seeds(seed: int, samples: int) -> list[int]:
    """The seed of each sample: a 63-bit hash of ``(seed, s)``, so that another run seed draws
    other numbers (``seed + s`` would share all but one sample with the run seed + 1)."""
    digests = (
        hashlib.blake2b(f"mmar-sample:{seed}:{s}".encode(), digest_size=8) for s in range(samples)
    )
    return [int.from_bytes(d.digest(), "little") >> 1 for d in digests]


@dataclass
class Draws:
    """One sampler's N draws over the split: flat metrics (``<metric>_mean``/``_best``,
    ``apd_<group>``, ``tokens_<k>`` per scale k = 1..K) and the same per sequence."""

    settings: dict
    metrics: dict[str, float]
    per_sequence: pd.DataFrame
    scales: tuple[int, ...] = ()
    seconds: float = 0.0

    def record(self) -> dict:
        """The record's entry: metric -> {mean, best}, APD per group, token diversity per scale."""
        m = self.metrics
        published = {
            name: {kind: m[f"{name}_{kind}"] for kind in ("mean", "best") if f"{name}_{kind}" in m}
            for name in DEFINITIONS
        }
        tokens = None
        if self.scales:
            differ = [m[f"tokens_{k + 1}"] for k in range(len(self.scales))]
            tokens = {"scales": list(self.scales), "differ": differ}
        return {
            "settings": dict(self.settings), "metrics": published,
            "apd": {group: m[f"apd_{group}"] for group in APD_GROUPS}, "tokens": tokens,
            "sequences": len(self.per_sequence), "seconds": self.seconds,
            "per_sequence": self.per_sequence.to_dict("records"),
        }  # fmt: skip


@contextlib.contextmanager
def _tokens(predictor: Any) -> Iterator[list[Tensor] | None]:
    """The predictor's recorded token indices, where it has tokens to record."""
    if not getattr(predictor, "token_scales", ()):
        yield None
        return
    with predictor.recording() as sink:
        yield sink


def _save(folder: Path, samples: Motion, skeleton: Skeleton, fps: float) -> None:
    """``sample_<s>.npz`` and ``gt.npz``, AMASS-format: the axis-angle, and the translation that
    puts the pelvis where it was posed (AMASS: pelvis = J_0 + trans), so that FK of a file gives
    the body that was scored."""
    pairs = enumerate(zip(samples.pred_positions, samples.pred_aa, strict=True))
    bodies = {f"sample_{s}": pair for s, pair in pairs}
    bodies["gt"] = (samples.gt_positions, samples.gt_aa)
    for name, (positions, aa) in bodies.items():
        trans = positions[:, 0].double().cpu() - skeleton.rest_joints[0]
        save_sequence(folder / f"{name}.npz", aa.double().cpu().numpy(), trans.numpy(), fps)


def draw(
    evaluator: Evaluator,
    sampler: Sampler,
    split: StoreSplit,
    seeds: Sequence[int],
    max_sequences: int | None = None,
    progress: bool = False,
    save_dir: Path | None = None,
) -> Draws:
    """``len(seeds)`` reconstructions of each sequence of ``split`` by ``sampler``, through the
    ``evaluator``'s protocol and refiner; ``save_dir``: each sequence's samples and its ground
    truth as AMASS-format npz (``<save_dir>/<sequence>/sample_<s>.npz``, ``gt.npz``)."""
    from rich.progress import Progress

    if len(seeds) < 2:
        raise ValueError(f"the multimodality metrics need at least 2 samples, got {len(seeds)}")
    predictor = sampler.predictor
    sampling = evaluator.using(predictor)
    skeleton = sampling._store_skeleton(split)
    count = len(split) if max_sequences is None else min(max_sequences, len(split))
    metrics = multimodality_collection(evaluator.fps).to(evaluator.device)
    scales = tuple(getattr(predictor, "token_scales", ()))
    tokens = TokenDiversity(scales).to(evaluator.device) if scales else None
    rows = []
    started = time.perf_counter()
    with (
        torch.inference_mode(),
        _eval_mode(predictor, evaluator.refiner),
        Progress(disable=not progress, transient=True) as bar,
    ):
        job = bar.add_task(f"drawing {len(seeds)} samples of {split.path.name}", total=count)
        for i in range(count):
            batch = sampling._batch(split, i)
            motions, indices = [], []
            for seed in seeds:
                predictor.seed = seed
                predictor.reseed()
                with _tokens(predictor) as sink:
                    motions.append(sampling.motion(batch, skeleton=skeleton))
                if sink is not None:
                    indices.append(torch.cat(sink))
            stacked = Motion(
                torch.stack([m.pred_positions for m in motions]), motions[0].gt_positions,
                torch.stack([m.pred_aa for m in motions]), motions[0].gt_aa,
            )  # fmt: skip
            values = metrics(**stacked._asdict(), sequence_id=batch["name"])
            if tokens is not None:
                shares = tokens(torch.stack(indices), batch["name"])
                values |= {f"tokens_{k + 1}": share for k, share in enumerate(shares)}
            rows.append({"name": batch["name"], "frames": len(batch["targets"]),
                         **{k: float(v) for k, v in values.items()}})  # fmt: skip
            if save_dir is not None:
                _save(Path(save_dir) / safe_stem(batch["name"]), stacked, skeleton, evaluator.fps)
            bar.advance(job)
    totals = {k: float(v) for k, v in metrics.compute().items()}
    if tokens is not None:
        shares = tokens.compute().reshape(-1)  # torchmetrics returns one scale's share as 0-d
        totals |= {f"tokens_{k + 1}": float(v) for k, v in enumerate(shares)}
    table = pd.DataFrame(rows)
    return Draws(dict(sampler.settings), totals, table, scales, time.perf_counter() - started)


def multimodality(
    evaluator: Evaluator,
    samplers: Sequence[Sampler],
    split: StoreSplit,
    samples: int,
    seed: int,
    max_sequences: int | None = None,
    progress: bool = False,
    save_dir: Path | None = None,
) -> dict:
    """The record's ``multimodality`` block: ``samples`` draws per sequence by each sampler.

    ``save_dir`` holds one folder per sampler (named from its settings) of :func:`draw`'s files.
    """
    if not check_samples(samples):
        raise ValueError(f"multimodality needs eval.samples >= 2, got {samples}")
    if not samplers:
        raise ValueError("no sampler: the model cannot draw reconstructions")
    seeds = sample_seeds(seed, samples)
    draws = []
    for sampler in samplers:
        folder = None
        if save_dir is not None:
            folder = Path(save_dir) / safe_stem(
                "_".join(f"{k}-{v}" for k, v in sampler.settings.items())
            )
        draws.append(draw(evaluator, sampler, split, seeds, max_sequences, progress, folder))
    return {
        "samples": samples, "seed": int(seed), "seeds": seeds, "seeding": SEEDING, "best": BEST,
        "draws": [d.record() for d in draws], "seconds": sum(d.seconds for d in draws),
    }  # fmt: skip
