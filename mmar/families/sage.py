"""SAGE (CVPR 2024) on the platform: part VQ-VAEs -> latent denoisers -> full-body decoder ->
an optional GRU refiner (conf/model/sage.yaml)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from omegaconf import DictConfig
from torch import nn

from mmar.eval.sampling import Sampler
from mmar.eval.settings import EvalSettings
from mmar.families import Family, StageSpec
from mmar.models.sage.decoder import NOISE, SagePredictor
from mmar.stages.sage.decoder import SageDecoderSection
from mmar.stages.sage.diffusion import SageDiffusionSection
from mmar.stages.sage.refiner import SageRefinerSection
from mmar.stages.sage.vqvae import SageVQVAESection


@dataclass
class SageEval(EvalSettings):
    sample_steps: int = 5  # DDIM, eta 0 (validation, the decoder's and the refiner's inputs, test)
    # How the online predictor draws each window's initial noise, for the refiner's inputs and the
    # test. fresh: each window from its own noise, a literal per-window sampler (consecutive output
    # frames are independent samples); shared: every window from the same noise, a deterministic
    # map from trackers to pose. The paper does not say; at quickstart sizes shared cut Jitter
    # 5485 -> 40 m/s^3 (GT 33) and MPJVE 55.6 -> 17.4 at equal MPJPE.
    noise: str = "fresh"

    def __post_init__(self) -> None:
        if self.noise not in NOISE:
            raise ValueError(f"eval.noise must be one of {list(NOISE)}, got {self.noise!r}")


def samplers(model: SagePredictor, cfg: DictConfig) -> list[Sampler]:
    """Fresh diffusion noise per sample: each draw is seeded on its own, with the test noise
    mode (fresh: every window from its own noise; shared: every window of a draw from one)."""
    drawn = SagePredictor(model.upper, model.lower, model.decoder, model.steps, None, model.noise)
    return [Sampler({"noise": model.noise, "sample_steps": model.steps}, drawn)]


def predictor(networks: Mapping[str, nn.Module], cfg: DictConfig):
    e = cfg.eval
    model = SagePredictor(
        networks["sage_upper"], networks["sage_lower"], networks["sage_decoder"], e.sample_steps,
        cfg.seed, e.noise,
    )  # fmt: skip
    return model, networks.get("sage_refiner")


SAGE = Family(
    name="sage",
    stages={
        "sage_vqvae": StageSpec(SageVQVAESection),
        # both denoisers from one section, sage_diffusion, as published
        "sage_upper": StageSpec(
            SageDiffusionSection, ("sage_vqvae",), config="sage_diffusion", fixed={"part": "upper"}
        ),
        "sage_lower": StageSpec(
            SageDiffusionSection,
            ("sage_vqvae", "sage_upper"),
            config="sage_diffusion",
            fixed={"part": "lower"},
        ),
        "sage_decoder": StageSpec(SageDecoderSection, ("sage_vqvae", "sage_upper", "sage_lower")),
        "sage_refiner": StageSpec(
            SageRefinerSection, ("sage_upper", "sage_lower", "sage_decoder"), feeds_itself=True
        ),
    },
    eval=SageEval,
    predictor=predictor,
    predictor_stages=("sage_upper", "sage_lower", "sage_decoder"),
    # the published preset has 136.47 M parameters over all five (the paper lists 137.35 M)
    counted=("sage_vqvae", "sage_upper", "sage_lower", "sage_decoder", "sage_refiner"),
    samplers=samplers,
)
