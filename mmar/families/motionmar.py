"""MotionMAR: TMT tokenizer -> MAN with SAC -> MRN (docs/model.md)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from omegaconf import DictConfig
from torch import nn

from mmar.eval.sampling import Sampler
from mmar.eval.settings import EvalSettings
from mmar.families import Family, StageSpec
from mmar.models.motionmar import Decoding, MotionMARPredictor
from mmar.stages.generator import GeneratorSection
from mmar.stages.refiner import RefinerSection
from mmar.stages.tokenizer import TokenizerSection


@dataclass
class MotionMAREval(EvalSettings):
    # the test decoding; S1 release: soft, tau 2.75 (S2/S3: 1.0). The generator's validation and
    # the refiner's inputs use it too.
    decoding: Decoding = field(default_factory=Decoding)
    # MAN's inference path: exact (the default: every published number) | fp32 (the fast path,
    # equal to 1e-5) | bf16 | int8 | auto (the faster of fp32 and bf16 here; docs/speed.md)
    inference: str = "exact"


def predictor(networks: Mapping[str, nn.Module], cfg: DictConfig):
    decoding = Decoding(**cfg.eval.decoding)
    inference = cfg.eval.get("inference", "exact")
    exact = inference == "exact"
    model = MotionMARPredictor(
        networks["tokenizer"], networks["generator"], decoding, cfg.seed, exact=exact,
        precision="fp32" if exact else inference,
    )  # fmt: skip
    return model, networks.get("refiner")


def samplers(model: MotionMARPredictor, cfg: DictConfig) -> list[Sampler]:
    """One sampler per temperature; one alone for continuous latents, which MAN regresses
    (no distribution to sample: every draw is the same, whatever the decoding)."""
    s = cfg.eval.sampling
    if model.tokenizer.quantizer.codebook is None:
        return [Sampler({"mode": "continuous"}, model.with_decoding(model.decoding))]
    if not s.taus:
        raise ValueError("eval.sampling.taus is empty: give at least one temperature")
    out = []
    for tau in s.taus:
        decoding = Decoding("sample", float(tau), s.top_k, s.top_p, model.decoding.guidance)
        out.append(Sampler(decoding.as_dict(), model.with_decoding(decoding)))
    return out


MOTIONMAR = Family(
    name="motionmar",
    stages={
        "tokenizer": StageSpec(TokenizerSection),
        "generator": StageSpec(GeneratorSection, upstream=("tokenizer",)),
        "refiner": StageSpec(RefinerSection, ("tokenizer", "generator"), feeds_itself=True),
    },
    eval=MotionMAREval,
    predictor=predictor,
    predictor_stages=("tokenizer", "generator"),
    counted=("generator", "refiner"),  # the paper's 42.36 M: MAN with SAC + MRN, not the tokenizer
    samplers=samplers,
)
