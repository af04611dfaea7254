"""The networks the published experiments compose have the paper's parameter counts: built on the
meta device (no memory, no initialisation) from the composed config sections a run uses, not from
the Python defaults."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from mmar.config import compose
from mmar.models.checkpoint import model_classes

KINDS = {"tokenizer": "tokenizer", "generator": "man", "refiner": "refiner",
         "sage_vqvae": "sage_tokenizers", "sage_diffusion": "sage_denoiser",
         "sage_decoder": "sage_decoder", "sage_refiner": "refiner"}  # fmt: skip


def parameters(cfg, section: str, **fields) -> int:
    model = {**OmegaConf.to_container(cfg[section].model, resolve=True), **fields}
    config_cls, model_cls = model_classes(KINDS[section], model.get("hierarchy", "temporal"))
    with torch.device("meta"):
        return sum(p.numel() for p in model_cls(config_cls(**model)).parameters())


def paper(*overrides: str):
    return compose("train", ["paths.output_dir=unused", *overrides])


@pytest.mark.parametrize(
    ("experiment", "man"),
    [("paper_s1", 40_514_624), ("paper_s2", 40_523_840), ("paper_s3", 41_138_240)],
)
def test_man_with_sac_as_published(experiment, man):
    """The paper's 40.51 M (S1); S2's fourth tracker and S3's 2048 x 256 codebook add to it."""
    assert parameters(paper(f"experiment={experiment}"), "generator") == man


def test_the_counted_motionmar_is_the_papers_42_36_m():
    cfg = paper("experiment=paper_s1")
    counted = parameters(cfg, "generator") + parameters(cfg, "refiner")
    assert parameters(cfg, "refiner") == 1_849_476  # MRN, a BiGRU 2 x 256
    assert counted == pytest.approx(42.36e6, rel=1e-3)


def test_the_s1_tokenizer_is_26_4_m():
    # docs/model.md: width 512, 4 + 4 layers, 1024 x 64, J = 3 (the release's file holds one more
    # unused phi conv: 26,361,220)
    assert parameters(paper("experiment=paper_s1"), "tokenizer") == 26_348_868


def test_the_appendix_man_is_the_papers_larger_model():
    # width 1024, 16 heads, 16 layers (the appendix's "8/16-layer settings", 16 taken): what
    # model=motionmar_appendix trains (the Python preset it replaced had 8 layers, 160.72 M)
    appendix = paper("experiment=paper_s1", "model=motionmar_appendix")
    assert parameters(appendix, "generator") == 311_829_760


def test_sage_at_its_published_sizes_is_the_papers_137_m():
    cfg = paper("experiment=paper_s1", "model=sage")
    code_dim = cfg.sage_vqvae.model.code_dim
    total = (
        parameters(cfg, "sage_vqvae")
        + parameters(cfg, "sage_diffusion")  # upper
        + parameters(cfg, "sage_diffusion", cond_latent_dim=code_dim)  # lower
        + parameters(cfg, "sage_decoder")
        + parameters(cfg, "sage_refiner")
    )
    assert total == pytest.approx(137.35e6, rel=0.01)  # the paper's efficiency table
