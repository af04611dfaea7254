"""The trained stages: one thin LightningModule per stage, wiring a model, its losses and metrics.

Each stage exports its model as ``{"kind", "config", "state_dict"}`` (the stage's ``model.pt``) and
has a loader that rebuilds the frozen model from that file (see each module).
"""

from mmar.stages.generator import GeneratorStage, load_generator, load_predictor
from mmar.stages.refiner import RefinerStage, load_refiner
from mmar.stages.tokenizer import TokenizerStage, load_tokenizer

__all__ = [
    "GeneratorStage",
    "RefinerStage",
    "TokenizerStage",
    "load_generator",
    "load_predictor",
    "load_refiner",
    "load_tokenizer",
]
