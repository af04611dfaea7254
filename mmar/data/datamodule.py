"""``MotionDataModule``: random training windows and whole validation/test sequences from a store.

Training follows the release's notion of an epoch: ``windows_per_sequence`` random windows of
``window`` frames from every training sequence long enough to hold one (shorter ones are dropped).
Windows are gathered a whole batch at a time (``__getitems__``) with one fancy-index per field on the
memory-mapped arrays, so a 512-window batch costs a handful of reads, not thousands.

Validation holds out ``val_fraction`` of the training sequences, chosen by a hash of their names (stable
across runs and machines); ``val_on_test=True`` validates on the test split as the release does.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from mmar.data.resumable import ResumableLoader
from mmar.data.store import MotionStore, StoreError, StoreSplit
from mmar.distributed import Ranks, rank_share

RANK_WEIGHT = "rank_weight"  # a DDP batch's loss weight (mmar.distributed.rank_share)
START = "start"  # a training window's first row in its split (mmar.stages.target_tokens)


def _as_batch(batch):
    return batch  # datasets below return ready batches; a module-level function pickles to workers


def held_out(names: list[str], fraction: float) -> np.ndarray:
    """Boolean mask of the ``round(fraction * n)`` (at least one) sequences held out for validation.

    They are the names with the smallest hashes: the choice is stable across runs and machines and
    does not depend on the order of the split list.
    """
    if fraction <= 0 or len(names) < 2:
        return np.zeros(len(names), dtype=bool)
    digests = np.array([hashlib.sha256(n.encode()).hexdigest() for n in names])
    count = min(len(names) - 1, max(1, round(fraction * len(names))))
    mask = np.zeros(len(names), dtype=bool)
    mask[np.argsort(digests, kind="stable")[:count]] = True
    return mask


def window_starts(offsets: np.ndarray, sequences: np.ndarray, window: int) -> np.ndarray:
    """Every start row of a ``window``-frame window inside the given sequences of a split."""
    ranges = [np.arange(offsets[s], offsets[s + 1] - window + 1) for s in sequences]
    return np.concatenate(ranges) if ranges else np.zeros(0, dtype=np.int64)


class WindowDataset(Dataset):
    """``windows_per_sequence`` random windows of each eligible sequence, batched by ``__getitems__``."""

    def __init__(
        self, split: StoreSplit, sequences: np.ndarray, window: int, windows_per_sequence: int
    ):
        lengths = split.lengths[sequences]
        self.split, self.window, self.per_sequence = split, window, windows_per_sequence
        self.before_draw: Callable[[], None] | None = None  # set by a ResumableLoader
        self.after_draw: Callable[[], None] | None = None
        self.ranks: Ranks | None = None  # under DDP: this rank keeps its share of each batch
        self.sequences = sequences[lengths >= window]
        if len(self.sequences) == 0:
            raise StoreError(f"{split.path}: no training sequence has {window} frames")

    def __len__(self) -> int:
        return len(self.sequences) * self.per_sequence

    def starts(self) -> np.ndarray:
        """Every start row a draw can pick: the windows an epoch samples from."""
        return window_starts(self.split.offsets, self.sequences, self.window)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        seq = self.sequences[np.asarray(indices) // self.per_sequence]
        starts = self.split.offsets[seq]
        room = self.split.offsets[seq + 1] - starts - self.window + 1
        # torch's generator: seeded per worker and per epoch by Lightning's seed_everything(workers=True).
        # The hooks let a ResumableLoader replay this draw after a restart (mmar.data.resumable).
        if self.before_draw is not None:
            self.before_draw()
        starts = starts + (torch.rand(len(seq)).numpy() * room).astype(np.int64)
        if self.after_draw is not None:
            self.after_draw()
        # Under DDP every rank draws the whole global batch (so every rank's random stream stays
        # the one process's) and reads only its share of it.
        share, weight = rank_share(len(seq), self.ranks) if self.ranks else (slice(None), None)
        seq, starts = seq[share], starts[share]
        frames = (starts[:, None] + np.arange(self.window)).reshape(-1)
        batch = {
            key: torch.from_numpy(np.ascontiguousarray(arr[frames])).reshape(
                len(seq), self.window, *arr.shape[1:]
            )
            for key, arr in self.split.fields.items()
        }
        batch[START] = torch.from_numpy(starts)  # the windows' first rows (MAN's target tokens)
        return batch if weight is None else {**batch, RANK_WEIGHT: torch.tensor(weight)}

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([index]).items()}


class SequenceDataset(Dataset):
    """Whole sequences, one per item, as a batch of one (``B = 1``) with its ``name``."""

    def __init__(self, split: StoreSplit, sequences: np.ndarray | None = None):
        self.split = split
        self.sequences = np.arange(len(split)) if sequences is None else sequences

    def __len__(self) -> int:
        return len(self.sequences)

    def __getitem__(self, index: int) -> dict:
        i = int(self.sequences[index])
        item = {k: torch.from_numpy(np.array(v))[None] for k, v in self.split.sequence(i).items()}
        item["name"] = [self.split.names[i]]
        return item


class MotionDataModule(L.LightningDataModule):
    def __init__(
        self,
        store: str | MotionStore,
        window: int = 20,
        windows_per_sequence: int = 500,
        batch_size: int = 512,
        num_workers: int = 0,
        pin_memory: bool = False,
        val_fraction: float = 0.1,
        val_on_test: bool = False,
        max_val_sequences: int | None = None,
    ):
        super().__init__()
        self.store = store if isinstance(store, MotionStore) else MotionStore.open(store)
        self.window, self.windows_per_sequence = window, windows_per_sequence
        self.batch_size, self.num_workers, self.pin_memory = batch_size, num_workers, pin_memory
        self.val_on_test, self.max_val_sequences = val_on_test, max_val_sequences
        train = self.store.split("train")
        val_mask = (
            np.zeros(len(train), bool) if val_on_test else held_out(train.names, val_fraction)
        )
        self.train_sequences = np.flatnonzero(~val_mask)
        self.val_sequences = np.flatnonzero(val_mask)

    @property
    def tracked_joints(self) -> tuple[int, ...]:
        return self.store.tracked_joints

    def ranks(self) -> Ranks | None:
        """The Trainer's processes when there are several (the loaders share the data out)."""
        trainer = self.trainer
        if trainer is None or trainer.world_size == 1:
            return None
        return Ranks(trainer.global_rank, trainer.world_size)

    def _loader(self, dataset: Dataset, shuffle: bool, batch_size: int | None) -> DataLoader:
        # Under DDP each rank scores its own sequences (a sequence the sampler repeats to even
        # the ranks out counts once: mmar.eval.metrics).
        ranks = self.ranks()
        sampler = None if ranks is None else DistributedSampler(dataset, ranks.world, ranks.rank,
                                                                shuffle=False)  # fmt: skip
        return DataLoader(
            dataset, batch_size=batch_size, shuffle=shuffle, num_workers=self.num_workers,
            pin_memory=self.pin_memory, collate_fn=_as_batch, persistent_workers=self.num_workers > 0,
            sampler=sampler,
        )  # fmt: skip

    def train_dataset(self) -> WindowDataset:
        split = self.store.split("train")
        return WindowDataset(split, self.train_sequences, self.window, self.windows_per_sequence)

    def train_dataloader(self) -> DataLoader:
        # Shuffled exactly as DataLoader(shuffle=True), and resumable at any step. batch_size is
        # the global batch, as the release's: under DDP every rank walks the same batches and
        # keeps its share of each (mmar.distributed.rank_share), so the steps are one process's.
        dataset = self.train_dataset()
        dataset.ranks = self.ranks()
        self._train_loader = ResumableLoader(
            dataset, self.batch_size, self._take_resume, num_workers=self.num_workers,
            pin_memory=self.pin_memory, collate_fn=_as_batch, persistent_workers=self.num_workers > 0,
        )  # fmt: skip
        return self._train_loader

    # A checkpoint keeps where the training loader is, and a resumed run's loader starts there.
    def state_dict(self) -> dict:
        loader = getattr(self, "_train_loader", None)
        return {} if loader is None else {"train_loader": loader.snapshot()}

    def load_state_dict(self, state: dict) -> None:
        self._resume = state.get("train_loader")

    def _take_resume(self) -> dict | None:
        """The snapshot to resume from, once: only the loader that iterates first gets it."""
        saved, self._resume = getattr(self, "_resume", None), None
        return saved

    def val_dataset(self) -> SequenceDataset:
        if self.val_on_test:
            dataset = SequenceDataset(self.store.split("test"))
        else:
            dataset = SequenceDataset(self.store.split("train"), self.val_sequences)
        if self.max_val_sequences is not None:
            dataset.sequences = dataset.sequences[: self.max_val_sequences]
        return dataset

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_dataset(), shuffle=False, batch_size=None)

    def test_dataset(self) -> SequenceDataset:
        return SequenceDataset(self.store.split("test"))

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_dataset(), shuffle=False, batch_size=None)
