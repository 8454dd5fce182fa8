"""Figures and reports. The only module that imports matplotlib (lazily)."""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.camera import Anchor, CameraModel, pivot_pixel, pixel_size_m
from pipeline.gates import Verdict
from pipeline.metrics import (
    PAPER_TIMES_S,
    average_error_percent,
    errors_at_times,
    maximum_error_percent,
    relative_error_by_arc_percent,
    relative_error_percent,
)
from pipeline.records import FitResult, SimResult, StationTracks
from pipeline.tables import sweep_table


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def model_positions_png(result: SimResult, *, every_s: float = 0.1, title: str | None = None) -> bytes:
    """Paper Fig. 3: the model's whip drawn every ``every_s`` seconds.

    Parameters
    ----------
    result : SimResult
        A simulated motion; its stations are joined by straight lines.
    every_s : float
        Spacing of the drawn instants, seconds (the paper uses 0.1 s).
    title : str, optional
        Figure title; a default names the order and K_theta.

    Returns
    -------
    bytes
        A PNG image.
    """
    default = f"{result.order}R PRBM, K_theta = {result.k_theta:g}: positions every {every_s:g} s"
    return figure_positions(result.t_s, result.stations_m, title or default, every_s)


# ---------------------------------------------------------------- the results report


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


@dataclass(frozen=True)
class Report:
    """A built report: text, tables and figures, ready for the runner to write."""

    markdown: str
    html: str
    figures: dict[str, bytes]
    errors: pd.DataFrame
    sweep: pd.DataFrame


def _png(figure) -> bytes:
    plt = _pyplot()
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    return buffer.getvalue()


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
    subset = errors[errors.order == order].sort_values(["t_s", "station"])
    t_s = subset.t_s.unique()
    return t_s, subset.error_percent.to_numpy().reshape(t_s.size, -1)


def best_order(fits: list[FitResult]) -> int | None:
    """The converged order with the smallest RMS (any order if none converged), or None."""
    good = [fit for fit in fits if fit.success] or fits
    return min(good, key=lambda fit: fit.rms_m).order if good else None


def figure_positions(t_s: np.ndarray, stations_m: np.ndarray, title: str, every_s: float = 0.1) -> bytes:
    """Fig. 3: a whip drawn every ``every_s`` seconds, from station positions (T, S, 2), metres."""
    plt = _pyplot()
    instants = np.arange(0.0, t_s[-1] + 1e-9, every_s)
    rows = np.unique([int(np.argmin(np.abs(t_s - t))) for t in instants])
    figure, axes = plt.subplots(figsize=(7, 4.5), dpi=110)
    for colour, row in zip(plt.cm.viridis(np.linspace(0, 1, rows.size)), rows, strict=True):
        axes.plot(
            *stations_m[row].T, "-o", color=colour, markersize=2.5, lw=1.4, label=f"t = {t_s[row]:.1f} s"
        )
    _whip_axes(axes, title)
    return _png(figure)


def _whip_axes(axes, title: str) -> None:
    axes.plot([0], [0], "ks", markersize=6)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    axes.set_title(title, fontsize=10)


def figure_observed_vs_model(t_s, observed_m, model_m, order: int, times=PAPER_TIMES_S) -> bytes:
    """Fig. 4: observed (dots) and model (lines) whips at the paper's instants."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(7, 4.5), dpi=110)
    for colour, time in zip(plt.cm.plasma(np.linspace(0, 0.85, len(times))), times, strict=True):
        row = int(np.argmin(np.abs(t_s - time)))
        if abs(t_s[row] - time) > 0.02:
            continue
        axes.plot(*observed_m[row].T, "o", color=colour, markersize=4, label=f"observed {time:.1f} s")
        axes.plot(*model_m[row].T, "-", color=colour, lw=1.5, label=f"{order}R model {time:.1f} s")
    _whip_axes(axes, f"Observed vs {order}R model (Fig. 4)")
    return _png(figure)


def figure_station_errors(t_s, errors, order: int, times=PAPER_TIMES_S) -> bytes:
    """Fig. 5: relative error per station at the paper's instants."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6.5, 4), dpi=110)
    at = errors_at_times(errors, t_s, times)
    for row, time in enumerate(times):
        axes.plot(np.arange(at.shape[1]), at[row], "-o", markersize=3, label=f"t = {time:.1f} s")
    _error_axes(axes, "station (0 = base, 10 = tip)", f"{order}R: relative error per station (Fig. 5)")
    return _png(figure)


def _error_axes(axes, xlabel: str, title: str) -> None:
    axes.set_xlabel(xlabel)
    axes.set_ylabel("relative error (% of L)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7)
    axes.set_title(title, fontsize=10)


def figure_grid(fit: FitResult) -> bytes:
    """Figs. 6-7: average error per station for every K_theta of the decade grid."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6.5, 4), dpi=110)
    for point in fit.grid:
        axes.plot(
            point.station_mean_percent,
            "-o",
            markersize=3,
            label=f"K_theta = 1e{point.log10_k_theta:+.0f}",
        )
    axes.set_yscale("log")
    _error_axes(axes, "station (0 = base, 10 = tip)", f"{fit.order}R: mean error per station over the grid")
    return _png(figure)


def figure_orders(errors: pd.DataFrame) -> bytes:
    """Fig. 8: average error per station of every order at its optimum."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6.5, 4), dpi=110)
    for order in sorted(errors.order.unique()):
        _, matrix = _errors_matrix(errors, order)
        axes.plot(np.nanmean(matrix, axis=0), "-o", markersize=3, label=f"{order}R")
    _error_axes(axes, "station (0 = base, 10 = tip)", "Each order at its fitted K_theta (Fig. 8)")
    return _png(figure)


def figure_over_time(errors: pd.DataFrame) -> bytes:
    """Fig. 9: maximum and average relative error over time, per order."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(7, 4), dpi=110)
    for colour, order in zip(plt.cm.tab10(np.arange(10)), sorted(errors.order.unique()), strict=False):
        t_s, matrix = _errors_matrix(errors, order)
        axes.plot(t_s, maximum_error_percent(matrix), "--", color=colour, lw=1.0, label=f"{order}R maximum")
        axes.plot(t_s, average_error_percent(matrix), "-", color=colour, lw=1.5, label=f"{order}R average")
    _error_axes(axes, "time from release (s)", "Relative error over time (Fig. 9)")
    return _png(figure)


def figure_objective(fits: list[FitResult]) -> bytes:
    """The objective against log10 K_theta on the grid, with IPOPT's optimum marked."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6.5, 4), dpi=110)
    for fit in sorted(fits, key=lambda f: f.order):
        line = axes.plot(
            [g.log10_k_theta for g in fit.grid], [g.objective for g in fit.grid], "-o", markersize=3
        )
        axes.plot(
            [fit.log10_k_theta],
            [fit.objective],
            "*",
            markersize=12,
            color=line[0].get_color(),
            label=f"{fit.order}R optimum {fit.k_theta:.3g}",
        )
    axes.set_yscale("log")
    axes.set_xlabel("log10 K_theta")
    axes.set_ylabel("objective (mean squared distance / 2L^2)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7)
    axes.set_title("Least-squares objective: decade grid and IPOPT optimum", fontsize=10)
    return _png(figure)


def figure_against_truth(title: str, t_s: np.ndarray, distance: np.ndarray, unit: str) -> bytes:
    """Mean and maximum over stations of a distance to the truth, over time."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(7, 3.5), dpi=110)
    with np.errstate(all="ignore"):
        axes.plot(t_s, np.nanmean(distance, axis=1), "-", lw=1.5, label="mean over stations")
        axes.plot(t_s, np.nanmax(distance, axis=1), "--", lw=1.0, label="maximum over stations")
    axes.set_xlabel("time from release (s)")
    axes.set_ylabel(unit)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7)
    axes.set_title(title, fontsize=10)
    return _png(figure)


def figure_calibration(camera: CameraModel) -> bytes:
    """The calibration at a glance: per-view errors, residual vectors and coverage.

    Left: each view's reprojection RMS (views dropped for errors far above
    the rest are listed). Middle: the mean residual vector (projected -
    detected) in each cell of the image, magnified. Right: how many views'
    corners cover each cell (0: the distortion is extrapolated there), with
    the swing area's outline and the pixel -> plane uncertainty.
    """
    plt = _pyplot()
    figure, (bars, arrows, cover) = plt.subplots(1, 3, figsize=(13, 4), dpi=110)
    names = list(camera.views_used)
    errors = [camera.per_view_rms_px.get(name, np.nan) for name in names]
    if names:
        bars.bar(np.arange(len(names)), errors, color="tab:blue")
        bars.axhline(camera.rms_px, color="k", lw=1, ls="--", label=f"overall {camera.rms_px:.3f} px")
        bars.set_xticks(np.arange(len(names)), names, rotation=90, fontsize=6)
        bars.legend(fontsize=7)
    dropped = [name for name, reason in camera.views_rejected if "reprojection error" in reason]
    missing = len(camera.views_rejected) - len(dropped)
    bars.set_title(
        f"{len(names)} views used, {len(dropped)} dropped, {missing} without the board", fontsize=9
    )
    bars.set_ylabel("reprojection RMS (px)")
    width, height = camera.image_size
    coverage = camera.coverage
    if coverage is None:
        for axes in (arrows, cover):
            axes.text(0.5, 0.5, "no calibration record\n(camera given, not calibrated here)", ha="center")
    else:
        rows, columns = coverage.counts.shape
        y, x = (np.mgrid[0:rows, 0:columns] + 0.5) * coverage.cell_px - 0.5
        residual = coverage.mean_residual_px
        longest = float(np.nanmax(np.linalg.norm(residual, axis=-1))) if np.isfinite(residual).any() else 0.0
        scale = 0.8 * coverage.cell_px / longest if longest > 0 else 1.0
        arrows.quiver(
            x, y, residual[..., 0] * scale, residual[..., 1] * scale, angles="xy", scale_units="xy", scale=1.0
        )
        arrows.set_title(f"mean residual per cell, x{scale:.0f} (largest {longest:.3f} px)", fontsize=9)
        image = cover.imshow(
            coverage.views, extent=(-0.5, width - 0.5, height - 0.5, -0.5), cmap="viridis", vmin=0
        )
        figure.colorbar(image, ax=cover, fraction=0.035, label="views covering")
        plane = camera.plane
        if plane is not None and plane.uncertainty is not None:
            u = plane.uncertainty
            outline = u.region_px[np.all(np.isfinite(u.region_px), axis=1)]
            label = f"{u.region}: plane error <= {u.max_mm:.2f} mm (1 sigma)"
            cover.plot(*np.r_[outline, outline[:1]].T, "r-", lw=1.2, label=label)
            cover.legend(fontsize=7, loc="lower right")
        cover.set_title(f"coverage: {coverage.counts.sum()} corners", fontsize=9)
    for axes in (arrows, cover):
        axes.set_xlim(-0.5, width - 0.5)
        axes.set_ylim(height - 0.5, -0.5)
        axes.set_aspect("equal")
        axes.set_xlabel("x (px)")
    return _png(figure)


def _markdown_table(table: pd.DataFrame, digits: int = 4) -> str:
    def cell(value) -> str:
        if isinstance(value, float | np.floating):
            return "" if np.isnan(value) else f"{value:.{digits}g}"
        return str(value)

    header = "| " + " | ".join(map(str, table.columns)) + " |"
    rule = "|" + "---|" * len(table.columns)
    rows = ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join([header, rule, *rows])


def _html_table(table: pd.DataFrame) -> str:
    return table.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="", border=0)


def build_report(inputs: ReportInputs) -> Report:
    """Tables, figures and the report text, from the saved results alone."""
    errors = error_table(inputs)
    sweep = sweep_table(inputs.fits)
    figures: dict[str, bytes] = {}
    best = best_order(inputs.fits)
    blocks: list[tuple] = [("h1", f"whip-pipeline report: {inputs.name}")]
    blocks += verdict_blocks(inputs.verdict)
    blocks += _summary_blocks(inputs, sweep)
    if best is not None and best in inputs.models:
        t_s, model_m = inputs.models[best].t_s, inputs.models[best].stations_m
        observed_m = _observed_at(inputs.tracks, t_s)
        _, matrix = _errors_matrix(errors, best)
        figures["fig3_model_positions.png"] = figure_positions(
            t_s, model_m, f"{best}R model every 0.1 s (Fig. 3)"
        )
        figures["fig4_observed_vs_model.png"] = figure_observed_vs_model(t_s, observed_m, model_m, best)
        figures["fig5_station_errors.png"] = figure_station_errors(t_s, matrix, best)
        at = errors_at_times(matrix, t_s)
        at_table = pd.DataFrame(at, columns=[f"s{k}" for k in range(at.shape[1])]).assign(
            t_s=list(PAPER_TIMES_S), average=average_error_percent(at)
        )
        blocks += [
            ("h2", f"Relative error of the best order ({best}R), % of L, at the paper's instants"),
            ("table", at_table[["t_s", *[c for c in at_table.columns if c != "t_s"]]]),
        ]
    if inputs.fits:
        for fit in inputs.fits:
            figures[f"fig6_7_grid_N{fit.order}.png"] = figure_grid(fit)
        figures["objective.png"] = figure_objective(inputs.fits)
    if not errors.empty:
        figures["fig8_orders.png"] = figure_orders(errors)
        figures["fig9_error_over_time.png"] = figure_over_time(errors)
    if inputs.truth is not None:
        figures.update(_truth_figures(inputs, best))
    figures["calibration.png"] = figure_calibration(inputs.camera)
    blocks += [("h2", "Figures"), *[("img", name) for name in figures]]
    return Report(
        markdown=_to_markdown(blocks),
        html=_to_html(blocks, figures, inputs.name),
        figures=figures,
        errors=errors,
        sweep=sweep,
    )


def verdict_blocks(verdict: Verdict) -> list[tuple]:
    """The report's first lines: reliable or not, and why."""
    notes = [("p", f"Note: {check.message}.") for check in verdict.notes]
    if verdict.reliable:
        order = verdict.preferred_order
        return [("p", f"Result: reliable (every gate passed for the preferred order, {order}R)."), *notes]
    lines = [("p", "RESULT UNRELIABLE: do not cite these numbers until the causes below are fixed.")]
    return [*lines, *[("p", f"- {check.message}") for check in verdict.failed], *notes]


def _summary_blocks(inputs: ReportInputs, sweep: pd.DataFrame) -> list[tuple]:
    info, summary = inputs.track_info, inputs.track_info.get("summary", {})
    video = info.get("video", {})
    nan = float("nan")
    video_name = Path(str(video.get("path", "?"))).name
    digest = str(video.get("sha256", ""))[:16]
    pixel_mm = 1000 * pixel_size_m(inputs.camera, pivot_pixel(inputs.camera, inputs.anchor))
    qualities = ", ".join(
        f"{count} {quality}" for quality, count in sorted(info.get("quality_counts", {}).items())
    )
    lines = [
        f"Video: {video_name}, {video.get('width')}x{video.get('height')} px, {video.get('fps', 0):g} fps, "
        f"{summary.get('frames')} frames, sha256 {digest}...",
        f"Calibration: RMS {inputs.camera.rms_px:.3f} px, pixel at the pivot {pixel_mm:.3f} mm, "
        f"pivot from the {inputs.anchor.source}.",
        f"Release: frame {summary.get('release_frame')} "
        f"(t = {summary.get('release_time_s', nan):.4f} s on the video's clock).",
        f"Tracking: {100 * summary.get('share_ok', nan):.1f} % of frames ok, "
        f"median length {100 * summary.get('median_length_ratio', nan):.2f} % of L; {qualities}.",
    ]
    blocks: list[tuple] = [("h2", "Inputs"), *[("p", line) for line in lines]]
    if inputs.fits:
        fits = pd.DataFrame(
            [
                {
                    "order": f.order,
                    "K_theta": f.k_theta,
                    "log10 95% low": f.interval_log10[0],
                    "log10 95% high": f.interval_log10[1],
                    "K (N m/rad)": f.k_n_m_per_rad,
                    "RMS (mm)": 1000 * f.rms_m,
                    "stations used": f.stations_used,
                    "status": f.status + ("" if f.success else " (FLAGGED: not converged)"),
                    "iterations": f.iterations,
                }
                for f in sorted(inputs.fits, key=lambda f: f.order)
            ]
        )
        blocks += [("h2", "Fitted orders"), ("table", fits), ("h2", "Tab. 2 equivalent"), ("table", sweep)]
    return blocks


def _truth_figures(inputs: ReportInputs, best: int | None) -> dict[str, bytes]:
    truth, tracks = inputs.truth, inputs.tracks
    assert truth is not None  # called only for synthetic videos
    figures = {}
    if tracks.frame is not None and truth.frame is not None and tracks.stations_px is not None:
        assert truth.stations_px is not None  # rendered truth always has pixels
        row = np.searchsorted(truth.frame, tracks.frame)
        known = (row < truth.n_times) & (truth.frame[np.clip(row, 0, truth.n_times - 1)] == tracks.frame)
        distance = np.linalg.norm(tracks.stations_px[known] - truth.stations_px[row[known]], axis=-1)
        distance[~tracks.valid[known]] = np.nan
        seen = np.isfinite(distance).any(axis=1)
        figures["tracked_vs_truth.png"] = figure_against_truth(
            "Tracked stations against the rendered truth",
            tracks.t_s[known][seen],
            distance[seen],
            "error (px)",
        )
    if best is not None and best in inputs.models:
        model = inputs.models[best]
        index = np.clip(np.searchsorted(truth.t_s, model.t_s), 0, truth.n_times - 1)
        distance_mm = 1000 * np.linalg.norm(model.stations_m - truth.stations_m[index], axis=-1)
        figures["model_vs_reference.png"] = figure_against_truth(
            f"Fitted {best}R model against the reference motion (truth)",
            model.t_s,
            distance_mm,
            "distance (mm)",
        )
    return figures


def _to_markdown(blocks: list[tuple]) -> str:
    parts = []
    for block in blocks:
        kind = block[0]
        if kind == "h1":
            parts.append(f"# {block[1]}")
        elif kind == "h2":
            parts.append(f"## {block[1]}")
        elif kind == "p":
            parts.append(block[1])
        elif kind == "table":
            parts.append(_markdown_table(block[1]))
        elif kind == "img":
            parts.append(f"![{block[1]}](figures/{block[1]})")
    return "\n\n".join(parts) + "\n"


def _to_html(blocks: list[tuple], figures: dict[str, bytes], name: str) -> str:
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>whip-pipeline report: {html.escape(name)}</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}table{border-collapse:collapse;"
        "font-size:12px}td,th{padding:2px 6px;border-bottom:1px solid #ddd}img{max-width:100%}</style>",
        "</head><body>",
    ]
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{html.escape(block[1])}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{html.escape(block[1])}</p>")
        elif kind == "table":
            parts.append(_html_table(block[1]))
        elif kind == "img":
            data = base64.b64encode(figures[block[1]]).decode()
            parts.append(f"<figure><img alt='{block[1]}' src='data:image/png;base64,{data}'></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
