"""The tracker layout every layer agrees on (docs/conventions.md), below both ``data`` and ``models``.

One tracker's 18 feature values, in order: its global rotation in 6D, its rotational velocity
``R_{t-1}^T R_t`` in 6D, its world position and its per-frame position difference. Device
recordings append a validity flag (:mod:`mmar.data.device`), 19 values.
"""

from __future__ import annotations

ROT6D = 6  # values of a 6D rotation (the first two columns of the matrix)
TRACKER_DIM = 18  # feature values per tracker
ROTATION = slice(0, 6)
ROTATIONAL_VELOCITY = slice(6, 12)
POSITION = slice(12, 15)
POSITION_DELTA = slice(15, 18)
HEAD = 15  # the head joint: the body is placed on its tracker
