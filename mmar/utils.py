"""Small shared helpers: atomic writes, stable hashing, JSON, names kept under their root."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any


@contextlib.contextmanager
def atomic_write(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds.

    Readers never see a half-written file and an interrupt leaves what was there before intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}"
    )
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    tmp_path.chmod(0o666 & ~umask)  # mkstemp makes files owner-only; keep the usual permissions
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def relative_name(name: str, what: str, root: str | Path | None = None) -> str:
    """``name`` as a clean relative POSIX path (``CMU/./s1//x.npz`` -> ``CMU/s1/x.npz``), so two
    spellings of one file compare equal. An absolute name, a ``..`` part or an empty name raise
    ValueError naming ``what`` (where the name came from, e.g. ``train.txt:3``), the name and
    ``root`` (the folder it must stay under, when known)."""
    path = PurePosixPath(name)
    if path.is_absolute():
        problem = "is absolute"
    elif ".." in path.parts:
        problem = "has a '..' part"
    elif not path.parts:
        problem = "is empty"
    else:
        return path.as_posix()
    under = root or "the data root"
    raise ValueError(f"{what}: {name!r} {problem}; a name must be a relative path under {under}")


def inside(root: str | Path, name: str, what: str) -> Path:
    """``root / name``, refused (ValueError naming ``what``, the name and the root) unless the
    name is relative (:func:`relative_name`) and, symbolic links resolved, stays under ``root``."""
    base = Path(root).resolve()
    relative = relative_name(name, what, base)
    target = (base / relative).resolve()
    if not target.is_relative_to(base):
        raise ValueError(f"{what}: {name!r} leads outside {base} (to {target}, through a link)")
    return Path(root) / relative


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (sorted keys, so equal objects give equal files)."""
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=str) + "\n")


def stable_hash(obj: Any, length: int = 16) -> str:
    """A short hex digest of a JSON-serialisable object, independent of dict order."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


def file_digest(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def plain(cfg: Any) -> Any:
    """A resolved plain-Python copy of an OmegaConf config (anything else is returned as is)."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(cfg, DictConfig | ListConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


class NpzError(ValueError):
    """Why an ``.npz`` archive could not be read (without the file name; callers add it)."""


def read_npz(source: str | Path | bytes, keys: tuple[str, ...] | None = None) -> dict[str, Any]:
    """All (or the named) arrays of an ``.npz`` archive, never unpickling; problems -> :class:`NpzError`."""
    import numpy as np

    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    if not data.startswith(b"PK"):
        raise NpzError("not an .npz archive (no zip header)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files if keys is None or k in keys}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as err:
        raise NpzError(f"not a readable .npz archive (truncated or corrupt: {err})") from err
    except ValueError as err:
        if "pickle" in str(err):
            raise NpzError(
                "holds pickled objects; refusing to unpickle (allow_pickle=False)"
            ) from err
        raise NpzError(f"unreadable array ({err})") from err


def safe_stem(text: str) -> str:
    """``text`` as a file name (a table, a store, a log folder named from content) of letters, digits and ``_.+-``: runs of other characters or of
    dots become ``-``, leading dots and dashes go (no ``..``, no hidden file), and a changed name
    gets a hash of the original so two settings never share a file. Safe names (``main_s1``) are
    kept as they are."""
    stem = re.sub(r"(?:[^A-Za-z0-9_.+-]|\.{2,})+", "-", text).lstrip(".-")[:100]
    return stem if stem == text else f"{stem or 'name'}-{stable_hash(text, 8)}"
