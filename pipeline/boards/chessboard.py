"""The chessboard: OpenCV's sector-based detector (the classic one as the fallback), corners refined with
the view's window, the first corner fixed by the colouring when the board allows it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.boards.grid import grid_spacing_px, orient_grid, refine_corners, subpix_half_windows
from pipeline.boards.pattern import BoardPattern, Detection, Orientation, Tries
from pipeline.config import CalibrationParams

if TYPE_CHECKING:
    from pipeline.boards import BoardSpec


SB_FAST_FLAGS = cv2.CALIB_CB_EXHAUSTIVE
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


def _sample(gray: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Bilinear grey levels at (M, 2) pixel positions; (M,) float32."""
    xy = np.asarray(points_px, np.float32).reshape(-1, 1, 2)
    return cv2.remap(gray, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def _chessboard_dark_score(gray: np.ndarray, image_px: np.ndarray, columns: int, rows: int) -> float:
    """How much darker the squares of the first corner's colour are (grey levels; > 0: dark)."""
    grid = image_px.reshape(rows, columns, 2)
    centres = (grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:]) / 4.0
    row, column = np.mgrid[0 : rows - 1, 0 : columns - 1]
    values = _sample(gray, centres.reshape(-1, 2))
    even = ((row + column) % 2 == 0).ravel()
    return float(values[~even].mean() - values[even].mean())


def _chessboard_points(columns: int, rows: int) -> np.ndarray:
    row, column = np.mgrid[0:rows, 0:columns]
    return np.c_[column.ravel(), row.ravel()].astype(float)


def _find_chessboard(gray: np.ndarray, size: tuple[int, int], tries: Tries = "all") -> np.ndarray | None:
    """The sector-based detector first (robust to strong distortion and small squares), then the classic.

    The sector-based detector runs exhaustive first, then exhaustive and
    accurate: the corners are refined by ``cornerSubPix`` afterwards either
    way, and the accurate pass (three times slower) only adds detections in
    hard views (one of OpenCV's 13). ``tries``: "first" runs only the first
    detector, "fallback" only the others.
    """
    attempts = [
        lambda: cv2.findChessboardCornersSB(gray, size, flags=SB_FAST_FLAGS),
        lambda: cv2.findChessboardCornersSB(gray, size, flags=SB_FLAGS),
        lambda: cv2.findChessboardCorners(gray, size, flags=CLASSIC_FLAGS),
    ]
    chosen = {"all": attempts, "first": attempts[:1], "fallback": attempts[1:]}[tries]
    for attempt in chosen:
        found, corners = attempt()
        if found:
            return corners.reshape(-1, 2).astype(np.float64)
    return None


def _detect_chessboard(
    gray: np.ndarray,
    board: BoardSpec,
    params: CalibrationParams,
    orientation: Orientation = "pattern",
    tries: Tries = "all",
) -> Detection | None:
    corners = _find_chessboard(gray, board.pattern_size, tries)
    if corners is None:
        return None
    ids = np.arange(len(corners))
    windows = subpix_half_windows(*grid_spacing_px(corners, ids, board.columns, board.rows), params)
    corners = refine_corners(gray, corners, windows)
    oriented = orient_grid(gray, corners, board, orientation, score=_chessboard_dark_score)
    return None if oriented is None else Detection(oriented, ids, window_px=int(np.median(windows)))


def _chessboard_found(gray: np.ndarray, board: BoardSpec) -> bool:
    found, _ = cv2.findChessboardCorners(gray, board.pattern_size, flags=cv2.CALIB_CB_FAST_CHECK)
    return bool(found)


def _chessboard_extent(columns: int, rows: int) -> tuple[tuple[float, float], tuple[float, float]]:
    return (-1.0, float(columns)), (-1.0, float(rows))


def _chessboard_dark(board: BoardSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    (x0, x1), (y0, y1) = _chessboard_extent(board.columns, board.rows)
    inside = (x > x0) & (x < x1) & (y > y0) & (y < y1)
    return ((np.floor(x) + np.floor(y)) % 2 == 0) & inside


PATTERN = BoardPattern(
    "chessboard",
    "square_mm",
    _chessboard_points,
    _detect_chessboard,
    _chessboard_found,
    _chessboard_extent,
    _chessboard_dark,
    fallback=True,
)
