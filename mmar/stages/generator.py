"""Stage 2: training MAN (with SAC) to predict the frozen tokenizer's token pyramid (docs/model.md).

Each training window is tokenised on the fly by the frozen tokenizer; MAN sees the trackers and,
by teacher forcing, the cumulative ``f_hat`` of the coarser scales, and predicts every scale's
tokens, in float32 outside any autocast as the release extracts them. The release leaves its
tokenizer in train mode for this but builds it with dropout 0 (``--vqvae_dropout 0.0`` in its VAR
files' args), which is the eval mode used here: the tokens are the ones the tokenizer decodes.

Loss: cross-entropy per position, no label smoothing, weighted by ``loss.scale_weighting``:
``"positions"`` (the release) averages over all ``L`` positions, so scales weigh 5:10:20;
``"scales"`` averages the per-scale means. The continuous ablation (``continuous_ae``) regresses the
latents with a squared error per position, the same weighting applied: the tokenizer's latents are
what its own VQ loss measures with a squared error, and MSE is the Gaussian counterpart of the CE.

Optimisation (the release): AdamW, betas (0.9, 0.95), weight decay 0.05 except on
``man.no_weight_decay()``; learning rate stepped per optimizer step by :class:`~mmar.stages.config.WarmupHoldDecayLR`
(VAR's ``lin0``). Gradient clipping (2.0) is the Trainer's ``gradient_clip_val``, set by the
pipeline. Validation: teacher-forced CE/accuracy on the non-overlapping windows of every sequence,
and the generated motion of the validation sequences (``fit.val_sequences`` of them) through the online protocol,
scored with every published metric (``val/mpjpe``, ...).

The trained tokenizer is handed over as a frozen module (:meth:`~mmar.stages.base.Stage.freeze`):
it follows the stage's device but is no part of the checkpoint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from mmar.data.datamodule import START, MotionDataModule
from mmar.models.fast import FastPath
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.motionmar import Decoding, MotionMARPredictor, check_compatible
from mmar.models.tokenizer import MotionTokenizer
from mmar.stages.base import DatasetInfo, Stage, sequence_windows
from mmar.stages.config import AdamW, Fit, WarmupHoldDecay
from mmar.stages.target_tokens import TargetTokens

WEIGHTINGS = ("positions", "scales")


@dataclass
class GeneratorLoss:
    # CE averaged over all positions (scales weigh 5:10:20), as released; "scales": scale means
    scale_weighting: str = "positions"

    def __post_init__(self) -> None:
        if self.scale_weighting not in WEIGHTINGS:
            raise ValueError(
                f"GeneratorStage: loss.scale_weighting must be one of {WEIGHTINGS}, "
                f"got {self.scale_weighting!r}"
            )


@dataclass
class GeneratorSection:
    """``generator:`` (the release's S1 setting)."""

    _target_: str = "mmar.stages.generator.GeneratorStage"
    model: MANConfig = field(default_factory=MANConfig)
    loss: GeneratorLoss = field(default_factory=GeneratorLoss)
    optim: AdamW = field(  # lr 1e-4 x batch 512 / 256
        default_factory=lambda: AdamW(lr=2.0e-4, weight_decay=0.05, betas=(0.9, 0.95))
    )
    schedule: WarmupHoldDecay = field(default_factory=WarmupHoldDecay)
    decoding: Any = field(default_factory=lambda: asdict(Decoding()))  # conf: ${eval.decoding}
    fit: Fit = field(  # an S1 epoch is ~9400 steps
        default_factory=lambda: Fit(
            epochs=500,
            windows_per_sequence=1000,
            grad_clip=2.0,
            val_sequences=4,
            val_every=10,
            checkpoint_every_steps=2000,
        )
    )


def scale_means(per_position: Tensor, scales: tuple[int, ...]) -> list[Tensor]:
    """The mean of ``per_position [B, L]`` over each scale's positions."""
    return [chunk.mean() for chunk in per_position.split(scales, dim=1)]


def per_scale(name: str, per_position: Tensor, scales: tuple[int, ...]) -> dict[str, Tensor]:
    """``{"<name>/<t_k>": mean over scale k}``: the logged per-scale terms."""
    means = scale_means(per_position, scales)
    return {f"{name}/{t}": mean for t, mean in zip(scales, means, strict=True)}


def weigh_scales(per_position: Tensor, scales: tuple[int, ...], weighting: str) -> Tensor:
    """``"positions"``: the mean over all ``L`` positions; ``"scales"``: the mean of scale means."""
    if weighting == "positions":
        return per_position.mean()
    if weighting == "scales":
        return torch.stack(scale_means(per_position, scales)).mean()
    raise ValueError(f"scale_weighting must be one of {WEIGHTINGS}, got {weighting!r}")


class GeneratorStage(Stage):
    Config = GeneratorSection
    product = "man"
    not_compilable = None  # fit.compile: teacher forcing through MAN's forward

    def __init__(
        self, config: dict | None, dataset: DatasetInfo | dict, tokenizer: MotionTokenizer
    ):
        super().__init__(config, dataset)
        self.loss_config = GeneratorLoss(**self.config["loss"])
        tok = tokenizer.config
        if (tok.tracker_joints, tok.window) != (len(self.tracked_joints), self.window):
            raise ValueError(
                f"GeneratorStage: the tokenizer takes {tok.tracker_joints} trackers and "
                f"{tok.window}-frame windows; the data has tracked joints "
                f"{list(self.tracked_joints)} and window {self.window}"
            )
        man = MANConfig(**self.config["model"])
        check_compatible(tok, man)
        self.freeze(tokenizer=tokenizer)
        self._targets = FastPath()  # the tokenizer's float32 encoder, rebuilt if its weights change
        self._tokens = TargetTokens()  # filled when training starts
        self.man = MotionAutoregressiveNetwork(man)
        # A plain attribute, not a submodule: the predictor wraps the live MAN and tokenizer.
        self.validate_with(
            MotionMARPredictor(tokenizer, self.man, Decoding(**self.config["decoding"]))
        )

    # --- teacher forcing ---------------------------------------------------------------------

    def loss_terms(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The weighted loss of a batch of windows and its per-scale terms."""
        scales = self.man.config.scales
        # The targets in float32 outside any autocast (as released), in eval mode (see train()).
        with torch.no_grad(), torch.autocast(self.device.type, enabled=False):
            indices = self._tokens.lookup(batch.get(START), scales)
            if indices is None:  # no table (continuous latents, or batches without starts)
                indices = self._target_encoder().encode(batch["targets"].float())
            inputs = self.man.teacher_inputs(self.tokenizer.quantizer, indices)
        outputs = self.man(batch["trackers"], inputs).float()
        target = torch.cat(indices, dim=1)
        if self.man.config.continuous:
            per_position = (outputs - target.float()).square().mean(dim=-1)
            terms = per_scale("mse", per_position, scales)
        else:
            per_position = F.cross_entropy(outputs.transpose(1, 2), target, reduction="none")
            correct = (outputs.argmax(dim=-1) == target).float()
            terms = {**per_scale("ce", per_position, scales), **per_scale("acc", correct, scales)}
            terms["acc"] = correct.mean()
        loss = weigh_scales(per_position, scales, self.loss_config.scale_weighting)
        return loss, terms

    def on_fit_start(self) -> None:
        """The training windows' target tokens, encoded once (:mod:`mmar.stages.target_tokens`)."""
        self._tokens.clear()
        datamodule = getattr(self.trainer, "datamodule", None)
        if self.tokenizer.quantizer.codebook is None or not isinstance(
            datamodule, MotionDataModule
        ):
            return
        windows = datamodule.train_dataset()
        self.fill_tokens(windows.split.fields["targets"], windows.starts())

    def on_fit_end(self) -> None:
        self._tokens.clear()  # a later batch of other windows must not find these tokens

    def fill_tokens(self, targets, starts) -> None:
        """Encode the target windows at ``starts`` of a split's ``targets`` rows for ``lookup``."""
        with torch.autocast(self.device.type, enabled=False):
            encoder = self._target_encoder()
            codes = self.tokenizer.quantizer.codebook.num_embeddings
            self._tokens.fill(encoder.encode, targets, starts, self.window, codes)

    def _target_encoder(self) -> MotionTokenizer:
        """The frozen tokenizer with its encoder on the fast path's float32 linears where the
        targets are tokens.

        Encoding the targets was 265 of a bf16 step's 1700 ms at batch 64 (124 ms this way). The
        step reads only the token indices (teacher forcing rebuilds its inputs from them), and a
        kernel's rounding moves a latent by ~1e-7, far less than the gap between two codes'
        distances: the indices, and so training, stay the same (tests/stages). Continuous latents
        (``continuous_ae``) are the targets themselves, so they keep the exact encoder."""
        if self.tokenizer.quantizer.codebook is None:  # continuous latents: the exact encoder
            return self.tokenizer
        return self._targets.encoder(self.tokenizer)

    def _log_terms(self, split: str, loss: Tensor, terms: dict[str, Tensor], size: int) -> None:
        sync = split != "train"  # under DDP: validation's are the mean of the ranks'
        self.log(f"{split}/loss", loss, batch_size=size, prog_bar=True, sync_dist=sync)
        self.log_dict(
            {f"{split}/{k}": v for k, v in terms.items()}, batch_size=size, sync_dist=sync
        )

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        loss, terms = self.loss_terms(batch)
        self._log_terms("train", loss, terms, len(batch["targets"]))
        return loss

    def parameter_groups(self) -> list[dict]:
        """Weight decay on all but ``man.no_weight_decay()`` (the release's groups)."""
        exempt = self.man.no_weight_decay()
        params = dict(self.man.named_parameters())
        decay = self.config["optim"]["weight_decay"]
        return [
            {"params": [p for n, p in params.items() if n not in exempt], "weight_decay": decay},
            {"params": [p for n, p in params.items() if n in exempt], "weight_decay": 0.0},
        ]

    # --- validation: whole sequences (the loader holds fit.val_sequences of them) ---------------

    @property
    def predictor(self) -> MotionMARPredictor:
        """The live MAN and the tokenizer as an online-protocol predictor (run it in eval mode)."""
        return self.evaluator.predictor

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        windows = sequence_windows(batch, self.window, ("targets", "trackers"))
        count = len(windows["targets"])
        if count:
            self._log_terms("val", *self.loss_terms(windows), count)
        self.evaluator.update(self.val_metrics, batch)  # generated motion, the online protocol
