"""The published split lists (S1, S2, S3) and their validation.

Split lists are data, read from a directory (``data.split_dir``), never shipped in the package. The
layout is that of ``../shared/protocols``: ``S1/<Subset>_{train,test}.txt`` (AvatarPoser protocol 1, with
MotionMAR's own BioMotionLab_NTroje train list as ``S1/motionmar_BioMotionLab_NTroje_train.txt``) and
``S3/{train,test}.txt`` (MotionMAR / SAGE random split of 14 subsets). Each line is an AMASS-relative
path ``<Subset>/<subject>/<take>_poses.npz``.
"""

from __future__ import annotations

import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mmar.utils import relative_name

AMASS_SUBSETS = (
    "ACCAD", "BMLmovi", "BioMotionLab_NTroje", "CMU", "EKUT", "Eyes_Japan_Dataset", "HumanEva", "KIT",
    "MPI_HDM05", "MPI_Limits", "MPI_mosh", "SFU", "TotalCapture", "Transitions_mocap",
)  # fmt: skip

# The data configs of the paper's settings (conf/data/<name>) -> the setting's name.
PAPER_SETTINGS = {"amass_s1": "s1", "amass_s2": "s2", "amass_s3": "s3", "gorp": "gorp"}

WHERE_TO_GET = (
    "S1/S2 lists: data_split/<subset>/{train,test}_split.txt of github.com/eth-siplab/AvatarPoser "
    "(saved as S1/<subset>_{train,test}.txt, shape.npz lines removed); S3 lists: "
    "VQVAE/prepare_data/data_split/s3_{train,test}.txt of github.com/Flipped111/MotionMAR "
    "(saved as S3/{train,test}.txt). Point data.split_dir at the folder holding S1/ and S3/."
)


class ProtocolError(ValueError):
    """Split lists that are missing or malformed; the message says which file and what to do."""


@dataclass(frozen=True)
class ProtocolSpec:
    """Which list files make each split, and the sequence counts the paper's protocol has."""

    name: str
    folder: str
    files: dict[str, tuple[str, ...]]
    expected: dict[str, dict[int, str]]  # split -> {count: variant name}
    subsets: tuple[str, ...] = AMASS_SUBSETS


_S1_TRAIN = ("CMU_train.txt", "BioMotionLab_NTroje_train.txt", "MPI_HDM05_train.txt")
_S1_FILES = {
    "train": _S1_TRAIN,
    "test": ("CMU_test.txt", "BioMotionLab_NTroje_test.txt", "MPI_HDM05_test.txt"),
}
_S1_COUNTS = {"train": {4814: "avatarposer", 4813: "motionmar"}, "test": {536: "avatarposer"}}
PROTOCOLS: dict[str, ProtocolSpec] = {
    "S1": ProtocolSpec("S1", "S1", _S1_FILES, _S1_COUNTS),
    # MotionMAR's own BML train list lacks rub086/0010_normal_jog2_poses.npz (4813 sequences).
    "S1-motionmar": ProtocolSpec(
        "S1-motionmar",
        "S1",
        {
            **_S1_FILES,
            "train": (
                "CMU_train.txt",
                "motionmar_BioMotionLab_NTroje_train.txt",
                "MPI_HDM05_train.txt",
            ),
        },
        _S1_COUNTS,
    ),
    "S3": ProtocolSpec(
        "S3",
        "S3",
        {"train": ("train.txt",), "test": ("test.txt",)},
        {"train": {11753: "motionmar"}, "test": {1307: "motionmar"}},
    ),
}


@dataclass
class SplitLists:
    """AMASS-relative paths per split, and which published variant the counts identify."""

    splits: dict[str, list[str]]
    variant: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        return {split: len(paths) for split, paths in self.splits.items()}


def read_list(
    path: Path,
    subsets: tuple[str, ...] | None = AMASS_SUBSETS,
    suffix: str | None = ".npz",
    root: Path | None = None,
) -> list[str]:
    """One split list: strip lines, skip blanks, normalise each entry to a relative path under
    the data root ``root`` (no absolute or ``..`` entries: :func:`mmar.utils.relative_name`),
    check its subset (unless None), suffix (unless None) and duplicates; errors name the file and
    line."""
    if not path.is_file():
        raise ProtocolError(f"{path}: split list not found. {WHERE_TO_GET}")
    entries, seen = [], {}
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        try:
            entry = relative_name(line, f"{path}:{number}", root)
        except ValueError as err:
            raise ProtocolError(str(err)) from None
        if suffix is not None and not entry.endswith(suffix):
            raise ProtocolError(f"{path}:{number}: {line!r} is not an {suffix} path")
        if subsets is not None and entry.split("/", 1)[0] not in subsets:
            raise ProtocolError(
                f"{path}:{number}: {line!r} is not under one of {', '.join(subsets)}"
            )
        if entry in seen:
            raise ProtocolError(f"{path}:{number}: duplicate entry {line!r} (line {seen[entry]})")
        seen[entry] = number
        entries.append(entry)
    return entries


def validate_splits(
    lists: SplitLists, expected: dict[str, dict[int, str]], source: str
) -> SplitLists:
    """No overlap between splits; counts identify a published variant, or a warning says they don't."""
    for split, paths in lists.splits.items():
        repeated = [path for path, n in Counter(paths).items() if n > 1]
        if repeated:
            raise ProtocolError(f"{source}: {split} lists {repeated[0]!r} more than once")
    names = list(lists.splits)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            overlap = set(lists.splits[a]) & set(lists.splits[b])
            if overlap:
                raise ProtocolError(
                    f"{source}: {len(overlap)} sequences in both {a} and {b}, e.g. {min(overlap)}"
                )
    for split, paths in lists.splits.items():
        known = expected.get(split, {})
        if len(paths) in known:
            lists.variant[split] = known[len(paths)]
        elif known:
            message = (
                f"{source}: {split} has {len(paths)} sequences; the published protocol has "
                f"{' or '.join(map(str, known))}. Results will not be comparable with the paper."
            )
            warnings.warn(message, stacklevel=2)
            lists.warnings.append(message)
            lists.variant[split] = f"custom ({len(paths)})"
    return lists


def read_protocol(split_dir: str | Path | None, protocol: str) -> SplitLists:
    """Read and validate the split lists of a published protocol (``S1``, ``S1-motionmar``, ``S3``)."""
    if protocol not in PROTOCOLS:
        raise ProtocolError(f"unknown protocol {protocol!r}; known: {', '.join(PROTOCOLS)}")
    if split_dir is None:
        raise ProtocolError(
            f"data.split_dir is not set: protocol {protocol} needs its split lists. {WHERE_TO_GET}"
        )
    spec = PROTOCOLS[protocol]
    folder = Path(split_dir).expanduser() / spec.folder
    if not folder.is_dir():
        raise ProtocolError(f"{folder}: split folder not found. {WHERE_TO_GET}")
    splits = {
        split: [entry for name in files for entry in read_list(folder / name, spec.subsets)]
        for split, files in spec.files.items()
    }
    return validate_splits(SplitLists(splits), spec.expected, str(folder))
