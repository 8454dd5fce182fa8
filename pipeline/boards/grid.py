"""What the full-grid patterns share: corner refinement with one window per view, and the labelling of
a detected grid the same way in every photo (see :mod:`pipeline.boards`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.boards.pattern import Orientation
from pipeline.config import CalibrationParams

if TYPE_CHECKING:
    from pipeline.boards import BoardSpec


# cornerSubPix stops when a corner moves less than 1e-3 px: the sample's own recipe (0.1 px) stops
# before the corners have converged to what the image can give (about 0.02 px).
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-3)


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
