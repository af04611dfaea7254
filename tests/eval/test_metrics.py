"""The published metrics: hand-computed cases, chunked/DDP aggregation, parity with the reference."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mmar.body import GROUPS
from mmar.eval.metrics import ERROR_METRICS, SequenceMetric, metric_collection
from mmar.eval.metrics import functional as F

NAMES = tuple(F.DEFINITIONS)


def _motion(frames: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """A random prediction / ground-truth pair: positions (m) and axis-angle (rad), [T, 22, 3]."""
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(frames, 22, 3, generator=g) * scale for scale in (0.5, 0.5, 1.5, 1.5))


def _score(motion, chunks=None, sequence_id="seq", collection=None):
    """Feed one sequence to a collection, split into chunks of the given lengths."""
    collection = collection if collection is not None else metric_collection()
    chunks = chunks or [len(motion[0])]
    start = 0
    for length in chunks:
        collection.update(*(x[start : start + length] for x in motion), sequence_id=sequence_id)
        start += length
    return collection


def _values(collection) -> dict[str, float]:
    return {name: value.item() for name, value in collection.compute().items()}


# --- hand-computed cases -----------------------------------------------------------------------


def test_joint_sets_are_the_published_ones():
    assert GROUPS["hands"] == (20, 21)
    assert GROUPS["upper"] == (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
    assert GROUPS["lower"] == (0, 1, 2, 4, 5, 7, 8, 10, 11)
    assert GROUPS["body"] == tuple(range(1, 22))


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("mpjpe", 1 / 22),
        ("hand_pe", 1 / 2),
        ("upper_pe", 1 / 13),
        ("lower_pe", 0.0),
        ("root_pe", 0.0),
        ("mpjve", 0.0),  # a constant offset moves with the joint
        ("mpjre", 0.0),
    ],
)
def test_constant_one_centimetre_offset_on_the_left_wrist(name, expected):
    _, gt_positions, _, gt_aa = _motion(6)
    pred_positions = gt_positions.clone()
    pred_positions[:, 20] += torch.tensor([0.0, 0.01, 0.0])
    value = F.DEFINITIONS[name](pred_positions, gt_positions, gt_aa, gt_aa)
    assert value.item() == pytest.approx(expected, abs=1e-5)


def test_jitter_of_a_constant_offset_equals_ground_truth_jitter():
    _, gt_positions, _, gt_aa = _motion(6)
    pred_positions = gt_positions + 0.01
    args = (pred_positions, gt_positions, gt_aa, gt_aa)
    assert F.jitter(*args).item() == pytest.approx(F.gt_jitter(*args).item(), rel=1e-5)


def test_jitter_of_a_cubic_trajectory_is_its_third_derivative():
    # x(t) = t^3 (t in seconds) has d3x/dt3 = 6 m/s^3 everywhere, so every term is exactly 6.
    fps = 60
    t = torch.arange(10, dtype=torch.float64) / fps
    positions = torch.zeros(10, 22, 3, dtype=torch.float64)
    positions[..., 0] = t[:, None] ** 3
    aa = torch.zeros_like(positions)
    assert F.gt_jitter(positions, positions, aa, aa, fps).item() == pytest.approx(6.0)
    assert F.jitter(positions, positions, aa, aa, fps).item() == pytest.approx(6.0)


def test_velocity_and_jitter_scale_with_fps():
    motion = _motion(8)
    for metric, power in ((F.mpjve, 1), (F.jitter, 3)):
        slow, fast = metric(*motion, fps=30).item(), metric(*motion, fps=60).item()
        assert slow == pytest.approx(fast / 2**power, rel=1e-5)


# Differences gt - pred on one joint, their |components| summed after each wrap rule (rad).
# (2.5, 2.5, 0) has every component below pi but its angle 3.54 past pi: only MotionMAR wraps it,
# to the opposite axis with angle 2 pi - 3.54. (3.2, 0, 0) is past pi on both readings.
WRAP_CASES = [
    ((2.5, 2.5, 0.0), math.sqrt(2) * (2 * math.pi - 2.5 * math.sqrt(2)), 5.0),
    ((3.2, 0.0, 0.0), 2 * math.pi - 3.2, 2 * math.pi - 3.2),
]


@pytest.mark.parametrize(("diff", "motionmar_sum", "agrol_sum"), WRAP_CASES)
def test_rotation_difference_past_pi_wraps(diff, motionmar_sum, agrol_sum):
    positions = torch.zeros(3, 22, 3)
    pred_aa = torch.zeros(3, 22, 3)
    pred_aa[:, 5] = -torch.tensor(diff) / 2  # pred and gt either side of the identity
    gt_aa = pred_aa.clone()
    gt_aa[:, 5] = torch.tensor(diff) / 2
    args = (positions, positions, pred_aa, gt_aa)
    degrees = 180 / math.pi
    assert F.mpjre(*args).item() == pytest.approx(motionmar_sum / 66 * degrees, rel=1e-5)
    assert F.mpjre_body(*args).item() == pytest.approx(agrol_sum / 63 * degrees, rel=1e-5)
    assert F.root_re(*args).item() == 0.0
    root = (positions, positions, pred_aa.roll(-5, dims=1), gt_aa.roll(-5, dims=1))
    assert F.root_re(*root).item() == pytest.approx(motionmar_sum / 3 * degrees, rel=1e-5)
    assert F.mpjre_body(*root).item() == 0.0  # AGRoL's MPJRE leaves the root out


def test_ground_truth_against_itself_scores_exactly_zero():
    _, gt_positions, _, gt_aa = _motion(7)
    args = (gt_positions, gt_positions, gt_aa, gt_aa)
    for name in ERROR_METRICS:
        assert F.DEFINITIONS[name](*args).item() == 0.0, name
    values = _values(_score(args, chunks=[3, 4]))
    assert all(values[name] == 0.0 for name in ERROR_METRICS)
    assert values["jitter"] == values["gt_jitter"] > 0


# --- aggregation -------------------------------------------------------------------------------


@pytest.mark.parametrize("chunks", [[1, 8], [2, 7], [3, 1, 1, 4], [4, 5], [8, 1]])
def test_sequence_split_into_chunks_equals_one_call(chunks):
    motion = _motion(9)
    whole = _values(_score(motion))
    split = _values(_score(motion, chunks))
    for name in NAMES:
        assert split[name] == pytest.approx(whole[name], rel=1e-12), name
        assert whole[name] == pytest.approx(F.DEFINITIONS[name](*motion).item(), rel=1e-6), name


def test_sequences_are_averaged_per_sequence_not_per_frame():
    metric = SequenceMetric("mpjpe")
    for frames, offset in ((4, 0.01), (12, 0.03)):
        _, gt_positions, _, aa = _motion(frames)
        metric.update(gt_positions + torch.tensor([offset, 0, 0]), gt_positions, aa, aa)
    # (1 cm + 3 cm) / 2 sequences; the frame mean would be (4 * 1 + 12 * 3) / 16 = 2.5 cm.
    assert metric.compute().item() == pytest.approx(2.0, rel=1e-5)


def test_each_call_without_sequence_id_is_its_own_sequence():
    motion = _motion(8)
    metric = SequenceMetric("mpjve")
    metric.update(*(x[:4] for x in motion))
    metric.update(*(x[4:] for x in motion))
    halves = [F.mpjve(*(x[:4] for x in motion)), F.mpjve(*(x[4:] for x in motion))]
    assert metric.compute().item() == pytest.approx(sum(halves).item() / 2, rel=1e-6)


def test_a_sequence_too_short_for_jitter_is_left_out_of_jitter_only():
    short, long = _motion(3, seed=1), _motion(10, seed=2)
    collection = metric_collection()
    collection.update(*short, sequence_id=0)
    collection.update(*long, sequence_id=1)
    values = _values(collection)
    assert values["jitter"] == pytest.approx(F.jitter(*long).item(), rel=1e-6)
    expected_mpjpe = (F.mpjpe(*short) + F.mpjpe(*long)).item() / 2
    assert values["mpjpe"] == pytest.approx(expected_mpjpe, rel=1e-6)


def test_two_processes_merged_equal_one_process():
    sequences = {f"s{i}": _motion(frames, seed=i) for i, frames in enumerate((5, 9, 13, 6))}
    single = metric_collection()
    for name, motion in sequences.items():
        _score(motion, [2, len(motion[0]) - 2], name, single)
    ranks = [metric_collection(), metric_collection()]
    for i, (name, motion) in enumerate(sequences.items()):
        _score(motion, [3, len(motion[0]) - 3], name, ranks[i % 2])
    merged = {}
    for name in NAMES:
        # what a DDP sync does to "cat" list states: rank 0's chunks, then rank 1's
        ranks[0][name].merge_state(ranks[1][name])
        merged[name] = ranks[0][name].compute().item()
    expected = _values(single)
    for name in NAMES:
        assert merged[name] == pytest.approx(expected[name], rel=1e-12), name


def test_forward_returns_the_chunk_value_and_keeps_accumulating():
    motion = _motion(10)
    metric = SequenceMetric("mpjve")
    first = metric(*(x[:6] for x in motion), sequence_id=3)
    metric(*(x[6:] for x in motion), sequence_id=3)
    assert first.item() == pytest.approx(F.mpjve(*(x[:6] for x in motion)).item(), rel=1e-6)
    assert metric.compute().item() == pytest.approx(F.mpjve(*motion).item(), rel=1e-6)
    metric.reset()  # a new epoch must not bridge onto the last sequence of the previous one
    metric.update(*(x[6:] for x in motion), sequence_id=3)
    assert metric.compute().item() == pytest.approx(F.mpjve(*(x[6:] for x in motion)).item())


def test_collection_names_and_prefix():
    collection = metric_collection(fps=30, prefix="test/")
    assert sorted(collection.keys()) == sorted(f"test/{name}" for name in NAMES)
    assert all(metric.fps == 30 for metric in collection.values())


def test_metrics_that_agree_on_the_first_sequence_stay_apart():
    _, gt_positions, _, aa = _motion(6, seed=1)
    noisy = _motion(6, seed=2)
    collection = metric_collection()
    collection.update(gt_positions, gt_positions, aa, aa, sequence_id=0)  # jitter == gt_jitter
    collection.update(*noisy, sequence_id=1)
    values = _values(collection)
    assert values["jitter"] != pytest.approx(values["gt_jitter"], rel=0.01)


def test_a_validation_batch_of_one_sequence_is_accepted():
    motion = _motion(6)
    metric = SequenceMetric("upper_pe")
    metric.update(*(x[None] for x in motion), sequence_id="CMU/01/01_01_poses.npz")
    assert metric.compute().item() == pytest.approx(F.upper_pe(*motion).item(), rel=1e-6)


# --- bad input ---------------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    motion = _motion(5)
    with pytest.raises(ValueError, match=r"gt_aa must be a tensor \[T, 22, 3\]"):
        F.mpjre(*motion[:3], motion[3].reshape(5, 66))
    with pytest.raises(ValueError, match="gt_positions has 4 frames"):
        F.mpjpe(motion[0], motion[1][:4], *motion[2:])
    with pytest.raises(ValueError, match="jitter needs at least 4 frames"):
        F.jitter(*(x[:3] for x in motion))
    with pytest.raises(ValueError, match="unknown metric 'mpjpe_cm'"):
        SequenceMetric("mpjpe_cm")
    with pytest.raises(ValueError, match="sequence_id must be non-negative"):
        SequenceMetric("mpjpe").update(*motion, sequence_id=-2)
    metric = SequenceMetric("mpjpe")
    metric.update(*motion, sequence_id="a")
    metric.update(*motion, sequence_id="b")
    with pytest.raises(ValueError, match="'a' arrived again after another sequence"):
        metric.update(*motion, sequence_id="a")


# --- parity with the official implementations ---------------------------------------------------

# Our name -> the reference's name, in the MotionMAR convention; mpjre_body is AGRoL's mpjre.
REFERENCE_NAMES = {
    "mpjre": "motionmar_scaled_mpjre",
    "mpjre_body": "agrol_scaled_mpjre",
    "root_re": "motionmar_scaled_rootre",
    "mpjpe": "motionmar_scaled_mpjpe",
    "hand_pe": "motionmar_scaled_handpe",
    "upper_pe": "motionmar_scaled_upperpe",
    "lower_pe": "motionmar_scaled_lowerpe",
    "root_pe": "motionmar_scaled_rootpe",
    "mpjve": "motionmar_scaled_mpjve",
    "jitter": "motionmar_scaled_pred_jitter",
    "gt_jitter": "motionmar_scaled_gt_jitter",
}
# Float32 rounding (measured <= 2.4e-7 relative). MPJRE alone sits 1.0e-5 off, in float32 and in
# float64 alike: the reference's Rodrigues divides the axis by (theta + 1e-6), we convert exactly.
REFERENCE_RTOL = {name: 1e-6 for name in REFERENCE_NAMES} | {"mpjre": 2e-5}


@pytest.fixture(scope="module")
def reference(reference_dir):
    with np.load(reference_dir / "metric_reference.npz", allow_pickle=False) as data:
        return dict(data)


def _reference_case(reference, case: int, dtype=torch.float32):
    def field(name):
        return torch.from_numpy(reference[f"case{case}_{name}"]).to(dtype).reshape(-1, 22, 3)

    return tuple(field(n) for n in ("pred_position", "gt_position", "pred_angle", "gt_angle"))


@pytest.mark.parametrize("case", [0, 1])
@pytest.mark.parametrize("name", NAMES)
def test_parity_with_the_reference_per_sequence(reference, case, name):
    value = F.DEFINITIONS[name](*_reference_case(reference, case)).item()
    expected = reference[f"case{case}_{REFERENCE_NAMES[name]}"]
    assert value == pytest.approx(expected, rel=REFERENCE_RTOL[name])


@pytest.mark.parametrize("case", [0, 1])
def test_both_mpjre_conventions_in_float64(reference_dir, reference, case):
    # The reference's float64 run shows the near-pi wrap is not what separates us from it.
    f64 = json.loads((reference_dir / "metric_reference.json").read_text())["cases"][case]
    motion = _reference_case(reference, case, torch.float64)
    mpjre, mpjre_body = F.mpjre(*motion).item(), F.mpjre_body(*motion).item()
    assert mpjre == pytest.approx(f64["motionmar_scaled_f64"]["mpjre"], rel=REFERENCE_RTOL["mpjre"])
    assert mpjre_body == pytest.approx(f64["agrol_scaled_f64"]["mpjre"], rel=1e-7)
    assert mpjre_body > 5 * mpjre  # the joints near pi, expressed on the other side of it


def test_parity_with_the_reference_dataset_aggregate(reference):
    collection = metric_collection(fps=int(reference["fps"]))
    for case in (0, 1):
        motion = _reference_case(reference, case)
        half = len(motion[0]) // 2
        _score(motion, [half, len(motion[0]) - half], f"case{case}", collection)
    values = _values(collection)
    for name, field in REFERENCE_NAMES.items():
        expected = reference[f"aggregate_{field}"]
        assert values[name] == pytest.approx(expected, rel=REFERENCE_RTOL[name]), name
