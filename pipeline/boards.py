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
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np

from pipeline.config import CalibrationParams
from pipeline.errors import PipelineError

# cornerSubPix stops when a corner moves less than 1e-3 px: the sample's own recipe (0.1 px) stops
# before the corners have converged to what the image can give (about 0.02 px).
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-3)
SB_FAST_FLAGS = cv2.CALIB_CB_EXHAUSTIVE
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
MIN_PARTIAL_POINTS = 6  # fewest ChArUco corners a view must show: 6 points fix a homography with slack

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
    """

    name: str
    size_key: str
    points_squares: Callable[[int, int], np.ndarray]
    detect: Callable[..., Detection | None]
    quick_check: Callable[[np.ndarray, BoardSpec], bool]
    extent_squares: Callable[[int, int], tuple[tuple[float, float], tuple[float, float]]]
    dark: Callable[[BoardSpec, np.ndarray, np.ndarray], np.ndarray]
    partial: bool = False


# ---------------------------------------------------------------- corner refinement


def grid_spacing_px(
    image_px: np.ndarray, ids: np.ndarray, columns: int, rows: int
) -> tuple[float, np.ndarray]:
    """The view's square side and each point's distance to its nearest grid neighbour, pixels.

    Parameters
    ----------
    image_px : (M, 2) float64
    ids : (M,) int
        Indices into the ``rows x columns`` grid, row-major.

    Returns
    -------
    square_px : float
        Median distance between neighbours along the rows and the columns (NaN if none).
    nearest_px : (M,) float64
        Per point; NaN for a point with no detected neighbour.
    """
    grid = np.full((rows, columns, 2), np.nan)
    grid.reshape(-1, 2)[ids] = image_px
    along_rows = np.linalg.norm(np.diff(grid, axis=1), axis=-1)
    along_columns = np.linalg.norm(np.diff(grid, axis=0), axis=-1)
    nearest = np.full((rows, columns, 4), np.nan)
    nearest[:, 1:, 0], nearest[:, :-1, 1] = along_rows, along_rows
    nearest[1:, :, 2], nearest[:-1, :, 3] = along_columns, along_columns
    sides = np.r_[along_rows.ravel(), along_columns.ravel()]
    sides = sides[np.isfinite(sides)]
    with warnings.catch_warnings():
        # A lone corner has no neighbour: NaN is the answer, not a warning.
        warnings.simplefilter("ignore", RuntimeWarning)
        spacing = np.nanmin(nearest, axis=-1)
    return (float(np.median(sides)) if sides.size else math.nan), spacing.reshape(-1)[ids]


def subpix_half_windows(square_px: float, nearest_px: np.ndarray, params: CalibrationParams) -> np.ndarray:
    """cornerSubPix half-window per corner, pixels (int array like ``nearest_px``).

    The window is one size for the whole view, ``subpix_window_fraction`` of
    the view's median square side in pixels: a window that changes across the
    image makes the detector's small bias (optical blur at the saddle) change
    with position, and the principal point and distortion absorb it (0.7 px
    of cy on Bouguet's photos with per-corner windows). It is capped per corner
    so that the window (2 h + 1 pixels wide) stays within one square there: a
    window reaching the next corner sees edges that do not pass through this
    one, which pulls the corner off. ``subpix_window_px`` fixes it instead.
    """
    nearest = np.asarray(nearest_px, float)
    if params.subpix_window_px:
        return np.full(nearest.shape, params.subpix_window_px, int)
    view_square_px = square_px if math.isfinite(square_px) else 10.0
    half = np.full(nearest.shape, round(params.subpix_window_fraction * view_square_px))
    cap = np.where(np.isfinite(nearest), np.floor((nearest - 1.0) / 2.0), half)
    return np.maximum(2, np.minimum(half, cap)).astype(int)


def refine_corners(gray: np.ndarray, image_px: np.ndarray, half_windows: np.ndarray) -> np.ndarray:
    """Sub-pixel saddle points (cornerSubPix), each with its own half-window; (M, 2) float64."""
    corners = np.asarray(image_px, np.float32).reshape(-1, 1, 2).copy()
    for half in np.unique(half_windows):
        index = np.flatnonzero(half_windows == half)
        corners[index] = cv2.cornerSubPix(
            gray, corners[index].copy(), (int(half), int(half)), (-1, -1), SUBPIX_CRITERIA
        )
    return corners.reshape(-1, 2).astype(np.float64)


# ---------------------------------------------------------------- orientation


def label_relabellings(columns: int, rows: int) -> list[np.ndarray]:
    """Every way of renumbering a ``rows x columns`` grid of labels that keeps it a grid.

    Returns
    -------
    list of (rows * columns,) int permutations
        ``permutation[i]`` is the new label of the point labelled ``i``: the
        grid's flips along either axis and the half turn (and, for a square
        grid, its transposes); the identity first.
    """
    labels = np.arange(rows * columns).reshape(rows, columns)
    grids = [labels, labels[:, ::-1], labels[::-1, :], labels[::-1, ::-1]]
    if rows == columns:
        grids += [g.T for g in grids]
    found = []
    for grid in grids:
        permutation = np.empty(rows * columns, np.int64)
        permutation[grid.ravel()] = labels.ravel()
        found.append(permutation)
    return found


def _homography_fit(object_squares: np.ndarray, image_px: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Board-to-image homography and its RMS residual, pixels."""
    homography, _ = cv2.findHomography(object_squares, image_px, 0)
    if homography is None:
        return None, math.inf
    projected = cv2.perspectiveTransform(object_squares.reshape(-1, 1, 2), homography).reshape(-1, 2)
    return homography, float(np.sqrt(np.mean(np.sum((projected - image_px) ** 2, axis=1))))


def _jacobian_at_centre(homography: np.ndarray, object_squares: np.ndarray) -> np.ndarray:
    """(2, 2) d(image)/d(board) of a homography at the board's centre."""
    x, y = object_squares.mean(axis=0)
    (a, b, c), (d, e, f), (g, h, i) = homography
    w = g * x + h * y + i
    u, v = (a * x + b * y + c) / w, (d * x + e * y + f) / w
    return np.array([[a - u * g, b - u * h], [d - v * g, e - v * h]]) / w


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


# Labellings whose homography fits agree to this relative tolerance describe the same geometry (a
# symmetry of the pattern); a wrong labelling misses by a grid step.
_SAME_FIT = 1e-3
# A homography through correctly numbered points misses by at most 3 % of their spacing even through
# strong barrel distortion (k1 = -0.4, rendered); a misnumbered grid by 70 %: a quarter separates them.
_WRONG_FIT_SHARE = 0.25


def orient_grid(
    gray: np.ndarray,
    image_px: np.ndarray,
    board: BoardSpec,
    orientation: Orientation,
    *,
    score: Callable[[np.ndarray, np.ndarray, int, int], float] | None = None,
) -> np.ndarray | None:
    """Relabel a full-grid detection the same way in every photo (see the module's docstring).

    Of the grid's renumberings (:func:`label_relabellings`), those whose
    board-to-image homography fits best are the ones that match the printed
    geometry (a detector can number an asymmetric circle grid's rows from the
    wrong side); of those, the right-handed ones (a board seen from its
    front); of those, the one the colouring picks ("pattern", when it can),
    else the one whose rows point most nearly to the image's right.

    Parameters
    ----------
    image_px : (N, 2) float64
        The detector's points, in the detector's labelling.
    orientation : {"pattern", "image"}
    score : callable, optional
        ``(gray, image_px, columns, rows) -> float``, larger when the labelling
        matches the printed colouring.

    Returns
    -------
    (N, 2) float64 or None
        None when no renumbering fits the printed geometry (the detector
        numbered the points inconsistently): the view cannot be used.
    """
    squares = board.kind.points_squares(board.columns, board.rows)
    fits = []
    for permutation in label_relabellings(board.columns, board.rows):
        relabelled = np.empty_like(image_px)
        relabelled[permutation] = image_px
        homography, residual = _homography_fit(squares, relabelled)
        if homography is not None:
            fits.append((residual, relabelled, _jacobian_at_centre(homography, squares)))
    if not fits:
        return None
    best = min(residual for residual, _, _ in fits)
    distances = np.linalg.norm(image_px[:, None] - image_px[None], axis=-1)
    np.fill_diagonal(distances, np.inf)
    if best > _WRONG_FIT_SHARE * float(np.median(distances.min(axis=1))):
        return None
    fits = [f for f in fits if f[0] <= best * (1 + _SAME_FIT) + 1e-9]
    candidates = [(points, jacobian) for _, points, jacobian in fits if np.linalg.det(jacobian) > 0]
    if not candidates:  # every geometric labelling is mirrored: keep them rather than none
        candidates = [(points, jacobian) for _, points, jacobian in fits]
    if orientation == "pattern" and score is not None and len(candidates) > 1:
        scores = np.array([score(gray, points, board.columns, board.rows) for points, _ in candidates])
        # Labellings the colouring cannot tell apart sample the same squares: equal scores.
        keep = scores >= scores.max() - 1e-3 * (1.0 + abs(scores.max()))
        candidates = [c for c, k in zip(candidates, keep, strict=True) if k]

    def rightwards(candidate: tuple[np.ndarray, np.ndarray]) -> tuple[float, float]:
        along_rows = candidate[1][:, 0] / (np.linalg.norm(candidate[1][:, 0]) + 1e-300)
        return (round(float(along_rows[0]), 9), -float(along_rows[1]))

    return max(candidates, key=rightwards)[0]


# ---------------------------------------------------------------- chessboard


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


# ---------------------------------------------------------------- asymmetric circles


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
    if tries == "fallback":
        return None  # one detector: nothing to fall back on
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


# ---------------------------------------------------------------- ChArUco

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
    if tries == "fallback":
        return None  # one detector: nothing to fall back on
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


PATTERNS: dict[str, BoardPattern] = {
    pattern.name: pattern
    for pattern in (
        BoardPattern(
            "chessboard",
            "square_mm",
            _chessboard_points,
            _detect_chessboard,
            _chessboard_found,
            _chessboard_extent,
            _chessboard_dark,
        ),
        BoardPattern(
            "circles-asymmetric",
            "spacing_mm",
            _circles_points,
            _detect_circles,
            _circles_found,
            _circles_extent,
            _circles_dark,
        ),
        BoardPattern(
            "charuco",
            "square_mm",
            _chessboard_points,
            _detect_charuco,
            _charuco_found,
            _chessboard_extent,
            _charuco_dark,
            partial=True,
        ),
    )
}
"""Board patterns by name; adding a pattern is adding an entry here."""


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
    params = CalibrationParams() if params is None else params
    return board.kind.detect(gray, board, params, orientation, tries)
