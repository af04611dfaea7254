"""MotionMAR: TMT tokenizer -> MAN with SAC -> MRN (docs/model.md)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from omegaconf import DictConfig
from torch import nn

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


def predictor(networks: Mapping[str, nn.Module], cfg: DictConfig):
    decoding = Decoding(**cfg.eval.decoding)
    model = MotionMARPredictor(networks["tokenizer"], networks["generator"], decoding, cfg.seed)
    return model, networks.get("refiner")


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
)
