"""``tracker_dim = 19``: the tokenizer decoder and MAN's SAC condition on the device validity mask."""

from __future__ import annotations

import pytest
import torch

from mmar.data.device import with_mask
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
from tests.conftest import TINY_TOKENIZER

MAN = dict(depth=1, width=32, heads=4, codebook_size=16, code_dim=8, cond_dropout=0.0)


def _batch(lost: bool) -> dict[str, torch.Tensor]:
    mask = torch.ones(2, 20, 3)
    if lost:
        mask[:, 8:14, 2] = 0.0  # the right controller lost for 6 frames
    return {
        "trackers": torch.randn(2, 20, 3, 18, generator=torch.Generator().manual_seed(0)),
        "tracker_mask": mask,
    }


def test_the_mask_channel_changes_what_the_models_see():
    tokenizer = MotionTokenizer(TokenizerConfig(**TINY_TOKENIZER, tracker_dim=19)).eval()
    man = MotionAutoregressiveNetwork(MANConfig(**MAN, tracker_dim=19)).eval()
    motion = torch.randn(2, 20, 22, 6)
    inputs = torch.randn(2, man.config.length - man.config.num_start, 8)
    seen, lost = with_mask(_batch(False), 19), with_mask(_batch(True), 19)
    with torch.no_grad():
        assert not torch.allclose(tokenizer(motion, seen).recon, tokenizer(motion, lost).recon)
        assert not torch.allclose(man(seen, inputs), man(lost, inputs))


def test_a_model_of_one_width_refuses_the_other():
    tokenizer = MotionTokenizer(TokenizerConfig(**TINY_TOKENIZER, tracker_dim=19))
    man = MotionAutoregressiveNetwork(MANConfig(**MAN))
    batch = _batch(True)
    with pytest.raises(ValueError, match=r"trackers \[B, 20, 3, 19\]"):
        tokenizer(torch.randn(2, 20, 22, 6), batch["trackers"])
    with pytest.raises(ValueError, match="trackers must be"):
        man(with_mask(batch, 19), torch.randn(2, 30, 8))
