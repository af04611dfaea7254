"""Motion Refinement Network (MRN, docs/model.md): a GRU that corrects a decoded motion sequence.

``theta [B, T, 22, 6]`` (the 6D rotations the tokenizer decoded, one frame per online window) is
flattened to ``[B, T, 132]`` and run through a ``layers``-deep GRU (dropout between layers) and a
Linear back to 132 values; the output is ``theta + delta``. The Linear starts at xavier gain 0.01
with a zero bias, so an untrained MRN passes its input through almost unchanged and training
begins from the decoded motion rather than from noise.

``hidden`` is the GRU's total width: 512 is 256 per direction for the released bidirectional
network (1.85 M parameters) and 512 for the unidirectional one. ``bidirectional=False`` is the
``causal_gru`` ablation: each output frame then depends only on the frames up to it, and
:meth:`MotionRefiner.step` runs it one frame at a time (live streaming) with the same result as
the full pass. :meth:`MotionRefiner.frame` refines one frame of a window (a bidirectional
stream's step) with the last layer run only as far as that frame's output reads.

Under CPU bf16 autocast a training step runs the GRU in bf16 (torch's CPU GRU is on none of
autocast's lists, so it would run in float32): its forward and backward over 64 clips of 500
frames 3.3-4.9 -> 1.5-2.2 s, the MRN's step 1.11x (docs/speed.md). Its layers then run one at a
time, with the inter-layer dropout drawn in float32 exactly as the GRU's own draws it, so bf16 and
float32 training drop the same units. Float32, inference and validation keep the float32 GRU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call

from mmar.layout import ROT6D
from mmar.models import reduced_precision

OUTPUT_GAIN = 0.01  # xavier gain of the output Linear: the correction starts small
GRU_TENSORS = ("weight_ih", "weight_hh", "bias_ih", "bias_hh")


@dataclass
class RefinerConfig:
    hidden: int = 512  # total over directions
    layers: int = 2
    bidirectional: bool = True
    dropout: float = 0.1  # between GRU layers (none after the last)
    num_joints: int = 22

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.layers < 1 or self.num_joints < 1:
            raise ValueError(
                f"RefinerConfig: hidden, layers and num_joints must be >= 1, got "
                f"{self.hidden}, {self.layers}, {self.num_joints}"
            )
        if self.bidirectional and self.hidden % 2:
            raise ValueError(
                f"RefinerConfig: a bidirectional GRU splits hidden={self.hidden} over two "
                "directions; it must be even"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"RefinerConfig: dropout must be in [0, 1), got {self.dropout}")

    @property
    def causal(self) -> bool:
        return not self.bidirectional

    @property
    def features(self) -> int:
        return self.num_joints * ROT6D

    @property
    def hidden_per_direction(self) -> int:
        return self.hidden // 2 if self.bidirectional else self.hidden


class MotionRefiner(nn.Module):
    """``refiner(theta [B, T, 22, 6]) -> theta + delta [B, T, 22, 6]``.

    Usable as the Evaluator's ``refiner`` callable as it is (``[1, T, 22, 6]`` in and out).
    """

    def __init__(self, config: RefinerConfig) -> None:
        super().__init__()
        self.config = config
        self.gru = nn.GRU(
            config.features,
            config.hidden_per_direction,
            num_layers=config.layers,
            batch_first=True,
            dropout=config.dropout if config.layers > 1 else 0.0,
            bidirectional=config.bidirectional,
        )
        self.head = nn.Linear(config.hidden, config.features)
        nn.init.xavier_uniform_(self.head.weight, gain=OUTPUT_GAIN)
        nn.init.zeros_(self.head.bias)

    def _check(self, theta: Tensor, frame_dims: int) -> None:
        expected = (self.config.num_joints, ROT6D)
        if theta.ndim != frame_dims + 2 or tuple(theta.shape[-2:]) != expected:
            shape = "[B, T, J, 6]" if frame_dims == 2 else "[B, J, 6]"
            raise ValueError(
                f"MotionRefiner: expected {shape} with J = {expected[0]}, got {tuple(theta.shape)}"
            )

    def forward(self, theta: Tensor) -> Tensor:
        self._check(theta, frame_dims=2)
        x = theta.flatten(2)
        bf16 = reduced_precision.training_dtype(x) == torch.bfloat16
        out = self._bf16_layers(x) if bf16 else self.gru(x)[0]
        return theta + self.head(out).unflatten(-1, theta.shape[-2:])

    def _bf16_layers(self, x: Tensor) -> Tensor:
        """``self.gru(x)[0]`` in bf16, a layer at a time. The dropout between layers is
        ``F.dropout`` of the float32 output, as ATen's GRU draws it: its mask fills a tensor of
        the output's strides (the GRU's output is not contiguous), so the same RNG state drops the
        same units in either precision."""
        gru = self.gru
        directions = ("", "_reverse") if gru.bidirectional else ("",)
        with torch.autocast("cpu", enabled=False):
            x = x.to(torch.bfloat16)
            for layer in range(gru.num_layers):
                if layer:
                    x = F.dropout(x.float(), gru.dropout, self.training).to(torch.bfloat16)
                view = self._view(f"layer{min(layer, 1)}", x.shape[-1], 1, gru.bidirectional)
                tensors = self._layers([layer], directions)
                bf16 = {name: t.to(torch.bfloat16) for name, t in tensors.items()}
                x, _ = functional_call(view, bf16, (x,))
        return x

    def frame(self, theta: Tensor, index: int) -> Tensor:
        """``forward(theta)[:, index]`` (``[B, 22, 6]``) with less work, for a live stream.

        The layers below the last run whole (each of their outputs reads every frame), but the
        last layer's forward direction runs only over frames ``0..index`` and its backward one over
        ``index..T-1``: at the released sizes and a 61-frame window refined at frame 50 that is 184
        of the 244 GRU steps.
        """
        self._check(theta, frame_dims=2)
        if not -theta.shape[1] <= index < theta.shape[1]:
            raise IndexError(f"MotionRefiner.frame: index {index} of {theta.shape[1]} frames")
        index %= theta.shape[1]
        if theta.device.type != "cpu":  # cuDNN wants the GRU's own flat weights: the whole pass
            return self(theta)[:, index]
        gru, last = self.gru, self.config.layers - 1
        x = theta.flatten(2)
        directions = ("", "_reverse") if gru.bidirectional else ("",)
        if last:
            below = self._view("below", gru.input_size, last, gru.bidirectional)
            x, _ = functional_call(below, self._layers(range(last), directions), (x,))
            x = F.dropout(x, gru.dropout, self.training)
        top = self._view("top", x.shape[-1], 1, False)
        out, _ = functional_call(top, self._layers([last], ("",)), (x[:, : index + 1],))
        out = out[:, -1]
        if gru.bidirectional:
            backward, _ = functional_call(
                top, self._layers([last], ("_reverse",)), (x[:, index:].flip(1),)
            )
            out = torch.cat([out, backward[:, -1]], dim=-1)
        return theta[:, index] + self.head(out).unflatten(-1, theta.shape[-2:])

    def _layers(self, layers, directions: tuple[str, ...]) -> dict[str, Tensor]:
        """The GRU's tensors of ``layers`` in ``directions`` (``""`` forward, ``"_reverse"``
        backward) named as a GRU of those alone names them (one direction: a forward GRU's)."""
        return {
            f"{name}_l{new}{d if len(directions) > 1 else ''}": getattr(
                self.gru, f"{name}_l{old}{d}"
            )
            for new, old in enumerate(layers)
            for d in directions
            for name in GRU_TENSORS
        }

    def _view(self, key: str, inputs: int, layers: int, bidirectional: bool) -> nn.GRU:
        """A weightless GRU of part of ``self.gru``'s layers, for ``functional_call`` (cached; not
        a submodule: it holds no state)."""
        views = self.__dict__.setdefault("_views", {})
        if key not in views:
            gru = self.gru
            views[key] = nn.GRU(
                inputs, gru.hidden_size, num_layers=layers, batch_first=True,
                dropout=gru.dropout if layers > 1 else 0.0, bidirectional=bidirectional,
                device="meta",
            )  # fmt: skip
        views[key].train(self.training)
        return views[key]

    def step(self, frame: Tensor, state: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One frame of the causal MRN: ``frame [B, 22, 6]`` and the GRU state (``None`` at the
        start) -> ``(refined frame [B, 22, 6], state [layers, B, hidden])``.

        Feeding frames 0..T-1 in order gives :meth:`forward` of the whole sequence (in eval mode;
        in training mode each call draws its own inter-layer dropout).
        """
        if not self.config.causal:
            raise RuntimeError(
                "MotionRefiner.step: a bidirectional MRN needs the whole sequence "
                "(its backward direction reads future frames); stream with bidirectional=False"
            )
        self._check(frame, frame_dims=1)
        out, state = self.gru(frame.flatten(1).unsqueeze(1), state)
        return frame + self.head(out[:, 0]).unflatten(-1, frame.shape[-2:]), state
