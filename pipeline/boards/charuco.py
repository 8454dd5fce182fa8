"""The ChArUco board: its markers number the corners (part of the board may be out of view); the markers
are painted out before the corners are refined with the chessboard's window."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.boards.chessboard import PATTERN as CHESSBOARD
from pipeline.boards.grid import grid_spacing_px, refine_corners, subpix_half_windows
from pipeline.boards.pattern import BoardPattern, Detection, Orientation, Tries
from pipeline.config import CalibrationParams

if TYPE_CHECKING:
    from pipeline.boards import BoardSpec


MIN_PARTIAL_POINTS = 6  # fewest ChArUco corners a view must show: 6 points fix a homography with slack

CHARUCO_PIXELS_PER_SQUARE = 64  # the printed board as the renderer samples it: 64 px a square


def aruco_dictionaries() -> dict[str, int]:
    """OpenCV's predefined ArUco dictionaries by name (``DICT_4X4_50`` ...)."""
    return {name: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")}


def charuco_board(board: BoardSpec) -> cv2.aruco.CharucoBoard:
    """OpenCV's ChArUco board for ``board`` (columns + 1 by rows + 1 squares)."""
    assert board.dictionary is not None and board.marker_m is not None  # checked by BoardSpec
    dictionary = cv2.aruco.getPredefinedDictionary(aruco_dictionaries()[board.dictionary])
    return cv2.aruco.CharucoBoard(
        (board.columns + 1, board.rows + 1), board.square_m, board.marker_m, dictionary
    )


def _detect_charuco(
    gray: np.ndarray,
    board: BoardSpec,
    params: CalibrationParams,
    orientation: Orientation = "pattern",
    tries: Tries = "all",
) -> Detection | None:
    # The markers number the corners: no orientation to choose, and part of the board may be out of view.
    printed = charuco_board(board)
    corners, ids, marker_corners, _ = cv2.aruco.CharucoDetector(printed).detectBoard(gray)
    if ids is None or len(ids) < MIN_PARTIAL_POINTS:
        return None
    ids = ids.ravel().astype(np.int64)
    if printed.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None
    corners = corners.reshape(-1, 2).astype(np.float64)
    windows = subpix_half_windows(*grid_spacing_px(corners, ids, board.columns, board.rows), params)
    clean = _without_markers(gray, marker_corners)
    return Detection(refine_corners(clean, corners, windows), ids, window_px=int(np.median(windows)))


MARKER_GROWTH = (
    1.15  # the marker's quad grown by 15 %: its blurred black border goes too, the white gap stays
)


def _without_markers(gray: np.ndarray, marker_corners) -> np.ndarray:
    """The photo with every detected marker painted over in the white around it: a plain chessboard.

    A corner window of a fifth of the square would reach the markers' black
    borders (the white gap around a marker is ``(1 - marker/square)/2`` of
    the square) and pull the corner; OpenCV's own refinement shrinks the
    window instead, and a small window under optical blur biases the corners
    (fx by -0.2 % on rendered boards). Painting the markers out lets the
    chessboard's window be used.
    """
    clean = gray.copy()
    height, width = gray.shape
    for quad in marker_corners:
        quad = np.asarray(quad, np.float64).reshape(4, 2)
        centre = quad.mean(axis=0)
        grown = centre + MARKER_GROWTH * (quad - centre)
        x0, y0 = np.clip(np.floor(grown.min(axis=0)).astype(int), 0, [width - 1, height - 1])
        x1, y1 = np.clip(np.ceil(grown.max(axis=0)).astype(int) + 1, 1, [width, height])
        patch = gray[y0:y1, x0:x1]
        if patch.size == 0:
            continue
        white = int(np.percentile(patch, 95))  # the white gap and the marker's white cells
        cv2.fillConvexPoly(clean, np.round(grown * 16).astype(np.int32), white, lineType=cv2.LINE_AA, shift=4)
    return clean


def _charuco_found(gray: np.ndarray, board: BoardSpec) -> bool:
    return _detect_charuco(gray, board, CalibrationParams()) is not None


def _charuco_dark(board: BoardSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    scale = CHARUCO_PIXELS_PER_SQUARE
    size = ((board.columns + 1) * scale, (board.rows + 1) * scale)
    printed = charuco_board(board).generateImage(size, marginSize=0, borderBits=1)
    # Board frame (origin at the first inner corner) to the printed image's pixels.
    x, y = np.asarray(x, float), np.asarray(y, float)
    finite = np.isfinite(x) & np.isfinite(y)
    column = np.floor((np.where(finite, x, -2.0) + 1.0) * scale).astype(np.int64)
    row = np.floor((np.where(finite, y, -2.0) + 1.0) * scale).astype(np.int64)
    inside = finite & (column >= 0) & (column < size[0]) & (row >= 0) & (row < size[1])
    dark = np.zeros(np.shape(x), bool)
    dark[inside] = printed[row[inside], column[inside]] < 128
    return dark


PATTERN = BoardPattern(
    "charuco",
    "square_mm",
    CHESSBOARD.points_squares,
    _detect_charuco,
    _charuco_found,
    CHESSBOARD.extent_squares,
    _charuco_dark,
    partial=True,
)
