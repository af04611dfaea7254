"""MAN's fast inference path: equal to the exact path in float32, on random weights and on the
release's weights; bf16 / int8 actually reduced; ``auto`` decided once and cached.

Tolerance (float32): the fast path computes the same sums in another grouping (one stacked AdaLN
matmul instead of one per block, ``x * (t / |x|)`` for ``(x / |x|) * t``, fused multiply-adds), so
each value differs from the exact one by rounding alone: a few float32 ulps (6e-8 relative) per
operation, over the ~40 operations a value passes through at these depths. Values are of order 1
(logits at full gate and head scale, code vectors, 6D rotations), so 1e-5 absolute with 1e-5
relative is ~100x that rounding and far below any change a wrong mask, cache position or
modulation row would make (those move values by O(1); the exact path's own cached vs recomputed
outputs, tests/models/test_man.py, agree to the same 1e-5).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mmar.models import precision as precision_module
from mmar.models.fast import FUSED_BF16_BATCH, FastMAN, attend
from mmar.models.linears import FusedLinear
from mmar.models.motionmar import MotionMARPredictor
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
from tests.models.test_man import VARIANTS, make_man, quantizer_for, trackers

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("guidance", [1.0, 2.5])
@pytest.mark.parametrize("variant", VARIANTS)
def test_fast_fp32_equals_the_exact_path(variant, guidance):
    man = make_man(**VARIANTS[variant])
    quantizer, x = quantizer_for(man), trackers(3)
    decoding = dict(mode="soft", tau=0.5, guidance=guidance)
    exact = man.rollout(x, quantizer, **decoding)
    fast = man.rollout(x, quantizer, **decoding, engine=FastMAN(man))
    torch.testing.assert_close(fast.outputs, exact.outputs, **TOL)
    torch.testing.assert_close(fast.f_hat, exact.f_hat, **TOL)


def test_fast_argmax_picks_the_exact_tokens():
    man = make_man()
    quantizer, x = quantizer_for(man), trackers(8)
    exact = man.rollout(x, quantizer, mode="argmax")
    fast = man.rollout(x, quantizer, mode="argmax", engine=FastMAN(man))
    assert torch.equal(fast.outputs.argmax(-1), exact.outputs.argmax(-1))
    torch.testing.assert_close(fast.f_hat, exact.f_hat, **TOL)


def test_fast_path_is_not_the_exact_code():
    """The engine's own blocks run (a hook on MAN's blocks never fires), and they read MAN's
    weights: a changed weight changes both paths alike."""
    man = make_man()
    quantizer, x = quantizer_for(man), trackers()
    called = []
    hook = man.blocks[0].register_forward_hook(lambda *args: called.append(1))
    fast = man.rollout(x, quantizer, mode="soft", engine=FastMAN(man))
    hook.remove()
    assert not called
    with torch.no_grad():
        man.blocks[1].mlp[0].weight.mul_(2.0)
    changed = man.rollout(x, quantizer, mode="soft", engine=FastMAN(man))
    assert (changed.outputs - fast.outputs).abs().max() > 1e-2
    torch.testing.assert_close(
        changed.outputs, man.rollout(x, quantizer, mode="soft").outputs, **TOL
    )


def tiny_predictor(**options) -> MotionMARPredictor:
    torch.manual_seed(0)
    man = make_man()
    c = man.config
    tokenizer = MotionTokenizer(
        TokenizerConfig(
            codebook_size=c.codebook_size, code_dim=c.code_dim, width=32, heads=2, enc_layers=1,
            dec_layers=1,
        )
    ).eval()  # fmt: skip
    torch.nn.init.normal_(tokenizer.quantizer.codebook.weight)
    return MotionMARPredictor(tokenizer, man, dict(mode="soft", tau=1.0), **options)


def test_the_predictor_switches_paths_without_changing_its_state():
    predictor = tiny_predictor()
    keys = set(predictor.state_dict())
    x = trackers(4)
    exact = predictor(x)
    fast = predictor.set_inference(exact=False)(x)
    torch.testing.assert_close(fast, exact, **TOL)
    assert set(predictor.state_dict()) == keys  # the engine is no submodule
    assert torch.equal(predictor.set_inference(exact=True)(x), exact)
    with pytest.raises(ValueError, match="fast path"):
        predictor.set_inference(exact=True, precision="int8")


def test_the_predictor_rebuilds_its_engine_when_the_weights_change():
    predictor = tiny_predictor(exact=False)
    x = trackers()
    before = predictor(x)
    with torch.no_grad():
        predictor.man.head.weight.mul_(3.0)  # in place, as an optimiser step
    after = predictor(x)
    assert (after - before).abs().max() > 1e-3
    torch.testing.assert_close(after, predictor.set_inference(exact=True)(x), **TOL)


def test_fast_path_refuses_a_training_man():
    with pytest.raises(RuntimeError, match="eval"):
        FastMAN(make_man().train())


@pytest.mark.parametrize("precision", ["bf16", "int8"])
def test_reduced_precisions_run_reduced_and_stay_close(precision):
    """The linears really are bf16 / int8, and the decoded motion stays near the exact one.

    Bound: bf16 keeps 8 significant bits (relative rounding 2^-9 = 2e-3 per operand) and int8 per
    channel 1/254 of a row's largest weight; here (2 blocks, decoded values up to 0.3) the
    deviations measure 1.5e-3 (bf16) and 1.6e-3 (int8, whose decoder rounds to bf16 on a CPU with
    bf16 units), so 1e-2 leaves a 6x margin while a wrong row or scale (changes of the values' own
    size) still fails; the fp32 fast path stays within 1e-5.
    """
    predictor = tiny_predictor(exact=False, precision=precision)
    x = trackers(4)
    reduced = predictor(x)
    engine = predictor.fast.engine(predictor.man)
    if precision == "bf16":
        assert isinstance(engine.layers[0].fc2, FusedLinear)
        assert engine.layers[0].fc2.weight.dtype == torch.bfloat16
    else:
        assert "quantized" in type(engine.layers[0].fc2).__module__  # torch.ao's dynamic Linear
    exact = predictor.set_inference(exact=True)(x)
    deviation = (reduced - exact).abs().max()
    assert 0 < deviation < 1e-2


def test_auto_is_fp32_without_bf16_units(monkeypatch, tmp_path):
    monkeypatch.setenv("MMAR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(precision_module, "cpu_flags", lambda: frozenset({"avx2", "fma"}))
    monkeypatch.setattr(precision_module, "measure", pytest.fail)  # no timing at all
    assert precision_module.resolve("auto", make_man()) == "fp32"
    assert not (tmp_path / precision_module.CACHE_FILE).exists()


@pytest.mark.parametrize(("bf16_wins_at", "choice"), [((1, 64), "bf16"), ((1,), "fp32")])
def test_auto_measures_once_and_caches_the_choice(monkeypatch, tmp_path, bf16_wins_at, choice):
    monkeypatch.setenv("MMAR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(precision_module, "cpu_flags", lambda: frozenset({"avx512_bf16"}))
    calls = []

    def measured(man, precision):
        calls.append(precision)
        return {str(b): 1.0 if precision == "bf16" and b in bf16_wins_at else 2.0 for b in (1, 64)}

    monkeypatch.setattr(precision_module, "measure", measured)
    man = make_man()
    assert precision_module.resolve("auto", man) == choice
    assert precision_module.resolve("auto", man) == choice
    assert sorted(calls) == ["bf16", "fp32"]  # one measurement, then the cache
    cached = json.loads((tmp_path / precision_module.CACHE_FILE).read_text())
    (entry,) = cached.values()
    assert entry["choice"] == choice and set(entry["seconds"]) == {"fp32", "bf16"}
    assert precision_module.resolve("int8", man) == "int8"  # explicit choices are not measured
    with pytest.raises(ValueError, match="precision"):
        precision_module.resolve("fp16", man)


def test_measure_times_every_batch():
    seconds = precision_module.measure(make_man(), "fp32", batches=(1, 3), repeats=1)
    assert set(seconds) == {"1", "3"} and all(np.isfinite(list(seconds.values())))


# --- the release's weights (../shared/reference/official, as tests/official/test_parity.py) -----

from tests.official.test_parity import SETTINGS  # noqa: E402  (expected.json's decodings)


@pytest.fixture(scope="module")
def release(shared_dir):
    from mmar.official import convert_release
    from mmar.official.files import read_release

    folder = shared_dir / "reference" / "official"
    if not (folder / "expected.npz").is_file():
        pytest.skip(f"{folder} (official-checkpoint fixtures) not found")
    with np.load(folder / "expected.npz", allow_pickle=False) as arrays:
        expected = {k: torch.from_numpy(arrays[k]) for k in arrays.files}
    return convert_release(read_release(folder, "s1"), "s1"), expected


def assert_close_to_scale(actual: torch.Tensor, expected: torch.Tensor, bound: float) -> None:
    """``|actual - expected| <= bound * max(1, max |expected|)`` everywhere."""
    scale = max(1.0, expected.abs().max().item())
    deviation = (actual - expected).abs().max().item()
    assert deviation <= bound * scale, f"{deviation:.3g} > {bound:.3g} x {scale:.3g}"


@pytest.mark.parametrize("setting", SETTINGS)
def test_fast_path_reproduces_the_release(release, setting):
    """Each scale's logits and the decoded window as the release computes them, and the online
    protocol equal to the exact path's.

    Logits: 1e-5 of the largest logit (they reach 12 here: 1e-5 is 10 float32 ulps of it). A
    logit's rounding follows the size of the products that sum to it, i.e. of the largest
    activations, not of its own value; the fast path's oneDNN products sum in another order than
    the release's BLAS (~1e-6 of that size per product; the exact path is 4.8e-6 from the release),
    and guidance ``g`` weighs the two branches' errors by ``g + |1 - g|`` (2 at g = 1.5). The
    decoded values (of order 1) and online outputs keep the parity tests' 1e-5.
    """
    modules, expected = release
    tokenizer, man = modules["tokenizer"], modules["generator"]
    engine = FastMAN(man)
    trackers = expected["window_sparse"].view(1, 20, 3, 18)
    decoding = {"tau": 1.0, "top_k": 0, "guidance": 1.0, **SETTINGS[setting]}
    heads = []
    hook = engine.head.register_forward_hook(lambda module, args, out: heads.append(out))
    try:
        with torch.no_grad():
            rollout = man.rollout(trackers, tokenizer.quantizer, **decoding, engine=engine)
            decoded = tokenizer.decode(rollout.f_hat, trackers)
    finally:
        hook.remove()
    g = decoding["guidance"]
    for k, logits in enumerate(heads):
        reference = expected[f"window_ar_{setting}_logits_s{k}"]
        assert_close_to_scale(logits, reference, 1e-5 * (g + abs(1 - g)))
    torch.testing.assert_close(decoded, expected[f"window_ar_{setting}"], **TOL)

    from mmar.eval.protocol import online_predict

    sequence = expected["sparse_joints"]
    predictor = MotionMARPredictor(tokenizer, man, SETTINGS[setting])
    with torch.no_grad():
        exact = online_predict(predictor, sequence, window=20, batch_windows=64)
        fast = online_predict(predictor.set_inference(exact=False), sequence, 20, 64)
    torch.testing.assert_close(fast, exact, **TOL)
    torch.testing.assert_close(fast.flatten(1), expected[f"online_{setting}"], **TOL)


def test_the_reconstructor_switches_its_predictor():
    from mmar.bench.stream import _take
    from mmar.reconstructor import Reconstructor

    exact = Reconstructor(tiny_predictor(), None, (15, 20, 21))
    poses = _take(0.5, exact)
    whole = exact.reconstruct(poses)
    fast = Reconstructor(tiny_predictor(), None, (15, 20, 21), precision="fp32")
    assert fast.predictor.fast is not None and exact.predictor.fast is None
    np.testing.assert_allclose(fast.reconstruct(poses).rotations, whole.rotations, **TOL)
    assert exact.set_precision("exact").predictor.fast is None
    with pytest.raises(ValueError, match="no fast path"):
        Reconstructor(torch.nn.Identity(), None, (15, 20, 21), precision="int8")


@pytest.mark.parametrize(("precision", "dtype"), [("fp32", torch.float32),
                                                  ("bf16", torch.bfloat16),
                                                  ("int8", torch.float32)])  # fmt: skip
def test_the_blocks_activations_are_in_the_products_dtype(precision, dtype):
    """Under bf16 every product of a block returns bf16, and the blocks' residual stream and KV
    cache are bf16 (no conversion between products); under fp32 and int8 they are float32, and
    the logits the quantiser reads are float32 in every precision."""
    man = make_man()
    engine, seen = FastMAN(man, precision), {}

    def keep(name: str, index: int):  # returns update's None, so the hook changes nothing
        return lambda module, args, *out: seen.update({name: [*args, *out][index]})

    hooks = [
        engine.layers[0].register_forward_pre_hook(keep("cache", 2)),
        engine.layers[0].register_forward_hook(keep("block", -1)),
        engine.head.register_forward_hook(keep("logits", -1)),
    ]
    man.rollout(trackers(3), quantizer_for(man), mode="soft", engine=engine)
    for hook in hooks:
        hook.remove()
    assert seen["block"].dtype == seen["cache"].dtype == dtype
    assert seen["logits"].dtype == torch.float32


@pytest.mark.parametrize("batch", [1, FUSED_BF16_BATCH + 1])  # the fused kernel, the products
def test_bf16_attention_is_softmax_attention(batch):
    """Both of :func:`attend`'s ways agree with float64 softmax attention of the same bf16 inputs.

    Bound: the scores (up to 3.6 here) and the weights are rounded to bf16 (2^-9 relative each),
    and the output, a weighted mean of values of order 1, moved by 5e-3 (fused) and 8e-3
    (products); 3e-2 leaves 4x that, while the fused kernel's default 1/sqrt(64) scale in place of
    1 moves it by 1.4-1.8, as would a wrong transpose or normalisation.
    """
    generator = torch.Generator().manual_seed(0)
    q, keys, values = (torch.randn(batch, 4, n, 64, generator=generator) for n in (10, 15, 15))
    q, keys, values = (q / 8).bfloat16(), keys.bfloat16(), values.bfloat16()
    out = attend(q, keys, values)
    weights = (q.double() @ keys.double().transpose(-1, -2)).softmax(dim=-1)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.double(), weights @ values.double(), rtol=0, atol=3e-2)
