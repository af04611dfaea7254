"""The refiner stage's data: clips of a frozen predictor's cached output with their ground truth.

:class:`RefinerDataModule` (a :class:`~mmar.data.datamodule.MotionDataModule`, same validation
split) trains on :class:`ClipDataset`: every epoch one random clip of ``clip_frames`` input frames
per training sequence (the whole sequence if shorter), i.e. the cached predictions
(:class:`~mmar.stages.predicted_inputs.PredictedInputs`) of its ``clip_frames - window + 1``
unpadded windows with the matching ground truth. Validation batches are whole sequences with their
cached online prediction (front-padded windows) as ``pred6d``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from mmar.data.datamodule import RANK_WEIGHT, MotionDataModule, SequenceDataset
from mmar.data.store import MotionStore, StoreError, StoreSplit
from mmar.distributed import Ranks, rank_share
from mmar.stages.predicted_inputs import PredictedInputs

TRAIN_FIELDS = ("targets", "trackers", "positions")  # what the losses read
MIN_FRAMES = 4  # refined frames a clip needs for every loss term (jitter: a third difference)


def _tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {key: torch.from_numpy(np.array(value)) for key, value in arrays.items()}


class ClipDataset(Dataset):
    """One random clip of cached predictions per training sequence and epoch, with its ground truth.

    ``generated`` holds the online prediction of ``sequences`` (entry ``k`` is ``sequences[k]``).
    As released, every sequence of at least ``window`` frames trains (one refined frame at 20; the
    loss terms that need more frames sit that clip out), a sequence of at most ``clip_frames``
    frames is one whole clip, and a longer one starts its clip at a uniform ``r`` in
    ``0 .. length - clip_frames - 1``. With ``equal_length`` (batches of more than one clip) every
    clip has exactly ``clip_frames - window + 1`` frames and shorter sequences are left out.
    """

    def __init__(
        self,
        split: StoreSplit,
        sequences: np.ndarray,
        generated: StoreSplit,
        clip_frames: int,
        window: int,
        equal_length: bool = False,
    ) -> None:
        if generated.names != [split.names[i] for i in sequences]:
            raise StoreError(
                f"{generated.path} does not hold the sequences of {split.path} asked for"
            )
        self.split, self.generated, self.window = split, generated, window
        self.sequences, self.clip_frames = np.asarray(sequences), clip_frames
        needed = clip_frames if equal_length else window
        self.lengths = split.lengths[self.sequences]
        self.kept = np.flatnonzero(self.lengths >= needed)  # entries of `sequences`
        if len(self.kept) == 0:
            raise StoreError(f"{split.path}: no training sequence has {needed} frames")

    def __len__(self) -> int:
        return len(self.kept)

    def start(self, index: int) -> int:
        """A random first frame for the clip of ``index`` (frames ``window-1 .. length-1`` are the
        unpadded windows' predictions). torch's generator is seeded per worker and epoch by
        Lightning's seed_everything(workers=True). The release's start never takes its last
        possible value, length - clip_frames."""
        length = int(self.lengths[self.kept[index]])
        return self.window - 1 + int(torch.randint(max(length - self.clip_frames, 1), ()))

    def clip(self, index: int, first: int | None = None) -> dict[str, torch.Tensor]:
        k = int(self.kept[index])
        first = self.start(index) if first is None else first
        frames = min(int(self.lengths[k]), self.clip_frames) - self.window + 1
        clip = slice(first, first + frames)
        sequence = self.split.sequence(int(self.sequences[k]))
        arrays = {key: sequence[key][clip] for key in TRAIN_FIELDS}
        arrays["pred6d"] = self.generated.sequence(k)["pred6d"][clip]
        return _tensors(arrays)

    before_draw = after_draw = None  # set by a ResumableLoader (mmar.data.resumable)
    ranks: Ranks | None = None  # under DDP: this rank keeps its share of each batch

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        if self.before_draw is not None:
            self.before_draw()
        starts = [self.start(i) for i in indices]  # the whole global batch's, as on one process
        if self.after_draw is not None:
            self.after_draw()
        share, weight = rank_share(len(indices), self.ranks) if self.ranks else (slice(None), None)
        pairs = list(zip(indices, starts, strict=True))[share]
        clips = [self.clip(i, first) for i, first in pairs]
        batch = {key: torch.stack([c[key] for c in clips]) for key in clips[0]}
        return batch if weight is None else {**batch, RANK_WEIGHT: torch.tensor(weight)}

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.clip(index)


class GeneratedSequenceDataset(SequenceDataset):
    """Whole sequences (``B = 1``), each with its cached online prediction as ``pred6d``."""

    def __init__(self, split: StoreSplit, sequences: np.ndarray, generated: StoreSplit | None):
        super().__init__(split, sequences)
        self.generated = generated

    def __getitem__(self, index: int) -> dict:
        item = super().__getitem__(index)
        item["pred6d"] = _tensors(self.generated.sequence(index))["pred6d"][None]
        return item


class RefinerDataModule(MotionDataModule):
    """:class:`MotionDataModule`'s split, with the refiner's clips and cached predictions.

    ``prepare_data`` (run once per machine by the Trainer, before ``fit``) generates whatever is
    not cached yet, on the Trainer's device.
    """

    def __init__(
        self,
        store: str | MotionStore,
        inputs: PredictedInputs,
        clip_frames: int = 500,
        batch_size: int = 1,
        **options,
    ) -> None:
        super().__init__(
            store, window=inputs.window, windows_per_sequence=1, batch_size=batch_size, **options
        )
        self.inputs, self.clip_frames = inputs, clip_frames

    def _val_selection(self) -> tuple[StoreSplit, np.ndarray]:
        base = super().val_dataset()
        return base.split, np.asarray(base.sequences)

    def _generated(
        self, split: StoreSplit, sequences: np.ndarray, device=None
    ) -> StoreSplit | None:
        if len(sequences) == 0:
            return None
        return self.inputs.get(self.store, split.path.name, sequences, device)

    def prepare_data(self) -> None:
        device = self.trainer.strategy.root_device if self.trainer is not None else None
        self._generated(self.store.split("train"), self.train_sequences, device)
        self._generated(*self._val_selection(), device)

    def train_dataset(self) -> ClipDataset:
        split = self.store.split("train")
        return ClipDataset(
            split, self.train_sequences, self._generated(split, self.train_sequences),
            self.clip_frames, self.window, equal_length=self.batch_size > 1,
        )  # fmt: skip

    def val_dataset(self) -> GeneratedSequenceDataset:
        split, sequences = self._val_selection()
        return GeneratedSequenceDataset(split, sequences, self._generated(split, sequences))
