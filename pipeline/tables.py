"""The tidy tables of a results folder: their schemas, and the one codec of each.

The station table (tracks, fitted models, simulations, rendered truth) has
one row per time and station. Its schema is :data:`STATION_COLUMNS`, written
down once here; :func:`station_table` writes a :class:`StationTracks` record
as that table and :func:`station_tracks` reads one back, checking every
column and naming the one that is missing or malformed.

The sweep table (the paper's Tab. 2 equivalent) has one row per fitted order:
:data:`SWEEP_COLUMNS`, written by :func:`sweep_table` whichever command made it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import PipelineError
from pipeline.records import FitResult, RecordError, StationTracks, default_station_s_m


class TableError(PipelineError):
    """A table lacks a required column, or a column holds values of the wrong kind."""


@dataclass(frozen=True)
class Column:
    """One column of a table.

    Attributes
    ----------
    name : str
    kind : {"int", "float", "bool", "str"}
    unit : str
        SI unit, or "" for counts, flags and labels.
    required : bool
        Whether a table read back must have it.
    meaning : str
    """

    name: str
    kind: str
    unit: str
    required: bool
    meaning: str


STATION_COLUMNS: tuple[Column, ...] = (
    Column("frame", "int", "", False, "video frame index (one time per frame)"),
    Column("t_s", "float", "s", True, "time from release, negative before it"),
    Column("station", "int", "", True, "station index, 0 = base (at the pivot) .. S - 1 = tip"),
    Column("s_m", "float", "m", False, "arc length of the station from the pivot (default k L / (S - 1))"),
    Column("x_px", "float", "px", False, "image x of the station, NaN where not seen"),
    Column("y_px", "float", "px", False, "image y of the station (down), NaN where not seen"),
    Column("x_m", "float", "m", True, "world x (towards the side the whip starts on), NaN where not seen"),
    Column("y_m", "float", "m", True, "world y (up), NaN where not seen"),
    Column("valid", "bool", "", False, "counts as an observation (default: x_m and y_m are finite)"),
    Column("quality", "str", "", False, "frame quality: ok, occluded, truncated, not_found, bad_length"),
    Column("length_m", "float", "m", False, "measured length of the seen centreline in that frame"),
)
"""The station table's columns, in the order they are written."""

SWEEP_COLUMNS: tuple[Column, ...] = (
    Column("order", "int", "", True, "PRBM order N"),
    Column("k_theta", "float", "", True, "fitted stiffness coefficient K_theta (Eq. 3)"),
    Column("log10_k_theta", "float", "", True, "log10 of K_theta"),
    Column("log10_k_theta_low95", "float", "", True, "95 % interval of log10 K_theta, low end"),
    Column("log10_k_theta_high95", "float", "", True, "95 % interval of log10 K_theta, high end"),
    Column("k_n_m_per_rad", "float", "N m/rad", True, "joint stiffness K at the fitted K_theta (Eq. 3)"),
    Column("damping_scale", "float", "", True, "damping multiplier (1 unless fitted)"),
    Column("release_offset_s", "float", "s", True, "fitted release-time shift (0 unless fitted)"),
    Column(
        "objective",
        "float",
        "",
        True,
        "least-squares objective: half the mean squared station distance / L^2",
    ),
    Column("sum_of_squares", "float", "%^2", True, "Tab. 2: sum of squared average errors at 0.1..0.9 s"),
    Column("average_error_percent", "float", "% of L", True, "time mean of the average station error"),
    Column("maximum_error_percent", "float", "% of L", True, "largest station error"),
    Column("rms_m", "float", "m", True, "root mean square station distance"),
    Column("grid_best_log10_k_theta", "float", "", True, "best point of the decade grid"),
    Column("status", "str", "", True, "IPOPT's return status"),
    Column("success", "bool", "", True, "IPOPT converged"),
    Column("iterations", "int", "", True, "IPOPT iterations"),
    Column("wall_s", "float", "s", True, "wall time of the fit"),
)
"""Tab. 2's equivalent, one row per order."""


def schema_markdown(columns: Iterable[Column]) -> str:
    """A Markdown table describing ``columns`` (for the docs)."""
    rows = [
        f"| `{c.name}` | {c.kind} | {c.unit} | {'yes' if c.required else 'no'} | {c.meaning} |"
        for c in columns
    ]
    return "\n".join(["| column | kind | unit | required | meaning |", "|---|---|---|---|---|", *rows])


# ---------------------------------------------------------------- station table


def station_table(tracks: StationTracks, *, constants: Mapping[str, Any] | None = None) -> pd.DataFrame:
    """A :class:`StationTracks` record as the tidy station table.

    Parameters
    ----------
    tracks : StationTracks
    constants : mapping, optional
        Extra columns holding one value each (e.g. ``{"order": 4}`` for a fitted model), put first.

    Returns
    -------
    pandas.DataFrame
        One row per time and station, in :data:`STATION_COLUMNS` order; the
        optional columns the record has (frame, pixels, quality, length) and
        always ``valid``.
    """
    n_t, n_s = tracks.n_times, tracks.n_stations
    columns: dict[str, Any] = {name: value for name, value in (constants or {}).items()}
    if tracks.frame is not None:
        columns["frame"] = np.repeat(tracks.frame, n_s)
    columns["t_s"] = np.repeat(tracks.t_s, n_s)
    columns["station"] = np.tile(np.arange(n_s), n_t)
    columns["s_m"] = np.tile(tracks.station_s_m, n_t)
    if tracks.stations_px is not None:
        columns["x_px"] = tracks.stations_px[..., 0].ravel()
        columns["y_px"] = tracks.stations_px[..., 1].ravel()
    columns["x_m"] = tracks.stations_m[..., 0].ravel()
    columns["y_m"] = tracks.stations_m[..., 1].ravel()
    columns["valid"] = tracks.valid.ravel()
    if tracks.quality is not None:
        columns["quality"] = np.repeat(tracks.quality.astype(str), n_s)
    if tracks.length_m is not None:
        columns["length_m"] = np.repeat(tracks.length_m, n_s)
    return pd.DataFrame(columns)


def station_tracks(
    table: pd.DataFrame, *, length_m: float | None = None, source: str = "table"
) -> StationTracks:
    """Read a station table back into a :class:`StationTracks` record, checking its schema.

    Parameters
    ----------
    table : pandas.DataFrame
        At least ``t_s``, ``station``, ``x_m``, ``y_m``; the optional columns of
        :data:`STATION_COLUMNS` where present. Rows may come in any order;
        a (time, station) missing from the table is not seen (NaN, not valid).
    length_m : float, optional
        The whip's length L, needed when the table has no ``s_m`` (stations
        are then at s_k = k L / (S - 1)) and checked against it when it has.
    source : str
        What the table is (a file name), for error messages.

    Raises
    ------
    TableError
        Naming the missing or malformed column, or a table whose rows do not
        form one time per frame and one position per station.
    """
    _check_columns(table, source)
    by = "frame" if "frame" in table.columns else "t_s"
    times = table.drop_duplicates(by).sort_values(by)
    if times.t_s.duplicated().any() or (by == "frame" and table.groupby("frame").t_s.nunique().max() > 1):
        raise TableError(f"{source}: column 't_s': expected one time per frame")
    if table.duplicated([by, "station"]).any():
        raise TableError(f"{source}: more than one row for a time and station")
    station_ids = np.sort(table.station.unique().astype(np.int64))
    if station_ids[0] != 0 or np.any(np.diff(station_ids) != 1):
        raise TableError(f"{source}: column 'station': expected stations numbered 0, 1, 2, ...")
    n_t, n_s = len(times), station_ids.size
    row = np.searchsorted(times[by].to_numpy(), table[by].to_numpy())
    column = table.station.to_numpy(np.int64)

    def grid(name: str, fill: Any, dtype: Any) -> np.ndarray:
        values = np.full((n_t, n_s), fill, dtype=dtype)
        values[row, column] = table[name].to_numpy(dtype)
        return values

    def pair(x_name: str, y_name: str) -> np.ndarray:
        return np.stack([grid(x_name, np.nan, float), grid(y_name, np.nan, float)], axis=-1)

    stations_m = pair("x_m", "y_m")
    valid = (
        grid("valid", False, bool) if "valid" in table.columns else np.all(np.isfinite(stations_m), axis=2)
    )
    per_time = times.set_index(by)
    try:
        return StationTracks(
            t_s=times.t_s.to_numpy(float),
            station_s_m=_arc_lengths(table, n_s, length_m, source),
            stations_m=stations_m,
            valid=valid,
            frame=times.frame.to_numpy(np.int64) if by == "frame" else None,
            stations_px=pair("x_px", "y_px") if {"x_px", "y_px"} <= set(table.columns) else None,
            quality=per_time.quality.to_numpy(str) if "quality" in table.columns else None,
            length_m=per_time.length_m.to_numpy(float) if "length_m" in table.columns else None,
        )
    except RecordError as error:
        raise TableError(f"{source}: {error}") from None


def _check_columns(table: pd.DataFrame, source: str) -> None:
    """Every required column present and every present column of its kind, or a TableError naming it."""
    required = [c.name for c in STATION_COLUMNS if c.required]
    for column in STATION_COLUMNS:
        if column.name not in table.columns:
            if column.required:
                needs = ", ".join(required)
                raise TableError(
                    f"{source}: column {column.name!r} is missing; a station table needs {needs}"
                )
            continue
        values = table[column.name]
        if not _of_kind(values, column.kind):
            raise TableError(
                f"{source}: column {column.name!r}: expected {column.kind} values ({column.meaning}), "
                f"got {values.dtype}"
            )
    if table.empty:
        raise TableError(f"{source}: the table has no rows")
    for name in ("t_s", "station"):
        if not np.all(np.isfinite(table[name].to_numpy(float))):
            raise TableError(f"{source}: column {name!r}: expected finite values, found missing ones")


def _of_kind(values: pd.Series, kind: str) -> bool:
    if kind == "float":
        return pd.api.types.is_numeric_dtype(values) and not pd.api.types.is_bool_dtype(values)
    if kind == "int":
        numbers = values.to_numpy(float) if pd.api.types.is_numeric_dtype(values) else None
        return (
            numbers is not None
            and not pd.api.types.is_bool_dtype(values)
            and bool(np.all(np.isfinite(numbers) & (numbers == np.round(numbers))))
        )
    if kind == "bool":
        return pd.api.types.is_bool_dtype(values)
    return bool(values.map(lambda value: isinstance(value, str)).all())


def _arc_lengths(table: pd.DataFrame, n_stations: int, length_m: float | None, source: str) -> np.ndarray:
    if "s_m" not in table.columns:
        if length_m is None:
            raise TableError(f"{source}: column 's_m' is missing and the whip length is not known")
        return default_station_s_m(length_m, n_stations)
    per_station = table.groupby("station").s_m
    if (per_station.nunique() > 1).any():
        raise TableError(f"{source}: column 's_m': expected one arc length per station")
    s_m = per_station.first().sort_index().to_numpy(float)
    if length_m is not None and not np.isclose(s_m[-1], length_m, rtol=1e-6):
        raise TableError(
            f"{source}: the stations are for a whip of {s_m[-1]:g} m but the config says {length_m:g} m; "
            "set [whip] length_m"
        )
    return s_m


# ---------------------------------------------------------------- sweep table


def sweep_table(results: Iterable[FitResult]) -> pd.DataFrame:
    """Tab. 2's equivalent: one row per order, columns :data:`SWEEP_COLUMNS`, sorted by order."""
    rows = [
        {
            "order": r.order,
            "k_theta": r.k_theta,
            "log10_k_theta": r.log10_k_theta,
            "log10_k_theta_low95": r.interval_log10[0],
            "log10_k_theta_high95": r.interval_log10[1],
            "k_n_m_per_rad": r.k_n_m_per_rad,
            "damping_scale": r.damping_scale,
            "release_offset_s": r.release_offset_s,
            "objective": r.objective,
            "sum_of_squares": r.sum_of_squares,
            "average_error_percent": r.mean_average_percent,
            "maximum_error_percent": r.max_maximum_percent,
            "rms_m": r.rms_m,
            "grid_best_log10_k_theta": r.grid_best_log10,
            "status": r.status,
            "success": r.success,
            "iterations": r.iterations,
            "wall_s": r.wall_s,
        }
        for r in sorted(results, key=lambda r: r.order)
    ]
    return pd.DataFrame(rows, columns=[c.name for c in SWEEP_COLUMNS])
