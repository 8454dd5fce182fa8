"""whip-pipeline: from a video of a falling flexible whip to a fitted N-R PRBM."""

__version__ = "0.1.0"
