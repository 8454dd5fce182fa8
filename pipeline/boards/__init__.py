"""Calibration boards: the registry of patterns, the board record and detection.

Each pattern is one :class:`BoardPattern` entry of :data:`PATTERNS`: where its
points are on the board, how to find them in a photo, and how the board looks
(for the renderer). Adding a pattern is adding an entry here; calibration, the
renderer, ``board.toml`` (:mod:`pipeline.board_toml`) and the CLI all read
the registry.

Board frame: origin at the first inner corner (or circle centre), x along the
board's rows, y along its columns, z = 0 on the board, metres. The first
point is fixed the same way in every photo (:func:`detect_board`):

* a chessboard whose two colourings differ under a half turn (``columns +
  rows`` odd): the square between the first four corners is black;
* a ChArUco board: its markers number the corners (corner 0 is next to the
  printed board's first square);
* otherwise (a colour-symmetric chessboard, a circle grid), and always for
  ``plane.png`` with chessboards and circle grids: the labelling whose rows run
  most nearly to the image's right, so in ``plane.png`` (rows horizontal) the
  origin is the top-left inner corner, x points right and y down.

Every labelling is also made right-handed in the image (a printed board is
seen from its front), so no view is ever mirrored, and one that does not fit
the printed geometry (a circle grid numbered along the wrong lattice
direction) is refused rather than used.

Modules: :mod:`.pattern` the registry's entry and the detection record,
:mod:`.grid` what the full-grid patterns share (corner refinement and
labelling), then one module per pattern (:mod:`.chessboard`,
:mod:`.circles`, :mod:`.charuco`); this module holds the registry, the board
record and :func:`detect_board`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.boards import charuco, chessboard, circles
from pipeline.boards.charuco import (
    CHARUCO_PIXELS_PER_SQUARE,
    MIN_PARTIAL_POINTS,
    aruco_dictionaries,
    charuco_board,
)
from pipeline.boards.grid import (
    SUBPIX_CRITERIA,
    grid_spacing_px,
    label_relabellings,
    orient_grid,
    refine_corners,
    subpix_half_windows,
)
from pipeline.boards.pattern import BoardError, BoardPattern, Detection, Orientation, Tries
from pipeline.config import CalibrationParams

__all__ = [
    "CHARUCO_PIXELS_PER_SQUARE",
    "DETECTION_SETTINGS",
    "MIN_PARTIAL_POINTS",
    "PATTERNS",
    "SUBPIX_CRITERIA",
    "BoardError",
    "BoardPattern",
    "BoardSpec",
    "Detection",
    "Orientation",
    "Tries",
    "aruco_dictionaries",
    "charuco_board",
    "detect_board",
    "detection_settings",
    "grid_spacing_px",
    "label_relabellings",
    "orient_grid",
    "refine_corners",
    "subpix_half_windows",
]

PATTERNS: dict[str, BoardPattern] = {
    pattern.name: pattern for pattern in (chessboard.PATTERN, circles.PATTERN, charuco.PATTERN)
}
"""Board patterns by name; adding a pattern is a module with its entry, and the entry here."""


# ---------------------------------------------------------------- the board record


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes
    ----------
    pattern : str
        A key of :data:`PATTERNS`.
    columns, rows : int
        Points per row and per column, as OpenCV's ``patternSize = (columns, rows)``
        (inner corners of a chessboard or a ChArUco board, circles of a circle grid).
    square_m : float
        The pattern's unit length: a chessboard's square side; for the
        asymmetric grid OpenCV's spacing unit (circle centres in one row are
        ``2 * square_m`` apart, rows are ``square_m`` apart), metres.
    pivot_board_m : (2,) tuple of float, optional
        The pivot O on the board lying in the swing plane, board frame, metres.
    dictionary : str, optional
        ChArUco only: the ArUco dictionary's OpenCV name, e.g. ``"DICT_5X5_100"``.
    marker_m : float, optional
        ChArUco only: the side of a marker, metres (less than ``square_m``).
    """

    pattern: str
    columns: int
    rows: int
    square_m: float
    pivot_board_m: tuple[float, float] | None = None
    dictionary: str | None = None
    marker_m: float | None = None

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise BoardError(
                f"pattern: expected one of {', '.join(repr(p) for p in PATTERNS)}, got {self.pattern!r}"
            )
        for name in ("columns", "rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 2:
                raise BoardError(f"{name}: expected an integer >= 2, got {value!r}")
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            raise BoardError(f"square size: expected a positive length, got {self.square_m!r}")
        if self.pivot_board_m is not None:
            pivot = tuple(float(v) for v in self.pivot_board_m)
            if len(pivot) != 2 or not all(math.isfinite(v) for v in pivot):
                raise BoardError(f"pivot: expected two finite numbers, got {self.pivot_board_m!r}")
            object.__setattr__(self, "pivot_board_m", pivot)
        self._check_charuco()

    def _check_charuco(self) -> None:
        if self.pattern != "charuco":
            if self.dictionary is not None or self.marker_m is not None:
                raise BoardError(f"dictionary and marker size are for ChArUco boards, not a {self.pattern}")
            return
        dictionaries = aruco_dictionaries()
        if self.dictionary not in dictionaries:
            raise BoardError(
                f"dictionary: expected an ArUco dictionary such as 'DICT_5X5_100' "
                f"(one of {', '.join(sorted(dictionaries))}), got {self.dictionary!r}"
            )
        if self.marker_m is None or not (0 < self.marker_m < self.square_m):
            raise BoardError(
                f"marker size: expected a marker side between 0 and the square side "
                f"({1000 * self.square_m:g} mm), got {self.marker_m!r}"
            )
        markers = ((self.columns + 1) * (self.rows + 1)) // 2
        available = cv2.aruco.getPredefinedDictionary(dictionaries[self.dictionary]).bytesList.shape[0]
        if markers > available:
            raise BoardError(
                f"dictionary: {self.dictionary} has {available} markers but a board of "
                f"{self.columns + 1}x{self.rows + 1} squares needs {markers}"
            )

    @property
    def kind(self) -> BoardPattern:
        """The pattern's registry entry."""
        return PATTERNS[self.pattern]

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's ``(points per row, points per column)``."""
        return (self.columns, self.rows)

    @property
    def point_count(self) -> int:
        """Points on the whole board."""
        return self.columns * self.rows

    def object_points_m(self) -> np.ndarray:
        """(rows * columns, 3) float32 board points in OpenCV's detection order, metres."""
        points = np.zeros((self.rows * self.columns, 3), np.float32)
        points[:, :2] = self.kind.points_squares(self.columns, self.rows) * self.square_m
        return points

    def describe(self) -> str:
        """E.g. ``13x12 chessboard``, for messages."""
        return f"{self.columns}x{self.rows} {self.pattern}"

    def resized(self, columns: int, rows: int) -> BoardSpec:
        """The same board with another pattern size (for suggestions)."""
        return replace(self, columns=columns, rows=rows)


DETECTION_SETTINGS = ("subpix_window_fraction", "subpix_window_px")
"""The fields of :class:`pipeline.config.CalibrationParams` that :func:`detect_board` reads (every other
setting leaves a photo's points as they are; a test scans the detectors' sources for any other)."""


def detection_settings(params: CalibrationParams) -> dict[str, object]:
    """The settings a detection depends on, by name (a cache's key)."""
    return {name: getattr(params, name) for name in DETECTION_SETTINGS}


def detect_board(
    gray: np.ndarray,
    board: BoardSpec,
    params: CalibrationParams | None = None,
    *,
    orientation: Orientation = "pattern",
    tries: Tries = "all",
) -> Detection | None:
    """Find the board's points in one grey image.

    Parameters
    ----------
    gray : (H, W) uint8
    board : BoardSpec
    params : CalibrationParams, optional
    orientation : {"pattern", "image"}
        How the first point is chosen when the board allows more than one
        labelling (see the module's docstring): "image" for ``plane.png``.
    tries : {"all", "first", "fallback"}
        Every detector of the pattern in turn, only the first (fast) one, or
        only the others (for a second pass over the views the first missed).

    Returns
    -------
    Detection or None
        None if the board is not found.
    """
    if tries == "fallback" and not board.kind.fallback:
        return None  # one detector: nothing to fall back on
    params = CalibrationParams() if params is None else params
    return board.kind.detect(gray, board, params, orientation, tries)
