"""The asymmetric circle grid: ``findCirclesGrid``'s blob centres, labelled by the image."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.boards.grid import orient_grid
from pipeline.boards.pattern import BoardPattern, Detection, Orientation, Tries
from pipeline.config import CalibrationParams

if TYPE_CHECKING:
    from pipeline.boards import BoardSpec


def _circles_points(columns: int, rows: int) -> np.ndarray:
    # OpenCV's asymmetric grid: centres in a row 2 units apart, odd rows shifted by one, rows 1 unit apart.
    row, column = np.mgrid[0:rows, 0:columns]
    return np.c_[(2 * column + row % 2).ravel(), row.ravel()].astype(float)


def _detect_circles(
    gray: np.ndarray,
    board: BoardSpec,
    params: CalibrationParams,
    orientation: Orientation = "pattern",
    tries: Tries = "all",
) -> Detection | None:
    # Blob centres need no sub-pixel refinement; every circle looks alike, so the image orders them.
    found, centres = cv2.findCirclesGrid(gray, board.pattern_size, flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
    if not found:
        return None
    points = orient_grid(gray, centres.reshape(-1, 2).astype(np.float64), board, "image")
    return None if points is None else Detection(points, np.arange(len(points)))


def _circles_found(gray: np.ndarray, board: BoardSpec) -> bool:
    found, _ = cv2.findCirclesGrid(gray, board.pattern_size, flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
    return bool(found)


def _circles_extent(columns: int, rows: int) -> tuple[tuple[float, float], tuple[float, float]]:
    return (-1.0, 2.0 * (columns - 1) + 2.0), (-1.0, float(rows))


def _circles_dark(board: BoardSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    columns, rows = board.columns, board.rows
    row = np.round(y)
    column = np.round((x - row % 2) / 2.0)
    centre_x, centre_y = 2.0 * column + row % 2, row
    valid = (row >= 0) & (row < rows) & (column >= 0) & (column < columns)
    return valid & ((x - centre_x) ** 2 + (y - centre_y) ** 2 < 0.4**2)


PATTERN = BoardPattern(
    "circles-asymmetric",
    "spacing_mm",
    _circles_points,
    _detect_circles,
    _circles_found,
    _circles_extent,
    _circles_dark,
)
