"""``board.toml``: the calibration board's description, read and written.

The file names a pattern of :data:`pipeline.boards.PATTERNS`, its size and
unit length in millimetres and, optionally, the pivot's position on the board
lying in the swing plane; it goes through the same typed loader as
``whip.toml``, so every key is checked with its bounds and choices.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from typing import ClassVar

from pipeline.boards import PATTERNS, BoardError, BoardSpec, aruco_dictionaries
from pipeline.options import ConfigError, check_options, option, record_from_mapping


@dataclass(frozen=True)
class BoardFile:
    """The contents of ``board.toml``, checked by the same typed loader as ``whip.toml``.

    Attributes
    ----------
    pattern : str
        A key of :data:`PATTERNS`.
    columns, rows : int
        Inner corners (chessboard, ChArUco) or circles per row and per column.
    square_mm, spacing_mm : float, optional
        The unit length, under the key the pattern names (``square_mm`` is
        also accepted for a circle grid's spacing).
    pivot_mm : (x, y), optional
        The pivot on the board lying in the swing plane, millimetres.
    dictionary : str, optional
        ChArUco: the ArUco dictionary, e.g. ``"DICT_5X5_100"``.
    marker_mm : float, optional
        ChArUco: the side of a marker, millimetres.
    """

    SECTION: ClassVar[str] = ""  # board.toml has no sections: keys are named alone

    pattern: str = option("chessboard", choices=lambda: PATTERNS)
    columns: int = option(0, low=2)
    rows: int = option(0, low=2)
    square_mm: float | None = option(None, low=0.0, low_open=True)
    spacing_mm: float | None = option(None, low=0.0, low_open=True)
    pivot_mm: tuple[float, float] | None = None
    dictionary: str | None = option(None, choices=lambda: aruco_dictionaries())
    marker_mm: float | None = option(None, low=0.0, low_open=True)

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
    if board.pattern == "charuco":
        for key in ("dictionary", "marker_mm"):
            if getattr(board, key) is None:
                raise BoardError(
                    f"{source}: missing key {key!r}; a ChArUco board needs its ArUco dictionary "
                    '(e.g. dictionary = "DICT_5X5_100") and its marker side in millimetres (marker_mm)'
                )
    pivot = None if board.pivot_mm is None else (board.pivot_mm[0] / 1000.0, board.pivot_mm[1] / 1000.0)
    try:
        return BoardSpec(
            board.pattern,
            board.columns,
            board.rows,
            size_mm / 1000.0,
            pivot_board_m=pivot,
            dictionary=board.dictionary,
            marker_m=None if board.marker_mm is None else board.marker_mm / 1000.0,
        )
    except BoardError as error:
        raise BoardError(f"{source}: {error}") from None


def board_to_toml(board: BoardSpec, *, comment: str = "") -> str:
    """The ``board.toml`` text that :func:`board_from_toml` reads back as ``board``."""
    lines = [f"# {comment}"] if comment else []
    lines += [
        f'pattern = "{board.pattern}"',
        f"columns = {board.columns}",
        f"rows = {board.rows}",
        f"{board.kind.size_key} = {1000.0 * board.square_m:g}",
    ]
    if board.dictionary is not None and board.marker_m is not None:
        lines += [f'dictionary = "{board.dictionary}"', f"marker_mm = {1000.0 * board.marker_m:g}"]
    if board.pivot_board_m is not None:
        x_mm, y_mm = (round(1000.0 * v, 3) for v in board.pivot_board_m)
        lines.append(f"pivot_mm = [{x_mm:g}, {y_mm:g}]")
    return "\n".join(lines) + "\n"
