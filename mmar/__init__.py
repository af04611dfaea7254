"""mmar: MotionMAR reproduced — multi-scale autoregressive full-body motion from sparse trackers."""

__version__ = "0.1.0"
