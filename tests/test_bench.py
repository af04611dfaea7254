"""What ``mmar bench`` counts: FLOPs of matrix products and of attention, on the CPU too; the
reference workload, efficiencies and issue 18's targets as the benchmarks report them."""

from __future__ import annotations

import json
import sys
import types

import pytest
import torch
from torch import nn

import mmar.bench as bench
from mmar.bench import measure, online
from mmar.bench.generator import flops, targets
from mmar.bench.reference import encoder
from mmar.models.transformer import SelfAttention
from tests.models.test_fast import tiny_predictor


def test_flops_count_attention_on_the_cpu():
    width, frames = 64, 20
    attention = SelfAttention(width, heads=4, dropout=0.0).eval()
    linears = 2 * frames * width * 3 * width + 2 * frames * width * width  # qkv, output
    scores_and_mix = 2 * 2 * frames * frames * width  # q k^T and p v, over all heads
    with torch.no_grad():
        assert flops(attention, torch.randn(1, frames, width)) == linears + scores_and_mix


# --- the reference workload, efficiency and the online section (issue 18) --------------------

STUB_REFERENCE = {
    "flops_per_window": 1e9,
    "fp32": {"gflops_per_second": 100.0, "windows_per_second": 100.0},
    "bf16": {"gflops_per_second": 400.0, "windows_per_second": 400.0},
}


@pytest.fixture
def stub_reference(monkeypatch):
    monkeypatch.setattr(bench, "reference_figures", lambda device="cpu": STUB_REFERENCE)
    monkeypatch.setattr(online, "reference_figures", lambda device="cpu": STUB_REFERENCE)


def test_the_reference_is_counted_outside_torchs_fused_inference_kernel():
    """In inference mode nn.TransformerEncoder takes its fused kernel, which the counter cannot
    see; counted, it shows every product of the 8 layers: per token qkv, output, 2 FFN linears
    (1.76 GFLOPs over 35 tokens) plus attention (0.02 GFLOPs)."""
    width, ffn, depth, tokens = 512, 2048, 8, 35
    linears = 2 * tokens * depth * (width * 3 * width + width * width + 2 * width * ffn)
    attention = depth * 2 * 2 * tokens * tokens * width
    with torch.inference_mode():
        counted = flops(encoder(), torch.randn(1, tokens, width))
    assert counted == linears + attention == 1_781_678_080
    assert torch.backends.mha.get_fastpath_enabled()  # restored after counting


def test_efficiency_is_against_the_reference_in_the_same_precision(stub_reference):
    fp32 = bench.efficiency(2e9, 10.0, "fp32")
    assert fp32["achieved_gflops_per_second"] == 20.0 and fp32["efficiency"] == 0.2
    assert bench.efficiency(2e9, 10.0, "bf16")["efficiency"] == 0.05
    int8 = bench.efficiency(2e9, 10.0, "int8")  # the reference has no int8: set against fp32
    assert int8["reference_precision"] == "fp32" and int8["efficiency"] == 0.2


def test_interleaved_timing_takes_the_calls_in_turn():
    order = []
    seconds = measure.interleaved_seconds(
        {"a": lambda: order.append("a"), "b": lambda: order.append("b")}, warmup=1, repeats=3
    )
    assert order == ["a", "b", "a", "b", "a", "b", "a", "b"]
    assert set(seconds) == {"a", "b"} and all(s >= 0 for s in seconds.values())


def test_gru_flops_use_every_weight_once_per_frame():
    gru = nn.GRU(132, 256, num_layers=2, bidirectional=True, batch_first=True)
    weights = sum(w.numel() for name, w in gru.named_parameters() if name.startswith("weight"))
    assert online.gru_flops(gru, 7) == 7 * 2 * weights
    # MotionRefiner.frame at frame 2 of 7: the last layer's directions run 3 and 5 steps
    last = sum(w.numel() for n, w in gru.named_parameters() if n.startswith("weight") and "l1" in n)
    assert online.gru_flops(gru, 7, at=2) == 7 * 2 * (weights - last) + (3 + 5) * 2 * last // 2


def test_online_section_reports_every_path(stub_reference):
    base = tiny_predictor()
    models = online.predictors(base.tokenizer, base.man, base.decoding.as_dict(), online.PATHS)
    one = torch.randn(1, 20, 3, 18)
    with torch.inference_mode():
        window_flops = online.path_flops(base.tokenizer, base.man, base.decoding.as_dict(),
                                         online.PATHS, one)  # fmt: skip
        figures = online.throughput(models, window_flops, [2], repeats=1, device="cpu")["2"]
    # The fast path computes the AdaLN modulations (2 blocks x 6 and the head's 2 rows of width
    # 32, from a 32-wide condition) once per window instead of once per scale: 2 fewer of them;
    # everything else it counts alike (oneDNN's Linear included).
    c = base.man.config
    adaln = 2 * c.width * (c.depth * 6 + 2) * c.width
    assert window_flops["exact"] - window_flops["fp32"] == (len(c.scales) - 1) * adaln
    assert window_flops["fp32"] == window_flops["bf16"] == window_flops["int8"]
    assert set(figures) == set(online.PATHS)
    for path, f in figures.items():
        expected = "bf16" if path == "bf16" else "fp32"
        assert f["reference_precision"] == expected and f["frames_per_second"] > 0
        assert f["efficiency"] == pytest.approx(
            f["achieved_gflops_per_second"] / STUB_REFERENCE[expected]["gflops_per_second"]
        )


def test_weight_bytes_count_man_once_per_scale_in_each_paths_precision(monkeypatch):
    base = tiny_predictor()
    man, tokenizer = base.man, base.tokenizer
    models = online.predictors(tokenizer, man, base.decoding.as_dict(), online.PATHS)
    scales = len(man.config.scales)

    def fp32_bytes(*modules):
        return 4 * sum(t.numel() for m in modules for t in [*m.parameters(), *m.buffers()])

    decoder = fp32_bytes(tokenizer.tracker_proj, tokenizer.decoder, tokenizer.head)
    exact = online.weight_bytes_per_window(models["exact"])
    per_scale = fp32_bytes(man.blocks, man.head_norm, man.head)
    assert exact == scales * per_scale + decoder + fp32_bytes(man.sac)
    fast = {p: online.weight_bytes_per_window(models[p]) for p in ("fp32", "bf16", "int8")}
    # the fast path drops the per-scale modulation; bf16 halves the bytes, int8 MAN's again
    assert fast["fp32"] < exact and fast["int8"] < fast["bf16"] < 0.6 * fast["fp32"]
    monkeypatch.setattr(online, "read_bandwidth", lambda device: 1e9)
    figures = online.bandwidth(models, {p: {"frames_per_second": 10.0} for p in models}, "cpu")
    assert figures["exact"]["bandwidth_fraction"] == pytest.approx(10 * exact / 1e9)
    assert figures["bf16"]["frames_per_second_at_bandwidth"] == pytest.approx(1e9 / fast["bf16"])


def test_stored_bytes_count_every_int8_weight_once():
    """fbgemm hands out fresh unpacked copies of its weights: each is counted (1 byte a weight,
    a float32 bias), however the ids of freed copies are reused."""
    from mmar.models.linears import int8_linear

    sizes = [(64, 32), (48, 64), (32, 48)] * 4
    layers = torch.nn.Sequential(
        *(int8_linear(torch.randn(o, i), torch.zeros(o)) for o, i in sizes)
    )
    expected = sum(o * i + 4 * o for o, i in sizes)
    assert [measure.stored_bytes(layers) for _ in range(3)] == [expected] * 3


def test_read_bandwidth_is_a_positive_rate():
    assert measure.read_bandwidth(repeats=1) > 0


def test_targets_say_which_bounds_are_met():
    section = {
        "throughput": {"64": {"fp32": {"efficiency": 0.9, "efficiency_interleaved": 1.1},
                              "int8": {"efficiency": 0.5}}},
        "end_to_end_batch1": {
            "threads1": {"refiner_frames": 61, "int8": {"vs_reference_fp32_interleaved": 0.3}}
        },
        "stream": {"threads1": {"frames": 10, "fp32": {"p99_over_median": 1.2}}},
    }  # fmt: skip
    checks = targets(section, torch.device("cpu"))
    assert checks["efficiency_batch64/fp32"] == {"value": 1.1, "met": True}  # interleaved first
    assert checks["efficiency_batch64/int8"]["met"] is False
    assert checks["end_to_end_batch1/threads1/int8"] == {"value": 0.3, "met": False}
    assert checks["stream_p99_over_median/threads1/fp32"]["met"] is True


def test_training_targets_take_the_faster_precision(monkeypatch, stub_reference):
    from mmar.bench import training

    monkeypatch.setattr(training, "reference_figures", lambda device="cpu": STUB_REFERENCE)
    measured = {
        "generator/batch64/fp32": {"windows_per_second": 30.0, "efficiency": 0.95},
        "generator/batch64/bf16": {"windows_per_second": 50.0, "efficiency": 0.5},
        "refiner/batch1/fp32": {"windows_per_second": 2.0, "efficiency": 0.95},
        "refiner/batch1/bf16": {"windows_per_second": 1.0, "efficiency": 0.99},
    }
    checks = training.targets(measured, "cpu")
    assert checks["efficiency/generator/batch64"] == {"precision": "bf16", "value": 0.5,
                                                      "met": False}  # fmt: skip
    # bf16 at 0.5x the reference's float32 windows/s: 2.38x the release's 0.21x
    assert checks["bf16_over_release/generator/batch64"]["value"] == pytest.approx(0.5 / 0.21)
    assert checks["bf16_over_release/generator/batch64"]["met"] is True
    assert checks["efficiency/refiner/batch1"]["precision"] == "fp32"
    assert "bf16_over_release/refiner/batch1" not in checks  # fp32 chosen, and no release figure


def test_training_targets_prefer_the_reference_timed_in_turn(monkeypatch, stub_reference):
    from mmar.bench import training

    monkeypatch.setattr(training, "reference_figures", lambda device="cpu": STUB_REFERENCE)
    measured = {"tokenizer/batch64/bf16": {
        "windows_per_second": 50.0, "efficiency": 0.5, "efficiency_interleaved": 0.95,
        "reference_fp32_windows_per_second_interleaved": 50.0,
    }}  # fmt: skip
    checks = training.targets(measured, "cpu")
    assert checks["efficiency/tokenizer/batch64"] == {"precision": "bf16", "value": 0.95,
                                                      "met": True}  # fmt: skip
    # 1.0x the float32 reference timed beside it (not 0.5x the one at the start): 1 / 0.39
    value = checks["bf16_over_release/tokenizer/batch64"]["value"]
    assert value == pytest.approx(1 / 0.39)


def test_training_targets_take_the_precision_a_stage_fixes(monkeypatch, stub_reference):
    # The release's tokenizer trains in float32 under any trainer: its bound is float32's, and
    # bf16 (faster) is still held against the release.
    from mmar.bench import training

    monkeypatch.setattr(training, "reference_figures", lambda device="cpu": STUB_REFERENCE)
    fixed = {"stage_precision": "fp32"}
    measured = {
        "tokenizer/batch64/fp32": {"windows_per_second": 30.0, "efficiency": 0.93, **fixed},
        "tokenizer/batch64/bf16": {"windows_per_second": 50.0, "efficiency": 0.7, **fixed},
    }
    checks = training.targets(measured, "cpu")
    assert checks["efficiency/tokenizer/batch64"] == {"precision": "fp32", "value": 0.93,
                                                      "met": True}  # fmt: skip
    assert checks["bf16_over_release/tokenizer/batch64"]["value"] > 0
    only_bf16 = {"tokenizer/batch64/bf16": measured["tokenizer/batch64/bf16"]}
    assert training.targets(only_bf16, "cpu")["efficiency/tokenizer/batch64"]["precision"] == "bf16"


def test_interleaved_efficiency_is_against_the_reference_call_in_the_same_precision(
    stub_reference,
):
    figures = bench.efficiency(2e9, 10.0, "bf16")  # 20 GFLOP/s
    # 64 reference windows of 1 GFLOP in 0.32 s: 200 GFLOP/s when timed in turn
    timed = bench.interleaved(figures, {"reference_bf16": 0.32, "reference_fp32": 0.01})
    assert timed["reference_gflops_per_second_interleaved"] == pytest.approx(200.0)
    assert timed["efficiency_interleaved"] == pytest.approx(0.1)
    assert bench.interleaved(figures, {"reference_fp32": 0.01}) == figures  # no bf16 call


def test_every_record_carries_the_reference(monkeypatch, tmp_path, stub_reference):
    module = types.ModuleType("fake_bench", "A stub benchmark.")
    module.add_arguments = lambda parser: None
    module.run = lambda args: {"figure": 1.0}
    monkeypatch.setitem(sys.modules, "fake_bench", module)
    monkeypatch.setitem(bench.BENCHMARKS, "fake", "fake_bench")
    assert bench.cli(["fake", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "fake.json").read_text())
    assert record["reference"] == STUB_REFERENCE and record["figure"] == 1.0


def test_the_bounds_are_the_chosen_paths():
    """Issue 18's bounds are checked on the fast path in the precision ``auto`` picks, end to end
    on the benchmark's thread count, the stream on every thread count; other paths only compare."""
    from mmar.bench.generator import bounds

    checks = {
        name: {"value": 1.0, "met": True}
        for name in (
            "efficiency_batch64/exact", "efficiency_batch64/bf16", "efficiency_batch64/fp32",
            "end_to_end_batch1/threads1/bf16", "end_to_end_batch1/threads2/bf16",
            "end_to_end_batch1/threads2/fp32", "stream_p99_over_median/threads1/bf16",
            "stream_p99_over_median/threads2/bf16", "stream_p99_over_median/threads2/int8",
            "cuda_fps_batch1",
        )
    }  # fmt: skip
    assert sorted(bounds(checks, "bf16", threads=2)) == [
        "cuda_fps_batch1", "efficiency_batch64/bf16", "end_to_end_batch1/threads2/bf16",
        "stream_p99_over_median/threads1/bf16", "stream_p99_over_median/threads2/bf16",
    ]  # fmt: skip
    fp32 = bounds(checks, "fp32", threads=2)  # no fp32 stream was measured: not met
    assert sorted(fp32) == [
        "cuda_fps_batch1", "efficiency_batch64/fp32", "end_to_end_batch1/threads2/fp32",
        "stream_p99_over_median/fp32",
    ]  # fmt: skip
    assert fp32["stream_p99_over_median/fp32"]["met"] is False
    # a run that left the chosen path out cannot say its bounds hold
    unmeasured = bounds({"cuda_fps_batch1": checks["cuda_fps_batch1"]}, "int8", threads=2)
    assert [name for name, c in unmeasured.items() if c["met"] is False] == [
        "efficiency_batch64/int8", "end_to_end_batch1/threads2/int8", "stream_p99_over_median/int8",
    ]  # fmt: skip
