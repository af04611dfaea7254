"""mmar: MotionMAR reproduced — multi-scale autoregressive full-body motion from sparse trackers.

``mmar.load(<run record | stage folder | official:s1>)`` gives a trained model as a
:class:`~mmar.reconstructor.Reconstructor` (README, "Use a trained model").
"""

from __future__ import annotations

__version__ = "0.1.0"


def load(source, overrides=(), device="cpu"):
    """A trained model, ready to reconstruct or stream (:func:`mmar.loading.load`).

    Imported on first use, so ``import mmar`` (and ``mmar --help``) stays free of torch.
    """
    from mmar.loading import load as _load

    return _load(source, overrides, device)
