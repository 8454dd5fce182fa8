"""What a board pattern is (:class:`BoardPattern`, one entry of the registry), the points found in one
photo (:class:`Detection`), and the error a bad board description raises.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.errors import PipelineError

if TYPE_CHECKING:
    from pipeline.boards import BoardSpec


Orientation = Literal["pattern", "image"]
Tries = Literal["all", "first", "fallback"]


class BoardError(PipelineError):
    """A board description is missing, malformed or inconsistent."""


@dataclass(frozen=True, eq=False)
class Detection:
    """Board points found in one photo.

    Attributes
    ----------
    image_px : (M, 2) float64
        Sub-pixel image points, pixels.
    ids : (M,) int64
        Each point's index into :meth:`BoardSpec.object_points_m` (all of them,
        in order, for a full-grid pattern; those seen, for ChArUco).
    window_px : int
        The ``cornerSubPix`` half-window used (0: not refined, e.g. circle centres).
    """

    image_px: np.ndarray
    ids: np.ndarray
    window_px: int = 0

    def __post_init__(self) -> None:
        image = np.asarray(self.image_px, np.float64).reshape(-1, 2)
        ids = np.asarray(self.ids, np.int64).ravel()
        if len(ids) != len(image):
            raise BoardError(f"detection: {len(image)} points but {len(ids)} ids")
        for name, value in (("image_px", image), ("ids", ids)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class BoardPattern:
    """One kind of calibration board.

    Attributes
    ----------
    name : str
        The value of ``pattern`` in ``board.toml``.
    size_key : str
        The ``board.toml`` key of its unit length (``square_mm`` or ``spacing_mm``).
    points_squares : callable
        ``(columns, rows) -> (rows * columns, 2)`` board points in OpenCV's
        detection order, in units of the square size.
    detect : callable
        ``(gray, board, params, orientation, tries) -> Detection or None`` (see :func:`detect_board`).
    quick_check : callable
        ``(gray, board) -> bool``: a fast "is this board (of this size) in the photo".
    extent_squares : callable
        ``(columns, rows) -> ((x0, x1), (y0, y1))`` the printed pattern's extent, square units.
    dark : callable
        ``(board, x, y) -> bool array``: where the printed pattern is dark, at
        board points in square units (the renderer draws the board from it).
    partial : bool
        Whether a view may show only part of the board (its points carry ids).
    fallback : bool
        Whether ``detect`` has slower detectors after its first, fast one
        (``tries="fallback"`` finds nothing on a pattern without).
    """

    name: str
    size_key: str
    points_squares: Callable[[int, int], np.ndarray]
    detect: Callable[..., Detection | None]
    quick_check: Callable[[np.ndarray, BoardSpec], bool]
    extent_squares: Callable[[int, int], tuple[tuple[float, float], tuple[float, float]]]
    dark: Callable[[BoardSpec, np.ndarray, np.ndarray], np.ndarray]
    partial: bool = False
    fallback: bool = False
