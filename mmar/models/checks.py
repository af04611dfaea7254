"""The size checks every model config makes in ``__post_init__``, with one wording."""

from __future__ import annotations


def check_heads(config) -> None:
    """``config.width`` splits evenly over ``config.heads`` (at least one) attention heads."""
    if config.heads < 1 or config.width % config.heads:
        raise ValueError(
            f"{type(config).__name__}: width {config.width} must be a multiple of heads "
            f"{config.heads}"
        )


def check_sizes(config, names: tuple[str, ...]) -> None:
    """Every field in ``names`` is at least 1; the error lists all that are not."""
    small = {name: getattr(config, name) for name in names if getattr(config, name) < 1}
    if small:
        raise ValueError(f"{type(config).__name__}: sizes must be >= 1, got {small}")
