"""The fast dropout mask: F.dropout's distribution, drawn from torch's seeded generator."""

import math

import pytest
import torch

from mmar.models.dropout import LEVELS, Dropout, dropout, keep_mask

COUNT = 3 * 2**20


def sigmas(observed: float, expected: float, count: int) -> float:
    """How many binomial standard deviations ``observed`` (a share of ``count``) is off."""
    return abs(observed - expected) / math.sqrt(expected * (1 - expected) / count)


@pytest.mark.parametrize("p", [0.1, 0.3, 0.5, 0.9])
def test_drop_rate_is_the_realised_probability(p):
    torch.manual_seed(0)
    keep, dropped = keep_mask(torch.Size([COUNT]), p, torch.device("cpu"))
    assert dropped == round(p * LEVELS) / LEVELS and abs(dropped - p) <= 0.5 / LEVELS
    # Within 5 sigma (a chance of 6e-7 a case); a field read with the sign bit's 15 bits, or two
    # overlapping fields, moves the rate of a third or a quarter of the elements by far more.
    assert sigmas(1 - keep.float().mean().item(), dropped, COUNT) < 5
    for field in range(3):  # each of a word's three fields alone
        share = 1 - keep[field::3].float().mean().item()
        assert sigmas(share, dropped, COUNT // 3) < 5


def test_fields_of_one_word_are_independent():
    torch.manual_seed(1)
    keep, q = keep_mask(torch.Size([COUNT]), 0.5, torch.device("cpu"))
    fields = keep.view(-1, 3).float()
    both = (1 - fields[:, 0]) * (1 - fields[:, 1])  # dropped together
    assert sigmas(both.mean().item(), q * q, COUNT // 3) < 5


def test_kept_values_are_rescaled_and_dropped_ones_zero():
    x = torch.rand(64, 20, 512, dtype=torch.float64) + 1.0  # no zeros of its own
    torch.manual_seed(2)
    y = dropout(x, 0.1)
    torch.manual_seed(2)
    keep, q = keep_mask(x.shape, 0.1, x.device)
    assert torch.equal(y == 0, ~keep)
    torch.testing.assert_close(y[keep], x[keep] / (1 - q), rtol=1e-15, atol=0)


def test_seeded_masks_repeat_and_successive_ones_differ():
    x = torch.ones(10_000)
    torch.manual_seed(3)
    first, second = dropout(x, 0.2), dropout(x, 0.2)
    torch.manual_seed(3)
    assert torch.equal(dropout(x, 0.2), first)
    assert not torch.equal(first, second)


def test_every_precision_draws_the_same_masks():
    # bf16 and float32 training drop the same elements (their losses are compared step by step)
    x = torch.ones(10_000)
    torch.manual_seed(5)
    exact = dropout(x, 0.2)
    torch.manual_seed(5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        reduced = dropout(x.bfloat16(), 0.2)
    assert torch.equal(exact == 0, reduced == 0)


def test_gradient_is_the_mask_times_the_scale():
    x = torch.randn(4096, requires_grad=True)
    torch.manual_seed(4)
    y = dropout(x, 0.25)
    y.sum().backward()
    torch.manual_seed(4)
    keep, q = keep_mask(x.shape, 0.25, x.device)
    torch.testing.assert_close(x.grad, keep.float() / (1 - q))


def test_dtype_kept_and_identity_outside_training():
    x = torch.randn(8, 16, dtype=torch.bfloat16)
    assert dropout(x, 0.1).dtype == torch.bfloat16
    assert dropout(x, 0.1, training=False) is x and dropout(x, 0.0) is x
    module = Dropout(0.1).eval()
    assert module(x) is x


@pytest.mark.parametrize("p", [-0.1, 1.0])
def test_invalid_probability(p):
    with pytest.raises(ValueError, match="p must be in"):
        Dropout(p)
    with pytest.raises(ValueError, match="p must be in"):
        dropout(torch.ones(3), p)
