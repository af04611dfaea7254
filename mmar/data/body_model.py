"""Rest joints from a user's SMPL-H ``model.npz``, read with numpy and without unpickling.

``J = J_regressor @ (v_template + shapedirs · betas)``; the first 22 rows are the body joints. The
official ``.pkl`` models need pickle; convert them once to ``.npz`` (the AMASS release ships the
``smplh/{male,female}/model.npz`` layout this reader expects).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from mmar.body.skeleton import NUM_JOINTS, PARENTS, Skeleton
from mmar.utils import NpzError, read_npz


class ModelFileError(ValueError):
    """A body model file that cannot give the rest skeleton; the message names file and problem."""


def _read(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ModelFileError(f"{path}: no such body model file")
    try:
        return read_npz(path, ("v_template", "J_regressor", "shapedirs", "kintree_table"))
    except NpzError as err:
        raise ModelFileError(f"{path}: {err}") from err


def rest_joints_from_model_file(
    path: str | Path, betas: Tensor | np.ndarray | None = None
) -> Tensor:
    """The 22 body rest joints ``[22, 3]`` float64 of an SMPL-H model file, for ``betas`` (default 0)."""
    path = Path(path)
    arrays = _read(path)
    for key in ("v_template", "J_regressor"):
        if key not in arrays:
            raise ModelFileError(f"{path}: missing key {key!r} (found {sorted(arrays)})")
    v_template = arrays["v_template"].astype(np.float64)
    regressor = arrays["J_regressor"].astype(np.float64)
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        raise ModelFileError(f"{path}: v_template must be (V, 3), got {v_template.shape}")
    if (
        regressor.ndim != 2
        or regressor.shape[1] != v_template.shape[0]
        or regressor.shape[0] < NUM_JOINTS
    ):
        raise ModelFileError(
            f"{path}: J_regressor must be (>=22, {v_template.shape[0]}), got {regressor.shape}"
        )
    if "kintree_table" in arrays:
        parents = arrays["kintree_table"][0, :NUM_JOINTS].astype(np.int64)
        parents[parents >= 2**31] = -1  # stored as uint32 in the release files
        parents[0] = -1
        if tuple(parents.tolist()) != PARENTS:
            raise ModelFileError(
                f"{path}: kinematic tree is not the SMPL body tree: {parents.tolist()}"
            )
    vertices = v_template
    if betas is not None:
        betas = np.asarray(betas, dtype=np.float64).reshape(-1)
        if "shapedirs" not in arrays:
            raise ModelFileError(f"{path}: betas given but the model has no 'shapedirs'")
        shapedirs = arrays["shapedirs"].astype(np.float64)
        if betas.shape[0] > shapedirs.shape[-1]:
            raise ModelFileError(
                f"{path}: {betas.shape[0]} betas but only {shapedirs.shape[-1]} shape dirs"
            )
        vertices = v_template + shapedirs[..., : betas.shape[0]] @ betas
    joints = regressor[:NUM_JOINTS] @ vertices
    if not np.isfinite(joints).all():
        raise ModelFileError(f"{path}: rest joints are not finite")
    return torch.from_numpy(joints)


def skeleton_from_model_file(
    path: str | Path, betas: Tensor | np.ndarray | None = None
) -> Skeleton:
    """The protocol skeleton with the rest joints of a user's SMPL-H ``model.npz``."""
    return Skeleton(rest_joints_from_model_file(path, betas), source=f"model:{Path(path).name}")
