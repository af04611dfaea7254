"""The embedded synthetic motion set: procedural whole-body motion written as AMASS npz files.

``python train.py`` without AMASS trains and evaluates on this set. It is written as an AMASS-like
tree (``<root>/Synthetic/<subject>/<take>_poses.npz``, SMPL+H G format at 120 fps, so preparation
exercises its stride to 60 fps) with split lists ``<root>/splits/{train,test}.txt``, and goes
through exactly the reading and preparation code of real data.

Each subject has a posture and movement style (:class:`~mmar.data.synthetic_motions.Style`); each
take is a plan of blended segments (walking and turning at several speeds, standing with weight
shifts, reaching, crouching, jumping, waving, pointing, clapping) posed on the protocol skeleton
with feet on the floor. The split is by take, stratified over subjects, as the published AMASS
protocols split by sequence: every subject's style appears in both splits (with eight subjects a
split by subject would leave one or two styles to test on).
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mmar.body.rotations import rotmat_to_axis_angle
from mmar.body.skeleton import NUM_JOINTS, Skeleton
from mmar.data.amass import MAX_FPS, MIN_FPS, save_sequence
from mmar.data.synthetic_legs import place_on_floor
from mmar.data.synthetic_motions import KINDS, Segment, Style, build_controls, plan_take
from mmar.data.synthetic_pose import pose_take
from mmar.data.synthetic_timing import irregular_timing
from mmar.utils import atomic_write, write_json

SUBSET = "Synthetic"
GENERATOR_VERSION = 2  # bump on any change of the generated motion: cached trees are rewritten
_STAMP = "synthetic.json"
_SPLITS = ("train", "test")


@dataclass(frozen=True)
class SyntheticConfig:
    subjects: int = 8
    takes_per_subject: int = 8
    seconds: tuple[float, float] = (4.0, 8.0)  # range of take durations
    fps: float = 120.0
    test_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        try:
            low, high = (float(s) for s in self.seconds)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"synthetic seconds must be a (min, max) pair, got {self.seconds!r}"
            ) from err
        object.__setattr__(self, "seconds", (low, high))
        for name in ("subjects", "takes_per_subject", "seed"):
            value, least = getattr(self, name), 0 if name == "seed" else 1
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                raise ValueError(f"synthetic {name} must be an integer >= {least}, got {value!r}")
        if not 1.0 <= low <= high < math.inf:
            raise ValueError(
                f"synthetic seconds must be (min, max) with 1 <= min <= max, got {self.seconds}"
            )
        if not MIN_FPS <= self.fps <= MAX_FPS:
            raise ValueError(f"synthetic fps={self.fps} outside [{MIN_FPS:g}, {MAX_FPS:g}]")
        if not 0.0 <= self.test_fraction < 1.0 or (self.test_fraction > 0 and self.takes < 2):
            raise ValueError(
                f"synthetic test_fraction={self.test_fraction} must be in [0, 1) and leave at least "
                f"one training take (there are {self.takes} takes)"
            )

    @property
    def takes(self) -> int:
        return self.subjects * self.takes_per_subject


def synthesize_take(
    rng: np.random.Generator, style: Style, plan: tuple[Segment, ...], fps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pose one planned take (see :func:`~mmar.data.synthetic_motions.plan_take`).

    Returns AMASS ``poses`` ``[N, 156]`` (local axis-angle, root in the Z-up world, hands zero) and
    ``trans`` ``[N, 3]`` (FK root = ``J_0 + trans``) of the protocol skeleton.
    """
    skeleton = Skeleton.smplh_male()
    controls = build_controls(rng, style, plan, fps)
    with _one_thread():
        local = irregular_timing(rng, pose_take(controls, style, skeleton, fps, rng), fps)
        trans = place_on_floor(skeleton, local, controls, fps, rng.uniform(-1.0, 1.0, 2))
        poses = np.zeros((len(local), 156))
        poses[:, : 3 * NUM_JOINTS] = rotmat_to_axis_angle(local).reshape(len(local), -1).numpy()
    return poses, trans


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """Posing is many tiny ``[N, 3, 3]`` products: extra threads only contend (10x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _take_rng(config: SyntheticConfig, *key: int) -> np.random.Generator:
    return np.random.default_rng([config.seed, *key])


def _split(config: SyntheticConfig, names: list[list[str]]) -> dict[str, list[str]]:
    """Test takes spread evenly over subjects: ranked by a per-subject shuffle, taken rank by rank."""
    count = round(config.takes * config.test_fraction)
    count = min(max(count, 1 if config.test_fraction > 0 else 0), config.takes - 1)
    ranked = [
        (rank, subject, name)
        for subject, takes in enumerate(names)
        for rank, name in enumerate(_take_rng(config, 2, subject).permutation(takes))
    ]
    test = {str(name) for _, _, name in sorted(ranked)[:count]}
    every = sorted(name for takes in names for name in takes)
    return {"train": [n for n in every if n not in test], "test": [n for n in every if n in test]}


def _existing(root: Path, stamp: dict) -> dict[str, list[str]] | None:
    try:
        if json.loads((root / _STAMP).read_text()) != stamp:
            return None
        lists = {s: (root / "splits" / f"{s}.txt").read_text().splitlines() for s in _SPLITS}
    except (OSError, ValueError):
        return None
    every = [path for paths in lists.values() for path in paths]
    return lists if all((root / path).is_file() for path in every) else None


def write_synthetic_amass(root: str | Path, config: SyntheticConfig) -> dict[str, list[str]]:
    """Write the set under ``root`` and return its split lists (root-relative paths).

    Deterministic (same config, same bytes) and idempotent: a tree already written with the same
    config and generator version (``synthetic.json``) is left as it is.
    """
    root = Path(root)
    stamp = json.loads(json.dumps({"generator": GENERATOR_VERSION, **asdict(config)}))
    lists = _existing(root, stamp)
    if lists is not None:
        return lists
    if (root / _STAMP).is_file():  # a tree of another config: it is ours to replace
        (root / _STAMP).unlink()
        shutil.rmtree(root / SUBSET, ignore_errors=True)

    with _one_thread():
        names = [
            [_write_take(root, config, subject, take) for take in range(config.takes_per_subject)]
            for subject in range(config.subjects)
        ]
    lists = _split(config, names)
    for split, paths in lists.items():
        with atomic_write(root / "splits" / f"{split}.txt") as tmp:
            tmp.write_text("".join(f"{path}\n" for path in paths))
    write_json(root / _STAMP, stamp)  # last: an interrupted write is redone next time
    return lists


def _write_take(root: Path, config: SyntheticConfig, subject: int, take: int) -> str:
    style = Style.sample(_take_rng(config, 0, subject))
    rng = _take_rng(config, 1, subject, take)
    # Every run of len(KINDS) consecutive takes starts with each motion kind once.
    first = KINDS[(subject * config.takes_per_subject + take) % len(KINDS)]
    plan = plan_take(rng, rng.uniform(*config.seconds), first=first)
    poses, trans = synthesize_take(rng, style, plan, config.fps)
    kinds = "_".join(dict.fromkeys(segment.kind for segment in plan))
    path = f"{SUBSET}/subject{subject + 1:02d}/{take + 1:02d}_{kinds}_poses.npz"
    save_sequence(root / path, poses, trans, config.fps)
    return path
