"""A reduced-precision CPU training step's own kernels equal torch's ops they replace."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mmar.models.reduced_precision import L2Normalize, gelu, normalize, training_dtype


def test_only_a_reduced_precision_cpu_training_step_takes_the_levers():
    x = torch.randn(3, 4)
    assert training_dtype(x) is None  # float32
    assert training_dtype(x.bfloat16()) is torch.bfloat16  # a network held in bf16
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert training_dtype(x) is torch.bfloat16
        with torch.no_grad():  # validation, inference
            assert training_dtype(x) is None
    with torch.no_grad():
        assert training_dtype(x.bfloat16()) is None


def test_l2_normalize_is_f_normalize_with_its_gradient_in_float64():
    x = torch.randn(2, 3, 5, 8, dtype=torch.float64)
    x[0, 0, 0] = 1e-14  # a row clamped to eps: no projection, as F.normalize's clamp gives
    x.requires_grad_()
    torch.testing.assert_close(L2Normalize.apply(x, 1e-12), F.normalize(x, dim=-1))
    grad = torch.randn_like(x)
    (expected,) = torch.autograd.grad(F.normalize(x, dim=-1), x, grad)
    (got,) = torch.autograd.grad(L2Normalize.apply(x, 1e-12), x, grad)
    torch.testing.assert_close(got, expected)
    assert torch.autograd.gradcheck(
        lambda t: L2Normalize.apply(t, 1e-12), (x[1:].detach().requires_grad_(),)
    )


def test_normalize_under_bf16_autocast_rounds_once_to_the_dtype_torch_gives():
    x = torch.randn(4, 8, dtype=torch.bfloat16, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ours = normalize(x)
        with torch.no_grad():
            torchs = normalize(x)
    exact = F.normalize(x.double(), dim=-1)
    assert ours.dtype == torchs.dtype == torch.bfloat16
    # float32 inside, one rounding to bf16 (half its 2^-7 spacing: at most 2^-8 relative)
    torch.testing.assert_close(ours.double(), exact, rtol=2**-8, atol=0)
    torch.testing.assert_close(torchs.double(), exact, rtol=2**-7, atol=0)


def test_the_erf_gelu_of_a_bf16_step_rounds_as_the_tanh_gelu_but_on_one_percent():
    every = torch.arange(2**16, dtype=torch.int32).to(torch.int16).view(torch.bfloat16).double()
    x = every[torch.isfinite(every) & (every.abs() <= 8)]
    tanh, erf = F.gelu(x, approximate="tanh"), F.gelu(x)
    assert (tanh - erf).abs().max() < 4.8e-4
    a, b = tanh.bfloat16(), erf.bfloat16()
    differ = a != b
    assert differ.double().mean() < 0.011
    # bf16 neighbours (one step apart bit-wise) wherever |GELU| >= 0.1; in the negative tail
    # (x <= -2.19, |GELU| < 0.1) the 4.7e-4 is more steps of bf16's finer spacing there
    steps = (a.view(torch.int16).int() - b.view(torch.int16).int()).abs()
    assert steps[tanh.abs() >= 0.1].max() == 1


def test_gelu_takes_the_erf_form_only_in_a_reduced_precision_training_step():
    x = torch.randn(64, requires_grad=True)
    assert torch.equal(gelu(x, "tanh"), F.gelu(x, approximate="tanh"))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(gelu(x, "tanh"), F.gelu(x))
        with torch.no_grad():
            assert torch.equal(gelu(x, "tanh"), F.gelu(x, approximate="tanh"))
