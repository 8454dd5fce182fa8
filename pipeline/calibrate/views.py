"""The calibration views: the board found in each (fast detector first, the slower ones on the misses),
one image size checked, natural ordering of file names, and the message when too few views show the board.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping

import numpy as np

from pipeline.boards import BoardSpec, Detection, Tries, detect_board
from pipeline.calibrate.fitting import CalibrationError
from pipeline.config import CalibrationParams


def _suggest_sizes(gray: np.ndarray, board: BoardSpec) -> list[tuple[int, int]]:
    """Nearby pattern sizes that do match one image (cheap: a few fast checks)."""
    candidates = {(board.columns + dc, board.rows + dr) for dc in (-1, 0, 1) for dr in (-1, 0, 1)}
    candidates |= {(board.rows, board.columns), (board.columns - 1, board.rows - 1)}
    candidates.discard((board.columns, board.rows))
    matches = []
    for columns, rows in sorted(candidates):
        if min(columns, rows) < 2:
            continue
        if board.kind.quick_check(gray, board.resized(columns, rows)):
            matches.append((columns, rows))
    return matches


def _too_few_message(
    views: Mapping[str, np.ndarray],
    found: int,
    rejected: list[tuple[str, str]],
    board: BoardSpec,
    params: CalibrationParams,
    *,
    dropped: int = 0,
) -> str:
    """Why calibration cannot go on, with the pattern sizes that would match if the board is misdescribed."""
    missing = [name for name, reason in rejected if "not found" in reason]
    name = missing[0] if missing else sorted(views, key=natural_key)[0]
    suggestions = _suggest_sizes(views[name], board) if missing else []
    hint = (
        f"; {name} matches {', '.join(f'columns={c}, rows={r}' for c, r in suggestions)} in board.toml"
        if suggestions
        else ""
    )
    if not found:
        hint = hint or "; check columns and rows (inner corners, not squares) in board.toml"
        return f"the {board.describe()} was found in none of the {len(views)} views{hint}"
    if dropped:
        return (
            f"only {found - dropped} of {len(views)} views are usable (need {params.min_views}): "
            f"{dropped} had errors far above the rest{hint}; retake sharp photos of the whole board"
        )
    return (
        f"only {found} of {len(views)} views show the board (need {params.min_views}){hint}; "
        "add photos of the whole board in varied poses"
    )


def natural_key(name: str) -> list:
    """Sort key that puts Image2 before Image10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _check_sizes(views: Mapping[str, np.ndarray]) -> tuple[int, int]:
    sizes = {name: (image.shape[1], image.shape[0]) for name, image in views.items()}
    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        first = next(iter(sizes.items()))
        odd = next(name for name, size in sizes.items() if size != first[1])
        raise CalibrationError(
            f"views have different image sizes ({first[0]} is {first[1][0]}x{first[1][1]}, {odd} is "
            f"{sizes[odd][0]}x{sizes[odd][1]}); use photos from one camera at one resolution"
        )
    return distinct[0]


FALLBACK_PROBES = 3  # views the slower detectors try when the fast one found the board in none

Detector = Callable[[np.ndarray, BoardSpec, CalibrationParams, Tries], Detection | None]
"""``detect(gray, board, params, tries)``: one view's points, or None (:func:`detect_board`'s contract)."""


def _detect_board(gray: np.ndarray, board: BoardSpec, params: CalibrationParams, tries: Tries):
    return detect_board(gray, board, params, tries=tries)


def _detect_views(
    views: Mapping[str, np.ndarray],
    board: BoardSpec,
    params: CalibrationParams,
    progress: Callable[[int, int | None], None] | None = None,
    detect: Detector | None = None,
) -> tuple[dict[str, Detection], list[tuple[str, str]]]:
    """Every view's points: the fast detector on all, then the slower fallbacks on those it missed.

    When the fast detector finds the board in no view at all, the fallbacks
    try a few views first: a board described with the wrong size is found by
    none of them, and trying every detector on every view would take seconds
    per view before saying so.
    """
    detect = detect or _detect_board
    names = sorted(views, key=natural_key)
    found: dict[str, Detection] = {}
    for index, name in enumerate(names):
        detection = detect(views[name], board, params, "first")
        if detection is not None:
            found[name] = detection
        if progress is not None:
            progress(index + 1, len(names))
    missed = [name for name in names if name not in found]
    for index, name in enumerate(missed):
        if not found and index >= FALLBACK_PROBES:
            break
        if progress is not None:  # the slower detectors on the views the fast one missed
            progress(len(names) + index, len(names) + len(missed))
        detection = detect(views[name], board, params, "fallback")
        if detection is not None:
            found[name] = detection
    if progress is not None and missed:
        progress(len(names) + len(missed), len(names) + len(missed))
    detections = {name: found[name] for name in names if name in found}
    rejected = [(name, f"{board.describe()} not found") for name in names if name not in found]
    return detections, rejected
