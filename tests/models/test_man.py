"""MAN: masks by gradients, KV-cached generation, teacher forcing, SAC wiring, init and presets."""

from __future__ import annotations

import math

import pytest
import torch

from mmar.models import reduced_precision
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.quantizer import MultiScaleQuantizer, QuantizerConfig

SCALES = (5, 10, 20)
ONE_SCALE = (20,)
# Gates and head at full scale: with the release's near-zero init (AdaLN-zero) every block starts
# as the identity, and a broken mask or cache would hide below any tolerance.
TINY = dict(
    depth=2, width=32, heads=4, codebook_size=16, code_dim=8, adaln_gamma=1.0, head_scale=1.0
)
VARIANTS = {
    "block": {},
    "token": dict(scales=ONE_SCALE, mask="token"),
    "continuous": dict(continuous=True),
    "raw": dict(sac="raw"),
    "none": dict(sac="none"),
}


def make_man(**overrides) -> MotionAutoregressiveNetwork:
    return MotionAutoregressiveNetwork(MANConfig(**{**TINY, **overrides})).eval()


def quantizer_for(man: MotionAutoregressiveNetwork) -> MultiScaleQuantizer:
    c = man.config
    config = QuantizerConfig(c.code_dim, c.codebook_size, c.scales, continuous=c.continuous)
    quantizer = MultiScaleQuantizer(config)
    if quantizer.codebook is not None:
        torch.nn.init.normal_(quantizer.codebook.weight)  # distinct codes, so inputs carry signal
    return quantizer.eval()


def trackers(batch: int = 2) -> torch.Tensor:
    return torch.randn(batch, 20, 3, 18)


def split(per_position: torch.Tensor, scales: tuple[int, ...]) -> list[torch.Tensor]:
    return list(per_position.split(scales, dim=1))


def input_grad_norms(man, loss_of_logits) -> torch.Tensor:
    """|d loss / d scale_inputs| per input position."""
    c = man.config
    inputs = torch.randn(2, c.length - c.num_start, c.code_dim, requires_grad=True)
    loss_of_logits(man(trackers(), inputs)).backward()
    return inputs.grad.abs().sum(dim=(0, 2))


@pytest.mark.parametrize("k", range(3))
def test_block_mask_hides_finer_scales(k):
    man = make_man()
    ends = [5, 15, 35]
    grads = input_grad_norms(man, lambda logits: logits[:, ends[k] - SCALES[k] : ends[k]].sum())
    # scale_inputs position j is sequence position 5 + j: the inputs of scales 2 and 3.
    seen = torch.arange(5, 35) < ends[k]
    assert (grads[~seen] == 0).all()
    assert (grads[seen] > 0).all()


@pytest.mark.parametrize("i", [0, 7, 19])
def test_token_mask_hides_later_positions(i):
    man = make_man(**VARIANTS["token"])
    grads = input_grad_norms(man, lambda logits: logits[:, i].sum())
    # Input j (the code of token j) sits at position j + 1: output i sees inputs j < i only.
    seen = torch.arange(19) < i
    assert (grads[~seen] == 0).all()
    assert (grads[seen] > 0).all()


@pytest.mark.parametrize(
    ("variant", "guidance"),
    [("block", 1.0), ("block", 2.5), ("token", 1.0), ("token", 2.5), ("continuous", 1.0)],
)
def test_kv_cache_equals_full_recomputation(variant, guidance):
    man = make_man(**VARIANTS[variant])
    quantizer, x = quantizer_for(man), trackers()
    decoding = dict(mode="soft", tau=0.5, guidance=guidance)
    cached = man.rollout(x, quantizer, **decoding)
    full = man.rollout(x, quantizer, **decoding, use_cache=False)
    torch.testing.assert_close(cached.outputs, full.outputs, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cached.f_hat, full.f_hat, rtol=1e-4, atol=1e-5)
    assert cached.f_hat.shape == (2, 20, 8)
    assert cached.outputs.shape == (2, man.config.length, man.config.out_dim)


@pytest.mark.parametrize("variant", VARIANTS)
def test_argmax_generation_equals_teacher_forcing_on_its_tokens(variant):
    man = make_man(**VARIANTS[variant])
    quantizer, x = quantizer_for(man), trackers()
    rollout = man.rollout(x, quantizer, mode="argmax")
    outputs = rollout.outputs
    tokens = split(outputs if man.config.continuous else outputs.argmax(-1), man.config.scales)
    torch.testing.assert_close(rollout.f_hat, quantizer.indices_to_fhat(tokens))
    forced = man(x, man.teacher_inputs(quantizer, tokens))
    torch.testing.assert_close(forced, outputs, rtol=1e-4, atol=1e-5)


def test_generation_follows_the_trackers():
    man = make_man()
    quantizer, x = quantizer_for(man), trackers()
    a = man.generate(x, quantizer, mode="soft")
    b = man.generate(x + 0.5 * torch.randn_like(x), quantizer, mode="soft")
    assert not torch.allclose(a, b, atol=1e-4)


def test_guidance_blends_the_unconditional_branch():
    man = make_man()
    quantizer, x = quantizer_for(man), trackers()
    other = trackers()
    run = lambda t, g: man.rollout(t, quantizer, mode="soft", guidance=g).outputs  # noqa: E731
    # g = 0 is the unconditional model: it ignores the trackers altogether.
    torch.testing.assert_close(run(x, 0.0), run(other, 0.0))
    # The first scale depends on nothing generated, so there the blend is exactly linear.
    cond, uncond = run(x, 1.0)[:, :5], run(x, 0.0)[:, :5]
    torch.testing.assert_close(run(x, 3.0)[:, :5], uncond + 3.0 * (cond - uncond))


def block_inputs(man, x) -> torch.Tensor:
    """What the first block receives: the embedded token inputs ``[B, L, W]``."""
    captured = []
    hook = man.blocks[0].register_forward_pre_hook(lambda _, args: captured.append(args[0]))
    inputs = torch.zeros(x.shape[0], man.config.length - 5, man.config.code_dim)
    man(x, inputs)
    hook.remove()
    return captured[0]


def test_no_sac_removes_the_per_scale_path():
    latent, none = make_man(), make_man(sac="none")
    assert none.sac.align is None and latent.sac.align is not None
    assert not any("align" in name for name, _ in none.named_modules())
    x = trackers()
    changed = x.clone()
    changed[:, 18:] += 1.0  # only the last two frames
    delta_latent = block_inputs(latent, changed) - block_inputs(latent, x)
    delta_none = block_inputs(none, changed) - block_inputs(none, x)
    # Without SAC the trackers reach the network only through the AdaLN condition: no token
    # input moves, not even the first scale's (the release's start token carries no trackers).
    assert (delta_none == 0).all()
    # With SAC each position moves with the trackers near its own time: the late positions of
    # every scale move, the early positions of the finer scales do not.
    moved = delta_latent.abs().amax(dim=(0, 2)) > 1e-6
    assert moved[[4, 14, 34]].all()
    assert not moved[[5, 15]].any()
    assert not torch.allclose(delta_latent[:, 0], delta_latent[:, 4])


def test_seeded_sampling_is_reproducible():
    man = make_man()
    quantizer, x = quantizer_for(man), trackers()

    def sample(seed: int) -> torch.Tensor:
        generator = torch.Generator().manual_seed(seed)
        return man.generate(x, quantizer, mode="sample", top_k=8, generator=generator)

    torch.testing.assert_close(sample(1), sample(1), rtol=0, atol=0)
    assert not torch.allclose(sample(1), sample(2))


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_parameter_gets_a_gradient(variant):
    # No condition dropout: a fully dropped batch would leave SAC without a gradient.
    man = make_man(**VARIANTS[variant], cond_dropout=0.0).train()
    c = man.config
    out = man(trackers(), torch.randn(2, c.length - c.num_start, c.code_dim))
    out.square().mean().backward()
    missing = [n for n, p in man.named_parameters() if p.grad is None or not p.grad.any()]
    assert not missing


def bf16_gradients(man) -> dict[str, torch.Tensor]:
    c = man.config
    torch.manual_seed(0)
    inputs = torch.randn(2, c.length - c.num_start, c.code_dim)
    man.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = man(trackers(), inputs)
    out.float().square().mean().backward()
    return {n: p.grad.clone() for n, p in man.named_parameters()}


def test_bf16_cpu_training_gives_torchs_gradients(monkeypatch):
    # mmar.models.reduced_precision: a bf16 CPU training step attends with products (torch's CPU
    # kernels are slow for a bf16 backward at 35 tokens) and normalises q and k with its own
    # backward; the gradients must be torch's kernels' (the margin: bf16 rounding of the scores
    # and outputs, 5e-3 measured; a missing mask or scale moves them by far more).
    man = make_man(cond_dropout=0.0, drop_path=0.0).train()
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention

    def spy(*args, **kwargs):
        calls.append(torch.is_grad_enabled())
        return sdpa(*args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    product_grads = bf16_gradients(man)
    assert calls == []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        man(trackers(), torch.randn(2, man.config.length - man.config.num_start, 8))
    assert calls == [False] * man.config.depth  # inference: torch's kernel
    monkeypatch.setattr(reduced_precision, "training_dtype", lambda x: None)
    kernel_grads = bf16_gradients(man)
    assert len(calls) == 2 * man.config.depth
    for name, grad in kernel_grads.items():
        assert (product_grads[name] - grad).norm() <= 2e-2 * grad.norm() + 1e-12, name


def test_init_follows_the_release():
    man = MotionAutoregressiveNetwork(MANConfig(depth=4, width=64, heads=4, codebook_size=256))
    std = (1 / (3 * 64)) ** 0.5
    ada = man.blocks[1].ada[-1]
    assert ada.weight[:128].std().item() == pytest.approx(1e-3 * std, rel=0.15)  # gates: AdaLN-zero
    assert ada.weight[128:].std().item() == pytest.approx(0.5 * std, rel=0.15)
    assert (ada.bias == 0).all()
    assert man.head.weight.std().item() == pytest.approx(0.02 * std, rel=0.15)
    assert man.blocks[0].mlp[-1].weight.std().item() == pytest.approx(std / math.sqrt(8), rel=0.15)
    temperature = man.blocks[0].attn.log_temperature
    torch.testing.assert_close(temperature, torch.full_like(temperature, math.log(4)))
    assert [b.drop_rate for b in man.blocks] == pytest.approx([0, 1 / 180, 2 / 180, 3 / 180])


def test_no_weight_decay_spares_embeddings_biases_and_temperatures_but_not_the_start_token():
    man = make_man()
    exempt = man.no_weight_decay()
    assert {"start_pos", "pos_embed", "level_embed.weight"} <= exempt
    assert {"blocks.0.attn.log_temperature", "blocks.1.attn.q_bias", "head.bias"} <= exempt
    decayed = {n for n, _ in man.named_parameters()} - exempt
    assert {"blocks.0.attn.qkv.weight", "head.weight", "sac.encoder.embed.weight"} <= decayed
    assert "sac.start" in decayed  # the release decays its [1, 1, C] sos_token
    assert all(p.ndim >= 2 for n, p in man.named_parameters() if n in decayed - {"sac.start"})


def test_bad_configs_and_inputs_are_named():
    with pytest.raises(ValueError, match="mask='token' needs a single scale"):
        MANConfig(mask="token")
    with pytest.raises(ValueError, match="a single scale needs mask='token'"):
        MANConfig(scales=ONE_SCALE)
    with pytest.raises(ValueError, match="not divisible by heads"):
        MANConfig(width=30, heads=4)
    man = make_man()
    with pytest.raises(ValueError, match=r"scale_inputs must be \[2, 30, 8\]"):
        man(trackers(), torch.zeros(2, 35, 8))
    with pytest.raises(ValueError, match="quantizer scales"):
        man.generate(trackers(), quantizer_for(make_man(**VARIANTS["token"])))
