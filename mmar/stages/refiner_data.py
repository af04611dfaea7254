"""The refiner stage's data: the frozen predictor's output, generated once and cached.

:class:`PredictedInputs` runs a frozen predictor — :class:`GeneratedInputs`: MotionMAR's (tokenizer +
MAN, the test decoding settings); :class:`~mmar.stages.sage_refiner.SageInputs`: SAGE's — over
whole store sequences with the online protocol and caches each set of sequences as a small store
split (``pred6d.npy`` [frames, 22, 6] float32, ``offsets.npy``, ``names.json``) in
``<cache_dir>/<split>-<hash>/``. The hash covers everything the prediction depends on (the model
files' contents, the decoding settings, the window, the store and the sequences), so a cache is
reused exactly when it is still right; ``complete.json`` is written last and marks it finished.

:class:`RefinerDataModule` (a :class:`~mmar.data.datamodule.MotionDataModule`, same validation
split) trains on :class:`ClipDataset`: every epoch one random clip of ``clip_frames`` input frames
per training sequence (the whole sequence if shorter), i.e. the cached predictions of its
``clip_frames - window + 1`` unpadded windows with the matching ground truth. Validation batches
are whole sequences with their cached online prediction (front-padded windows) as ``pred6d``.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from mmar.data.datamodule import MotionDataModule, SequenceDataset
from mmar.data.store import MotionStore, StoreError, StoreSplit, write_split
from mmar.eval.protocol import online_predict
from mmar.paths import cache_dir as default_cache_dir
from mmar.predictor import Decoding, MotionMARPredictor
from mmar.stages.generator import load_predictor
from mmar.utils import file_digest, stable_hash, write_json

log = logging.getLogger(__name__)

CACHE_VERSION = 1  # bump on any change of what a cached prediction holds
COMPLETE = "complete.json"
GENERATE_BATCH_WINDOWS = 1024
TRAIN_FIELDS = ("targets", "trackers", "positions")  # what the losses read
MIN_FRAMES = 4  # refined frames a clip needs for every loss term (jitter: a third difference)


class PredictedInputs(ABC):
    """The online prediction of store sequences by a frozen predictor, generated once per set.

    A subclass names the predictor: its ``model_files`` (their contents key the cache), its
    :meth:`settings` (they key it too), how to load it (:meth:`predictor`) and the
    :meth:`sizes` it takes.
    """

    def __init__(
        self,
        model_files: Mapping[str, str | Path],
        window: int = 20,
        cache_dir: str | Path | None = None,
        batch_windows: int = GENERATE_BATCH_WINDOWS,
    ) -> None:
        self.model_files = {name: Path(path) for name, path in model_files.items()}
        self.window, self.batch_windows = window, batch_windows
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir() / "refiner-inputs"

    @abstractmethod
    def settings(self) -> dict:
        """What the prediction depends on beyond the model files (decoding, sampling)."""

    @abstractmethod
    def predictor(self) -> nn.Module:
        """The frozen predictor: ``trackers [N, W, J, D] -> [N, W, 22, 6]``."""

    @abstractmethod
    def sizes(self, predictor: nn.Module) -> tuple[int, int]:
        """The number of trackers and the window the predictor takes."""

    @cached_property
    def _models(self) -> dict[str, str]:
        return {name: file_digest(path) for name, path in self.model_files.items()}

    def folder(self, store: MotionStore, split: str, sequences: np.ndarray) -> Path:
        """Where the prediction of ``store``'s ``split`` sequences ``sequences`` is cached."""
        stored = store.split(split)
        key = {
            "version": CACHE_VERSION, "models": self._models, "decoding": self.settings(),
            "window": self.window, "store": stable_hash(store.manifest), "split": split,
            "names": [stored.names[i] for i in sequences],
            "frames": stored.lengths[sequences].tolist(),
        }  # fmt: skip
        return self.cache_dir / f"{split}-{stable_hash(key)}"

    def get(
        self,
        store: MotionStore,
        split: str,
        sequences: np.ndarray,
        device: str | torch.device | None = None,
    ) -> StoreSplit:
        """The cached prediction (sequence ``k`` of it is ``sequences[k]``), made on ``device``
        (default CPU) first if it is not there yet."""
        folder = self.folder(store, split, sequences)
        if not (folder / COMPLETE).is_file():
            self._generate(store.split(split), sequences, folder, torch.device(device or "cpu"))
        return StoreSplit(folder)

    def _generate(
        self, split: StoreSplit, sequences: np.ndarray, folder: Path, device: torch.device
    ) -> None:
        started = time.perf_counter()
        log.info("generating refiner inputs of %d sequences on %s", len(sequences), device)
        predictor = self.predictor().to(device)
        (trackers, window), tracked = self.sizes(predictor), split.fields["trackers"].shape[1]
        if (trackers, window) != (tracked, self.window):
            name, path = next(iter(self.model_files.items()))
            raise ValueError(
                f"the {name} {path} takes {trackers} trackers and {window}-frame windows; "
                f"{split.path} has {tracked} trackers and the refiner stage window {self.window}"
            )

        def parts():
            for i in sequences:
                trackers = torch.from_numpy(np.array(split.sequence(i)["trackers"])).to(device)
                with torch.inference_mode():
                    pred = online_predict(predictor, trackers, self.window, self.batch_windows)
                yield split.names[i], {"pred6d": pred.float().cpu().numpy()}

        write_split(folder, parts(), total=int(split.lengths[sequences].sum()))
        write_json(folder / COMPLETE, {"sequences": len(sequences), "source": str(split.path)})
        log.info("refiner inputs in %s (%.1f s)", folder, time.perf_counter() - started)


class GeneratedInputs(PredictedInputs):
    """The MotionMAR predictor's inputs: the tokenizer and MAN of two model files, decoded with
    the test decoding settings."""

    def __init__(
        self,
        tokenizer_path: str | Path,
        generator_path: str | Path,
        decoding: Decoding,
        window: int = 20,
        cache_dir: str | Path | None = None,
        batch_windows: int = GENERATE_BATCH_WINDOWS,
    ) -> None:
        files = {"tokenizer": tokenizer_path, "man": generator_path}
        super().__init__(files, window, cache_dir, batch_windows)
        self.tokenizer_path, self.generator_path = Path(tokenizer_path), Path(generator_path)
        self.decoding = decoding

    def settings(self) -> dict:
        return self.decoding.as_dict()

    def predictor(self) -> MotionMARPredictor:
        return load_predictor(self.tokenizer_path, self.generator_path, self.decoding)

    def sizes(self, predictor: MotionMARPredictor) -> tuple[int, int]:
        config = predictor.tokenizer.config
        return config.tracker_joints, config.window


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

    def clip(self, index: int) -> dict[str, torch.Tensor]:
        k = int(self.kept[index])
        length = int(self.lengths[k])
        frames = min(length, self.clip_frames) - self.window + 1
        # frames window-1 .. length-1 are the unpadded windows' predictions; torch's generator
        # is seeded per worker and epoch by Lightning's seed_everything(workers=True). The
        # release's start never takes its last possible value, length - clip_frames.
        starts = max(length - self.clip_frames, 1)
        first = self.window - 1 + int(torch.randint(starts, ()))
        clip = slice(first, first + frames)
        sequence = self.split.sequence(int(self.sequences[k]))
        arrays = {key: sequence[key][clip] for key in TRAIN_FIELDS}
        arrays["pred6d"] = self.generated.sequence(k)["pred6d"][clip]
        return _tensors(arrays)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        clips = [self.clip(i) for i in indices]
        return {key: torch.stack([c[key] for c in clips]) for key in clips[0]}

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
