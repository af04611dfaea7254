"""The MotionMAR predictor: trackers of a window -> MAN's token pyramid -> the tokenizer's decoder.

``MotionMARPredictor(tokenizer, man, decoding)`` is an online-protocol predictor
(:mod:`mmar.eval.protocol`): ``predictor(trackers [N, 20, J, 18]) -> [N, 20, 22, 6]``. Each window is
generated scale by scale with MAN's KV cache, then ``f_hat`` and the window's trackers go through
the frozen decoder. The pipeline evaluates with it, and the refiner stage makes its training inputs
with it (docs/model.md: frozen MAN and decoder in eval mode, test decoding settings).
:meth:`MotionMARPredictor.recording` also hands out the code index MAN chose at every token
position (the multimodality evaluation, docs/multimodality.md), without changing a number.

:class:`Decoding` holds the test decoding settings (the config's ``eval.decoding``); the
release decodes S1 softly with ``tau = 2.75`` and no guidance.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from mmar.models.fast import FastPath
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.quantizer import DECODE_MODES
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig

# MAN fields that must equal the tokenizer's: MAN predicts the tokenizer's tokens.
SHARED_FIELDS = (
    "codebook_size",
    "code_dim",
    "scales",
    "tracker_joints",
    "tracker_dim",
    "continuous",
)


@dataclass
class Decoding:
    """How MAN's outputs become codes: ``mode`` argmax | sample | soft (see the quantiser).

    ``tau`` is the temperature of both soft decoding and sampling (the release's one knob:
    ``softmax(logits / tau)`` over the ``top_k`` largest logits); ``top_p`` (nucleus sampling, an
    extra of ours) applies to sampling only; ``guidance`` is the classifier-free scale
    ``uncond + g (cond - uncond)``, constant over scales as released (1: none, no second pass).
    """

    mode: str = "soft"
    tau: float = 2.75
    top_k: int = 0
    top_p: float = 1.0
    guidance: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in DECODE_MODES:
            raise ValueError(f"decoding.mode must be one of {DECODE_MODES}, got {self.mode!r}")
        if self.tau <= 0 or self.top_k < 0 or not 0 < self.top_p <= 1:
            raise ValueError(
                "decoding: need tau > 0, top_k >= 0 and 0 < top_p <= 1, got "
                f"tau={self.tau}, top_k={self.top_k}, top_p={self.top_p}"
            )

    @classmethod
    def of(cls, decoding: Mapping | Decoding | None) -> Decoding:
        """From a config section (the config system has checked its keys)."""
        if decoding is None or isinstance(decoding, Decoding):
            return decoding or cls()
        return cls(**decoding)

    def as_dict(self) -> dict:
        return asdict(self)


def shared_with(tokenizer: TokenizerConfig) -> dict:
    """The MAN config fields a tokenizer fixes (``MANConfig(**shared_with(tok), depth=...)``)."""
    return {name: getattr(tokenizer, name) for name in SHARED_FIELDS}


def check_compatible(tokenizer: TokenizerConfig, man: MANConfig) -> None:
    """MAN predicts the tokenizer's tokens: codebook, code size, scales and trackers must agree."""
    mismatched = [
        f"{name}={getattr(man, name)} but the tokenizer's is {getattr(tokenizer, name)}"
        for name in SHARED_FIELDS
        if getattr(man, name) != getattr(tokenizer, name)
    ]
    if mismatched:
        raise ValueError(f"the MAN config does not fit the tokenizer: {'; '.join(mismatched)}")


class MotionMARPredictor(nn.Module):
    """``trackers [N, 20, J, 18] -> [N, 20, 22, 6]`` through MAN and the tokenizer's decoder.

    The wrapped networks must be in eval mode when it runs (drop-path, condition dropout and the
    decoder's dropout have no place at inference), and ``train()`` keeps them there, so a refiner
    stage may hold the predictor as a submodule. Construction changes neither their mode nor
    ``requires_grad``: the generator stage wraps its live MAN to validate it.
    The pipeline builds one from frozen model files (:mod:`mmar.families.motionmar`). ``seed``
    fixes the draws of ``mode="sample"``: the random generator is created on the first call's device and
    advances from call to call, so a run is reproducible as a whole (:meth:`reseed` starts it
    again, from ``seed`` as it is then).
    """

    def __init__(
        self,
        tokenizer: MotionTokenizer,
        man: MotionAutoregressiveNetwork,
        decoding: Mapping | Decoding | None = None,
        seed: int | None = None,
        exact: bool = True,
        precision: str = "fp32",
    ) -> None:
        super().__init__()
        check_compatible(tokenizer.config, man.config)
        self.tokenizer, self.man = tokenizer, man
        self.decoding = Decoding.of(decoding)
        self.seed = seed
        self._rng: torch.Generator | None = None
        self._sink: list[Tensor] | None = None
        self.set_inference(exact, precision)

    def train(self, mode: bool = True) -> MotionMARPredictor:
        return super().train(False)

    def set_inference(self, exact: bool = True, precision: str = "fp32") -> MotionMARPredictor:
        """MAN's exact path (the default, what published numbers use) or its fast one in
        ``precision`` auto | fp32 | bf16 | int8 (:mod:`mmar.models.fast`, docs/speed.md)."""
        if exact and precision != "fp32":
            raise ValueError(f"precision={precision!r} is the fast path's: pass exact=False")
        self.exact, self.fast = exact, None if exact else FastPath(precision)
        return self

    def reseed(self) -> None:
        """Draw from ``seed`` again, as if no window had been predicted yet."""
        self._rng = None

    def with_decoding(self, decoding: Mapping | Decoding, seed: int | None = None):
        """The same networks and inference settings with another decoding (a sampling one)."""
        other = copy.copy(self)  # shares the networks; every other setting carries over as is
        other.decoding, other.seed = Decoding.of(decoding), seed
        other._rng, other._sink = None, None
        return other

    @property
    def token_scales(self) -> tuple[int, ...]:
        """The token positions per scale that :meth:`recording` reports; () when there is no
        discrete choice to report (continuous latents, or soft decoding's mixture of codes)."""
        quantizer = self.tokenizer.quantizer
        if quantizer.codebook is None or self.decoding.mode == "soft":
            return ()
        return tuple(quantizer.scales)

    @contextlib.contextmanager
    def recording(self) -> Iterator[list[Tensor]]:
        """Within the block, every call appends the chosen code indices of its windows,
        ``[N, sum(token_scales)]`` (coarse scale first), to the list it yields; nothing when
        :attr:`token_scales` is ()."""
        sink: list[Tensor] = []
        self._sink = sink
        try:
            yield sink
        finally:
            self._sink = None

    @contextlib.contextmanager
    def _recorded(self) -> Iterator[None]:
        """A forward hook on the codebook sees the very index tensors argmax or sampling looked
        up, so recording cannot change what is generated (soft decoding never looks one up)."""
        if self._sink is None or not self.token_scales:
            yield
            return
        looked_up: list[Tensor] = []
        hook = self.tokenizer.quantizer.codebook.register_forward_hook(
            lambda module, args, output: looked_up.append(args[0])
        )
        try:
            yield
        finally:
            hook.remove()
        self._sink.append(torch.cat(looked_up, dim=1))

    def _draws(self, device: torch.device) -> torch.Generator | None:
        if self.seed is None or self.decoding.mode != "sample":
            return None
        if self._rng is None or self._rng.device != device:
            self._rng = torch.Generator(device).manual_seed(self.seed)
        return self._rng

    @torch.no_grad()
    def generate(self, trackers: Tensor) -> Tensor:
        """``f_hat [N, 20, C]`` generated from ``trackers [N, 20, J, 18]`` (KV cache on)."""
        training = [name for name in ("tokenizer", "man") if getattr(self, name).training]
        if training:
            raise RuntimeError(
                f"MotionMARPredictor: the {' and '.join(training)} is in training mode; "
                "call .eval() first (dropout and drop-path would corrupt the prediction)"
            )
        d = self.decoding
        with self._recorded():
            return self.man.generate(
                trackers, self.tokenizer.quantizer, mode=d.mode, tau=d.tau,
                top_k=d.top_k, top_p=d.top_p, guidance=d.guidance,
                generator=self._draws(trackers.device),
                engine=None if self.fast is None else self.fast.engine(self.man),
            )  # fmt: skip

    @torch.no_grad()
    def forward(self, trackers: Tensor) -> Tensor:
        f_hat = self.generate(trackers)
        decoder = self.tokenizer if self.fast is None else self.fast.decoder(self.tokenizer)
        return decoder.decode(f_hat, trackers)
