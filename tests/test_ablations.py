"""Each ablation config changes the model it claims to: checked on the models built from the
composed config (structure or behaviour), not on the config text."""

from __future__ import annotations

import pytest
import torch

from mmar.config import compose
from mmar.families import get_family
from mmar.models import MANConfig, MotionAutoregressiveNetwork, MotionTokenizer, TokenizerConfig
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.stages.refiner import RefinerStage
from mmar.utils import plain
from tests.conftest import TINY


def built(ablation: str) -> dict:
    cfg = plain(compose("train", [*TINY, f"ablation={ablation}", "paths.output_dir=."]))
    return {
        "cfg": cfg,
        "tokenizer": MotionTokenizer(TokenizerConfig(**cfg["tokenizer"]["model"])),
        "man": MotionAutoregressiveNetwork(MANConfig(**cfg["generator"]["model"])),
        "refiner": MotionRefiner(RefinerConfig(**cfg["refiner"]["model"])),
    }


@pytest.fixture(scope="module")
def full() -> dict:
    return built("none")


def test_no_mrn_drops_the_refinement_stage(full):
    cfg = built("no_mrn")["cfg"]
    assert cfg["stages"] == ["tokenizer", "generator"] and "refiner" in full["cfg"]["stages"]
    assert set(cfg["stages"]) < set(get_family(cfg["family"]).stages)


def test_no_sac_removes_the_per_scale_control_path(full):
    man = built("no_sac")["man"]
    assert man.sac.align is None and full["man"].sac.align is not None
    trackers = torch.randn(2, 20, 3, 18)
    control = man.sac.eval()(trackers)
    assert control.tokens is None and full["man"].sac.eval()(trackers).tokens is not None


def test_raw_multiscale_resamples_the_raw_signals(full):
    raw = built("raw_multiscale")["man"].sac.eval()
    latent = full["man"].sac.eval()
    raw.load_state_dict(latent.state_dict())  # same weights: only the order of operations differs
    trackers = torch.randn(2, 20, 3, 18)
    assert raw.config.mode == "raw" and not torch.allclose(
        raw(trackers).tokens, latent(trackers).tokens
    )


@pytest.mark.parametrize(
    "ablation, scales", [("two_scales", (10, 20)), ("four_scales", (2, 5, 10, 20))]
)
def test_scale_schedules(full, ablation, scales):
    model = built(ablation)
    assert model["tokenizer"].quantizer.scales == scales and model["man"].config.scales == scales
    assert full["tokenizer"].quantizer.scales == (5, 10, 20)
    indices = model["tokenizer"].eval().encode(torch.randn(1, 20, 22, 6), torch.randn(1, 20, 3, 18))
    assert [i.shape[1] for i in indices] == list(scales)


def test_no_tmt_is_one_scale_with_next_token_prediction():
    model = built("no_tmt")
    assert model["tokenizer"].quantizer.scales == (20,)
    assert model["man"].config.mask == "token" and model["man"].config.num_start == 1


def test_continuous_ae_has_no_codebook_and_regresses_latents(full):
    model = built("continuous_ae")
    assert (
        model["tokenizer"].quantizer.codebook is None
        and full["tokenizer"].quantizer.codebook is not None
    )
    assert model["man"].config.out_dim == model["tokenizer"].config.code_dim


def test_causal_gru_is_unidirectional_and_causal(full):
    causal = built("causal_gru")["refiner"].eval()
    assert not causal.config.bidirectional and full["refiner"].config.bidirectional
    x = torch.randn(1, 30, 22, 6)
    y = x.clone()
    y[:, 20:] += 1.0  # the future changes
    assert torch.equal(causal(x)[:, :20], causal(y)[:, :20])
    assert not torch.equal(full["refiner"].eval()(x)[:, :20], full["refiner"].eval()(y)[:, :20])


def test_geodesic_loss_changes_the_refiner_rotation_term(tmp_path):
    terms = {}
    for ablation in ("none", "geodesic_loss"):
        model = built(ablation)
        rest = [[0.0, 0.0, 0.0]] * 22
        stage = RefinerStage(
            model["cfg"]["refiner"],
            {"tracked_joints": [15, 20, 21], "rest_joints": rest, "fps": 60, "window": 20},
            tokenizer=model["tokenizer"].eval().requires_grad_(False),
            generator=model["man"].eval().requires_grad_(False),
            cache_dir=str(tmp_path / "inputs"),
        )
        torch.manual_seed(0)
        targets = torch.randn(1, 30, 22, 6)
        batch = {
            "targets": targets,
            "trackers": torch.randn(1, 30, 3, 18),
            "positions": torch.randn(1, 30, 22, 3),
        }
        terms[ablation] = stage.loss_terms(targets + 0.3 * torch.randn_like(targets), batch)[
            "rotation"
        ]
    assert not torch.isclose(terms["none"], terms["geodesic_loss"])


def test_recipe_paper_selects_the_papers_stated_settings():
    release = compose("train", ["experiment=paper_s1"])
    paper = compose("train", ["experiment=paper_s1", "recipe=paper"])
    assert (release.meta.recipe, paper.meta.recipe) == ("release", "paper")
    assert (release.generator.optim.lr, paper.generator.optim.lr) == (2.0e-4, 1.0e-4)
    assert (release.generator.optim.weight_decay, paper.generator.optim.weight_decay) == (
        0.05,
        1e-4,
    )
    assert (release.refiner.optim.lr, paper.refiner.optim.lr) == (8.0e-5, 1.0e-4)
    assert paper.tokenizer.loss.velocity == 0 and paper.tokenizer.loss.root_weight == 1.0
    stated = {k for k, v in paper.refiner.loss.items() if not isinstance(v, str) and v}
    assert stated == {"rotation", "velocity", "velocity3"}
    # after the experiment (S2's MRN weights give way), before the ablation (it keeps its change)
    assert compose("train", ["experiment=paper_s2", "recipe=paper"]).refiner.loss.velocity == 1.0
    geodesic = compose("train", ["recipe=paper", "ablation=geodesic_loss"])
    assert geodesic.refiner.loss.rotation_distance == "geodesic"
