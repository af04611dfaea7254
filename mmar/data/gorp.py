"""The device-tracked data sources: ``data=gorp`` (recordings on disk) and ``data=gorp_sim``.

Both end as a folder of device recordings with split lists and a :class:`DeviceReader`, which
``prepare`` runs on every file in place of the AMASS reader: the simulated set goes through exactly
the code real GORP files will.

- ``gorp``: ``data.device_dir`` holds the recordings, read by ``data.adapter`` (``open``: the open
  format of :mod:`mmar.data.device`), and ``splits/{train,test}.txt`` (or ``data.split_dir``) of
  paths relative to it.
- ``gorp_sim``: devices simulated (:mod:`mmar.data.gorp_sim`, knobs ``data.devices``) on the
  AMASS-format motion of ``data.base`` (a source config of its own: synthetic, cmu, folder or
  amass), written once into ``raw/gorp_sim-<hash>`` under the same names and splits as the base.

With ``data.calibration.offsets: train`` the device offsets are fitted once over the training split
(cached in ``raw/offsets-<hash>.json``) and applied to every sequence, test included: the test
ground truth never informs the input.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from mmar.body.skeleton import Skeleton
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.calibration import CalibrationConfig, DeviceReader, OffsetFit, fit_offsets
from mmar.data.device import DEVICE_JOINTS, get_adapter, save_device_sequence
from mmar.data.gorp_sim import DeviceSimConfig, simulate
from mmar.data.protocols import ProtocolError, SplitLists, read_list, validate_splits
from mmar.data.sources import ResolvedSource, data_dir, resolve_source, source_failure
from mmar.utils import inside, stable_hash, write_json

log = logging.getLogger(__name__)
SIM_VERSION = 1  # bump when gorp_sim.py changes what it writes


def device_lists(root: Path, split_dir: str | Path | None = None) -> SplitLists:
    """``train.txt`` / ``test.txt`` in ``split_dir`` (default ``<root>/splits``): one recording per
    line, relative to ``root`` (no absolute or ``..`` entries), any file type (an adapter may read
    a release's own files)."""
    folder = Path(split_dir).expanduser() if split_dir else root / "splits"
    lists = {}
    for split in ("train", "test"):
        path = folder / f"{split}.txt"
        if not path.is_file():
            raise ProtocolError(f"{path}: split list not found (one recording per line)")
        lists[split] = read_list(path, subsets=None, suffix=None, root=root)
    return validate_splits(SplitLists(lists), {}, str(folder))


def _skeleton(data: Mapping[str, Any]) -> Skeleton:
    from mmar.data.prepare import skeleton_for  # prepare imports the sources

    return skeleton_for(data)


def _stat(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def _train_offsets(
    data: Mapping[str, Any],
    source: ResolvedSource,
    adapter: str,
    config: CalibrationConfig,
    cache: Path,
) -> dict[str, dict[str, list[float]]]:
    """Offsets fitted over the training split, cached on the files and the settings."""
    skeleton, tracked = _skeleton(data), tuple(int(j) for j in data["tracked_joints"])
    names = source.lists.splits["train"]
    key = {
        "files": [(n, *_stat(source.root / n)) for n in names if (source.root / n).is_file()],
        "root": str(source.root),
        "adapter": adapter, "calibration": vars(config), "tracked": tracked,
        "skeleton": skeleton.fingerprint(),
    }  # fmt: skip
    record = cache / "raw" / f"offsets-{stable_hash(key, 12)}.json"
    if record.is_file():
        return json.loads(record.read_text())["offsets"]
    total: dict[str, OffsetFit] = {}
    fitted = 0
    for path in (source.root / name for name in names):
        try:
            fits = fit_offsets(get_adapter(adapter).read(path), skeleton, tracked, config)
        except (SequenceError, ValueError) as err:  # prepare reports the file again
            log.warning("offset fit skips %s: %s", path, err)
            continue
        for device, fit in fits.items():
            total.setdefault(device, OffsetFit()).merge(fit)
        fitted += 1
    if not total:
        raise ProtocolError(f"{source.root}: no training recording to fit device offsets on")
    offsets = {device: fit.solve().config() for device, fit in total.items()}
    log.info("device offsets fitted over %d training recordings: %s", fitted, offsets)
    write_json(record, {"offsets": offsets, "frames": {d: f.count for d, f in total.items()}})
    return offsets


def _with_reader(data: Mapping[str, Any], source: ResolvedSource, cache: Path) -> ResolvedSource:
    try:
        config = CalibrationConfig(**dict(data.get("calibration") or {}))
        adapter = str(data.get("adapter", "open"))
        get_adapter(adapter)
        offsets = None
        if config.offsets == "fixed":
            offsets = {d: o.config() for d, o in config.fixed_offsets().items()}
    except (TypeError, ValueError) as err:
        raise ProtocolError(f"data.calibration / data.adapter: {err}") from err
    missing = sorted(set(int(j) for j in data["tracked_joints"]) - set(DEVICE_JOINTS.values()))
    if missing:
        raise ProtocolError(
            f"data.tracked_joints: no device tracks joints {missing} ({DEVICE_JOINTS})"
        )
    if config.offsets == "train":
        offsets = _train_offsets(data, source, adapter, config, cache)
    return replace(source, reader=DeviceReader(adapter, config, offsets))


def gorp_source(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    root = data_dir(data, "device_dir", "the folder of device recordings")
    lists = device_lists(root, data.get("split_dir"))
    return _with_reader(data, ResolvedSource(root, lists, data.get("protocol", "gorp")), cache)


def gorp_sim_source(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    base_config = dict(data.get("base") or {})
    if base_config.get("source", "amass") in ("gorp", "gorp_sim"):
        raise ProtocolError("data.base: simulate devices on AMASS-format motion, not on devices")
    try:
        config = DeviceSimConfig(**dict(data.get("devices") or {}))
    except (TypeError, ValueError) as err:
        raise ProtocolError(f"data.devices: {err}") from err
    base = resolve_source(base_config, cache)
    skeleton = _skeleton(data)
    key = {
        "base": str(base.root), "lists": stable_hash(base.lists.splits), "devices": vars(config),
        "skeleton": skeleton.fingerprint(), "version": SIM_VERSION,
    }  # fmt: skip
    root = cache / "raw" / f"gorp_sim-{stable_hash(key, 10)}"
    simulated, failures = _simulate_all(base, root, skeleton, config)
    splits = {s: [n for n in names if n in simulated] for s, names in base.lists.splits.items()}
    lists = validate_splits(SplitLists(splits), {}, str(root))
    protocol = data.get("protocol", "gorp_sim")
    source = ResolvedSource(root, lists, protocol, failures=(*base.failures, *failures))
    return _with_reader(data, source, cache)


def _simulate_all(
    base: ResolvedSource, root: Path, skeleton: Skeleton, config: DeviceSimConfig
) -> tuple[set[str], list[dict[str, Any]]]:
    """Simulate the base's files not yet simulated from their current content; the names done
    and, per file skipped, a failure entry for ``report.json``.

    ``root/simulated.json`` maps each name to its base file's (size, mtime): a changed file is
    simulated again, an unchanged set costs one ``stat`` per file. Every output stays under
    ``root`` (:func:`mmar.utils.inside`), checked for all names before any is written.
    """
    names = [n for names in base.lists.splits.values() for n in names]
    try:
        outs = {name: inside(root, name, f"data.base split entry of {base.root}") for name in names}
    except ValueError as err:
        raise ProtocolError(str(err)) from None
    record_path = root / "simulated.json"
    previous = json.loads(record_path.read_text()) if record_path.is_file() else {}
    record, failures = {}, []
    for name, out in outs.items():
        source = base.root / name
        try:
            stat = _stat(source)
            if previous.get(name) != stat or not out.is_file():
                save_device_sequence(out, simulate(load_sequence(source), name, skeleton, config))
        except (OSError, SequenceError) as err:
            log.warning("gorp_sim skips %s: %s", source, err)
            failures.append(source_failure(name, source, err, "gorp_sim"))
            continue
        record[name] = stat
    if record != previous:
        log.info("simulated devices on %d sequences of %s into %s", len(record), base.root, root)
        write_json(record_path, record)
    return set(record), failures
