"""The refiner stage's inputs: a frozen predictor's online prediction of whole store sequences,
generated once and cached.

:class:`PredictedInputs` runs a frozen predictor (MotionMAR's tokenizer + MAN with the test decoding
settings, or SAGE's denoisers + decoder) over whole store sequences with the online protocol and
caches each set of sequences as a small store split (``pred6d.npy`` [frames, 22, 6] float32,
``offsets.npy``, ``names.json``) in ``<cache_dir>/<split>-<hash>/``. The hash covers everything the
prediction depends on (the networks' weights, the predictor's settings, the window, the store and
the sequences), so a cache is reused exactly when it is still right; ``complete.json`` is written
last and marks it finished.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable, Mapping
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mmar.data.store import MotionStore, StoreSplit, write_split
from mmar.eval.protocol import BATCH_WINDOWS, online_predict
from mmar.paths import cache_dir as default_cache_dir
from mmar.utils import stable_hash, write_json

log = logging.getLogger(__name__)

CACHE_VERSION = 2  # bump on any change of what a cached prediction holds
COMPLETE = "complete.json"


def weights_digest(network: nn.Module) -> str:
    """A digest of a network's weights (its state dict's names, shapes, dtypes and bytes)."""
    digest = hashlib.sha256()
    for name, tensor in network.state_dict().items():
        digest.update(f"{name}:{tuple(tensor.shape)}:{tensor.dtype}".encode())
        digest.update(tensor.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


class PredictedInputs:
    """The online prediction of store sequences by a frozen predictor, generated once per set.

    ``make_predictor()`` builds the predictor afresh for each generation (a sampling predictor
    starts from its seed every time); ``networks`` are the frozen networks it runs (their weights
    key the cache) and ``settings`` what else the prediction depends on (decoding, sampling).
    """

    def __init__(
        self,
        make_predictor: Callable[[], nn.Module],
        networks: Mapping[str, nn.Module],
        settings: Mapping,
        window: int = 20,
        cache_dir: str | Path | None = None,
        batch_windows: int = BATCH_WINDOWS,
    ) -> None:
        self.make_predictor = make_predictor
        self.networks, self.settings = dict(networks), dict(settings)
        self.window, self.batch_windows = window, batch_windows
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir() / "refiner-inputs"

    @cached_property
    def _weights(self) -> dict[str, str]:
        return {name: weights_digest(network) for name, network in self.networks.items()}

    def folder(self, store: MotionStore, split: str, sequences: np.ndarray) -> Path:
        """Where the prediction of ``store``'s ``split`` sequences ``sequences`` is cached."""
        stored = store.split(split)
        key = {
            "version": CACHE_VERSION, "networks": self._weights, "settings": self.settings,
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
        predictor = self.make_predictor().to(device)

        def parts():
            for i in sequences:
                trackers = torch.from_numpy(np.array(split.sequence(i)["trackers"])).to(device)
                with torch.inference_mode():
                    pred = online_predict(predictor, trackers, self.window, self.batch_windows)
                yield split.names[i], {"pred6d": pred.float().cpu().numpy()}

        write_split(folder, parts(), total=int(split.lengths[sequences].sum()))
        write_json(folder / COMPLETE, {"sequences": len(sequences), "source": str(split.path)})
        log.info("refiner inputs in %s (%.1f s)", folder, time.perf_counter() - started)
