"""SAGE's networks: part tokenizers (VQ-VAE and TMT), the cosine schedule, x0-prediction, DDIM, the
stratified denoisers, the full-body decoder and the composed predictor."""

from __future__ import annotations

import math

import pytest
import torch

from mmar.body import GROUPS, NUM_JOINTS
from mmar.models.sage.decoder import (
    FullBodyDecoder,
    FullBodyDecoderConfig,
    SagePredictor,
    check_compatible,
)
from mmar.models.sage.diffusion import (
    DenoiserConfig,
    LatentDenoiser,
    add_noise,
    cosine_alpha_bar,
    ddim_sample,
    ddim_timesteps,
    x0_loss,
)
from mmar.models.sage.vqvae import (
    PARTS,
    PartVQVAE,
    SageTokenizerConfig,
    SageTokenizers,
    VectorQuantizer,
)
from mmar.models.tokenizer import MotionTokenizer

C = 8  # latent size of the tiny networks
TINY_TOKENIZER = dict(width=16, heads=2, enc_layers=1, dec_layers=1, code_dim=C, codebook_size=16)
TINY_DENOISER = dict(latent_dim=C, width=16, depth=2, heads=2)


def windows(n: int = 3, trackers: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(n, 20, NUM_JOINTS, 6), torch.randn(n, 20, trackers, 18)


def awake(module: torch.nn.Module) -> torch.nn.Module:
    """A network whose zero-initialised (AdaLN-Zero) layers are random: its output depends on
    every input, as after training."""
    for p in module.parameters():
        torch.nn.init.normal_(p, std=0.3)
    return module.eval()


def denoisers() -> tuple[LatentDenoiser, LatentDenoiser]:
    upper = awake(LatentDenoiser(DenoiserConfig(**TINY_DENOISER)))
    lower = awake(LatentDenoiser(DenoiserConfig(**TINY_DENOISER, cond_latent_dim=C)))
    return upper, lower


def predictor(seed: int | None = 0) -> SagePredictor:
    torch.manual_seed(1)
    decoder = FullBodyDecoder(FullBodyDecoderConfig(latent_dim=C, width=16, heads=2, layers=1))
    return SagePredictor(*denoisers(), decoder.eval(), steps=5, seed=seed)


# --- part tokenizers --------------------------------------------------------------------------


def test_parts_are_sages_split_sharing_only_the_root():
    assert PARTS["upper"] == (0, 3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
    assert PARTS["lower"] == (0, 1, 2, 4, 5, 7, 8, 10, 11) == GROUPS["lower"]
    assert set(PARTS["upper"]) | set(PARTS["lower"]) == set(range(NUM_JOINTS))
    assert set(PARTS["upper"]) & set(PARTS["lower"]) == {0}


def test_vector_quantizer_picks_the_nearest_code_and_is_straight_through():
    vq = VectorQuantizer(4, 2, beta=0.25)
    with torch.no_grad():
        vq.codebook.weight.copy_(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]]))
    z_e = torch.tensor([[[0.9, 0.2], [0.1, 0.7], [4.0, 4.5]]], requires_grad=True)
    z_q, loss, indices, stats = vq(z_e)
    assert indices.tolist() == [[1, 2, 3]]
    torch.testing.assert_close(z_q, vq.codebook.weight[indices])
    codes = vq.codebook.weight[indices].detach()
    torch.testing.assert_close(loss, 1.25 * (codes - z_e.detach()).square().mean())
    z_q.sum().backward()
    torch.testing.assert_close(z_e.grad, torch.ones_like(z_e))  # the identity
    assert float(stats["usage"]) == 0.75


def test_sage_vqvae_encoder_sees_the_trackers_and_reconstructs_its_part():
    tokenizers = SageTokenizers(SageTokenizerConfig(**TINY_TOKENIZER)).eval()
    assert all(isinstance(t.net, PartVQVAE) for t in (tokenizers.upper, tokenizers.lower))
    motion, trackers = windows()
    out = tokenizers.upper(motion, trackers)
    assert out.recon.shape == (3, 20, 14, 6) and out.f_hat.shape == (3, 20, C)
    assert tokenizers.lower(motion, trackers).recon.shape == (3, 20, 9, 6)
    part = tokenizers.upper.part(motion)
    torch.testing.assert_close(part, motion[:, :, list(PARTS["upper"])])
    encode = tokenizers.upper.net.encode
    assert not torch.allclose(encode(part, trackers), encode(part, trackers + 1))
    body = tokenizers.reconstruct(motion, trackers)
    torch.testing.assert_close(body[..., PARTS["upper"], :], out.recon)
    torch.testing.assert_close(
        body[..., PARTS["lower"][1:], :], tokenizers.lower(motion, trackers).recon[..., 1:, :]
    )
    with pytest.raises(ValueError, match=r"expected trackers \[B, 20, 3, 18\]"):
        tokenizers.upper(motion, trackers[:, :, :2])


def test_sage_tmt_builds_tmt_part_tokenizers_whose_latent_is_f_hat():
    tokenizers = SageTokenizers(SageTokenizerConfig(**TINY_TOKENIZER, tokenizer="tmt")).eval()
    for tokenizer, joints in ((tokenizers.upper, 14), (tokenizers.lower, 9)):
        assert isinstance(tokenizer.net, MotionTokenizer)
        config = tokenizer.net.config
        assert (config.num_joints, config.scales, config.code_dim) == (joints, (5, 10, 20), C)
    motion, trackers = windows()
    out = tokenizers.lower(motion, trackers)
    assert out.recon.shape == (3, 20, 9, 6) and len(out.indices) == 3
    torch.testing.assert_close(
        out.f_hat, tokenizers.lower.net.quantizer.indices_to_fhat(out.indices)
    )
    # the TMT encoder sees the motion only: the trackers reach its decoder, not its latent
    torch.testing.assert_close(tokenizers.lower(motion, trackers + 1).f_hat, out.f_hat)
    assert not torch.allclose(tokenizers.lower(motion, trackers + 1).recon, out.recon)


@pytest.mark.parametrize("kind", ["vqvae", "tmt"])
def test_latent_statistics_standardise_the_measured_latents(kind):
    tokenizer = SageTokenizers(SageTokenizerConfig(**TINY_TOKENIZER, tokenizer=kind)).upper.eval()
    motion, trackers = windows(64)
    with torch.no_grad():
        raw = tokenizer(motion, trackers).f_hat.double().flatten(0, 1)
        tokenizer.set_latent_stats(raw.sum(0), raw.square().sum(0), torch.tensor(len(raw)))
        latent = tokenizer.latent(motion, trackers).flatten(0, 1)
    used = raw.std(0) > 1e-4  # a channel no code moves keeps the floor of its std
    torch.testing.assert_close(latent.mean(0), torch.zeros(C), atol=1e-4, rtol=0)
    torch.testing.assert_close(latent.std(0, correction=0)[used], torch.ones(int(used.sum())))


def test_bad_tokenizer_configuration_fails_clearly():
    with pytest.raises(ValueError, match="tokenizer must be one of"):
        SageTokenizerConfig(tokenizer="vae")
    with pytest.raises(ValueError, match="multiple of heads"):
        SageTokenizerConfig(width=30, heads=4)


# --- schedule, objective, sampler -------------------------------------------------------------


def test_cosine_alpha_bar_falls_monotonically_from_one_to_zero():
    ab = cosine_alpha_bar(1000)
    assert ab.shape == (1000,) and ab[0] > 0.9999 and ab[-1] < 1e-6
    assert (ab.diff() < 0).all()

    def f(t: float) -> float:
        return math.cos((t / 1000 + 0.008) / 1.008 * math.pi / 2) ** 2

    assert float(ab[499]) == pytest.approx(f(500) / f(0), rel=1e-5)  # no clipping mid-way


def test_ddim_uses_trailing_timesteps_from_pure_noise():
    assert ddim_timesteps(1000, 5) == [999, 799, 599, 399, 199]
    assert ddim_timesteps(1000, 1) == [999]
    with pytest.raises(ValueError, match="1 <= steps <= 1000"):
        ddim_timesteps(1000, 0)


def test_the_training_target_is_the_clean_sample():
    ab = cosine_alpha_bar(1000)
    x0 = torch.randn(16, 20, C)
    assert float(x0_loss(lambda x_t, t: x0, ab, x0)) == 0.0
    zeros = x0_loss(lambda x_t, t: torch.zeros_like(x_t), ab, x0)
    torch.testing.assert_close(zeros, x0.square().mean())
    # what the network sees runs from the clean sample (t = 0) to pure noise (t = T - 1)
    t, noise = torch.tensor([0, 999]), torch.randn(2, 20, C)
    noised = add_noise(ab, x0[:2], t, noise)
    torch.testing.assert_close(noised[0], x0[0], atol=0.05, rtol=0)
    torch.testing.assert_close(noised[1], noise[1], atol=1e-3, rtol=0)


def test_ddim_returns_the_denoisers_last_prediction_after_five_calls():
    ab, target, seen = cosine_alpha_bar(1000), torch.randn(2, 20, C), []

    def oracle(x_t, t):
        seen.append(t.tolist())
        return target

    torch.testing.assert_close(ddim_sample(oracle, ab, (2, 20, C), 5), target)
    assert seen == [[t, t] for t in (999, 799, 599, 399, 199)]


def test_ddim_is_deterministic_given_the_seed():
    upper, _ = denoisers()
    _, trackers = windows(4)

    def sample(seed: int) -> torch.Tensor:
        return upper.sample(trackers, steps=5, generator=torch.Generator().manual_seed(seed))

    torch.testing.assert_close(sample(0), sample(0), atol=0, rtol=0)
    assert not torch.allclose(sample(0), sample(1))


# --- denoisers --------------------------------------------------------------------------------


def test_a_fresh_denoiser_predicts_the_latent_mean():
    denoiser = LatentDenoiser(DenoiserConfig(**TINY_DENOISER))  # AdaLN-Zero and a zero output
    x_t, (_, trackers) = torch.randn(3, 20, C), windows()
    assert torch.equal(denoiser(x_t, torch.tensor([0, 500, 999]), trackers), torch.zeros(3, 20, C))


def test_the_lower_denoiser_depends_on_the_upper_latent():
    upper_net, lower = denoisers()
    _, trackers = windows()
    x_t, t = torch.randn(3, 20, C), torch.tensor([10, 500, 999])
    upper = torch.randn(3, 20, C)
    changed = upper.clone()
    changed[0, 5] += 1.0  # one frame of one window
    out, other = lower(x_t, t, trackers, upper), lower(x_t, t, trackers, changed)
    assert not torch.allclose(out[0], other[0]) and torch.equal(out[1:], other[1:])
    assert not torch.allclose(lower(x_t, t, trackers + 0.5, upper), out)  # and on the trackers
    with pytest.raises(ValueError, match="takes an upper latent"):
        lower(x_t, t, trackers)
    with pytest.raises(ValueError, match="takes no upper latent"):
        upper_net(x_t, t, trackers, upper)


# --- the composed predictor -------------------------------------------------------------------


def test_the_predictor_chains_upper_lower_and_decoder():
    sage = predictor()
    _, trackers = windows(5)
    with torch.no_grad():
        out = sage(trackers)
    assert out.shape == (5, 20, NUM_JOINTS, 6) and torch.isfinite(out).all()

    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        upper = sage.upper.sample(trackers, steps=5, generator=generator)
        lower = sage.lower.sample(trackers, upper, steps=5, generator=generator)
        torch.testing.assert_close(out, sage.decoder(upper, lower, trackers))
    assert not sage.train().training and not sage.upper.training  # stays in eval mode


def test_the_predictor_is_reproducible_from_its_seed():
    sage = predictor()
    _, trackers = windows(2)
    with torch.no_grad():
        first, second = sage(trackers), sage(trackers)
        assert not torch.allclose(first, second)  # the generator advances from call to call
        sage.reseed()
        torch.testing.assert_close(sage(trackers), first, atol=0, rtol=0)
        torch.testing.assert_close(predictor()(trackers), first, atol=0, rtol=0)
        assert not torch.allclose(predictor(seed=1)(trackers), first)


def test_shared_noise_makes_the_predictor_a_deterministic_map_of_the_trackers():
    _, trackers = windows(2)
    # float64: batch sizes reassociate sums differently, and 5 DDIM steps amplify that; in float32
    # it reaches 1e-5 on some CPUs, in float64 it stays near 1e-13 on any
    trackers = trackers.double()
    same = trackers[:1].expand(3, -1, -1, -1)  # one window three times in a batch
    fresh, shared = predictor().double(), predictor().double()
    shared.noise = "shared"
    with torch.no_grad():
        apart = fresh(same)
        sampling = (apart[0] - apart[1]).abs().max()  # each window its own noise
        assert sampling > 0.1
        together = shared(same)
        # equal up to float64 reassociation: a millionth of what separates two samples bounds it
        bound = dict(atol=1e-6 * float(sampling), rtol=0)
        torch.testing.assert_close(together[0], together[2], **bound)
        torch.testing.assert_close(shared(same), together, atol=0, rtol=0)  # every call alike
        torch.testing.assert_close(shared(trackers[:1])[0], together[0], **bound)
    with pytest.raises(ValueError, match="noise must be one of"):
        SagePredictor(shared.upper, shared.lower, shared.decoder, noise="per-sequence")


def test_networks_that_do_not_chain_fail_clearly():
    upper, lower = denoisers()
    wide = FullBodyDecoder(FullBodyDecoderConfig(latent_dim=2 * C, width=16, heads=2, layers=1))
    with pytest.raises(ValueError, match="latent sizes: upper 8, lower 8, decoder 16"):
        check_compatible(upper, lower, wide)
    decoder = FullBodyDecoder(FullBodyDecoderConfig(latent_dim=C, width=16, heads=2, layers=1))
    with pytest.raises(ValueError, match="the lower denoiser takes a 0-value upper latent"):
        check_compatible(upper, upper, decoder)


def test_dead_codes_restart_on_encoder_outputs():
    vq = VectorQuantizer(8, 2, beta=0.25, restart_after=2)
    with torch.no_grad():
        vq.codebook.weight.copy_(torch.arange(16.0).view(8, 2))
    z_e = torch.tensor([[[0.1, 0.9], [2.2, 2.8]]])  # always codes 0 and 1
    vq(z_e)
    assert torch.equal(vq.codebook.weight[2:], torch.arange(4.0, 16.0).view(6, 2))  # 1 step: kept
    stats = vq(z_e)[3]
    assert float(stats["restarted"]) == 6
    moved = vq.codebook.weight[2:]
    assert all(any(torch.equal(code, row) for row in z_e[0]) for code in moved)
    assert "restarted" not in vq.eval()(z_e)[3]  # only while training


@pytest.mark.parametrize("kind", ["vqvae", "tmt"])
def test_the_raw_latent_is_the_tokenizers_quantised_latent(kind):
    tokenizer = SageTokenizers(SageTokenizerConfig(**TINY_TOKENIZER, tokenizer=kind)).lower.eval()
    motion, trackers = windows()
    torch.testing.assert_close(
        tokenizer.raw_latent(motion, trackers), tokenizer(motion, trackers).f_hat
    )
