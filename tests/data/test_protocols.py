import pytest

from mmar.data.protocols import ProtocolError, read_protocol


@pytest.mark.parametrize(
    "protocol, train, test, variant",
    [
        ("S1", 4814, 536, "avatarposer"),
        ("S1-motionmar", 4813, 536, "motionmar"),
        ("S3", 11753, 1307, "motionmar"),
    ],
)
def test_published_lists(shared_dir, protocol, train, test, variant):
    lists = read_protocol(shared_dir / "protocols", protocol)
    assert lists.counts() == {"train": train, "test": test}
    assert lists.variant["train"] == variant and not lists.warnings
    assert all(p.endswith("_poses.npz") for p in lists.splits["test"])


def test_missing_lists_say_where_to_get_them(tmp_path):
    with pytest.raises(ProtocolError, match="AvatarPoser"):
        read_protocol(None, "S1")
    with pytest.raises(ProtocolError, match=r"split folder not found.*AvatarPoser"):
        read_protocol(tmp_path, "S3")
    with pytest.raises(ProtocolError, match="unknown protocol"):
        read_protocol(tmp_path, "S9")


def _lists(tmp_path, train, test):
    (tmp_path / "S3").mkdir(exist_ok=True)
    (tmp_path / "S3" / "train.txt").write_text("\n".join(train) + "\n")
    (tmp_path / "S3" / "test.txt").write_text("\n".join(test) + "\n")


@pytest.mark.parametrize(
    "train, message",
    [
        (["CMU/01/01_01_poses.npz", "CMU/01/01_01_poses.npz"], "train.txt:2: duplicate"),
        (["CMU/01/01_01_poses.txt"], "train.txt:1: .* is not an .npz path"),
        (["Mixamo/01/a_poses.npz"], "train.txt:1: .* is not under one of"),
        (["CMU/02/02_01_poses.npz"], "1 sequences in both train and test"),
    ],
)
def test_malformed_lists(tmp_path, train, message):
    _lists(tmp_path, train, ["CMU/02/02_01_poses.npz"])
    with pytest.raises(ProtocolError, match=message):
        read_protocol(tmp_path, "S3")


def test_unpublished_counts_warn_and_are_recorded(tmp_path):
    _lists(
        tmp_path, ["CMU/01/01_01_poses.npz", "", "KIT/3/walk_poses.npz"], ["CMU/02/02_01_poses.npz"]
    )
    with pytest.warns(UserWarning, match="published protocol has (11753|1307)"):
        lists = read_protocol(tmp_path, "S3")
    assert lists.counts() == {"train": 2, "test": 1}
    assert lists.variant == {"train": "custom (2)", "test": "custom (1)"}
    assert len(lists.warnings) == 2
