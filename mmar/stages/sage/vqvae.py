"""SAGE stage 1: both part tokenizers on random 20-frame windows, then their latent statistics.

Loss of a part = ``rec`` x SmoothL1 of its 6D rotations + ``velocity`` x SmoothL1 of their frame
differences + ``local_joints`` x SmoothL1 of its joints' root-relative FK positions + ``hands``
(upper body) x the head-aligned wrists against the wrist trackers + ``vq`` x its quantiser's loss
(the VQ-VAE's codebook + commitment terms; the TMT's multi-scale one). A part holds the root and
every joint up its chains, so FK of the ground truth with the part's joints reconstructed places
the part's joints by its own rotations alone. SAGE does not publish its weights; the defaults are
the TMT stage's release weights. The parts' losses are summed: their parameters are disjoint, so
one optimiser trains each as it would alone. Logged per part: ``train/{upper,lower}/<term>`` and
the quantiser's code usage and perplexity.

When training ends, the per-channel mean and standard deviation of each part's raw latent (``z_q``,
the TMT's ``f_hat``) over up to ``stats_batches`` training batches become the tokenizers'
standardisation: the latent every later stage works with (:mod:`mmar.models.sage.vqvae`).

Validation: both parts reconstruct the consecutive windows of each validation sequence, assembled
into one body (the upper part's root) and scored with every published metric (the offline protocol,
as the TMT stage), beside the parts' loss terms ``val/{upper,lower}/<term>``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor

from mmar import losses
from mmar.body import GROUPS
from mmar.body.rotations import sixd_to_rotmat
from mmar.layout import HEAD
from mmar.models.sage.vqvae import SageTokenizerConfig, SageTokenizers
from mmar.stages.base import DatasetInfo, Stage, sequence_windows
from mmar.stages.config import AdamW, Fit, LossWeights, MultiStep


@dataclass
class PartLoss(LossWeights):
    """Per part, summed over both parts (the TMT stage's release weights; SAGE publishes none)."""

    rec: float = 1.0
    velocity: float = 10.0
    local_joints: float = 5.0
    hands: float = 5.0  # the upper body's wrists
    vq: float = 1.0


@dataclass
class SageVQVAESection:
    _target_: str = "mmar.stages.sage.vqvae.SageVQVAEStage"
    model: SageTokenizerConfig = field(
        default_factory=lambda: SageTokenizerConfig(restart_after=100)
    )
    loss: PartLoss = field(default_factory=PartLoss)
    optim: AdamW = field(default_factory=lambda: AdamW(lr=2.0e-4, betas=(0.9, 0.99)))
    schedule: MultiStep = field(default_factory=lambda: MultiStep(milestones=[60, 80]))
    stats_batches: int = 100  # training batches the latent statistics are measured on
    fit: Fit = field(default_factory=lambda: Fit(epochs=100, val_every=10))


class PartsReconstruction:
    """Both tokenizers as a protocol predictor: the parts of each target window, reconstructed."""

    uses_targets = True

    def __init__(self, model: SageTokenizers):
        self.model = model

    def __call__(self, trackers: Tensor, targets: Tensor) -> Tensor:
        return self.model.reconstruct(targets, trackers)


class SageVQVAEStage(Stage):
    Config = SageVQVAESection

    def __init__(self, config: dict | None, dataset: DatasetInfo | dict):
        super().__init__(config, dataset)
        self.loss_weights = asdict(PartLoss(**self.config["loss"]))
        self.stats_batches = int(self.config["stats_batches"])
        if self.stats_batches < 1:
            raise ValueError(
                f"SageVQVAEStage: stats_batches must be >= 1, got {self.stats_batches}"
            )
        model = SageTokenizerConfig(**self.config["model"])
        self.check_sizes(model)
        self.model = SageTokenizers(model)
        if self.loss_weights["hands"]:  # a layout without the head or a wrist fails here
            losses.tracker_rows(self.tracked_joints, (HEAD, *GROUPS["hands"]))
        self.validate_with(PartsReconstruction(self.model), protocol="offline")

    # --- training ----------------------------------------------------------------------------

    def loss_terms(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The unweighted terms ``<part>/<term>`` with a non-zero weight, and the quantisers'
        statistics ``<part>/<statistic>``."""
        w, terms, stats = self.loss_weights, {}, {}
        targets, trackers = batch["targets"], batch["trackers"]
        for name, tokenizer in self.model.parts().items():
            out = tokenizer(targets, trackers)
            target = tokenizer.part(targets)
            if w["rec"]:
                terms[f"{name}/rec"] = losses.smooth_l1(out.recon, target)
            if w["velocity"]:
                terms[f"{name}/velocity"] = losses.velocity(out.recon, target)
            hands = w["hands"] and name == "upper"  # the lower body has no wrists
            if w["local_joints"] or hands:
                joints = list(tokenizer.joints)
                index = torch.tensor(joints, device=targets.device)
                # The part holds the root and every joint up its chains, so its joints' positions
                # depend on its own rotations only: the other part may stay the ground truth.
                body = targets.index_copy(2, index, out.recon.to(targets.dtype))
                with torch.autocast(targets.device.type, enabled=False):  # FK in float32
                    rotmats = sixd_to_rotmat(body.float())
                    positions = losses.fk_positions(rotmats, self.skeleton)
                if w["local_joints"]:
                    terms[f"{name}/local_joints"] = losses.local_joints(
                        positions[..., joints, :], batch["positions"][..., joints, :]
                    )
                if hands:
                    terms[f"{name}/hands"] = losses.hand_alignment(
                        rotmats, trackers, self.skeleton, self.tracked_joints, positions
                    )
            if w["vq"]:
                terms[f"{name}/vq"] = out.vq_loss
            stats.update({f"{name}/{key}": value for key, value in out.stats.items()})
        return terms, stats

    def weighted(self, terms: dict[str, Tensor]) -> Tensor:
        return sum(self.loss_weights[key.split("/")[1]] * term for key, term in terms.items())

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        terms, stats = self.loss_terms(batch)
        total, size = self.weighted(terms), len(batch["targets"])
        self.log("train/loss", total, batch_size=size, prog_bar=True)
        self.log_dict({f"train/{k}": v for k, v in {**terms, **stats}.items()}, batch_size=size)
        return total

    # --- the latent statistics ---------------------------------------------------------------

    def on_train_end(self) -> None:
        loader = self.trainer.train_dataloader or self.trainer.datamodule.train_dataloader()
        self.measure_latents(loader)

    @torch.no_grad()
    def measure_latents(self, batches: Iterable[dict[str, Tensor]]) -> None:
        """Set each part's latent standardisation from up to ``stats_batches`` of ``batches``."""
        training, sums = self.model.training, {}
        self.model.eval()
        for i, batch in enumerate(batches):
            if i == self.stats_batches:
                break
            targets, trackers = (batch[k].to(self.device) for k in ("targets", "trackers"))
            for name, tokenizer in self.model.parts().items():
                f_hat = tokenizer.raw_latent(targets, trackers).double().flatten(0, 1)
                values = torch.stack([f_hat.sum(0), f_hat.square().sum(0)])
                count = torch.full_like(values[:1], len(f_hat))
                sums[name] = sums.get(name, 0) + torch.cat([values, count])
        self.model.train(training)
        if not sums:
            raise ValueError("SageVQVAEStage: no training batch to measure the latents on")
        for name, tokenizer in self.model.parts().items():
            tokenizer.set_latent_stats(*self._over_processes(sums[name]))

    def _over_processes(self, sums: Tensor) -> Tensor:
        """Under DDP every process measured its own windows: their sums, everywhere."""
        if self._trainer is None:  # measured outside a fit
            return sums
        return self.trainer.strategy.reduce(sums, reduce_op="sum")

    # --- validation: whole sequences ---------------------------------------------------------

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        windows = sequence_windows(batch, self.window, ("targets", "trackers", "positions"))
        count = len(windows["targets"])
        if count:
            terms, _ = self.loss_terms(windows)
            self.log_dict({f"val/{k}": v for k, v in terms.items()}, batch_size=count)
        self.evaluator.update(self.val_metrics, batch)
