"""Issue 16, paths: a name from a split list, a config, a record or a file is refused unless it
stays under its root, and no command writes outside its output or cache folder.

One test per entry point; each asserts the refusal (or, for table names, the sanitised name) and
that a sentinel outside the root is untouched and nothing new appeared beside it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from mmar import viz
from mmar.body.skeleton import JOINT_NAMES
from mmar.config import compose
from mmar.data.amass import save_sequence
from mmar.data.bvh import write_bvh
from mmar.data.gorp import device_lists
from mmar.data.prepare import prepare
from mmar.data.protocols import ProtocolError, read_list, read_protocol
from mmar.data.sources import resolve_source
from mmar.paths import RESULTS_DIR
from mmar.results import new_record, write_record
from mmar.tables import cli as tables_cli
from mmar.utils import inside, plain, relative_name
from tests.data.helpers import smooth_motion, write_motion

PAPER = RESULTS_DIR / "paper" / "paper_results.csv"


def _files(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file() or p.is_symlink()}


@pytest.fixture
def outside(tmp_path):
    """A folder outside every root, holding the user's own file (a sentinel): after each test it
    must hold exactly that file, unchanged."""
    folder = tmp_path / "outside"
    sentinel = write_motion(folder / "own_poses.npz", seed=7)
    before = sentinel.read_bytes()
    yield folder
    assert _files(folder) == {sentinel}, "something was written outside the root"
    assert sentinel.read_bytes() == before, "the user's own file was overwritten"


# --- the helper -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "clean"),
    [("CMU/./s1/x.npz", "CMU/s1/x.npz"), ("CMU//s1/x.npz/", "CMU/s1/x.npz"), ("./a", "a")],
)
def test_aliases_of_one_file_normalise_to_one_name(name, clean):
    assert relative_name(name, "list.txt:1") == clean


@pytest.mark.parametrize(
    ("name", "problem"),
    [("/etc/passwd", "is absolute"), ("a/../../b", "has a '..' part"), ("..", "has a '..' part"),
     (".", "is empty"), ("", "is empty")],
)  # fmt: skip
def test_the_helper_refuses_names_that_leave_their_root(tmp_path, name, problem):
    under = re.escape(str(tmp_path.resolve()))
    with pytest.raises(ValueError, match=rf"^where it came from: .* {problem}; .* under {under}$"):
        inside(tmp_path, name, "where it came from")


def test_the_helper_resolves_links(tmp_path, outside):
    root = tmp_path / "root"
    root.mkdir()
    (root / "link").symlink_to(outside, target_is_directory=True)
    (root / "file").symlink_to(outside / "own_poses.npz")
    assert inside(root, "a/./b.npz", "x") == root / "a" / "b.npz"
    for name in ("link/new.npz", "file"):
        where = re.escape(f"list.txt:4: '{name}' leads outside {root.resolve()}")
        with pytest.raises(ValueError, match=rf"^{where}"):
            inside(root, name, "list.txt:4")


# --- split lists: AMASS protocols, folder sources, device lists -------------------------------


def _amass_lists(split_dir: Path, train: list[str]) -> None:
    (split_dir / "S3").mkdir(parents=True, exist_ok=True)
    (split_dir / "S3" / "train.txt").write_text("\n".join(train) + "\n")
    (split_dir / "S3" / "test.txt").write_text("CMU/02/02_01_poses.npz\n")


@pytest.mark.parametrize(
    ("entry", "problem"),
    [
        ("/abs/CMU/01_poses.npz", "is absolute"),
        ("CMU/../../../outside/own_poses.npz", "has a '..' part"),  # the subset check saw 'CMU'
        ("CMU/01/../../../x_poses.npz", "has a '..' part"),
    ],
)
def test_amass_split_lists_refuse_entries_outside_the_root(tmp_path, outside, entry, problem):
    _amass_lists(tmp_path / "lists", ["CMU/01/01_01_poses.npz", entry])
    with pytest.raises(ProtocolError, match=re.escape(f"S3/train.txt:2: '{entry}' {problem}")):
        read_protocol(tmp_path / "lists", "S3")


def test_amass_split_list_aliases_are_one_file(tmp_path):
    _amass_lists(tmp_path / "lists", ["CMU/./01/01_01_poses.npz", "KIT//3/walk_poses.npz"])
    with pytest.warns(UserWarning, match="published protocol"):
        lists = read_protocol(tmp_path / "lists", "S3")
    assert lists.splits["train"] == ["CMU/01/01_01_poses.npz", "KIT/3/walk_poses.npz"]
    _amass_lists(tmp_path / "lists", ["CMU/01/01_01_poses.npz", "CMU/./01/01_01_poses.npz"])
    with pytest.raises(ProtocolError, match=r"train\.txt:2: duplicate entry .* \(line 1\)"):
        read_protocol(tmp_path / "lists", "S3")


@pytest.fixture
def folder(tmp_path):
    """A folder source of two AMASS-format files with their split lists."""
    root = tmp_path / "raw"
    for name in ("A/a_poses.npz", "A/b_poses.npz"):
        write_motion(root / name, frames=60, seed=len(name))
    (root / "splits").mkdir()
    (root / "splits" / "test.txt").write_text("A/b_poses.npz\n")
    return root


@pytest.mark.parametrize("entry", ["{own}", "../outside/own_poses.npz"])
def test_folder_split_lists_refuse_entries_outside_the_root(folder, outside, tmp_path, entry):
    entry = entry.format(own=outside / "own_poses.npz")
    (folder / "splits" / "train.txt").write_text(f"A/a_poses.npz\n\n{entry}\n")
    where = re.escape(f"splits/train.txt:3: '{entry}' ")
    with pytest.raises(ProtocolError, match=rf"{where}.* under {re.escape(str(folder))}$"):
        resolve_source({"source": "folder", "root": str(folder)}, tmp_path / "cache")
    assert not (tmp_path / "cache").exists()


@pytest.mark.parametrize("entry", ["/etc/passwd", "../outside/own_poses.npz", "rec/../../x.csv"])
def test_device_lists_refuse_entries_outside_the_root(tmp_path, outside, entry):
    root = tmp_path / "devices"
    (root / "splits").mkdir(parents=True)
    (root / "splits" / "train.txt").write_text(f"rec/a.csv\n{entry}\n")
    (root / "splits" / "test.txt").write_text("rec/./b.csv\n")
    where = re.escape(f"splits/train.txt:2: '{entry}' ")
    with pytest.raises(ProtocolError, match=rf"{where}.* under {re.escape(str(root))}$"):
        device_lists(root)
    (root / "splits" / "train.txt").write_text("rec/a.csv\n")
    assert device_lists(root).splits == {"train": ["rec/a.csv"], "test": ["rec/b.csv"]}


def test_read_list_names_the_file_and_line(tmp_path):
    (tmp_path / "l.txt").write_text("CMU/a_poses.npz\n/CMU/b_poses.npz\n")
    where = re.escape(f"{tmp_path}/l.txt:2: '/CMU/b_poses.npz' is absolute")
    with pytest.raises(ProtocolError, match=rf"^{where}"):
        read_list(tmp_path / "l.txt")


# --- data=gorp_sim: simulated recordings stay in the cache -------------------------------------


def _gorp_sim(root: Path) -> dict:
    data = plain(compose("train", ["data=gorp_sim"]).data)
    data["base"] = {"source": "folder", "root": str(root)}
    return data


@pytest.mark.parametrize("entry", ["{own}", "../../../outside/own_poses.npz"])
def test_gorp_sim_never_writes_outside_the_cache(folder, outside, tmp_path, entry):
    """The measured failures: an absolute name overwrote the user's file in place, a ``..`` name
    wrote outside the cache. Now the list is refused before anything is simulated."""
    entry = entry.format(own=outside / "own_poses.npz")
    (folder / "splits" / "train.txt").write_text(f"A/a_poses.npz\n{entry}\n")
    with pytest.raises(ProtocolError, match=re.escape(f"train.txt:2: '{entry}'")):
        resolve_source(_gorp_sim(folder), tmp_path / "cache")
    assert not (tmp_path / "cache").exists()


def test_gorp_sim_refuses_a_link_out_of_its_folder(folder, outside, tmp_path):
    (folder / "splits" / "train.txt").write_text("A/a_poses.npz\n")
    data, cache = _gorp_sim(folder), tmp_path / "cache"
    root = resolve_source(data, cache).root
    assert _files(root) == {root / "A/a_poses.npz", root / "A/b_poses.npz", root / "simulated.json"}
    for path in _files(root):
        path.unlink()
    (root / "A").rmdir()
    (root / "A").symlink_to(outside, target_is_directory=True)  # a planted link in the cache
    where = re.escape(f"'A/a_poses.npz' leads outside {root.resolve()}")
    with pytest.raises(ProtocolError, match=where):
        resolve_source(data, cache)


# --- data=cmu: BVH imports stay under raw/bvh-<hash>, their failures are per-file entries -------


@pytest.fixture
def bvh_data(tmp_path):
    """Three small BVH clips on the SMPL skeleton (imported with a joint map file), one garbage."""
    folder = tmp_path / "bvh"
    for seed, name in enumerate(("walk_a", "walk_b", "walk_c")):
        poses, trans = smooth_motion(20, seed)
        write_bvh(folder / f"{name}.bvh", poses, trans, 60.0)
    (folder / "garbage.bvh").write_text("HIERARCHY\nROOT nothing\n")
    joint_map = tmp_path / "smpl.map"
    joint_map.write_text("".join(f"{name} {name}\n" for name in JOINT_NAMES))
    return {
        "name": "cmu", "source": "cmu", "bvh_dir": str(folder), "joint_map": str(joint_map),
        "bvh_scale": 0.01, "bvh_calibration": None, "tracked_joints": [15, 20, 21],
    }  # fmt: skip


def _listed(source) -> list[str]:
    return sorted(name for names in source.lists.splits.values() for name in names)


def test_bvh_import_failures_are_per_file_entries(bvh_data, tmp_path):
    source = resolve_source(bvh_data, tmp_path / "cache")
    assert _listed(source) == [f"CMU_bvh/walk_{c}_poses.npz" for c in "abc"]
    (failure,) = source.failures
    assert failure["name"] == "garbage.bvh" and failure["stage"] == "bvh import"
    assert failure["file"] == str(tmp_path / "bvh" / "garbage.bvh") and failure["error"]
    assert resolve_source(bvh_data, tmp_path / "cache").failures == source.failures  # remembered


def test_bvh_import_failures_reach_the_report(bvh_data, tmp_path):
    store = prepare(bvh_data, tmp_path / "cache", workers=1, progress=False)
    report = json.loads((store.path / "report.json").read_text())
    assert [f["name"] for f in report["failures"]] == ["garbage.bvh"]


def test_bvh_imports_refuse_a_link_out_of_their_folder(bvh_data, tmp_path, outside):
    cache = tmp_path / "cache"
    root = resolve_source(bvh_data, cache).root
    planted = root / "CMU_bvh" / "walk_a_poses.npz"
    planted.unlink()
    planted.symlink_to(outside / "own_poses.npz")  # a link planted in the cache
    source = resolve_source(bvh_data, cache)
    assert _listed(source) == [f"CMU_bvh/walk_{c}_poses.npz" for c in "bc"]
    (failure,) = [f for f in source.failures if f["name"] == "walk_a.bvh"]
    assert f"'CMU_bvh/walk_a_poses.npz' leads outside {root.resolve()}" in failure["error"]
    for path in (root / "CMU_bvh").iterdir():
        path.unlink()
    (root / "CMU_bvh").rmdir()
    (root / "CMU_bvh").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ProtocolError, match=r"0 clip\(s\) imported"):
        resolve_source(bvh_data, cache)
    record = json.loads((root / "import.json").read_text())
    assert list(record["failures"]) == ["garbage.bvh"]  # a link is no failure of the file's content


# --- mmar tables: file names from records stay inside --out ------------------------------------


def _record(runs: Path, name, **fields) -> None:
    record = new_record(
        "train", "r", status="ok", seed=0, meta={"model": "motionmar", "ablation": "none"},
        data={"name": name, "source": "amass", "tracked_joints": [15, 20, 21]},
        metrics={"mpjpe": 3.0, "mpjre": 2.5}, **fields,
    )  # fmt: skip
    write_record(record, runs)


def _tables(tmp_path, capsys) -> tuple[int, str]:
    code = tables_cli(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
                       "--paper", str(PAPER), "--bench"])  # fmt: skip
    return code, capsys.readouterr().err


def test_table_names_from_records_stay_inside_out(tmp_path, outside, capsys):
    runs, out = tmp_path / "runs", tmp_path / "out"
    names = ("amass_s1", "../outside/evil", str(outside / "abs"), ".hidden", "a b\\c", "x" * 300)
    for name in names:
        _record(runs, name)
    code, _ = _tables(tmp_path, capsys)
    assert code == 0
    stems = sorted(p.stem for p in out.iterdir() if p.suffix == ".md")
    assert "main_s1" in stems and "README" in stems  # safe names are kept as they were
    assert len([s for s in stems if s.startswith("main_")]) == len(names)
    assert all(re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,120}", s) for s in stems), stems
    assert not any(".." in s for s in stems)
    assert _files(tmp_path) <= _files(out) | _files(runs) | _files(outside)
    assert "| main | ../outside/evil |" in (out / "README.md").read_text()  # shown as recorded


def test_tables_refuse_a_link_out_of_out(tmp_path, outside, capsys):
    _record(tmp_path / "runs", "amass_s1")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "main_s1.md").symlink_to(outside / "own_poses.npz")
    code, err = _tables(tmp_path, capsys)
    assert code == 2 and "'main_s1.md' leads outside" in err
    assert _files(tmp_path / "out") == {tmp_path / "out" / "main_s1.md"}  # nothing written


# --- mmar tables: a garbage record is skipped with one warning naming it -----------------------


@pytest.mark.parametrize(
    "garbage",
    [
        "{not json",
        "[1, 2]",
        '{"id": "x", "kind": "train", "status": "ok"}',
        '{"id": "y", "kind": "train", "meta": "motionmar", "metrics": {"mpjpe": 1}}',
        '{"id": "z", "kind": "train", "data": {"name": {"a": 1}}, "metrics": {"mpjpe": 1}}',
        '{"id": "w", "kind": "train", "meta": {"experiment": [1]}, "metrics": {"mpjpe": 1}}',
        '{"id": "v", "kind": "train", "config": "x", "metrics": {"mpjpe": "many"}}',
        "\xff\xfe",
    ],
)
def test_a_garbage_record_is_skipped_with_one_warning(tmp_path, capsys, garbage):
    _record(tmp_path / "runs", "amass_s1")
    bad = tmp_path / "runs" / "zz-garbage.json"
    bad.write_bytes(garbage.encode("latin-1"))
    code, err = _tables(tmp_path, capsys)
    assert code == 0 and (tmp_path / "out" / "main_s1.md").is_file()
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and f"{bad}: skipped, not a usable results record" in warnings[0]
    assert "Traceback" not in err
    assert "1 unusable files skipped" in (tmp_path / "out" / "README.md").read_text()


# --- mmar visualize: a degenerate file ----------------------------------------------------------


def test_visualize_names_the_file_and_the_problem(tmp_path, capsys):
    motion = tmp_path / "still_poses.npz"
    save_sequence(motion, np.zeros((5, 22, 3)), np.zeros((5, 3)), 60.0)
    model = tmp_path / "huge_model.npz"  # rest joints 1e30 m out: "Singular matrix" before
    np.savez(model, v_template=np.full((22, 3), 1e30), J_regressor=np.eye(22))
    for out in ("strip.png", "clip.gif"):
        assert viz.cli([str(motion), "--out", str(tmp_path / out), "--model", str(model)]) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"error: {motion}: cannot draw: joints reach 1e+30 m"), err
        assert "Singular" not in err and not (tmp_path / out).exists()
