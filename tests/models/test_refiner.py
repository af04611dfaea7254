"""The MRN: shapes, residual start, causality of the unidirectional variant, streaming, gradients."""

from __future__ import annotations

import pytest
import torch

from mmar.models.refiner import MotionRefiner, RefinerConfig

TINY = dict(hidden=16, layers=2)


def refiner(**overrides) -> MotionRefiner:
    return MotionRefiner(RefinerConfig(**{**TINY, **overrides}))


def motion(batch: int = 2, frames: int = 12) -> torch.Tensor:
    return torch.randn(batch, frames, 22, 6)


@pytest.mark.parametrize("bidirectional", [True, False])
def test_output_shape_and_gru_widths(bidirectional):
    model = refiner(bidirectional=bidirectional)
    assert model(motion()).shape == (2, 12, 22, 6)
    per_direction = 8 if bidirectional else 16
    assert model.gru.hidden_size == per_direction and model.gru.bidirectional == bidirectional
    assert model.head.in_features == 16  # the GRU output is `hidden` wide either way


def test_starts_near_the_identity_and_is_exactly_residual():
    model = refiner().eval()
    theta = motion()
    delta = model(theta) - theta
    assert 0 < delta.abs().max() < 0.05  # xavier gain 0.01 on the output Linear
    torch.testing.assert_close(model.head.bias, torch.zeros(22 * 6))
    torch.nn.init.zeros_(model.head.weight)
    assert torch.equal(model(theta), theta)


@pytest.mark.parametrize("bidirectional", [True, False])
def test_only_the_unidirectional_refiner_is_causal(bidirectional):
    model = refiner(bidirectional=bidirectional).eval()
    torch.nn.init.normal_(model.head.weight)  # a correction large enough to see
    theta = motion()
    changed = theta.clone()
    changed[:, 7:] += torch.randn_like(changed[:, 7:])
    before, after = model(theta), model(changed)
    past_equal = torch.allclose(before[:, :7], after[:, :7], atol=1e-6)
    assert past_equal is not bidirectional  # the backward direction reads the future
    assert not torch.allclose(before[:, 7:], after[:, 7:])


@pytest.mark.parametrize(("layers", "bidirectional"), [(1, True), (2, True), (3, True), (2, False)])
def test_one_frame_equals_that_frame_of_the_full_pass(layers, bidirectional):
    model = refiner(layers=layers, bidirectional=bidirectional).eval()
    torch.nn.init.normal_(model.head.weight)  # the correction large enough to see
    theta = motion(frames=11).double()
    model.double()
    full = model(theta)
    for index in (0, 4, 10, -1):
        torch.testing.assert_close(model.frame(theta, index), full[:, index], rtol=0, atol=1e-12)
    with pytest.raises(IndexError, match="index 11 of 11 frames"):
        model.frame(theta, 11)
    fresh = refiner(layers=layers, bidirectional=bidirectional)
    assert model.state_dict().keys() == fresh.state_dict().keys()  # no new state


def test_one_frame_trains_every_parameter_it_reads():
    model = refiner().train()
    model.frame(motion(), 3).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


def test_streaming_steps_equal_the_full_pass():
    model = refiner(bidirectional=False).eval()
    torch.nn.init.normal_(model.head.weight)
    theta = motion(frames=9)
    state, frames = None, []
    for t in range(theta.shape[1]):
        out, state = model.step(theta[:, t], state)
        frames.append(out)
    assert state.shape == (2, 2, 16)  # [layers, B, hidden]
    torch.testing.assert_close(torch.stack(frames, dim=1), model(theta))
    with pytest.raises(RuntimeError, match="bidirectional MRN needs the whole sequence"):
        refiner().step(theta[:, 0])


@pytest.mark.parametrize("bidirectional", [True, False])
def test_every_parameter_gets_a_gradient(bidirectional):
    model = refiner(bidirectional=bidirectional).train()
    model(motion()).square().sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_bad_input_and_config_fail_clearly():
    with pytest.raises(
        ValueError, match=r"expected \[B, T, J, 6\] with J = 22, got \(2, 12, 132\)"
    ):
        refiner()(torch.randn(2, 12, 132))
    with pytest.raises(ValueError, match=r"expected \[B, J, 6\]"):
        refiner(bidirectional=False).step(motion())
    with pytest.raises(ValueError, match="must be even"):
        RefinerConfig(hidden=15)
    with pytest.raises(ValueError, match="dropout"):
        RefinerConfig(dropout=1.0)
    assert RefinerConfig(hidden=15, bidirectional=False).causal


@pytest.mark.parametrize("bidirectional", [True, False])
def test_a_bf16_training_step_runs_the_gru_in_bf16_with_float32s_dropout(bidirectional):
    """Under CPU bf16 autocast with gradients on, the GRU runs in bf16 a layer at a time; its
    inter-layer dropout drops the units float32's GRU drops from the same RNG state (p = 0.5, a
    head of std 0.25: bf16 rounding moved the output by 0.012-0.021 over eight seeds, another
    mask by 1.3-2.5, either side of the 0.1 bound). Without gradients (validation, inference)
    autocast leaves the float32 GRU, bitwise."""
    model = refiner(bidirectional=bidirectional, dropout=0.5, hidden=64).train()
    torch.nn.init.normal_(model.head.weight, std=0.25)
    theta = motion(frames=40)
    torch.manual_seed(3)
    exact = model(theta)
    torch.manual_seed(3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        reduced = model(theta)
        with torch.no_grad():
            torch.manual_seed(3)
            unchanged = model(theta)
            torch.manual_seed(3)
            gru = model.gru(theta.flatten(2))[0]  # float32: on none of autocast's lists
            expected = theta + model.head(gru).unflatten(-1, (22, 6))
    assert not torch.equal(reduced, exact)  # the bf16 path ran
    torch.testing.assert_close(reduced.float(), exact, rtol=0, atol=0.1)
    assert gru.dtype == torch.float32 and torch.equal(unchanged, expected)
    reduced.float().square().sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.dtype == torch.float32 and p.grad.abs().sum() > 0, name
