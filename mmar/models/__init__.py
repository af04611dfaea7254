"""The MotionMAR models as plain ``nn.Module``s: TMT tokenizer, SAC + MAN generator, MRN refiner."""

from mmar.models.control import SACConfig, ScaleAwareControl
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.quantizer import MultiScaleQuantizer, QuantizerConfig, QuantizerOutput
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig, TokenizerOutput

__all__ = [
    "MANConfig",
    "MotionAutoregressiveNetwork",
    "MotionTokenizer",
    "MultiScaleQuantizer",
    "QuantizerConfig",
    "QuantizerOutput",
    "SACConfig",
    "ScaleAwareControl",
    "TokenizerConfig",
    "TokenizerOutput",
]
