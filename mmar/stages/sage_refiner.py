"""SAGE stage 4: the optional refiner, a unidirectional 2-layer GRU (hidden 512), residual.

The MRN's training (:class:`~mmar.stages.refiner.BaseRefinerStage`: its losses, clips and
validation) on the frozen SAGE predictor's online output instead of MotionMAR's: every training and
validation sequence goes once through DDIM upper -> DDIM lower -> the full-body decoder, the noise
drawn from ``seed``, and is cached (:class:`SageInputs`). ``conf/model/sage.yaml`` sets
``bidirectional: false``, as SAGE's refiner runs online.
"""

from __future__ import annotations

from pathlib import Path

from mmar.models.sage import SagePredictor
from mmar.stages.refiner import BaseRefinerStage
from mmar.stages.refiner_data import GENERATE_BATCH_WINDOWS, PredictedInputs
from mmar.stages.sage import load_sage_predictor
from mmar.utils import plain


class SageInputs(PredictedInputs):
    """The SAGE predictor of three model files, sampling in ``steps`` DDIM steps from ``seed``."""

    def __init__(
        self,
        upper_path: str | Path,
        lower_path: str | Path,
        decoder_path: str | Path,
        steps: int,
        seed: int,
        window: int = 20,
        cache_dir: str | Path | None = None,
        batch_windows: int = GENERATE_BATCH_WINDOWS,
        noise: str = "fresh",
    ) -> None:
        files = {"decoder": decoder_path, "upper": upper_path, "lower": lower_path}
        super().__init__(files, window, cache_dir, batch_windows)
        self.steps, self.seed, self.noise = steps, seed, noise

    def settings(self) -> dict:
        return {"sample_steps": self.steps, "seed": self.seed, "noise": self.noise}

    def predictor(self) -> SagePredictor:
        files = self.model_files
        return load_sage_predictor(
            files["upper"], files["lower"], files["decoder"], self.steps, self.seed, self.noise
        )

    def sizes(self, predictor: SagePredictor) -> tuple[int, int]:
        return predictor.tracker_joints, predictor.window


class SageRefinerStage(BaseRefinerStage):
    def __init__(
        self,
        model: dict,
        loss: dict,
        optim: dict,
        data: dict,
        sage_upper_path: str,
        sage_lower_path: str,
        sage_decoder_path: str,
        sample_steps: int = 5,
        seed: int = 0,
        clip_frames: int = 500,
        cache_dir: str | None = None,
        noise: str = "fresh",
    ):
        model, loss, optim, data = map(plain, (model, loss, optim, data))
        super().__init__(model, loss, optim, data, clip_frames)
        paths = [str(p) for p in (sage_upper_path, sage_lower_path, sage_decoder_path)]
        self.save_hyperparameters({
            "model": model, "loss": loss, "optim": optim, "data": data,
            "sage_upper_path": paths[0], "sage_lower_path": paths[1], "sage_decoder_path": paths[2],
            "sample_steps": sample_steps, "seed": seed, "clip_frames": clip_frames, "noise": noise,
            "cache_dir": None if cache_dir is None else str(cache_dir),
        })  # fmt: skip
        self.inputs = SageInputs(
            *paths, sample_steps, seed, self.window, cache_dir, noise=noise
        )  # the test predictor's noise (pipeline: sage_refiner.noise), so it refines what it gets
