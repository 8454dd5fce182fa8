"""A study: its table of videos, and its results table across them (video x order).

The study table has one row per video: the video, its calibration (a
folder or a camera.json), optionally a whip.toml of its own and a results
folder name, and free label columns (``length_m``, ``material``, ``repeat``,
...) that flow into the results. :func:`study_from_rows` checks the rows
(read from CSV or TOML by the batch job) and resolves their paths.

The results table (``study.csv`` / ``study.parquet``) has one row per video
and fitted order: its labels, K_theta with its interval, the equivalent
Young's modulus, the errors, the video's status and the gates that failed.
Its columns are :data:`STUDY_COLUMNS`, written down once here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import PipelineError
from pipeline.gates import Check, Verdict
from pipeline.records import FitResult
from pipeline.tables import Column


class StudyError(PipelineError):
    """The study table cannot be used as it is (the message names the row and the column)."""


VIDEO_COLUMN = "video"
CALIBRATION_COLUMN = "calibration"
CONFIG_COLUMN = "config"
NAME_COLUMN = "name"
INPUT_COLUMNS = (VIDEO_COLUMN, CALIBRATION_COLUMN, CONFIG_COLUMN, NAME_COLUMN)
"""The study table's own columns; every other column is a label."""

# A video's outcome in a study.
RELIABLE = "reliable"
UNRELIABLE = "unreliable"
ERROR = "error"  # a PipelineError: an input or setting the user can fix
BUG = "bug"  # any other exception: an internal error
CRASHED = "crashed"  # the worker running it died every time it was tried
STATUSES = (RELIABLE, UNRELIABLE, ERROR, BUG, CRASHED)

Label = str | int | float | bool | None


@dataclass(frozen=True)
class StudyVideo:
    """One row of a study table.

    Attributes
    ----------
    name : str
        The video's results folder inside the study's (default: the video's stem).
    video : Path
    calibration : Path
        A calibration folder or a camera.json.
    config : Path or None
        The video's own whip.toml, applied over the study's.
    labels : dict
        Label column -> value (str, int, float, bool, or None when empty).
    where : str
        Where the row is, for messages ("videos.csv line 3").
    """

    name: str
    video: Path
    calibration: Path
    config: Path | None = None
    labels: dict[str, Label] = field(default_factory=dict)
    where: str = ""


@dataclass(frozen=True)
class Study:
    """A study: its name, where its table came from, its videos and their label columns."""

    name: str
    source: Path
    videos: tuple[StudyVideo, ...]
    label_names: tuple[str, ...]


STUDY_COLUMNS: tuple[Column, ...] = (
    Column("video", "str", "", True, "the video's name: its results folder inside the study's"),
    Column("order", "int", "", False, "PRBM order N (empty when the video failed before a fit)"),
    Column(
        "status",
        "str",
        "",
        True,
        "the video's outcome: reliable, unreliable (a gate failed), error (an input to fix), "
        "bug (an internal error), crashed (its worker died every time it was tried)",
    ),
    Column("preferred", "bool", "", False, "the order the video's verdict judges (converged, smallest RMS)"),
    Column("k_theta", "float", "", False, "fitted stiffness coefficient K_theta (Eq. 3)"),
    Column("k_theta_low95", "float", "", False, "95 % interval of K_theta, low end"),
    Column("k_theta_high95", "float", "", False, "95 % interval of K_theta, high end"),
    Column("k_n_m_per_rad", "float", "N m/rad", False, "joint stiffness K at the fitted K_theta (Eq. 3)"),
    Column("youngs_modulus_pa", "float", "Pa", False, "Young's modulus E of the video's [whip]"),
    Column(
        "e_equivalent_pa",
        "float",
        "Pa",
        False,
        "K_theta E: the modulus a PRBM with K_theta = 1 would need (K_theta scales E I)",
    ),
    Column("e_equivalent_low95_pa", "float", "Pa", False, "95 % interval of the equivalent E, low end"),
    Column("e_equivalent_high95_pa", "float", "Pa", False, "95 % interval of the equivalent E, high end"),
    Column("rms_m", "float", "m", False, "root mean square station distance"),
    Column("average_error_percent", "float", "% of L", False, "time mean of the average station error"),
    Column("maximum_error_percent", "float", "% of L", False, "largest station error"),
    Column("sum_of_squares", "float", "%^2", False, "Tab. 2: sum of squared average errors at 0.1..0.9 s"),
    Column("success", "bool", "", False, "IPOPT converged"),
    Column("ipopt_status", "str", "", False, "IPOPT's return status"),
    Column(
        "failed_gates",
        "str",
        "",
        True,
        "the tracking gates and this order's fit gates that failed, ';'-separated (empty: none)",
    ),
    Column("message", "str", "", True, "the error, or the failed gates' messages (empty: none)"),
    Column("cached", "bool", "", True, "every stage of the video came from the cache in this run"),
    Column("wall_s", "float", "s", True, "the video's wall time in this run"),
    Column("results_dir", "str", "", True, "the video's results folder"),
    Column("video_path", "str", "", True, "the video file"),
)
"""``study.csv``'s columns, in the order they are written; label columns go after ``video``."""


# ---------------------------------------------------------------- the study table


def _text(value: Any) -> str | None:
    """A path cell: None when empty (NaN from a CSV, "" or missing)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    text = str(value).strip()
    return text or None


def _label(value: Any, where: str, column: str) -> Label:
    """A label cell as plain Python (numpy scalars unwrapped, NaN as None)."""
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    if isinstance(value, str | int | float | bool):
        return value
    raise StudyError(
        f"{where}: label {column!r} is a {type(value).__name__}; labels must be numbers, text or true/false"
    )


def _path(text: str, base: Path) -> Path:
    path = Path(text).expanduser()
    return path if path.is_absolute() else base / path


def _check_name(name: str, where: str) -> str:
    if name in ("", ".", "..") or "/" in name or "\\" in name:
        raise StudyError(f"{where}: {name!r} cannot be a results folder name; give the row a plain name")
    return name


def _check_label_names(names: Sequence[str], source: str) -> None:
    taken = {c.name for c in STUDY_COLUMNS}
    for name in names:
        if not isinstance(name, str) or not name.strip():
            raise StudyError(f"{source}: a label column has no name; name every column")
        if name in taken:
            raise StudyError(
                f"{source}: label column {name!r} is also a column of study.csv; rename the label"
            )


def study_from_rows(
    rows: Sequence[tuple[str, Mapping[str, Any]]],
    *,
    name: str,
    source: Path,
    base: Path,
    calibration: Path | None = None,
) -> Study:
    """Check a study table's rows and resolve their paths.

    Parameters
    ----------
    rows : sequence of (where, row)
        Each row as column -> value, with where it is for messages.
    name : str
        The study's name (its results folder).
    source : Path
        The table (or folder) the rows came from.
    base : Path
        Relative paths in the rows are relative to this folder (the table's).
    calibration : Path, optional
        The calibration of rows that give none.

    Raises
    ------
    StudyError
        No rows, a row without a video or calibration, two rows with one
        results folder, or a label that is also a results column.
    """
    if not rows:
        raise StudyError(f"{source}: no videos in the study; add one row per video")
    label_names = list(dict.fromkeys(k for _, row in rows for k in row if k not in INPUT_COLUMNS))
    _check_label_names(label_names, str(source))
    videos: list[StudyVideo] = []
    seen: dict[str, str] = {}
    for where, row in rows:
        video_text = _text(row.get(VIDEO_COLUMN))
        if video_text is None:
            raise StudyError(f"{where}: no video; give the video file in the {VIDEO_COLUMN!r} column")
        video = _path(video_text, base)
        calibration_text = _text(row.get(CALIBRATION_COLUMN))
        row_calibration = _path(calibration_text, base) if calibration_text else calibration
        if row_calibration is None:
            raise StudyError(
                f"{where}: no calibration for {video.name}; add a {CALIBRATION_COLUMN!r} column (a folder "
                "or camera.json), pass --calibration, or put a calibration/ folder beside the table"
            )
        config_text = _text(row.get(CONFIG_COLUMN))
        video_name = _check_name(_text(row.get(NAME_COLUMN)) or video.stem, where)
        if video_name in seen:
            raise StudyError(
                f"{where}: the results folder {video_name!r} is also {seen[video_name]}'s; give the rows "
                f"distinct values in a {NAME_COLUMN!r} column"
            )
        seen[video_name] = where
        labels = {label: _label(row.get(label), where, label) for label in label_names}
        videos.append(
            StudyVideo(
                name=video_name,
                video=video,
                calibration=row_calibration,
                config=_path(config_text, base) if config_text else None,
                labels=labels,
                where=where,
            )
        )
    return Study(name=name, source=source, videos=tuple(videos), label_names=tuple(label_names))


def merge_mappings(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` on top, table by table (a video's whip.toml over the study's)."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_mappings(merged[key], value)
        else:
            merged[key] = value
    return merged


# ---------------------------------------------------------------- the results table


@dataclass(frozen=True)
class VideoResult:
    """What became of one video of a study.

    Attributes
    ----------
    name : str
    status : str
        One of :data:`STATUSES`.
    message : str
        One line: the error, or the failed gates (empty when reliable).
    fits : tuple of FitResult
        Without their model stations.
    verdict : Verdict or None
        None when the video failed before it was judged.
    youngs_modulus_pa : float
        E of the video's [whip] (NaN when its config could not be read).
    cache_hits : dict
        Stage -> whether it came from the cache.
    warnings : tuple of str
    wall_s : float
    worker : str
        The Dask worker that ran it.
    traceback : str
        For a bug: the traceback, for the study's manifest.
    """

    name: str
    status: str
    message: str = ""
    fits: tuple[FitResult, ...] = ()
    verdict: Verdict | None = None
    youngs_modulus_pa: float = math.nan
    cache_hits: dict[str, bool] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    wall_s: float = math.nan
    worker: str = ""
    traceback: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status: expected one of {', '.join(STATUSES)}, got {self.status!r}")

    @property
    def cached(self) -> bool:
        """Every stage came from the cache."""
        return bool(self.cache_hits) and all(self.cache_hits.values())

    @property
    def preferred(self) -> FitResult | None:
        """The fit of the order the verdict judges."""
        order = self.verdict.preferred_order if self.verdict is not None else None
        return next((fit for fit in self.fits if fit.order == order), None)

    @property
    def preferred_interval(self) -> tuple[float, float]:
        """The 95 % interval of the preferred order's K_theta (NaN without one)."""
        fit = self.preferred
        return (math.nan, math.nan) if fit is None else k_theta_interval(fit)


def failed_gates(verdict: Verdict, order: int | None) -> tuple[Check, ...]:
    """The deciding gates of the tracking and of ``order``'s fit that failed."""
    return tuple(c for c in verdict.checks if not c.passed and not c.advisory and c.order in (None, order))


def outcome_status(verdict: Verdict, failed_orders: Sequence[int]) -> tuple[str, str]:
    """A processed video's status and message, as ``whip process`` judges it (exit 1 unless reliable)."""
    if verdict.reliable and not failed_orders:
        return RELIABLE, ""
    messages = [c.message for c in verdict.failed]
    if failed_orders:
        messages.append(f"IPOPT did not converge for order(s) {', '.join(map(str, failed_orders))}")
    return UNRELIABLE, "; ".join(messages)


def power10(exponent: float) -> float:
    """10 ** exponent, infinite (or 0) beyond floating point: an order the data do not pin down has an
    interval of log10 K_theta thousands of decades wide."""
    try:
        return 10.0**exponent
    except OverflowError:
        return math.inf


def k_theta_interval(fit: FitResult) -> tuple[float, float]:
    """The 95 % interval of K_theta (from that of log10 K_theta)."""
    low, high = fit.interval_log10
    return power10(low), power10(high)


def _fit_columns(fit: FitResult, modulus_pa: float) -> dict[str, Any]:
    low, high = k_theta_interval(fit)
    return {
        "order": fit.order,
        "k_theta": fit.k_theta,
        "k_theta_low95": low,
        "k_theta_high95": high,
        "k_n_m_per_rad": fit.k_n_m_per_rad,
        "youngs_modulus_pa": modulus_pa,
        "e_equivalent_pa": fit.k_theta * modulus_pa,
        "e_equivalent_low95_pa": low * modulus_pa,
        "e_equivalent_high95_pa": high * modulus_pa,
        "rms_m": fit.rms_m,
        "average_error_percent": fit.mean_average_percent,
        "maximum_error_percent": fit.max_maximum_percent,
        "sum_of_squares": fit.sum_of_squares,
        "success": fit.success,
        "ipopt_status": fit.status,
    }


def _rows_of(video: StudyVideo, result: VideoResult, results_dir: Path) -> list[dict[str, Any]]:
    common = {
        "video": video.name,
        **video.labels,
        "status": result.status,
        "cached": result.cached,
        "wall_s": result.wall_s,
        "results_dir": str(results_dir),
        "video_path": str(video.video),
    }
    if not result.fits or result.verdict is None:
        return [{**common, "failed_gates": "", "message": result.message}]
    rows = []
    for fit in sorted(result.fits, key=lambda f: f.order):
        failed = failed_gates(result.verdict, fit.order)
        message = "; ".join(c.message for c in failed)
        if not fit.success:
            message = "; ".join(m for m in (message, f"IPOPT: {fit.status}") if m)
        rows.append(
            {
                **common,
                **_fit_columns(fit, result.youngs_modulus_pa),
                "preferred": fit.order == result.verdict.preferred_order,
                "failed_gates": ";".join(c.name for c in failed),
                "message": message,
            }
        )
    return rows


_NULLABLE = {"int": "Int64", "bool": "boolean", "float": "float64", "str": "object"}


def study_table(study: Study, results: Mapping[str, VideoResult], results_root: Path) -> pd.DataFrame:
    """The results table: one row per video and order (one row for a video without fits).

    Parameters
    ----------
    results : mapping
        Video name -> its result; videos without one are left out.
    results_root : Path
        The study's results folder (each video's is ``results_root / name``).

    Returns
    -------
    DataFrame
        Columns :data:`STUDY_COLUMNS` with the study's labels after ``video``, in the
        study table's row order.
    """
    rows = [
        row
        for video in study.videos
        if video.name in results
        for row in _rows_of(video, results[video.name], Path(results_root) / video.name)
    ]
    names = [c.name for c in STUDY_COLUMNS]
    columns = [names[0], *study.label_names, *names[1:]]
    table = pd.DataFrame(rows, columns=columns)
    for column in STUDY_COLUMNS:
        table[column.name] = table[column.name].astype(_NULLABLE[column.kind])  # type: ignore[call-overload]
    for name in ("failed_gates", "message"):
        table[name] = table[name].fillna("")
    for name in study.label_names:
        table[name] = _one_kind(table[name])
    return table


def _one_kind(values: pd.Series) -> pd.Series:
    """A label column as one kind (numbers, text or flags), so Parquet can hold it: mixed kinds as text."""
    present = values.dropna()
    kinds = {
        "flag" if isinstance(v, bool) else "number" if isinstance(v, int | float) else "text" for v in present
    }
    if len(kinds) <= 1:
        return values
    return values.map(lambda v: None if v is None or (isinstance(v, float) and math.isnan(v)) else str(v))


def numeric_labels(table: pd.DataFrame, label_names: Sequence[str]) -> list[str]:
    """The labels whose values are all numbers (and not all the same), for plots against them."""
    numeric = []
    for name in label_names:
        values = table[name].dropna()
        is_number = all(isinstance(v, int | float | np.number) and not isinstance(v, bool) for v in values)
        if len(values) and is_number and values.astype(float).nunique() > 1:
            numeric.append(name)
    return numeric
