"""The TMT VQ-VAE: shapes, encode/decode consistency, gradients, tracker decoder, the S1 preset."""

from __future__ import annotations

from dataclasses import asdict

import pytest
import torch
import torch.nn.functional as F

from mmar.models import MotionTokenizer, TokenizerConfig
from mmar.models.dropout import Dropout, dropout
from mmar.models.transformer import SelfAttention, sinusoidal_positions
from tests.conftest import TINY_TOKENIZER

SCHEDULES = [(5, 10, 20), (10, 20), (2, 5, 10, 20), (20,)]


def make(**overrides) -> MotionTokenizer:
    return MotionTokenizer(TokenizerConfig(**{**TINY_TOKENIZER, **overrides}))


def window(batch: int = 2, joints: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(batch, 20, 22, 6), torch.randn(batch, 20, joints, 18)


@pytest.mark.parametrize("scales", SCHEDULES)
@pytest.mark.parametrize("continuous", [False, True])
def test_shapes(scales, continuous):
    tokenizer = make(scales=scales, continuous=continuous, tracker_joints=4)
    motion, trackers = window(joints=4)
    out = tokenizer(motion, trackers)
    assert out.recon.shape == motion.shape
    assert out.f_hat.shape == (2, 20, 8) and out.vq_loss.shape == ()
    assert [index.shape[:2] for index in out.indices] == [(2, t) for t in scales]
    assert tokenizer.next_scale_inputs(out.indices).shape == (2, sum(scales) - scales[0], 8)


@pytest.mark.parametrize("continuous", [False, True])
def test_encode_then_indices_to_fhat_reproduce_the_forward_pass(continuous):
    tokenizer = make(continuous=continuous).eval()
    motion, trackers = window()
    with torch.no_grad():
        out = tokenizer(motion, trackers)
        indices = tokenizer.encode(motion, trackers)
        f_hat = tokenizer.indices_to_fhat(indices)
        recon = tokenizer.decode(f_hat, trackers)
    assert all(torch.equal(a, b) for a, b in zip(indices, out.indices, strict=True))
    assert torch.equal(f_hat, out.f_hat)
    assert torch.equal(recon, out.recon)


@pytest.mark.parametrize("scales", SCHEDULES)
@pytest.mark.parametrize("continuous", [False, True])
def test_every_parameter_gets_a_gradient(scales, continuous):
    tokenizer = make(scales=scales, continuous=continuous).train()
    motion, trackers = window()
    out = tokenizer(motion, trackers)
    (F.smooth_l1_loss(out.recon, motion) + 0.25 * out.vq_loss).backward()
    for name, parameter in tokenizer.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_continuous_variant_has_no_codebook():
    tokenizer = make(continuous=True)
    names = [name for name, _ in tokenizer.named_parameters()]
    assert tokenizer.quantizer.codebook is None and not any("codebook" in n for n in names)
    assert make().quantizer.codebook.weight.shape == (16, 8)
    out = tokenizer(*window())
    assert out.vq_loss == 0 and out.indices[0].shape == (2, 5, 8)


def test_the_decoder_conditions_on_the_trackers_unless_disabled():
    motion, trackers = window()
    other = torch.randn_like(trackers)
    with_trackers = make().eval()
    f_hat = with_trackers.indices_to_fhat(with_trackers.encode(motion))
    assert not torch.allclose(
        with_trackers.decode(f_hat, trackers), with_trackers.decode(f_hat, other)
    )
    with pytest.raises(ValueError, match="takes the trackers"):
        with_trackers.decode(f_hat)
    without = make(decoder_trackers=False).eval()
    assert without.tracker_proj is None and without.decoder.proj.in_features == 8
    assert torch.equal(without.decode(f_hat, trackers), without.decode(f_hat))
    assert without(motion).recon.shape == motion.shape


def test_logits_to_fhat_delegates_with_sampling_options():
    tokenizer = make()
    logits = [torch.randn(1, t, 16) for t in tokenizer.config.scales]
    seeded = [torch.Generator().manual_seed(0) for _ in range(2)]
    draws = [tokenizer.logits_to_fhat(logits, mode="sample", generator=g, top_k=4) for g in seeded]
    assert torch.equal(*draws)
    argmax = [F.one_hot(x.argmax(-1), 16).float() for x in logits]
    assert torch.equal(tokenizer.logits_to_fhat(argmax), tokenizer.logits_to_fhat(logits))


def test_positions_are_sine_tables_and_break_time_symmetry():
    table = sinusoidal_positions(20, 6)
    assert torch.equal(table[0], torch.tensor([0.0, 1, 0, 1, 0, 1]))
    torch.testing.assert_close(table[3, 2], torch.sin(torch.tensor(3 * 1e4 ** (-2 / 6))))
    tokenizer = make().eval()
    motion = torch.randn(1, 1, 22, 6).expand(1, 20, 22, 6)
    latents = tokenizer.to_code(tokenizer.encoder(motion.flatten(2)))
    assert not torch.allclose(latents[:, 0], latents[:, 1])  # equal frames, different positions


def test_config_round_trips_through_a_dict():
    tokenizer = make(scales=(10, 20), distance="l2")
    config = TokenizerConfig(**asdict(tokenizer.config))
    assert config == tokenizer.config and config.quantizer_config().scales == (10, 20)
    restored = MotionTokenizer(config)
    restored.load_state_dict(tokenizer.state_dict())
    motion, trackers = window()
    assert torch.equal(
        restored.eval()(motion, trackers).recon, tokenizer.eval()(motion, trackers).recon
    )


def test_bad_configs_and_inputs_are_named():
    with pytest.raises(ValueError, match="finest scale must be the window 20"):
        TokenizerConfig(scales=(5, 10))
    with pytest.raises(ValueError, match="multiple of heads"):
        TokenizerConfig(width=30, heads=4)
    with pytest.raises(
        ValueError, match=r"TokenizerConfig: sizes must be >= 1, got \{'dec_layers': 0\}"
    ):
        TokenizerConfig(dec_layers=0)
    tokenizer = make()
    with pytest.raises(ValueError, match=r"expected motion \[B, 20, 22, 6\]"):
        tokenizer.encode(torch.zeros(1, 20, 132))
    with pytest.raises(ValueError, match=r"expected trackers \[B, 20, 3, 18\]"):
        tokenizer(*window(joints=4))


def test_the_stacks_and_codebook_start_as_released():
    """N(0, 0.02) Linear weights and zero biases inside both stacks, LayerNorms at 1 and 0, the
    input Linear at PyTorch's default and the codebook at the embedding's N(0, 1)."""
    tokenizer = make(width=128, heads=4, code_dim=32, codebook_size=512)
    for stack in (tokenizer.encoder, tokenizer.decoder):
        block = stack.blocks[0]
        for linear in (block.attn.qkv, block.attn.proj, block.mlp[0], block.mlp[2]):
            assert linear.weight.std().item() == pytest.approx(0.02, rel=0.05)
            assert (linear.bias == 0).all()
        assert stack.out.weight.std().item() == pytest.approx(0.02, rel=0.05)
        assert (block.norm1.weight == 1).all() and (stack.norm.bias == 0).all()
        fan_in = stack.proj.in_features  # kaiming-uniform default: std 1 / sqrt(3 fan_in)
        assert stack.proj.weight.std().item() == pytest.approx((3 * fan_in) ** -0.5, rel=0.1)
    codebook = tokenizer.quantizer.codebook.weight
    assert codebook.std().item() == pytest.approx(1.0, rel=0.05)
    assert abs(codebook.mean().item()) < 0.05


def test_dropout_is_on_attention_residuals_and_the_decoder_embedding_only():
    tokenizer = make(dropout=0.5).train()
    encoder, decoder = tokenizer.encoder, tokenizer.decoder
    assert isinstance(decoder.embed_drop, Dropout) and decoder.embed_drop.p == 0.5
    assert isinstance(encoder.embed_drop, torch.nn.Identity)
    block = decoder.blocks[0]
    assert block.attn.dropout == 0.5 and block.drop.p == 0.5
    # the FFN hidden layer is not dropped: the second Linear sees the activation as it is
    seen = {}
    block.mlp[1].register_forward_hook(lambda m, a, out: seen.update(activation=out))
    block.mlp[2].register_forward_pre_hook(lambda m, args: seen.update(hidden=args[0]))
    motion, trackers = window()
    tokenizer(motion, trackers)
    assert torch.equal(seen["activation"], seen["hidden"])
    first, second = tokenizer(motion, trackers).recon, tokenizer(motion, trackers).recon
    assert not torch.equal(first, second)  # dropout acts in training mode
    tokenizer.eval()
    assert torch.equal(tokenizer(motion, trackers).recon, tokenizer(motion, trackers).recon)


def test_quantisation_stays_in_float32_under_autocast():
    """As released: the residual loop runs with autocast off, so bf16 training picks the codes
    a float32 pass picks."""
    tokenizer = make().eval()
    motion, _ = window()
    with torch.no_grad():
        latents = tokenizer._latents(motion)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = tokenizer.quantizer(latents.bfloat16())
    assert mixed.f_hat.dtype == torch.float32 and mixed.vq_loss.dtype == torch.float32
    # the bf16 input is itself rounded: the codes are those of the rounded latents in float32
    with torch.no_grad():
        rounded = tokenizer.quantizer(latents.bfloat16().float())
    assert all(torch.equal(a, b) for a, b in zip(rounded.indices, mixed.indices, strict=True))
    torch.testing.assert_close(rounded.f_hat, mixed.f_hat, rtol=0, atol=0)


def test_attention_dropping_on_the_cpu_attends_as_torchs_kernel_and_drops_weights():
    """The CPU path of a dropping SelfAttention (products, mmar's masks): with a p that rounds
    to a zero threshold nothing is dropped and it is torch's kernel's attention (float64); at
    p = 0.5 it drops about half of the attention weights, doubling the kept ones."""
    attn = SelfAttention(32, 4, dropout=2**-18).double()
    x = torch.randn(3, 7, 32, dtype=torch.float64)
    torch.testing.assert_close(attn.train()(x), attn.eval()(x))  # eval: torch's kernel
    attn.dropout = 0.5
    torch.manual_seed(1)
    out = attn.train()(x)
    torch.manual_seed(1)  # the forward's only draw is its mask
    kept = dropout(torch.ones(3, 4, 7, 7, dtype=torch.float64), 0.5)
    assert 0.4 < (kept == 0).double().mean() < 0.6 and set(kept.unique().tolist()) == {0.0, 2.0}
    q, k, v = attn.qkv(x).view(3, 7, 3, 4, -1).permute(2, 0, 3, 1, 4).unbind(0)
    weights = (q @ k.transpose(-1, -2) / 8**0.5).softmax(dim=-1)
    expected = attn.proj(((weights * kept) @ v).transpose(1, 2).reshape(3, 7, 32))
    torch.testing.assert_close(out, expected)
