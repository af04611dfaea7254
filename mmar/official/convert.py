"""The release's three state dicts as mmar's modules: sizes read off the tensors, then a
rename-and-reshape checked key by key.

Each network has a table ``release key -> Rule`` built from the sizes: the mmar key it becomes
(``sos_token [1, 1, C]`` -> ``sac.start [C]``; the VQ-VAE's separate query/key/value -> one fused
``qkv``), or a constant buffer that must hold the value the release constructs (sine tables,
the block-causal mask, the scale ids, the zero key bias), or an entry mmar drops (the phi conv a
3-scale schedule never uses, the codebook-usage statistic). A key the table lacks, a key the file
lacks and a shape off the table are each an error naming the file and the key.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mmar.layout import TRACKER_DIM
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.quantizer import phi_index
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
from mmar.models.transformer import sinusoidal_positions

POSE_DIM = 22 * 6
RELEASE_PHIS = 4  # the release always builds four phi convs and picks one per scale


class OfficialWeightsError(ValueError):
    """A release file that is missing, damaged or not what the import was asked for."""


@dataclass(frozen=True)
class Rule:
    target: str | None  # the mmar key; None: a constant checked by ``check``, or dropped
    shape: tuple[int, ...]  # the tensor's shape in the release file
    part: int | None = None  # which third of the fused qkv target this is
    check: Callable[[Tensor], bool] | None = None  # a buffer must hold what the release constructs
    why: str = ""  # what the check or the drop is about, for the error


def release_phi(k: int, num_scales: int) -> int:
    """The release's conv of scale ``k``: the nearest of 4 ticks in [1/12, 11/12] to k / (K - 1)."""
    if num_scales == 1:
        return 0
    ticks = np.linspace(1 / 3 / RELEASE_PHIS, 1 - 1 / 3 / RELEASE_PHIS, RELEASE_PHIS)
    return int(np.argmin(np.abs(ticks - k / (num_scales - 1))))


# --- reading sizes off the tensors ------------------------------------------------------------


def shape_of(state: Mapping[str, Tensor], key: str, path: Path, ndim: int) -> tuple[int, ...]:
    tensor = state.get(key)
    if not isinstance(tensor, Tensor):
        raise OfficialWeightsError(f"{path}: key {key!r} missing (not a release file of this kind)")
    if tensor.ndim != ndim:
        raise OfficialWeightsError(
            f"{path}: key {key!r} has shape {list(tensor.shape)}, expected {ndim} dimensions"
        )
    return tuple(tensor.shape)


def count_indexed(state: Mapping[str, Tensor], pattern: str) -> int:
    """How many ``i`` match ``pattern`` (a regex with one group); they must be 0..n-1."""
    found = {int(m.group(1)) for key in state if (m := re.fullmatch(pattern, key))}
    return len(found) if found == set(range(len(found))) else -1


def tracker_joints(values: int, path: Path, key: str) -> int:
    if values % TRACKER_DIM:
        raise OfficialWeightsError(
            f"{path}: {key!r} takes {values} tracker values, not a multiple of {TRACKER_DIM}"
        )
    return values // TRACKER_DIM


def _layers(state: Mapping[str, Tensor], prefix: str, path: Path) -> int:
    layers = count_indexed(state, re.escape(prefix) + r"(\d+)\..*")
    if layers < 1:
        raise OfficialWeightsError(f"{path}: no consecutive layers {prefix}0, {prefix}1, ...")
    return layers


# --- the VQ-VAE --------------------------------------------------------------------------------


def tokenizer_config(
    state: Mapping[str, Tensor], path: Path, scales: tuple[int, ...], heads: int, window: int
) -> TokenizerConfig:
    width, pose = shape_of(state, "emb.weight", path, 2)
    if pose != POSE_DIM:
        raise OfficialWeightsError(f"{path}: 'emb.weight' takes {pose} values, not 22 x 6")
    code_dim, _ = shape_of(state, "quant_emb.weight", path, 2)
    codebook, _ = shape_of(state, "quantizer.embedding.weight", path, 2)
    hidden, _ = shape_of(state, "encoder_stacks.0.blocks.0.mlp.0.weight", path, 2)
    _, sparse = shape_of(state, "up_sparse.weight", path, 2)
    hits, _ = shape_of(state, "quantizer.ema_vocab_hit_SV", path, 2)
    if hits != len(scales):
        raise OfficialWeightsError(
            f"{path}: the quantizer counts {hits} scales, the VAR file's schedule {scales} has "
            f"{len(scales)}: the VQ-VAE and VAR files do not belong together"
        )
    for stack in ("encoder_stacks", "decoder_stacks"):
        if count_indexed(state, stack + r"\.(\d+)\..*") != 1:
            raise OfficialWeightsError(f"{path}: expected one {stack}.0, found another layout")
    try:
        return TokenizerConfig(
            code_dim=code_dim, codebook_size=codebook, scales=scales, width=width, heads=heads,
            enc_layers=_layers(state, "encoder_stacks.0.blocks.", path),
            dec_layers=_layers(state, "decoder_stacks.0.blocks.", path),
            ffn_ratio=hidden // width, tracker_joints=tracker_joints(sparse, path, "up_sparse"),
            window=window, dropout=0.1,  # the published training dropout (not in the weights)
        )  # fmt: skip
    except ValueError as err:
        raise OfficialWeightsError(f"{path}: sizes that mmar cannot build: {err}") from err


def _stack_rules(release: str, ours: str, layers: int, width: int, hidden: int) -> dict[str, Rule]:
    table = sinusoidal_positions(2048, width)[None]
    rules = {
        f"{release}.pos.0.pe": Rule(None, (1, 2048, width), check=lambda t: torch.equal(t, table),
                                    why="the sine position table"),
        f"{release}.ln_f.weight": Rule(f"{ours}.norm.weight", (width,)),
        f"{release}.ln_f.bias": Rule(f"{ours}.norm.bias", (width,)),
        f"{release}.head.weight": Rule(f"{ours}.out.weight", (width, width)),
    }  # fmt: skip
    for i in range(layers):
        src, dst = f"{release}.blocks.{i}", f"{ours}.blocks.{i}"
        for name, norm in (("ln1", "norm1"), ("ln2", "norm2")):
            rules[f"{src}.{name}.weight"] = Rule(f"{dst}.{norm}.weight", (width,))
            rules[f"{src}.{name}.bias"] = Rule(f"{dst}.{norm}.bias", (width,))
        for part, name in enumerate(("query", "key", "value")):
            rules[f"{src}.attn.{name}.weight"] = Rule(
                f"{dst}.attn.qkv.weight", (width, width), part
            )
            rules[f"{src}.attn.{name}.bias"] = Rule(f"{dst}.attn.qkv.bias", (width,), part)
        for name, shape in (("attn.proj", (width, width)), ("mlp.0", (hidden, width)),
                            ("mlp.2", (width, hidden))):  # fmt: skip
            rules[f"{src}.{name}.weight"] = Rule(f"{dst}.{name}.weight", shape)
            rules[f"{src}.{name}.bias"] = Rule(f"{dst}.{name}.bias", shape[:1])
    return rules


def _linear(release: str, ours: str, out: int, inp: int, bias: bool = True) -> dict[str, Rule]:
    rules = {f"{release}.weight": Rule(f"{ours}.weight", (out, inp))}
    if bias:
        rules[f"{release}.bias"] = Rule(f"{ours}.bias", (out,))
    return rules


def tokenizer_rules(c: TokenizerConfig) -> dict[str, Rule]:
    w, d, hidden = c.width, c.code_dim, c.ffn_ratio * c.width
    sparse = c.tracker_joints * c.tracker_dim
    rules = {
        **_linear("emb", "encoder.proj", w, POSE_DIM),
        **_stack_rules("encoder_stacks.0", "encoder", c.enc_layers, w, hidden),
        **_linear("quant_emb", "to_code", d, w),
        **_linear("up_sparse", "tracker_proj", d, sparse),
        **_linear("post_quant_emb", "decoder.proj", w, 2 * d),
        **_stack_rules("decoder_stacks.0", "decoder", c.dec_layers, w, hidden),
        **_linear("reg_body.0", "head.0", w, w),
        **_linear("reg_body.2", "head.2", POSE_DIM, w),
        "quantizer.embedding.weight": Rule("quantizer.codebook.weight", (c.codebook_size, d)),
        "quantizer.ema_vocab_hit_SV": Rule(None, (len(c.scales), c.codebook_size),
                                           why="a training statistic, not used by the model"),
    }  # fmt: skip
    # mmar builds one conv per used release conv: scale k's release conv goes to scale k's phi.
    num_scales, num_phi = len(c.scales), min(len(c.scales), c.phi_share)
    used = {
        release_phi(k, num_scales): phi_index(k, num_scales, num_phi) for k in range(num_scales)
    }
    for r in range(RELEASE_PHIS):
        for name, shape in (("weight", (d, d, 3)), ("bias", (d,))):
            target = f"quantizer.phis.{used[r]}.{name}" if r in used else None
            rules[f"quantizer.quant_resi.qresi_ls.{r}.{name}"] = Rule(
                target, shape, why=f"phi conv {r}, which no scale of {c.scales} uses"
            )
    return rules


# --- the VAR (MAN with SAC) --------------------------------------------------------------------


def generator_config(
    state: Mapping[str, Tensor], path: Path, scales: tuple[int, ...], args: Mapping
) -> MANConfig:
    *_, width = shape_of(state, "sos_token", path, 3)
    vocab, _ = shape_of(state, "head.weight", path, 2)
    _, code_dim = shape_of(state, "word_embed.weight", path, 2)
    _, sparse = shape_of(state, "cond_encoder.input_proj.weight", path, 2)
    _, heads, _, _ = shape_of(state, "blocks.0.attn.scale_mul_1H11", path, 4)
    hidden, _ = shape_of(state, "blocks.0.ffn.fc1.weight", path, 2)
    # What the weights do not show comes from the training command's args (its defaults if absent).
    try:
        return MANConfig(
            depth=_layers(state, "blocks.", path), width=width, heads=heads, codebook_size=vocab,
            code_dim=code_dim, scales=scales, mlp_ratio=hidden / width,
            tracker_joints=tracker_joints(sparse, path, "cond_encoder.input_proj"),
            adaln_gamma=float(args.get("alng", 1e-3)), adaln_scale=float(args.get("aln", 0.5)),
            head_scale=float(args.get("hd", 0.02)),
        )  # fmt: skip
    except ValueError as err:
        raise OfficialWeightsError(f"{path}: sizes that mmar cannot build: {err}") from err


def _block_causal(scales: tuple[int, ...]) -> Tensor:
    levels = torch.tensor([k for k, t in enumerate(scales) for _ in range(t)])
    allowed = levels[None, :] <= levels[:, None]
    return torch.zeros(allowed.shape).masked_fill(~allowed, -math.inf)[None, None]


def generator_rules(c: MANConfig) -> dict[str, Rule]:
    w, length, hidden = c.width, c.length, round(c.mlp_ratio * c.width)
    levels = torch.tensor([[k for k, t in enumerate(c.scales) for _ in range(t)]])
    mask = _block_causal(c.scales)
    rules = {
        "sos_token": Rule("sac.start", (1, 1, w)),
        "pos_start": Rule("start_pos", (1, c.scales[0], w)),
        "pos_1LC": Rule("pos_embed", (1, length, w)),
        "lvl_1L": Rule(None, (1, length), check=lambda t: torch.equal(t, levels),
                       why="the scale index of each position"),
        "attn_bias_for_masking": Rule(None, (1, 1, length, length),
                                      check=lambda t: torch.equal(t, mask),
                                      why="the block-causal mask (0 where allowed, -inf elsewhere)"),
        **_linear("word_embed", "input_proj", w, c.code_dim),
        **_linear("cond_encoder.input_proj", "sac.encoder.embed", w, c.tracker_joints * TRACKER_DIM),
        "lvl_embed.weight": Rule("level_embed.weight", (len(c.scales), w)),
        **_linear("head_nm.ada_lin.1", "head_norm.ada.1", 2 * w, w),
        **_linear("head", "head", c.codebook_size, w),
    }  # fmt: skip
    for conv in (0, 2):
        rules[f"cond_encoder.body.{conv}.weight"] = Rule(f"sac.encoder.temporal.{conv}.weight",
                                                         (w, w, 3))  # fmt: skip
        rules[f"cond_encoder.body.{conv}.bias"] = Rule(f"sac.encoder.temporal.{conv}.bias", (w,))
    for i in range(c.depth):
        src = dst = f"blocks.{i}"
        rules.update({
            f"{src}.attn.scale_mul_1H11": Rule(f"{dst}.attn.log_temperature", (1, c.heads, 1, 1)),
            f"{src}.attn.q_bias": Rule(f"{dst}.attn.q_bias", (w,)),
            f"{src}.attn.v_bias": Rule(f"{dst}.attn.v_bias", (w,)),
            f"{src}.attn.zero_k_bias": Rule(None, (w,), check=lambda t: not t.any(),
                                            why="the key bias, zero by construction"),
            f"{src}.attn.mat_qkv.weight": Rule(f"{dst}.attn.qkv.weight", (3 * w, w)),
            **_linear(f"{src}.attn.proj", f"{dst}.attn.proj", w, w),
            **_linear(f"{src}.ffn.fc1", f"{dst}.mlp.0", hidden, w),
            **_linear(f"{src}.ffn.fc2", f"{dst}.mlp.2", w, hidden),
            **_linear(f"{src}.ada_lin.1", f"{dst}.ada.1", 6 * w, w),
        })  # fmt: skip
    return rules


# --- the refiner -------------------------------------------------------------------------------


def refiner_config(state: Mapping[str, Tensor], path: Path) -> RefinerConfig:
    _, per_direction = shape_of(state, "refine_net.weight_hh_l0", path, 2)
    _, inputs = shape_of(state, "refine_net.weight_ih_l0", path, 2)
    if inputs != POSE_DIM:
        raise OfficialWeightsError(f"{path}: the GRU takes {inputs} values, not 22 x 6")
    bidirectional = "refine_net.weight_ih_l0_reverse" in state
    layers = count_indexed(state, r"refine_net\.weight_ih_l(\d+)(?:_reverse)?")
    if layers < 1:
        raise OfficialWeightsError(f"{path}: no consecutive GRU layers refine_net.*_l0, _l1, ...")
    hidden = per_direction * (2 if bidirectional else 1)
    return RefinerConfig(hidden=hidden, layers=layers, bidirectional=bidirectional, dropout=0.1)


def refiner_rules(c: RefinerConfig) -> dict[str, Rule]:
    h, gates = c.hidden_per_direction, 3 * c.hidden_per_direction
    directions = ("", "_reverse") if c.bidirectional else ("",)
    rules = _linear("linear", "head", POSE_DIM, c.hidden)
    for layer in range(c.layers):
        inputs = POSE_DIM if layer == 0 else c.hidden
        for suffix in directions:
            for name, shape in (("weight_ih", (gates, inputs)), ("weight_hh", (gates, h)),
                                ("bias_ih", (gates,)), ("bias_hh", (gates,))):  # fmt: skip
                key = f"{name}_l{layer}{suffix}"
                rules[f"refine_net.{key}"] = Rule(f"gru.{key}", shape)
    return rules


# --- applying a table --------------------------------------------------------------------------


def apply_rules(
    state: Mapping[str, Tensor], rules: Mapping[str, Rule], target: Mapping[str, Tensor], path: Path
) -> dict[str, Tensor]:
    """mmar's state dict from the release's: every key checked, then renamed and reshaped.

    ``target`` is a freshly built mmar model's state dict: its shapes, and the values of the
    buffers no release key sets (mmar's codebook-usage statistics start at zero).
    """
    missing = [key for key in rules if key not in state]
    unexpected = [key for key in state if key not in rules]
    if missing or unexpected:
        problems = [f"key {k!r} missing" for k in missing[:3]]
        problems += [f"unexpected key {k!r}" for k in unexpected[:3]]
        more = len(missing) + len(unexpected) - len(problems)
        raise OfficialWeightsError(
            f"{path}: {'; '.join(problems)}{f' (and {more} more)' if more > 0 else ''}"
        )
    out, parts = {}, {}
    for key, rule in rules.items():
        tensor = state[key]
        if not isinstance(tensor, Tensor) or tuple(tensor.shape) != rule.shape:
            found = list(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
            raise OfficialWeightsError(
                f"{path}: key {key!r} is {found}, expected {list(rule.shape)}"
            )
        if rule.check is not None and not rule.check(tensor):
            raise OfficialWeightsError(f"{path}: key {key!r} does not hold {rule.why}")
        if rule.target is None:
            continue
        if not tensor.dtype.is_floating_point:
            raise OfficialWeightsError(f"{path}: key {key!r} is {tensor.dtype}, expected floats")
        if not torch.isfinite(tensor).all():
            raise OfficialWeightsError(f"{path}: key {key!r} holds NaN or Inf")
        if rule.part is None:
            out[rule.target] = tensor.detach().float().reshape(target[rule.target].shape)
        else:
            parts.setdefault(rule.target, {})[rule.part] = tensor.detach().float()
    for key, by_part in parts.items():
        out[key] = torch.cat([by_part[i] for i in range(3)]).reshape(target[key].shape)
    untouched = set(target) - set(out)
    return {**{k: target[k] for k in untouched}, **out}


def convert(
    config, rules: Mapping[str, Rule], state: Mapping[str, Tensor], path: Path
) -> nn.Module:
    """The mmar model ``config`` describes, loaded from ``state`` checked against ``rules``."""
    model_cls = {TokenizerConfig: MotionTokenizer, MANConfig: MotionAutoregressiveNetwork,
                 RefinerConfig: MotionRefiner}[type(config)]  # fmt: skip
    model = model_cls(config)
    model.load_state_dict(apply_rules(state, rules, model.state_dict(), path))  # strict
    return model.eval().requires_grad_(False)
