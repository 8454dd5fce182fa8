"""What a report is made of (the saved results), what it is (text, tables, figures), the error table."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from pipeline.camera import Anchor, CameraModel
from pipeline.gates import Verdict
from pipeline.metrics import (
    PAPER_TIMES_S,
    average_error_percent,
    errors_at_times,
    relative_error_by_arc_percent,
    relative_error_percent,
)
from pipeline.records import DampingStudy, FitResult, StationTracks
from pipeline.report.style import Figure

# ---------------------------------------------------------------- the results report


@dataclass(frozen=True)
class Provenance:
    """Where a report's numbers come from.

    Attributes
    ----------
    version : str
        The package version.
    git_revision : str or None
        The source tree's commit (None outside a git checkout).
    config : dict
        The resolved configuration (``pipeline.config.config_to_mapping``).
    inputs_sha256 : dict of str to str
        Input and intermediate files by name, with their SHA-256.
    """

    version: str
    git_revision: str | None
    config: dict[str, Any]
    inputs_sha256: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class ReportInputs:
    """Everything a report is made from: the saved results, no video.

    Attributes
    ----------
    name : str
        The results folder's name (the video's stem).
    tracks : StationTracks
        The tracked stations of every frame.
    track_info : dict
        track.json (video, release, summary).
    camera : CameraModel
        The camera the video was tracked with.
    anchor : Anchor
        The whip's world frame used by the tracking.
    fits : list of FitResult
        One per order, in the order they were fitted.
    models : dict of int to StationTracks
        The fitted model's stations at the observation times, by order.
    truth : StationTracks or None
        The rendered truth when the video is synthetic (``valid`` = visible).
    length_m : float
    verdict : Verdict
        Whether the result can be trusted, and every gate.
    provenance : Provenance or None
        Configuration, version and input hashes (None: the report says they were not given).
    damping_study : DampingStudy or None
        ``whip process --study damping``'s fits of every order under every law (None: no study).
    drive : dict
        The fits' driven base (:func:`pipeline.jobs.drive.drive_summary`, from fits.json; empty for a
        free base or fits written before it was recorded).
    """

    name: str
    tracks: StationTracks
    track_info: dict
    camera: CameraModel
    anchor: Anchor
    fits: list[FitResult]
    models: dict[int, StationTracks]
    truth: StationTracks | None
    length_m: float
    verdict: Verdict
    provenance: Provenance | None = None
    damping_study: DampingStudy | None = None
    drive: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Report:
    """A built report: text, tables and figures, ready for the runner to write.

    Attributes
    ----------
    markdown, html : str
    figures : dict of str to Figure
        By file name; ``figure.png`` goes to ``figures/``.
    errors : pandas.DataFrame
        errors.csv.
    sweep : pandas.DataFrame
        sweep.csv.
    summary : tuple of str
        The summary's sentences, in order.
    """

    markdown: str
    html: str
    figures: dict[str, Figure]
    errors: pd.DataFrame
    sweep: pd.DataFrame
    summary: tuple[str, ...] = ()


@dataclass(frozen=True)
class Table:
    """A table of the report, its cells already formatted.

    Attributes
    ----------
    key : str
        The HTML table's id.
    columns : tuple of str
        Headers, with units.
    rows : tuple of tuple of str
    numeric : tuple of bool
        Columns of numbers (right-aligned, never wrapped).
    """

    key: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    numeric: tuple[bool, ...]


def _observed_at(tracks: StationTracks, t_s: np.ndarray) -> np.ndarray:
    """Valid tracked stations (metres) at the frames nearest the model's times ``t_s``, (T, S, 2)."""
    index = np.searchsorted(tracks.t_s, t_s - 1e-9)
    return tracks.observed_m[np.clip(index, 0, tracks.n_times - 1)]


def error_table(inputs: ReportInputs) -> pd.DataFrame:
    """errors.csv: every order x time x station, in percent of L and of s_k."""
    frames = []
    for order, model in sorted(inputs.models.items()):
        observed_m = _observed_at(inputs.tracks, model.t_s)
        errors = relative_error_percent(model.stations_m, observed_m, inputs.length_m)
        by_arc = relative_error_by_arc_percent(model.stations_m, observed_m, model.station_s_m)
        n_t, n_s = errors.shape
        frames.append(
            pd.DataFrame(
                {
                    "order": order,
                    "t_s": np.repeat(model.t_s, n_s),
                    "station": np.tile(np.arange(n_s), n_t),
                    "s_m": np.tile(model.station_s_m, n_t),
                    "error_percent": errors.ravel(),
                    "error_by_arc_percent": by_arc.ravel(),
                }
            )
        )
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _errors_matrix(errors: pd.DataFrame, order: int) -> tuple[np.ndarray, np.ndarray]:
    """The times (T,) and errors (T, S), % of L, of one order from errors.csv."""
    subset = errors[errors.order == order].sort_values(["t_s", "station"])
    t_s = subset.t_s.unique()
    return t_s, subset.error_percent.to_numpy().reshape(t_s.size, -1)


def best_order(fits: list[FitResult]) -> int | None:
    """The converged order with the smallest RMS (any order if none converged), or None."""
    good = [fit for fit in fits if fit.success] or fits
    return min(good, key=lambda fit: fit.rms_m).order if good else None


@dataclass(frozen=True)
class InstantErrors:
    """An order's errors at the paper's instants, the paper's headline metrics.

    Attributes
    ----------
    times_s : tuple of float
        The paper's instants this run has a model time at.
    maximum_percent : float
        The largest station error at those instants, % of L.
    average_percent : float
        The mean over those instants of the average station error, % of L.
    by_time : (len(PAPER_TIMES_S), S) float64
        Each instant's station errors (NaN rows where not sampled).
    """

    times_s: tuple[float, ...]
    maximum_percent: float
    average_percent: float
    by_time: np.ndarray


def instant_errors(errors: pd.DataFrame, order: int) -> InstantErrors:
    """The paper's headline metrics (Fig. 9's maximum and average) at its instants, for one order."""
    t_s, matrix = _errors_matrix(errors, order)
    at = errors_at_times(matrix, t_s) if t_s.size else np.full((len(PAPER_TIMES_S), 11), np.nan)
    sampled = np.isfinite(at).any(axis=1)
    times = tuple(t for t, ok in zip(PAPER_TIMES_S, sampled, strict=True) if ok)
    if not sampled.any():
        return InstantErrors(times, math.nan, math.nan, at)
    return InstantErrors(
        times_s=times,
        maximum_percent=float(np.nanmax(at[sampled])),
        average_percent=float(np.mean(average_error_percent(at[sampled]))),
        by_time=at,
    )
