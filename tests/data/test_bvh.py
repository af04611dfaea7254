"""BVH import: parser errors with file and line, Euler orders, exact retargeting of an SMPL-shaped
hierarchy, and the shared CMU clips imported onto SMPL (skipped when ../shared/mocap is absent)."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import roma
import torch

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, SMPL_MALE_REST_JOINTS
from mmar.data import bvh
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.bvh import BvhError, read_bvh

TINY = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
\tJOINT Arm
\t{
\t\tOFFSET 1 0 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tJOINT Hand
\t\t{
\t\t\tOFFSET 1 0 0
\t\t\tCHANNELS 3 Zrotation Yrotation Xrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 1 0
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.01
0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 90 90 0 90 0 0 0
"""  # line 21 = MOTION, 24-25 = motion lines


def _write(tmp_path, text, name="clip.bvh", newline="\n"):
    path = tmp_path / name
    path.write_bytes(text.replace("\n", newline).encode())
    return path


def _replace(old, new):
    return lambda text: text.replace(old, new, 1)


def _cut(before):
    return lambda text: text[: text.index(before)]


BROKEN = {  # name: (edit of TINY, the line the error names, words of the error)
    "motion truncated": (_replace("Frames: 2", "Frames: 3"), 25, "2 motion lines, but 'Frames: 3': truncated"),
    "hierarchy cut off": (_cut("\t\t\tEnd Site"), 13, "file ends inside the hierarchy"),
    "no MOTION": (_cut("MOTION"), 20, "no MOTION section"),
    "too few values": (_replace("90 0 0 0\n", "90 0 0\n"), 25, "11 values, the hierarchy declares 12"),
    "too many lines": (_replace("Frames: 2", "Frames: 1"), 25, "2 motion lines, but 'Frames: 1'"),
    "non-numeric": (_replace("1 2 3", "1 abc 3"), 25, "non-numeric motion value 'abc'"),
    "NaN": (_replace("1 2 3", "1 nan 3"), 25, "NaN or Inf"),
    "zero frames": (_replace("Frames: 2", "Frames: 0"), 22, "there is no motion"),
    "bad frame time": (_replace("0.01", "soon"), 23, "expected 'Frame Time: <number>'"),
    "missing brace": (_replace("\t\t}\n\t}\n", "\t}\n"), 20, "unbalanced braces: '{' of joint 'Hips' (line 3)"),
    "extra brace": (_replace("MOTION", "}\nMOTION"), 21, "unbalanced braces: '}' without '{'"),
    "unknown channel": (_replace("Xrotation Yrotation", "Wrotation Yrotation"), 9, "unknown channel 'Wrotation'"),
    "bad offset": (_replace("OFFSET 1 0 0", "OFFSET 1 0 x"), 8, "OFFSET of 'Arm': 'x' is not a number"),
}  # fmt: skip


@pytest.mark.parametrize("case", BROKEN)
def test_broken_files_name_the_file_and_line(tmp_path, case):
    edit, line, words = BROKEN[case]
    path = _write(tmp_path, edit(TINY))
    with pytest.raises(BvhError) as caught:
        read_bvh(path)
    assert isinstance(caught.value, SequenceError)
    assert caught.value.line == line
    assert str(caught.value).startswith(f"{path}: line {line}: ")
    assert words in str(caught.value)


def test_line_endings_do_not_matter(tmp_path):
    lf = read_bvh(_write(tmp_path, TINY, "lf.bvh"))
    crlf = read_bvh(_write(tmp_path, TINY, "crlf.bvh", newline="\r\n"))
    mixed = TINY.replace("\n", "\r\n", 20)  # CRLF hierarchy, LF motion, as in the CMU files
    mixed = read_bvh(_write(tmp_path, mixed, "mixed.bvh", newline="\n"))
    for other in (crlf, mixed):
        assert other.names == lf.names == ("Hips", "Arm", "Hand")
        assert other.channels == lf.channels
        np.testing.assert_array_equal(other.motion, lf.motion)
    assert lf.fps == 100.0 and lf.motion.shape == (2, 12)


def test_euler_orders_and_positions_by_hand(tmp_path):
    """Frame 1: root at (1, 2, 3), root ZYX = (90, 0, 90), arm XYZ = (90, 0, 90).

    Root R = Rz(90) Rx(90) takes the arm offset (1, 0, 0) to (0, 1, 0): arm at (1, 3, 3) (the
    reversed order would give (1, 2, 4)). Arm global = Rz90 Rx90 . Rx90 Rz90 takes the hand
    offset (1, 0, 0) to (1, 0, 0): hand at (2, 3, 3) (reading the arm as ZYX would give (1, 3, 4)).
    """
    rotations, positions = bvh.bvh_forward_kinematics(read_bvh(_write(tmp_path, TINY)))
    np.testing.assert_allclose(positions[0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(positions[1], [[1, 2, 3], [1, 3, 3], [2, 3, 3]], atol=1e-12)
    np.testing.assert_allclose(rotations[1, 0], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)


def test_any_subset_and_order_of_channels(tmp_path):
    hierarchy = ["ROOT R", "{", "OFFSET 5 0 0", "CHANNELS 2 Zrotation Yposition", "JOINT C", "{",
                 "OFFSET 1 0 0", "CHANNELS 0", "End Site", "{", "OFFSET 0 0 1", "}", "}", "}"]  # fmt: skip
    text = "\n".join(["HIERARCHY", *hierarchy, "MOTION", "Frames: 1", "Frame Time: 0.5", "90 7"])
    _, positions = bvh.bvh_forward_kinematics(read_bvh(_write(tmp_path, text)))
    # Yposition replaces the offset's y; Zrotation 90 turns the child's (1, 0, 0) into (0, 1, 0).
    np.testing.assert_allclose(positions[0], [[5, 7, 0], [5, 8, 0]], atol=1e-12)


@pytest.mark.parametrize("axes", ["XYZ", "ZYX", "YXZ", "ZXY", "XZY", "YZX", "Z", "XY"])
def test_euler_matches_roma(axes):
    degrees = np.random.default_rng(0).uniform(-200, 200, (16, len(axes)))
    expected = roma.euler_to_rotmat(axes, torch.from_numpy(degrees), degrees=True).numpy()
    np.testing.assert_allclose(bvh.euler_to_rotmat(axes, degrees), expected, atol=1e-12)


def _smpl_shaped_bvh(tmp_path, flip: bool = False):
    """A BVH whose hierarchy is SMPL's rest skeleton (metres, Y-up, joint names = SMPL's)."""
    rest = np.asarray(SMPL_MALE_REST_JOINTS) * ([-1, 1, -1] if flip else 1)
    lines = []

    def joint(j: int) -> None:
        offset = " ".join(f"{v:.8f}" for v in (rest[j] - rest[PARENTS[j]] if j else np.zeros(3)))
        channels = "6 Xposition Yposition Zposition" if j == 0 else "3"
        kind = "ROOT" if j == 0 else "JOINT"
        lines.extend([f"{kind} {JOINT_NAMES[j]}", "{", f"OFFSET {offset}"])
        lines.append(f"CHANNELS {channels} Zrotation Yrotation Xrotation")
        for child in (c for c, p in enumerate(PARENTS) if p == j):
            joint(child)
        lines.append("}")

    joint(0)
    motion = np.random.default_rng(1).uniform(-60, 60, (5, 3 + 3 * len(JOINT_NAMES)))
    motion[:, :3] = rest[0] + np.random.default_rng(2).normal(0, 0.5, (5, 3))
    rows = [" ".join(f"{v:.10f}" for v in row) for row in motion]
    text = "\n".join(["HIERARCHY", *lines, "MOTION", "Frames: 5", "Frame Time: 0.05", *rows])
    return read_bvh(_write(tmp_path, text + "\n", "smpl.bvh"))


def test_retarget_reproduces_an_smpl_shaped_motion(tmp_path, skeleton):
    source = _smpl_shaped_bvh(tmp_path)
    identity = {name: name for name in JOINT_NAMES}
    poses, trans = bvh.retarget(source, identity, scale=1.0, calibration=None)
    _, smpl = skeleton.forward_kinematics(
        axis_angle_to_rotmat(torch.from_numpy(poses)), torch.from_numpy(trans)
    )
    _, expected = bvh.bvh_forward_kinematics(source)
    expected = expected[:, [source.names.index(name) for name in JOINT_NAMES]]  # BVH: depth first
    np.testing.assert_allclose(smpl.numpy(), expected @ bvh.Y_UP_TO_Z_UP.T, atol=1e-9)


def test_calibration_errors(tmp_path):
    identity = {name: name for name in JOINT_NAMES}
    with pytest.raises(BvhError, match="does not face"):
        bvh.retarget(_smpl_shaped_bvh(tmp_path, flip=True), identity, 1.0, calibration=None)
    with pytest.raises(BvhError, match="calibration frame 5 leaves no motion"):
        bvh.retarget(_smpl_shaped_bvh(tmp_path), identity, 1.0, calibration=5)


def test_unknown_skeleton_lists_what_is_missing(tmp_path):
    with pytest.raises(BvhError) as caught:
        bvh.retarget(read_bvh(_write(tmp_path, TINY)))
    message = str(caught.value)
    assert "'LeftUpLeg'" in message and "'Hips'" not in message.split("so SMPL")[0]
    assert "'left_hip'" in message and "'pelvis'" not in message


def _map_text(joint_map) -> str:
    return "\n".join(f"{'-' if b is None else b} {s}  # comment" for s, b in joint_map.items())


PELVIS_AT_REST = _map_text({**bvh.CMU_MAP, "pelvis": None})


def test_joint_map_file(tmp_path):
    path = tmp_path / "cmu.map"
    path.write_text("# bvh smpl\n\n" + _map_text(bvh.CMU_MAP) + "\n")
    assert bvh.read_joint_map(path) == dict(bvh.CMU_MAP)


@pytest.mark.parametrize(
    ("content", "line", "words"),
    [
        ("Hips pelvis\nHips pelvis extra\n", 2, "expected '<bvh_joint> <smpl_joint>'"),
        ("Hips pelvis\nHead pelvis\n", 2, "mapped twice"),
        ("Hips pelvis\n", None, "SMPL joints not mapped ['left_hip'"),
        ("Hips pelvis\nX tail\n", None, "unknown SMPL joints ['tail']"),
        (PELVIS_AT_REST, None, "the pelvis needs a BVH joint"),
    ],
)
def test_bad_joint_maps(tmp_path, content, line, words):
    path = tmp_path / "bad.map"
    path.write_text(content)
    with pytest.raises(BvhError) as caught:
        bvh.read_joint_map(path)
    assert caught.value.line == line and words in str(caught.value)


# --- the shared CMU clips -------------------------------------------------------------------


@pytest.fixture(scope="module")
def imported(cmu_dir, tmp_path_factory):
    """Every clip at 120 Hz, the walk and the run also at 60 Hz, through the CLI."""
    out = tmp_path_factory.mktemp("imported")
    assert bvh.cli([str(cmu_dir), "--out", str(out / "120")]) == 0
    assert bvh.cli([str(cmu_dir / "16_27.bvh"), str(cmu_dir / "09_01.bvh"), "--out", str(out / "60"),
                    "--fps", "60"]) == 0  # fmt: skip
    return out


def _posed(path, skeleton):
    sequence = load_sequence(path)
    local = axis_angle_to_rotmat(torch.from_numpy(sequence.poses))
    return skeleton.forward_kinematics(local, torch.from_numpy(sequence.trans))[1].numpy()


def test_frame_counts_and_format(cmu_dir, imported):
    clips = sorted(cmu_dir.glob("*.bvh"))
    assert len(clips) == 7
    for clip in clips:
        frames = len(read_bvh(clip).motion)
        sequence = load_sequence(imported / "120" / f"{clip.stem}_poses.npz")
        assert sequence.poses.shape == (frames - 1, 22, 3)  # the T-pose frame dropped
        assert sequence.source_fps == 120.0 and sequence.gender == "male"
        if clip.stem in ("16_27", "09_01"):
            half = load_sequence(imported / "60" / f"{clip.stem}_poses.npz")
            assert len(half.poses) == math.ceil((frames - 1) / 2) and half.source_fps == 60.0
            np.testing.assert_array_equal(half.poses, sequence.poses[::2])


# SMPL bone (joint -> joint) and the BVH bone it follows. Limb and spine bones hang rigidly from
# their mapped joint; the hip and shoulder lines are joined through unmapped BVH joints.
BONES = [
    ("left_hip", "left_knee", "LeftUpLeg", "LeftLeg"), ("left_knee", "left_ankle", "LeftLeg", "LeftFoot"),
    ("left_ankle", "left_foot", "LeftFoot", "LeftToeBase"),
    ("right_hip", "right_knee", "RightUpLeg", "RightLeg"),
    ("right_knee", "right_ankle", "RightLeg", "RightFoot"),
    ("right_ankle", "right_foot", "RightFoot", "RightToeBase"), ("spine1", "spine2", "Spine", "Spine1"),
    ("neck", "head", "Neck1", "Head"), ("left_shoulder", "left_elbow", "LeftArm", "LeftForeArm"),
    ("left_elbow", "left_wrist", "LeftForeArm", "LeftHand"),
    ("right_shoulder", "right_elbow", "RightArm", "RightForeArm"),
    ("right_elbow", "right_wrist", "RightForeArm", "RightHand"),
]  # fmt: skip
LINES = [("right_hip", "left_hip", "RightUpLeg", "LeftUpLeg"),
         ("right_shoulder", "left_shoulder", "RightArm", "LeftArm")]  # fmt: skip


def test_bones_keep_smpl_lengths_and_source_directions(cmu_dir, imported, skeleton):
    for clip in sorted(cmu_dir.glob("*.bvh")):
        smpl = _posed(imported / "120" / f"{clip.stem}_poses.npz", skeleton)
        lengths = np.linalg.norm(smpl[:, 1:] - smpl[:, list(PARENTS[1:])], axis=-1)
        np.testing.assert_allclose(
            lengths, skeleton.bone_lengths.numpy()[None].repeat(len(smpl), 0)
        )
        source = read_bvh(clip)
        _, world = bvh.bvh_forward_kinematics(source)
        world = world[1:] @ bvh.Y_UP_TO_Z_UP.T
        for pairs, bound in ((BONES, 0.99), (LINES, 0.95)):
            for a, b, bvh_a, bvh_b in pairs:
                u = smpl[:, JOINT_INDEX[b]] - smpl[:, JOINT_INDEX[a]]
                v = world[:, source.names.index(bvh_b)] - world[:, source.names.index(bvh_a)]
                cos = (u * v).sum(-1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
                assert cos.min() > bound, (clip.name, a, b, cos.min())
        # The pelvis stays on the source hips (in metres, Z-up).
        np.testing.assert_allclose(smpl[:, 0], world[:, 0] * bvh.CMU_UNIT_M, atol=1e-9)


def _walk(path, skeleton):
    """Per-frame pelvis speed (m/s) along the ground and facing-vs-heading cosine (0.1 s steps)."""
    joints = _posed(path, skeleton)
    root = joints[:, 0, :2]
    speed = np.linalg.norm(np.diff(root, axis=0), axis=1).sum() * 120 / (len(root) - 1)
    left = joints[:, JOINT_INDEX["left_hip"], :2] - joints[:, JOINT_INDEX["right_hip"], :2]
    facing = np.stack([left[:, 1], -left[:, 0]], axis=1)  # left x up: SMPL's +Z, forward
    heading = root[12:] - root[:-12]
    cos = (facing[6:-6] * heading).sum(1)
    return speed, cos / np.linalg.norm(facing[6:-6], axis=1) / np.linalg.norm(heading, axis=1)


def test_walking_and_running_speeds_and_direction(imported, skeleton):
    # Measured: walk 16_27 1.59 m/s along its path (1.35 m/s start to end, a 90 deg turn),
    # run 09_01 3.56 m/s; facing vs heading: mean 0.97 / min 0.88 walking, mean 0.998 running.
    walk, walk_cos = _walk(imported / "120" / "16_27_poses.npz", skeleton)
    run, run_cos = _walk(imported / "120" / "09_01_poses.npz", skeleton)
    assert 0.5 < walk < 2.0 and 2.5 < run < 6.0
    assert walk_cos.mean() > 0.9 and walk_cos.min() > 0.7 and run_cos.mean() > 0.95


def test_walk_is_upright_with_feet_near_the_floor(cmu_dir, imported, skeleton, tmp_path):
    # Measured: head 0.62-0.63 m above the pelvis; lowest foot joint per frame 0.051-0.092 m
    # (SMPL's legs are 2 cm shorter than the subject's and its joints sit above the soles).
    joints = _posed(imported / "120" / "16_27_poses.npz", skeleton)
    feet = joints[:, bvh.FEET, 2].min(axis=1)
    assert (joints[:, JOINT_INDEX["head"], 2] - joints[:, 0, 2] > 0.45).all()
    assert (feet > -0.05).all() and (feet < 0.15).all()
    floored = tmp_path / "floored.npz"
    bvh.import_bvh(cmu_dir / "16_27.bvh", floored, floor=True)
    lowered = _posed(floored, skeleton)
    np.testing.assert_allclose(lowered[..., :2], joints[..., :2], atol=1e-12)
    assert abs(lowered[:, bvh.FEET, 2].min()) < 1e-9
    assert lowered[:, bvh.FEET, 2].min(axis=1).max() < 0.06


def test_batch_reports_failures_and_goes_on(cmu_dir, tmp_path, capsys):
    folder = tmp_path / "in"
    (folder / "sub").mkdir(parents=True)
    shutil.copy(cmu_dir / "09_01.bvh", folder / "sub" / "run.bvh")
    (folder / "broken.bvh").write_text(BROKEN["motion truncated"][0](TINY))
    assert bvh.cli([str(folder), "--out", str(tmp_path / "out")]) == 1
    captured = capsys.readouterr()
    assert f"FAILED {folder / 'broken.bvh'}: line 25: 2 motion lines" in captured.err
    assert "imported 1 of 2 BVH files" in captured.out
    assert sorted(p.name for p in (tmp_path / "out").rglob("*")) == ["run_poses.npz", "sub"]
