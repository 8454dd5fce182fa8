"""The report's figures of a run, and the run against the rendered truth."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.report.figures import (
    figure_against_truth,
    figure_grid,
    figure_objective,
    figure_observed_vs_model,
    figure_orders,
    figure_over_time,
    figure_positions,
    figure_station_errors,
)
from pipeline.report.inputs import ReportInputs, _errors_matrix, _observed_at
from pipeline.report.style import Figure
from pipeline.report.words import _sci

# ---------------------------------------------------------------- figures of the report


def _figures(
    inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None, colours: dict[int, str]
) -> tuple[dict[str, Figure], list[str]]:
    """Every figure that drew something, and a sentence for each that could not be drawn."""
    made: list[Figure] = []
    if preferred is not None and preferred in inputs.models:
        model = inputs.models[preferred]
        fit = next(f for f in inputs.fits if f.order == preferred)
        observed_m = _observed_at(inputs.tracks, model.t_s)
        _, matrix = _errors_matrix(errors, preferred)
        made.append(
            figure_positions(
                model.t_s,
                model.stations_m,
                title=f"Fig. 3: the fitted {preferred}R model every 0.1 s",
                caption=(
                    f"The fitted {preferred}R model (K_theta = {_sci(fit.k_theta)}) every 0.1 s from "
                    "release, the pivot O as a black square. Look for the bending wave that runs to the "
                    "tip and the tip overtaking the base as the whip swings through."
                ),
            )
        )
        made.append(figure_observed_vs_model(model.t_s, observed_m, model.stations_m, preferred))
        made.append(figure_station_errors(model.t_s, matrix, preferred))
    made += [figure_grid(fit) for fit in sorted(inputs.fits, key=lambda f: f.order) if fit.grid]
    if not errors.empty:
        made += [figure_orders(errors, colours), figure_over_time(errors, colours)]
    if inputs.fits:
        made.append(figure_objective(inputs.fits, colours))
    figures = {figure.name: figure for figure in made if not figure.empty}
    missing = [
        f"{figure.title} is not shown: it had nothing to draw (no model time near the paper's instants, or "
        "no valid station there)."
        for figure in made
        if figure.empty
    ]
    return figures, missing


@dataclass(frozen=True)
class TruthComparison:
    """The tracking and the model against the rendered truth (synthetic footage).

    Attributes
    ----------
    figures : tuple of Figure
    sentence : str
    tracked_mean_px : float
        Mean distance of the valid tracked stations from the truth, pixels.
    model_rms_mm : float or None
        RMS distance of the preferred model from the truth, millimetres.
    """

    figures: tuple[Figure, ...]
    sentence: str
    tracked_mean_px: float
    model_rms_mm: float | None


def _truth_comparison(
    inputs: ReportInputs, preferred: int | None, *, draw: bool = True
) -> TruthComparison | None:
    truth, tracks = inputs.truth, inputs.tracks
    if truth is None or tracks.frame is None or truth.frame is None or tracks.stations_px is None:
        return None
    if truth.stations_px is None:
        return None
    row = np.searchsorted(truth.frame, tracks.frame)
    known = (row < truth.n_times) & (truth.frame[np.clip(row, 0, truth.n_times - 1)] == tracks.frame)
    distance = np.linalg.norm(tracks.stations_px[known] - truth.stations_px[row[known]], axis=-1)
    distance[~tracks.valid[known]] = np.nan
    seen = np.isfinite(distance).any(axis=1)
    mean_px = float(np.nanmean(distance)) if seen.any() else math.nan
    p95_px = float(np.nanpercentile(distance, 95)) if seen.any() else math.nan
    figures: list[Figure] = []
    if draw:
        figures.append(
            figure_against_truth(
                "tracked_vs_truth.png",
                "Tracked stations against the rendered truth",
                tracks.t_s[known][seen],
                distance[seen],
                "distance from the truth (px)",
                f"The video is synthetic, so the true stations are known: the tracked stations' distance "
                f"from them, mean {mean_px:.2f} px and 95th percentile {p95_px:.2f} px over every valid "
                "station. Look for spikes: frames where the tracker's centreline left the whip.",
            )
        )
    model_rms_mm = None
    if preferred is not None and preferred in inputs.models:
        model = inputs.models[preferred]
        index = np.clip(np.searchsorted(truth.t_s, model.t_s - 1e-9), 0, truth.n_times - 1)
        distance_mm = 1000 * np.linalg.norm(model.stations_m - truth.stations_m[index], axis=-1)
        model_rms_mm = float(np.sqrt(np.nanmean(distance_mm**2)))
        if draw:
            figures.append(
                figure_against_truth(
                    "model_vs_reference.png",
                    f"The fitted {preferred}R model against the true motion",
                    model.t_s,
                    distance_mm,
                    "distance from the truth (mm)",
                    f"The fitted {preferred}R model's distance from the motion that was rendered (RMS "
                    f"{model_rms_mm:.1f} mm): what the model misses of the motion itself, free of tracking "
                    "error.",
                )
            )
    sentence = (
        f"the video is synthetic: the tracked stations are {mean_px:.2f} px (mean) from the rendered truth"
        + (
            f", and the {preferred}R model is {model_rms_mm:.1f} mm RMS from the true motion."
            if model_rms_mm is not None
            else "."
        )
    )
    return TruthComparison(tuple(f for f in figures if not f.empty), sentence, mean_px, model_rms_mm)


NOT_DRAWN = (
    "Not drawn: this run was asked for no figures (--no-figures); `whip report RESULTS` draws them from "
    "the saved results."
)


def _figure_blocks(
    figures: dict[str, Figure] | None, missing: list[str], truth: TruthComparison | None
) -> list[tuple]:
    """The figures' section; ``figures`` None when none were asked for."""
    if figures is None:
        return [("h2", "Figures", "figures"), ("p", NOT_DRAWN)]
    blocks: list[tuple] = [
        ("h2", "Figures", "figures"),
        ("p", "The paper's Figs. 3-9 redrawn from this run, one colour per order throughout."),
        *[("figure", figure) for figure in figures.values()],
        *[("p", text) for text in missing],
    ]
    if truth is not None and truth.figures:
        blocks += [("h3", "Against the rendered truth"), *[("figure", figure) for figure in truth.figures]]
    return blocks
