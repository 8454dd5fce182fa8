"""Calibration boards: the registry of patterns, the board record and ``board.toml``.

Each pattern is one :class:`BoardPattern` entry of :data:`PATTERNS`: where its
points are on the board, how to find them in a photo, and how the board looks
(for the renderer). Adding a pattern is adding an entry here; calibration, the
renderer, ``board.toml`` and the CLI all read the registry.

Board frame: origin at the first inner corner (or circle centre), x along the
board's rows, y along its columns, z = 0 on the board, metres.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from pipeline.config import CalibrationParams
from pipeline.errors import PipelineError
from pipeline.options import ConfigError, check_options, option, record_from_mapping

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)


class BoardError(PipelineError):
    """A board description is missing, malformed or inconsistent."""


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
        ``(gray, board, params) -> (rows * columns, 2) float32 or None``: image points, sub-pixel.
    quick_check : callable
        ``(gray, (columns, rows)) -> bool``: a fast "is this pattern size in the photo".
    extent_squares : callable
        ``(columns, rows) -> ((x0, x1), (y0, y1))`` the printed pattern's extent, square units.
    dark : callable
        ``(x, y, columns, rows) -> bool array``: where the printed pattern is dark, at
        board points in square units (the renderer draws the board from it).
    """

    name: str
    size_key: str
    points_squares: Callable[[int, int], np.ndarray]
    detect: Callable[..., np.ndarray | None]
    quick_check: Callable[[np.ndarray, tuple[int, int]], bool]
    extent_squares: Callable[[int, int], tuple[tuple[float, float], tuple[float, float]]]
    dark: Callable[[np.ndarray, np.ndarray, int, int], np.ndarray]


# ---------------------------------------------------------------- chessboard


def _chessboard_points(columns: int, rows: int) -> np.ndarray:
    row, column = np.mgrid[0:rows, 0:columns]
    return np.c_[column.ravel(), row.ravel()].astype(float)


def _subpix_half_window(corners: np.ndarray, board: BoardSpec, params: CalibrationParams) -> int:
    """cornerSubPix's half-window: a fraction of the local square size, at least 2 px, at most 15."""
    if params.subpix_window_px:
        return params.subpix_window_px
    grid = corners.reshape(board.rows, board.columns, 2)
    square_px = float(np.median(np.linalg.norm(np.diff(grid, axis=1), axis=-1)))
    return int(np.clip(round(params.subpix_window_fraction * square_px), 2, 15))


def _detect_chessboard(gray: np.ndarray, board: BoardSpec, params: CalibrationParams) -> np.ndarray | None:
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, board.pattern_size, flags=flags)
    if not found:
        return None
    half = _subpix_half_window(corners, board, params)
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(np.float32)


def _chessboard_found(gray: np.ndarray, size: tuple[int, int]) -> bool:
    found, _ = cv2.findChessboardCorners(gray, size, flags=cv2.CALIB_CB_FAST_CHECK)
    return bool(found)


def _chessboard_extent(columns: int, rows: int) -> tuple[tuple[float, float], tuple[float, float]]:
    return (-1.0, float(columns)), (-1.0, float(rows))


def _chessboard_dark(x: np.ndarray, y: np.ndarray, columns: int, rows: int) -> np.ndarray:
    (x0, x1), (y0, y1) = _chessboard_extent(columns, rows)
    inside = (x > x0) & (x < x1) & (y > y0) & (y < y1)
    return ((np.floor(x) + np.floor(y)) % 2 == 0) & inside


# ---------------------------------------------------------------- asymmetric circles


def _circles_points(columns: int, rows: int) -> np.ndarray:
    # OpenCV's asymmetric grid: centres in a row 2 units apart, odd rows shifted by one, rows 1 unit apart.
    row, column = np.mgrid[0:rows, 0:columns]
    return np.c_[(2 * column + row % 2).ravel(), row.ravel()].astype(float)


def _detect_circles(gray: np.ndarray, board: BoardSpec, params: CalibrationParams) -> np.ndarray | None:
    # Blob centres need no sub-pixel refinement.
    found, centres = cv2.findCirclesGrid(gray, board.pattern_size, flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
    return centres.reshape(-1, 2).astype(np.float32) if found else None


def _circles_found(gray: np.ndarray, size: tuple[int, int]) -> bool:
    found, _ = cv2.findCirclesGrid(gray, size, flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
    return bool(found)


def _circles_extent(columns: int, rows: int) -> tuple[tuple[float, float], tuple[float, float]]:
    return (-1.0, 2.0 * (columns - 1) + 2.0), (-1.0, float(rows))


def _circles_dark(x: np.ndarray, y: np.ndarray, columns: int, rows: int) -> np.ndarray:
    row = np.round(y)
    column = np.round((x - row % 2) / 2.0)
    centre_x, centre_y = 2.0 * column + row % 2, row
    valid = (row >= 0) & (row < rows) & (column >= 0) & (column < columns)
    return valid & ((x - centre_x) ** 2 + (y - centre_y) ** 2 < 0.4**2)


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
        (inner corners of a chessboard, circles of a circle grid).
    square_m : float
        The pattern's unit length: a chessboard's square side; for the
        asymmetric grid OpenCV's spacing unit (circle centres in one row are
        ``2 * square_m`` apart, rows are ``square_m`` apart), metres.
    pivot_board_m : (2,) tuple of float, optional
        The pivot O on the board lying in the swing plane, board frame, metres.
    """

    pattern: str
    columns: int
    rows: int
    square_m: float
    pivot_board_m: tuple[float, float] | None = None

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

    @property
    def kind(self) -> BoardPattern:
        """The pattern's registry entry."""
        return PATTERNS[self.pattern]

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's ``(points per row, points per column)``."""
        return (self.columns, self.rows)

    def object_points_m(self) -> np.ndarray:
        """(rows * columns, 3) float32 board points in OpenCV's detection order, metres."""
        points = np.zeros((self.rows * self.columns, 3), np.float32)
        points[:, :2] = self.kind.points_squares(self.columns, self.rows) * self.square_m
        return points


def detect_board(
    gray: np.ndarray, board: BoardSpec, params: CalibrationParams | None = None
) -> np.ndarray | None:
    """Find the board's points in one grey image.

    Parameters
    ----------
    gray : (H, W) uint8
    board : BoardSpec
    params : CalibrationParams, optional

    Returns
    -------
    (rows * columns, 2) float32 or None
        Sub-pixel image points in OpenCV's order, or None if the board is not found.
    """
    return board.kind.detect(gray, board, CalibrationParams() if params is None else params)


# ---------------------------------------------------------------- board.toml


@dataclass(frozen=True)
class BoardFile:
    """The contents of ``board.toml``, checked by the same typed loader as ``whip.toml``.

    Attributes
    ----------
    pattern : str
        A key of :data:`PATTERNS`.
    columns, rows : int
    square_mm, spacing_mm : float, optional
        The unit length, under the key the pattern names (``square_mm`` is
        also accepted for a circle grid's spacing).
    pivot_mm : (x, y), optional
        The pivot on the board lying in the swing plane, millimetres.
    """

    SECTION: ClassVar[str] = ""  # board.toml has no sections: keys are named alone

    pattern: str = option("chessboard", choices=lambda: PATTERNS)
    columns: int = option(0, low=2)
    rows: int = option(0, low=2)
    square_mm: float | None = option(None, low=0.0, low_open=True)
    spacing_mm: float | None = option(None, low=0.0, low_open=True)
    pivot_mm: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)


REQUIRED_BOARD_KEYS = ("pattern", "columns", "rows")


def board_from_toml(text: str, *, source: str = "board.toml") -> BoardSpec:
    """Parse ``board.toml`` into a :class:`BoardSpec`.

    Raises
    ------
    BoardError
        Naming ``source`` and the key that is missing, unknown, mistyped or out of range.
    """
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise BoardError(f"{source}: not valid TOML ({error})") from error
    for key in REQUIRED_BOARD_KEYS:
        if key not in document:
            raise BoardError(f"{source}: missing key {key!r}")
    try:
        board = record_from_mapping(BoardFile, document, "")
    except ConfigError as error:
        raise BoardError(f"{source}: {error}") from None
    size_key = PATTERNS[board.pattern].size_key
    size_mm = getattr(board, size_key, None) or board.square_mm
    if size_mm is None:
        raise BoardError(
            f"{source}: missing key {size_key!r}, the {board.pattern}'s unit length in millimetres"
        )
    pivot = None if board.pivot_mm is None else (board.pivot_mm[0] / 1000.0, board.pivot_mm[1] / 1000.0)
    return BoardSpec(board.pattern, board.columns, board.rows, size_mm / 1000.0, pivot_board_m=pivot)


def board_to_toml(board: BoardSpec, *, comment: str = "") -> str:
    """The ``board.toml`` text that :func:`board_from_toml` reads back as ``board``."""
    lines = [f"# {comment}"] if comment else []
    lines += [
        f'pattern = "{board.pattern}"',
        f"columns = {board.columns}",
        f"rows = {board.rows}",
        f"{board.kind.size_key} = {1000.0 * board.square_m:g}",
    ]
    if board.pivot_board_m is not None:
        x_mm, y_mm = (round(1000.0 * v, 3) for v in board.pivot_board_m)
        lines.append(f"pivot_mm = [{x_mm:g}, {y_mm:g}]")
    return "\n".join(lines) + "\n"
