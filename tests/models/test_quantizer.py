"""The multi-scale residual quantiser: residual loop, VQ loss, straight-through, decoding, health."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mmar.models.quantizer import (
    MultiScaleQuantizer,
    QuantizerConfig,
    mask_top_p,
    phi_index,
    resample,
    sample_indices,
)

SCHEDULES = [(5, 10, 20), (10, 20), (2, 5, 10, 20), (20,)]
DIM, CODES = 8, 16


def make(scales=(5, 10, 20), **overrides) -> MultiScaleQuantizer:
    options = {"code_dim": DIM, "codebook_size": CODES, **overrides}
    return MultiScaleQuantizer(QuantizerConfig(scales=scales, **options))


def latents(scales, batch: int = 3) -> torch.Tensor:
    return torch.randn(batch, scales[-1], DIM)


def cumulative(quantizer: MultiScaleQuantizer, indices) -> list[torch.Tensor]:
    f_hat, out = None, []
    for k, index in enumerate(indices):
        f_hat = quantizer.add_scale(k, f_hat, quantizer.codes(index))
        out.append(f_hat)
    return out


@pytest.mark.parametrize("num_scales", range(1, 9))
@pytest.mark.parametrize("phi_share", [1, 2, 3, 4, 6])
def test_phi_sharing_uses_every_conv_monotonically(num_scales, phi_share):
    num_phi = min(num_scales, phi_share)
    used = [phi_index(k, num_scales, num_phi) for k in range(num_scales)]
    assert sorted(set(used)) == list(range(num_phi))
    assert used == sorted(used)


def test_phi_sharing_of_the_default_schedules():
    assert make((5, 10, 20)).phi_of_scale == (0, 1, 2)
    assert make((2, 5, 10, 20)).phi_of_scale == (0, 1, 2, 3)
    assert make((1, 2, 4, 5, 10, 20), phi_share=4).phi_of_scale == (0, 1, 1, 2, 2, 3)


@pytest.mark.parametrize("scales", SCHEDULES)
@pytest.mark.parametrize("continuous", [False, True])
def test_shapes(scales, continuous):
    quantizer = make(scales, continuous=continuous)
    f = latents(scales)
    out = quantizer(f)
    assert out.f_hat.shape == f.shape and out.vq_loss.shape == ()
    for index, size in zip(out.indices, scales, strict=True):
        assert index.shape == ((3, size, DIM) if continuous else (3, size))
        assert index.dtype == (torch.float32 if continuous else torch.int64)
    assert quantizer.next_scale_inputs(out.indices).shape == (3, sum(scales) - scales[0], DIM)


@pytest.mark.parametrize("scales", SCHEDULES)
@pytest.mark.parametrize("continuous", [False, True])
def test_every_parameter_gets_a_gradient(scales, continuous):
    quantizer = make(scales, continuous=continuous)
    f = latents(scales).requires_grad_()
    out = quantizer(f)
    (out.f_hat * torch.randn_like(out.f_hat)).sum().add(out.vq_loss).backward()
    for name, parameter in quantizer.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
    assert f.grad.abs().sum() > 0


@pytest.mark.parametrize("scales", SCHEDULES)
def test_straight_through_gradient_is_exactly_the_identity(scales):
    quantizer = make(scales)
    f = torch.randn(1, scales[-1], DIM)
    jacobian = torch.autograd.functional.jacobian(lambda x: quantizer(x).f_hat, f)
    eye = torch.eye(f.numel()).view(*f.shape, *f.shape)
    assert torch.equal(jacobian, eye)


@pytest.mark.parametrize("scales", SCHEDULES)
def test_forward_value_is_the_reconstruction_of_its_indices(scales):
    quantizer = make(scales)
    f = latents(scales)
    out = quantizer(f)
    assert torch.equal(out.f_hat, quantizer.indices_to_fhat(out.indices))
    for forward_index, encoded in zip(out.indices, quantizer.encode(f), strict=True):
        assert torch.equal(forward_index, encoded)


def test_vq_loss_is_the_scale_mean_on_cumulative_fhat_with_stop_gradients():
    beta, scales = 0.25, (5, 10, 20)
    quantizer = make(scales, beta=beta)
    f = latents(scales).requires_grad_()
    out = quantizer(f)
    f_hats = [h.detach() for h in cumulative(quantizer, out.indices)]
    expected = torch.stack([(1 + beta) * F.mse_loss(h, f.detach()) for h in f_hats]).mean()
    torch.testing.assert_close(out.vq_loss, expected)
    out.vq_loss.backward()
    # Only the commitment term reaches the encoder side: beta * d mse(sg(f_hat), f) / d f.
    commit = torch.stack([2 * (f.detach() - h) / f.numel() for h in f_hats]).mean(0) * beta
    torch.testing.assert_close(f.grad, commit)


@pytest.mark.parametrize("distance", ["cosine", "l2"])
def test_a_code_vector_quantizes_to_itself(distance):
    quantizer = make((20,), distance=distance)
    for j in (0, 7, CODES - 1):
        f = quantizer.codebook.weight[j].detach().expand(2, 20, DIM)
        assert (quantizer.encode(f)[0] == j).all()


def test_cosine_matches_directions_and_adds_the_raw_code():
    quantizer = make((20,))
    f = latents((20,))
    before = quantizer(f)
    with torch.no_grad():
        quantizer.codebook.weight.mul_(10.0)
    after = quantizer(f)
    assert torch.equal(before.indices[0], after.indices[0])
    assert not torch.allclose(before.f_hat, after.f_hat)


def test_cosine_and_l2_differ_when_code_norms_differ():
    def unit(degrees: float) -> torch.Tensor:
        angle = torch.deg2rad(torch.tensor(degrees))
        return torch.stack([angle.cos(), angle.sin()])

    # x is 20 deg from the short code 0 and 10 deg from the long code 1, but far closer to code 0.
    codebook = torch.stack([unit(0.0), 10 * unit(30.0)])
    x = 1.2 * unit(20.0)
    chosen = {}
    for distance in ("cosine", "l2"):
        quantizer = MultiScaleQuantizer(
            QuantizerConfig(code_dim=2, codebook_size=2, scales=(20,), distance=distance)
        )
        with torch.no_grad():
            quantizer.codebook.weight.copy_(codebook)
        chosen[distance] = quantizer.encode(x.expand(1, 20, 2))[0].unique().tolist()
    assert chosen == {"cosine": [1], "l2": [0]}


def test_linear_resampling_is_point_sampling_with_half_pixel_centres():
    x = torch.arange(20.0).view(1, 20, 1)
    # align_corners=False: output i samples input (i + 0.5) * 4 - 0.5, between two frames.
    assert resample(x, 5, "linear").flatten().tolist() == [1.5, 5.5, 9.5, 13.5, 17.5]
    assert resample(x, 20, "linear") is x


@pytest.mark.parametrize("scales", SCHEDULES)
@pytest.mark.parametrize("continuous", [False, True])
def test_next_scale_inputs_equal_the_step_by_step_loop(scales, continuous):
    quantizer = make(scales, continuous=continuous)
    indices = quantizer.encode(latents(scales))
    f_hat, steps = None, []
    for k in range(len(scales) - 1):
        f_hat = quantizer.add_scale(k, f_hat, quantizer.codes(indices[k]))
        steps.append(quantizer.next_input(k, f_hat))
        assert steps[-1].shape == (3, scales[k + 1], DIM)
    inputs = quantizer.next_scale_inputs(indices)
    assert torch.equal(inputs, torch.cat(steps, dim=1) if steps else inputs[:, :0])


def test_step_api_rejects_bad_scales_and_shapes():
    quantizer = make((5, 10, 20))
    f_hat = torch.zeros(1, 20, DIM)
    with pytest.raises(ValueError, match="finest"):
        quantizer.next_input(2, f_hat)
    with pytest.raises(ValueError, match="out of range"):
        quantizer.add_scale(3, f_hat, torch.zeros(1, 20, DIM))
    with pytest.raises(ValueError, match=r"scale 0: expected codes \[B, 5, 8\]"):
        quantizer.add_scale(0, f_hat, torch.zeros(1, 10, DIM))
    with pytest.raises(ValueError, match=r"expected latents \[B, 20, 8\]"):
        quantizer(torch.zeros(1, 19, DIM))
    with pytest.raises(ValueError, match="expected 3 scales"):
        quantizer.indices_to_fhat([torch.zeros(1, 5, dtype=torch.long)])
    with pytest.raises(TypeError, match="integer code indices"):
        quantizer.codes(torch.zeros(1, 5))


def test_config_rejects_bad_values():
    for bad in (
        {"scales": (10, 5, 20)},
        {"scales": ()},
        {"distance": "dot"},
        {"resample": "cubic"},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            QuantizerConfig(**bad)
    assert QuantizerConfig(scales=[2, 5]).scales == (2, 5)  # YAML lists become tuples


def random_logits(quantizer, batch: int = 2) -> list[torch.Tensor]:
    return [torch.randn(batch, t, CODES) for t in quantizer.scales]


def test_one_hot_logits_decode_to_their_indices():
    quantizer = make()
    indices = quantizer.encode(latents(quantizer.scales))
    logits = [F.one_hot(index, CODES).float() for index in indices]
    expected = quantizer.indices_to_fhat(indices)
    assert torch.equal(quantizer.logits_to_fhat(logits, mode="argmax"), expected)
    torch.testing.assert_close(quantizer.logits_to_fhat(logits, mode="soft", tau=1e-3), expected)


def test_soft_decoding_tends_to_argmax_and_averages_codes():
    quantizer = make()
    logits = random_logits(quantizer)
    argmax = quantizer.logits_to_fhat(logits, mode="argmax")
    torch.testing.assert_close(quantizer.logits_to_fhat(logits, mode="soft", tau=1e-5), argmax)
    assert torch.equal(quantizer.logits_to_fhat(logits, mode="soft", tau=5.0, top_k=1), argmax)
    uniform = quantizer.logits_to_codes(torch.zeros(1, 5, CODES), mode="soft")
    torch.testing.assert_close(uniform[0, 0], quantizer.codebook.weight.mean(0))


def test_sampling_is_reproducible_with_a_seeded_generator():
    quantizer = make()
    logits = random_logits(quantizer)

    def draw(seed: int, **options) -> torch.Tensor:
        generator = torch.Generator().manual_seed(seed)
        return quantizer.logits_to_fhat(logits, mode="sample", generator=generator, **options)

    assert torch.equal(draw(1), draw(1))
    assert not torch.equal(draw(1), draw(2))
    argmax = quantizer.logits_to_fhat(logits, mode="argmax")
    assert torch.equal(draw(3, top_k=1), argmax)
    assert torch.equal(draw(3, top_p=1e-6), argmax)
    assert torch.equal(draw(3, tau=1e-4), argmax)


def test_sampling_draws_from_softmax_of_logits_over_tau():
    """As released: ``tau`` is the sampling temperature too (p ~ exp(logit / tau))."""
    logits = torch.tensor([0.0, math.log(3.0)]).expand(20000, 2)
    generator = torch.Generator().manual_seed(0)
    for tau, p_second in ((1.0, 0.75), (2.0, 3**0.5 / (1 + 3**0.5)), (0.5, 0.9)):
        share = sample_indices(logits, tau=tau, generator=generator).float().mean()
        assert abs(share - p_second) < 0.02  # 6 standard deviations of a 20000-draw share


def test_top_p_keeps_the_smallest_nucleus():
    probs = torch.tensor([0.15, 0.5, 0.05, 0.3])

    def kept(top_p: float) -> list[int]:
        return torch.isfinite(mask_top_p(probs.log(), top_p)).nonzero().flatten().tolist()

    assert kept(0.7) == [1, 3]
    assert kept(0.85) == [0, 1, 3]
    assert kept(1.0) == [0, 1, 2, 3]


def test_decoding_rejects_bad_arguments():
    quantizer = make()
    with pytest.raises(ValueError, match="mode must be one of"):
        quantizer.logits_to_codes(torch.zeros(1, 5, CODES), mode="greedy")
    with pytest.raises(ValueError, match=r"expected logits \[..., 16\]"):
        quantizer.logits_to_codes(torch.zeros(1, 5, CODES + 1))
    with pytest.raises(ValueError, match="tau > 0"):
        sample_indices(torch.zeros(1, CODES), tau=0.0)


def test_continuous_variant_keeps_the_pyramid_without_a_codebook():
    scales = (5, 10, 20)
    quantizer = make(scales, continuous=True)
    assert quantizer.codebook is None
    assert all(name.startswith("phis.") for name, _ in quantizer.named_parameters())
    assert not list(quantizer.buffers())
    f = latents(scales)
    out = quantizer(f)
    assert out.vq_loss == 0 and out.stats == {}
    # The first latent is what the VQ would have quantised: the encoder output at t_1.
    torch.testing.assert_close(out.indices[0], resample(f, 5, "linear"))
    assert torch.equal(out.f_hat, quantizer.indices_to_fhat(out.indices))
    # MAN regresses the latents: "logits" are latents, whatever the decoding mode.
    for mode in ("argmax", "soft", "sample"):
        assert torch.equal(quantizer.logits_to_fhat(out.indices, mode=mode), out.f_hat)
    with pytest.raises(ValueError, match=r"expected latents \[..., 8\]"):
        quantizer.logits_to_codes(torch.zeros(1, 5, CODES))


def test_usage_statistics_and_their_ema():
    quantizer = make((20,), usage_decay=0.5)
    codes = quantizer.codebook.weight.detach()
    f = codes[torch.tensor([0, 1] * 10)].unsqueeze(0)
    stats = quantizer.eval()(f).stats
    assert stats["usage/20"] == pytest.approx(2 / CODES)
    assert stats["perplexity/20"] == pytest.approx(2.0)
    assert stats["usage_ema/20"] == 0  # eval mode leaves the EMA untouched
    stats = quantizer.train()(f).stats
    assert stats["usage_ema/20"] == pytest.approx(2 / CODES)
    torch.testing.assert_close(quantizer.usage_ema[0, :2], torch.tensor([0.25, 0.25]))
    assert quantizer.unused_steps[:2].tolist() == [0, 0] and (quantizer.unused_steps[2:] == 1).all()


def test_dead_code_restart_replaces_only_dead_codes_with_batch_vectors():
    quantizer = make((20,), restart_after=1, codebook_size=64).train()
    before = quantizer.codebook.weight.detach().clone()
    f = torch.randn(1, 20, DIM, requires_grad=True)
    out = quantizer(f)
    used = out.indices[0].unique()
    dead = torch.ones(64, dtype=torch.bool)
    dead[used] = False
    after = quantizer.codebook.weight.detach()
    assert torch.equal(after[used], before[used])
    assert out.stats["restarted"] == dead.sum() > 0
    assert (after[dead] != before[dead]).any(-1).all()
    # Each restarted code is one of the vectors matched this step (the residual at scale 20 = f).
    assert (after[dead][:, None] == f.detach()[0][None]).all(-1).any(-1).all()
    (out.f_hat.sum() + out.vq_loss).backward()  # the graph survives the in-place restart


@pytest.mark.parametrize("overrides", [{}, {"restart_after": 1, "train": False}])
def test_no_restart_by_default_or_in_eval(overrides):
    train = overrides.pop("train", True)
    quantizer = make((20,), codebook_size=64, **overrides).train(train)
    before = quantizer.codebook.weight.detach().clone()
    quantizer(latents((20,)))
    assert torch.equal(quantizer.codebook.weight, before)
