"""A training DataLoader that Lightning can stop anywhere and restart onto the same batches and the
same random draws: a stage killed at any step and resumed trains exactly the weights it would have.

Every checkpoint keeps the loader's :meth:`~ResumableLoader.snapshot`, through its DataModule's
``state_dict()`` (Lightning restores a DataModule's state before it builds any loader, whatever the
checkpoint's point in the epoch), and the resumed loader's first pass starts from it. With
the data in the main process (``num_workers=0``, the default), one global random stream feeds, in
this order: the iterator's base seed and the shuffle's seed (at the epoch's ``iter()``), then per
batch the dataset's window draw and the training step (dropout, ...); Lightning fetches a sized
loader's next batch only when its loop asks for it. So a checkpoint after ``c`` steps of an epoch
holds two states of that stream: at the epoch's start, and now. Resuming replays them:

- after an epoch's end (all its batches drawn): the stream as it is now, then a new epoch;
- mid-epoch: the epoch's start state (the same base seed and shuffle), the first ``c`` batches of
  indices skipped unread, then batch ``c`` drawn from the stream as it was at the checkpoint.

Checkpoints within an epoch are never taken on its last batch
(:class:`mmar.training.MidEpochCheckpoint`), so a resume never skips the epoch's validation.
The states are only read, never drawn from, so an uninterrupted run is unchanged. With worker
processes the windows come from the workers' own seeded streams: an epoch-end resume is still exact,
a mid-epoch one restarts the workers' streams (same batches, other windows).
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler


def rng_state() -> dict[str, Any]:
    """Every global random stream, in types a ``weights_only`` checkpoint can hold."""
    kind, keys, position, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 (the global stream)
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), position, has_gauss, gauss],
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, position, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), position, has_gauss, gauss))  # noqa: NPY002
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])


class SkippingBatches(BatchSampler):
    """A shuffled batch sampler that can leave out the first ``skip`` batches of its next pass."""

    def __init__(self, dataset, batch_size: int):
        super().__init__(RandomSampler(dataset), batch_size, drop_last=False)
        self.skip, self.exhausted = 0, False

    def __iter__(self) -> Iterator[list[int]]:
        skip, self.skip, self.exhausted = self.skip, 0, False
        for i, batch in enumerate(super().__iter__()):  # the shuffle is drawn on the first batch
            if i >= skip:
                yield batch
        self.exhausted = True


class ResumableLoader(DataLoader):
    """A shuffled DataLoader with the same draws as ``DataLoader(shuffle=True)``, resumable.

    ``dataset.before_draw`` / ``dataset.after_draw`` (set here) are called around each batch's
    random draw. :meth:`snapshot` is what a checkpoint keeps; ``resume`` (called when a pass
    starts) hands back a snapshot to continue from, or None.
    """

    def __init__(self, dataset, batch_size: int, resume: Callable[[], dict | None], **options):
        self.batches = SkippingBatches(dataset, batch_size)
        super().__init__(dataset, batch_sampler=self.batches, **options)
        dataset.before_draw, dataset.after_draw = self._before_draw, self._after_draw
        self._take_resume = resume
        self._epoch_state: dict | None = None
        self._drawn = 0
        self._resume: dict | None = None  # the stream to draw the first resumed batch from

    def __iter__(self):
        saved = self._take_resume()
        if saved is not None:
            self._restore(saved)
        # a resumed pass starts counting at the batches it skips
        self._epoch_state, self._drawn = rng_state(), self.batches.skip
        return super().__iter__()

    def _before_draw(self) -> None:
        if self._resume is not None:
            set_rng_state(self._resume)
            self._resume = None

    def _after_draw(self) -> None:
        self._drawn += 1

    def snapshot(self) -> dict[str, Any]:
        return {
            "epoch_state": self._epoch_state, "drawn": self._drawn,
            "exhausted": self.batches.exhausted, "now": rng_state(),
        }  # fmt: skip

    def _restore(self, state: dict[str, Any]) -> None:
        if state.get("epoch_state") is None:  # saved before any batch was drawn
            return
        # Lightning stops a sized loader after its last batch without asking for another, so an
        # epoch has ended when all its batches were drawn: the next one starts from the stream.
        if state["exhausted"] or state["drawn"] >= len(self.batches):
            set_rng_state(state["now"])
            return
        # Mid-epoch: every batch drawn so far was trained on (Lightning fetches a sized loader's
        # next batch only when the loop asks for it): skip them, then draw on from the stream.
        set_rng_state(state["epoch_state"])
        self.batches.skip = state["drawn"]
        self._resume = state["now"]
