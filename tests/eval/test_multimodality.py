"""The multimodality metrics on hand-made samples: mean and best-of-N, APD per joint group, token
diversity per scale, per-sequence aggregation and DDP merging. float64 throughout: every expected
value is exact arithmetic on centimetre offsets, so the tolerances are float64 rounding."""

from __future__ import annotations

import math

import pytest
import torch

from mmar.body import GROUPS
from mmar.eval.metrics import DEFINITIONS, ERROR_METRICS, SequenceMetric
from mmar.eval.multimodality import (
    APD_GROUPS,
    PairwiseDistance,
    SampledMetric,
    TokenDiversity,
    multimodality_collection,
)

EXACT = dict(rel=1e-12, abs=1e-12)


def _body(frames: int = 6, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A moving ground truth ``[T, 22, 3]`` (m) and its axis-angle, float64."""
    g = torch.Generator().manual_seed(seed)
    positions = torch.randn(frames, 22, 3, generator=g, dtype=torch.float64).cumsum(0) * 0.05
    return positions, 0.3 * torch.randn(frames, 22, 3, generator=g, dtype=torch.float64)


def _shifted(positions: torch.Tensor, *offsets_cm, joints=GROUPS["all"]) -> torch.Tensor:
    """One sample per offset ``(x, y, z)`` cm: ``positions`` moved by it at ``joints``."""
    samples = positions.expand(len(offsets_cm), *positions.shape).clone()
    for s, offset in enumerate(offsets_cm):
        samples[s][:, joints] += torch.tensor(offset, dtype=torch.float64) / 100
    return samples


def _values(collection) -> dict[str, float]:
    return {name: float(value) for name, value in collection.compute().items()}


def _update(collection, samples, gt, aa, sample_aa=None, sequence_id=None):
    sample_aa = aa.expand(len(samples), *aa.shape) if sample_aa is None else sample_aa
    return collection(pred_positions=samples, gt_positions=gt, pred_aa=sample_aa, gt_aa=aa,
                      sequence_id=sequence_id)  # fmt: skip


def test_identical_samples_have_no_diversity_and_best_equals_mean():
    gt, aa = _body(8)
    sample = gt + 0.02  # one prediction, 2 cm off on every axis
    collection = multimodality_collection()
    _update(collection, sample.expand(4, *gt.shape), gt, aa)
    values = _values(collection)
    for group in APD_GROUPS:
        assert values[f"apd_{group}"] == 0.0
    single = SequenceMetric("mpjpe", fps=60)
    single.update(sample, gt, aa, aa)
    for name in ERROR_METRICS:
        assert values[f"{name}_best"] == values[f"{name}_mean"], name
    assert values["mpjpe_mean"] == pytest.approx(float(single.compute()), **EXACT)
    assert values["mpjpe_mean"] == pytest.approx(2 * math.sqrt(3), **EXACT)


def test_two_known_samples_give_the_apd_and_best_of_n_computed_by_hand():
    collection = multimodality_collection()
    gt, aa = _body(5, seed=1)
    # sequence a: +1 cm and -3 cm along x, 4 cm apart; MPJPE 1 and 3
    _update(collection, _shifted(gt, (1, 0, 0), (-3, 0, 0)), gt, aa, sequence_id="a")
    gt2, aa2 = _body(9, seed=2)
    # sequence b: 2 cm along x and 2 cm along y, 2 sqrt 2 cm apart; MPJPE 2 and 2
    _update(collection, _shifted(gt2, (2, 0, 0), (0, 2, 0)), gt2, aa2, sequence_id="b")
    values = _values(collection)
    apd = (4 + 2 * math.sqrt(2)) / 2  # per sequence, then the mean over the two
    for group in APD_GROUPS:
        assert values[f"apd_{group}"] == pytest.approx(apd, **EXACT), group
    assert values["mpjpe_mean"] == pytest.approx((2 + 2) / 2, **EXACT)
    assert values["mpjpe_best"] == pytest.approx((1 + 2) / 2, **EXACT)
    assert values["lower_pe_best"] == pytest.approx(1.5, **EXACT)
    assert values["mpjre_mean"] == values["mpjre_best"] == 0.0  # rotations as the ground truth


def test_apd_groups_see_only_their_joints():
    gt, aa = _body(4)
    lower = GROUPS["lower"]
    samples = _shifted(gt, (0, 0, 0), (0, 0, 5), joints=lower)  # the lower body 5 cm up in one
    values = _values(_update_and_return(gt, aa, samples))
    assert values["apd_lower"] == pytest.approx(5.0, **EXACT)
    assert values["apd_root"] == pytest.approx(5.0, **EXACT)  # the pelvis is a lower-body joint
    assert values["apd_hands"] == 0.0
    assert values["apd_all"] == pytest.approx(5.0 * len(lower) / 22, **EXACT)


def _update_and_return(gt, aa, samples):
    collection = multimodality_collection()
    _update(collection, samples, gt, aa)
    return collection


def test_best_of_n_is_chosen_per_metric():
    """Sample 0 has the better positions, sample 1 the better rotations: best-of-N takes each
    metric's own best sample (docs/interpretations.md)."""
    gt, aa = _body(6)
    samples = _shifted(gt, (1, 0, 0), (3, 0, 0))
    sample_aa = torch.stack([aa + 0.1, aa])  # sample 0 off by 0.1 rad on every component
    collection = multimodality_collection()
    _update(collection, samples, gt, aa, sample_aa)
    values = _values(collection)
    assert values["mpjpe_best"] == pytest.approx(1.0, **EXACT)
    assert values["mpjre_best"] == 0.0
    assert values["mpjre_mean"] == pytest.approx(0.1 * 180 / math.pi / 2, rel=1e-9)


def test_jitter_has_a_mean_and_no_best():
    gt, aa = _body(10)
    values = _values(_update_and_return(gt, aa, _shifted(gt, (1, 0, 0), (0, 1, 0))))
    assert "jitter_best" not in values and "gt_jitter_best" not in values
    assert values["jitter_mean"] == pytest.approx(
        values["gt_jitter_mean"], rel=1e-9
    )  # rigid shifts
    assert set(values) == {
        *(f"{n}_mean" for n in DEFINITIONS), *(f"{n}_best" for n in ERROR_METRICS),
        *(f"apd_{g}" for g in APD_GROUPS),
    }  # fmt: skip


def test_a_sequence_too_short_for_jitter_is_left_out_of_jitter_only():
    metric, mpjpe = SampledMetric("jitter"), SampledMetric("mpjpe")
    short, short_aa = _body(3)
    long, long_aa = _body(8, seed=3)
    for name, (gt, aa) in {"short": (short, short_aa), "long": (long, long_aa)}.items():
        samples = _shifted(gt, (1, 0, 0), (2, 0, 0))
        both = aa.expand(2, *aa.shape)
        metric.update(samples, gt, both, aa, name)
        mpjpe.update(samples, gt, both, aa, name)
    expected = DEFINITIONS["jitter"](long, long, long_aa, long_aa).item()
    assert float(metric.compute()["mean"]) == pytest.approx(expected, rel=1e-9)
    assert float(mpjpe.compute()["best"]) == pytest.approx(1.0, **EXACT)


def test_token_diversity_is_the_share_of_positions_not_all_alike_per_scale():
    metric = TokenDiversity((2, 3))
    # 3 samples x 2 windows x 5 positions; scale 1 = positions 0-1, scale 2 = positions 2-4
    codes = torch.tensor([
        [[1, 2, 3, 4, 5], [1, 1, 1, 1, 1]],
        [[1, 2, 3, 9, 5], [1, 1, 1, 1, 1]],
        [[1, 7, 3, 4, 5], [1, 1, 2, 1, 1]],
    ])  # fmt: skip
    first = metric(codes, sequence_id="a")
    torch.testing.assert_close(first, torch.tensor([1 / 4, 2 / 6], dtype=torch.float64))
    metric.update(codes[:1].expand(3, 2, 5), "b")  # every sample as the first: all alike
    torch.testing.assert_close(
        metric.compute(), torch.tensor([1 / 8, 1 / 6], dtype=torch.float64), rtol=0, atol=1e-15
    )


def test_per_sequence_means_then_the_mean_over_sequences():
    metric = PairwiseDistance("all")
    for frames, cm in ((2, 1.0), (30, 3.0)):  # a short and a long sequence
        gt, _ = _body(frames)
        metric.update(_shifted(gt, (0, 0, 0), (cm, 0, 0)), f"{frames}")
    assert float(metric.compute()) == pytest.approx(2.0, **EXACT)  # the frame mean: 2.87


def test_two_processes_merged_equal_one_and_a_shared_sequence_counts_once():
    sequences = {f"s{i}": _body(5 + i, seed=i) for i in range(4)}
    offsets = {name: ((i, 0, 0), (0, 2 * i, 1)) for i, name in enumerate(sequences)}
    single, ranks = multimodality_collection(), [multimodality_collection() for _ in range(2)]
    for i, (name, (gt, aa)) in enumerate(sequences.items()):
        _update(single, _shifted(gt, *offsets[name]), gt, aa, sequence_id=name)
        _update(ranks[i % 2], _shifted(gt, *offsets[name]), gt, aa, sequence_id=name)
    gt, aa = sequences["s0"]  # a distributed sampler's padding repeats s0 on rank 1
    _update(ranks[1], _shifted(gt, *offsets["s0"]), gt, aa, sequence_id="s0")
    for name, metric in ranks[0].items():
        metric.merge_state(ranks[1][name])  # what a DDP sync does to "cat" list states
    merged, expected = _values(ranks[0]), _values(single)
    assert merged.keys() == expected.keys()
    for name, value in expected.items():
        assert merged[name] == pytest.approx(value, **EXACT), name


def test_forward_returns_the_sequences_own_values():
    collection = multimodality_collection()
    gt, aa = _body(5)
    _update(collection, _shifted(gt, (0, 0, 0), (4, 0, 0)), gt, aa, sequence_id=1)
    own = _update(collection, _shifted(gt, (0, 0, 0), (2, 0, 0)), gt, aa, sequence_id=2)
    assert float(own["apd_all"]) == pytest.approx(2.0, **EXACT)
    assert float(own["mpjpe_best"]) == 0.0 and float(own["mpjpe_mean"]) == pytest.approx(1.0)
    assert _values(collection)["apd_all"] == pytest.approx(3.0, **EXACT)


def test_bad_inputs_are_named():
    gt, aa = _body(4)
    one = _shifted(gt, (1, 0, 0))
    with pytest.raises(ValueError, match="at least 2 samples"):
        PairwiseDistance().update(one)
    with pytest.raises(ValueError, match="at least 2 samples"):
        TokenDiversity((5,)).update(torch.zeros(1, 3, 5, dtype=torch.long))
    with pytest.raises(ValueError, match=r"\[N, windows, 5\]"):
        TokenDiversity((2, 3)).update(torch.zeros(2, 3, 4, dtype=torch.long))
    with pytest.raises(TypeError, match="integer"):
        TokenDiversity((2, 3)).update(torch.zeros(2, 3, 5))
    with pytest.raises(ValueError, match=r"samples of one sequence \[N, T, 22, 3\]"):
        SampledMetric("mpjpe").update(gt, gt, aa, aa)
    with pytest.raises(ValueError, match="unknown joint group"):
        PairwiseDistance("feet")
    with pytest.raises(ValueError, match="unknown metric"):
        SampledMetric("mpjpe_typo")
    metric = PairwiseDistance()
    metric.update(_shifted(gt, (0, 0, 0), (1, 0, 0)), "x")
    with pytest.raises(ValueError, match="scored twice"):
        metric.update(_shifted(gt, (0, 0, 0), (1, 0, 0)), "x")
    metric.reset()  # a new evaluation may score it again
    metric.update(_shifted(gt, (0, 0, 0), (1, 0, 0)), "x")
    with pytest.warns(UserWarning, match="before the ``update``"):  # nothing scored: no value
        assert math.isnan(float(PairwiseDistance().compute()))
