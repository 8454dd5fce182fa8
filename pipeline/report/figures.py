"""The paper's Figs. 3-9 redrawn from a run, the objective, the truth comparisons, the calibration figure."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from pipeline.camera import CameraModel
from pipeline.metrics import (
    PAPER_TIMES_S,
    average_error_percent,
    errors_at_times,
    maximum_error_percent,
)
from pipeline.records import DampingStudy, FitResult, SimResult
from pipeline.report.inputs import _errors_matrix
from pipeline.report.paper import PAPER_AVERAGE_ERROR_PERCENT, PAPER_MAX_ERROR_PERCENT, PAPER_PREFERRED_ORDER
from pipeline.report.style import (
    ERROR_LABEL,
    FIGURE_WIDTH_IN,
    INSTANT_TOLERANCE_S,
    MEAN_ERROR_LABEL,
    TIME_LABEL,
    Figure,
    _finish,
    _instant_colours,
    _key,
    _new_figure,
    _plot,
    _pyplot,
    _station_axis,
    _whip_axes,
    legend_outside,
    plain_log_ticks,
    power_of_ten,
)
from pipeline.report.words import _argmax_2d, _list_of_times, _order_list, _sci

# ---------------------------------------------------------------- figures


def figure_positions(
    t_s: np.ndarray,
    stations_m: np.ndarray,
    *,
    title: str,
    every_s: float = 0.1,
    name: str = "fig3_model_positions.png",
    caption: str | None = None,
) -> Figure:
    """Paper Fig. 3: a whip drawn every ``every_s`` seconds.

    Parameters
    ----------
    t_s : (T,) float64
        Seconds from release.
    stations_m : (T, S, 2) float64
        Station positions, metres, world frame.
    """
    instants = np.arange(0.0, t_s[-1] + 1e-9, every_s) if t_s.size else np.array([])
    rows = np.unique([int(np.argmin(np.abs(t_s - t))) for t in instants]).astype(int)
    figure, axes = _new_figure(4.2)
    plt = _pyplot()
    handles = []
    for colour, row in zip(plt.cm.viridis(np.linspace(0, 1, max(rows.size, 1))), rows, strict=False):
        label = f"t = {t_s[row]:.1f} s"
        _plot(axes, *stations_m[row].T, label, "-o", color=colour, markersize=2.5, lw=1.4)
        handles.append(_key(colour, label, marker="o", markersize=3))
    _whip_axes(axes)
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles)
    default = (
        f"The whip every {every_s:g} s from release, the pivot O as a black square. Look for the wave "
        "travelling from the pivot to the tip as the whip falls, and the tip lagging behind the base."
    )
    return _finish(figure, name, title, caption or default)


def model_positions_png(result: SimResult, *, every_s: float = 0.1, title: str | None = None) -> bytes:
    """Paper Fig. 3 for a simulated motion (``whip simulate --plot``): a PNG image."""
    default = f"{result.order}R PRBM, $K_\\theta$ = {result.k_theta:g}: positions every {every_s:g} s"
    return figure_positions(result.t_s, result.stations_m, title=title or default, every_s=every_s).png


def figure_observed_vs_model(
    t_s: np.ndarray,
    observed_m: np.ndarray,
    model_m: np.ndarray,
    order: int,
    *,
    times_s: Sequence[float] = PAPER_TIMES_S,
) -> Figure:
    """Paper Fig. 4: observed stations (dots) and the model (lines) at the paper's instants.

    Parameters
    ----------
    t_s : (T,) float64
        The model's times, s from release.
    observed_m, model_m : (T, S, 2) float64
        Observed stations at those times (NaN where not seen) and the model's, metres.
    """
    figure, axes = _new_figure(4.2)
    handles, drawn_at = [], []
    for colour, time in zip(_instant_colours(len(times_s)), times_s, strict=True):
        row = int(np.argmin(np.abs(t_s - time))) if t_s.size else -1
        if row < 0 or abs(t_s[row] - time) > INSTANT_TOLERANCE_S:
            continue
        _plot(axes, *observed_m[row].T, f"observed {time:.1f} s", "o", color=colour, markersize=4)
        _plot(axes, *model_m[row].T, f"model {time:.1f} s", "-", color=colour, lw=1.6)
        handles.append(_key(colour, f"t = {time:.1f} s", lw=1.6))
        drawn_at.append(time)
    handles += [
        _key("0.4", "observed (dots)", marker="o", linestyle="none", markersize=4),
        _key("0.4", f"{order}R model (lines)", lw=1.6),
    ]
    _whip_axes(axes)
    title = f"Fig. 4: the observed whip and the fitted {order}R model at the paper's instants"
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles)
    caption = (
        f"Tracked stations (dots) and the fitted {order}R model (lines, the same colour) at "
        f"{_list_of_times(drawn_at)} s after release, in the swing plane with the pivot O at the origin. "
        "Look for where the dots leave their line: the tip, late in the fall, is where a model with few "
        "links runs out of shape."
    )
    return _finish(figure, "fig4_observed_vs_model.png", title, caption)


def figure_station_errors(
    t_s: np.ndarray, errors: np.ndarray, order: int, *, times_s: Sequence[float] = PAPER_TIMES_S
) -> Figure:
    """Paper Fig. 5: the relative error of each station at the paper's instants.

    Parameters
    ----------
    t_s : (T,) float64
    errors : (T, S) float64
        Relative errors, % of L (NaN where not observed).
    """
    figure, axes = _new_figure(3.6)
    at = errors_at_times(errors, t_s, times_s)
    handles = []
    for colour, row, time in zip(_instant_colours(len(times_s)), at, times_s, strict=True):
        _plot(axes, np.arange(row.size), row, f"{time:.1f} s", "-o", color=colour, markersize=3)
        handles.append(_key(colour, f"t = {time:.1f} s", marker="o", markersize=3))
    _station_axis(axes, last=at.shape[1] - 1)
    axes.set_ylabel(ERROR_LABEL)
    title = f"Fig. 5: {order}R, relative error of each station at the paper's instants"
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles)
    worst = _argmax_2d(at)
    caption = (
        f"The {order}R model's error at each station, in percent of the whip's length L, at the instants "
        "of Fig. 4 (the same colours). The pivot (station 0) is fixed in both, so its error is 0. "
        + (
            f"Largest: {at[worst]:.2f} % at station {worst[1]}, {times_s[worst[0]]:.1f} s. "
            if worst is not None
            else ""
        )
        + "Look for errors growing towards the tip and with time."
    )
    return _finish(figure, "fig5_station_errors.png", title, caption)


def figure_grid(fit: FitResult) -> Figure:
    """Paper Figs. 6-7: the mean error per station for every K_theta of the decade grid.

    Stations whose mean error is 0 (the pivot) cannot sit on the log axis and are left off.
    """
    plt = _pyplot()
    figure, axes = _new_figure(3.8)
    points = sorted(fit.grid, key=lambda point: point.log10_k_theta)
    handles = []
    values = [np.asarray(point.station_mean_percent, float) for point in points]
    for colour, point, value in zip(
        plt.cm.viridis(np.linspace(0, 1, max(len(points), 1))), points, values, strict=False
    ):
        station = np.arange(value.size)
        keep = np.isfinite(value) & (value > 0)
        label = power_of_ten(point.log10_k_theta)
        _plot(axes, station[keep], value[keep], label, "-o", color=colour, markersize=3)
        handles.append(_key(colour, label, marker="o", markersize=3))
    axes.set_yscale("log")
    plain_log_ticks(axes)
    count = max((v.size for v in values), default=11)
    _station_axis(axes, first=1, last=count - 1)
    axes.set_xlim(0.5, count - 0.5)
    axes.set_ylabel(MEAN_ERROR_LABEL)
    title = f"Figs. 6-7: {fit.order}R, mean error per station for each $K_\\theta$ of the decade grid"
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles, title="grid point $K_\\theta$")
    best = min(points, key=lambda p: p.objective) if points else None
    caption = (
        f"For each K_theta of the paper's decade grid, the {fit.order}R model's error at each station, "
        "averaged over the fit window, on a log axis (the pivot, station 0, has no error and is left off). "
        + (
            f"The best grid point is K_theta = 1e{best.log10_k_theta:.0f} (mean error "
            f"{best.mean_average_percent:.2f} % of L); IPOPT then refines it to {_sci(fit.k_theta)}. "
            if best is not None
            else ""
        )
        + "Look for the curve that stays lowest at every station: too stiff and too soft both fail at "
        "the tip."
    )
    return _finish(figure, f"fig6_7_grid_N{fit.order}.png", title.replace("$K_\\theta$", "K_theta"), caption)


def figure_orders(errors: pd.DataFrame, colours: dict[int, str]) -> Figure:
    """Paper Fig. 8: the mean error per station of every order at its fitted K_theta."""
    figure, axes = _new_figure(3.6)
    handles = []
    means = {}
    for order in sorted(errors.order.unique()):
        _, matrix = _errors_matrix(errors, order)
        mean = average_error_percent(matrix.T)  # per station, over time (NaN for a station never seen)
        means[order] = mean
        _plot(axes, np.arange(mean.size), mean, f"{order}R", "-o", color=colours[order], markersize=3)
        handles.append(_key(colours[order], f"{order}R", marker="o", markersize=3))
    _station_axis(axes, last=max((m.size for m in means.values()), default=11) - 1)
    axes.set_ylabel(MEAN_ERROR_LABEL)
    title = "Fig. 8: every order at its fitted $K_\\theta$, mean error per station"
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles, title="order")
    tips = {order: mean[-1] for order, mean in means.items() if np.isfinite(mean[-1])}
    caption = (
        "Each order at its own fitted K_theta: the error at each station averaged over the fit window. "
        + (f"At the tip, {_order_list(tips, lowest=True)}. " if tips else "")
        + "Look for the order whose curve is lowest along the whole whip, and for how little more links add."
    )
    return _finish(figure, "fig8_orders.png", title.replace("$K_\\theta$", "K_theta"), caption)


def figure_over_time(errors: pd.DataFrame, colours: dict[int, str]) -> Figure:
    """Paper Fig. 9: the maximum (dashed) and average (solid) relative error over time, per order.

    The paper's 4R values on its own footage are drawn as grey reference lines.
    """
    figure, axes = _new_figure(3.8)
    handles = []
    peaks = {}
    for order in sorted(errors.order.unique()):
        t_s, matrix = _errors_matrix(errors, order)
        maximum = maximum_error_percent(matrix)
        _plot(axes, t_s, maximum, f"{order}R maximum", "--", color=colours[order], lw=1.0)
        _plot(
            axes, t_s, average_error_percent(matrix), f"{order}R average", "-", color=colours[order], lw=1.6
        )
        handles.append(_key(colours[order], f"{order}R", lw=1.6))
        if np.isfinite(maximum).any():
            peak = int(np.nanargmax(maximum))
            peaks[order] = (float(maximum[peak]), float(t_s[peak]))
    for value, style in ((PAPER_MAX_ERROR_PERCENT, "--"), (PAPER_AVERAGE_ERROR_PERCENT, "-")):
        axes.axhline(value, color="0.6", lw=0.9, linestyle=style, zorder=0)
    handles += [
        _key("0.3", "maximum over stations", lw=1.0, linestyle="--"),
        _key("0.3", "average over stations", lw=1.6),
        _key("0.6", f"the paper's {PAPER_PREFERRED_ORDER}R (its footage)", lw=0.9),
    ]
    axes.set_xlabel(TIME_LABEL)
    axes.set_ylabel(ERROR_LABEL)
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    title = "Fig. 9: maximum and average relative error over time"
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles)
    caption = (
        "The largest (dashed) and the average (solid) station error at each tracked frame, per order; the "
        f"grey lines are the paper's {PAPER_PREFERRED_ORDER}R on its own footage "
        f"({PAPER_MAX_ERROR_PERCENT:g} % maximum, {PAPER_AVERAGE_ERROR_PERCENT:g} % average). "
        + " ".join(
            f"{order}R peaks at {value:.2f} % at {time:.2f} s." for order, (value, time) in peaks.items()
        )
        + " Look for when the errors grow: a model that keeps up early and falls behind late misses the "
        "whip's whipping motion rather than its fall."
    )
    return _finish(figure, "fig9_error_over_time.png", title, caption)


def figure_objective(fits: Sequence[FitResult], colours: dict[int, str]) -> Figure:
    """The least-squares objective on the decade grid (dots) and IPOPT's optimum (star), per order."""
    figure, axes = _new_figure(3.6)
    handles = []
    for fit in sorted(fits, key=lambda f: f.order):
        grid = sorted(fit.grid, key=lambda g: g.log10_k_theta)
        x = np.array([g.log10_k_theta for g in grid])
        y = np.array([g.objective for g in grid], float)
        y = np.where(np.isfinite(y) & (y > 0), y, np.nan)  # a failed simulation has no objective
        _plot(axes, x, y, f"{fit.order}R grid", "-o", color=colours[fit.order], markersize=3, lw=1.0)
        _plot(
            axes,
            [fit.log10_k_theta],
            [fit.objective],
            f"{fit.order}R optimum",
            "*",
            color=colours[fit.order],
            markersize=12,
            markeredgecolor="k",
            markeredgewidth=0.5,
        )
        handles.append(_key(colours[fit.order], f"{fit.order}R: {_sci(fit.k_theta)}", lw=1.0))
    handles.append(_key("0.3", "IPOPT's optimum", marker="*", linestyle="none", markersize=10))
    axes.set_yscale("log")
    plain_log_ticks(axes)
    axes.set_xlabel("$\\log_{10} K_\\theta$")
    axes.set_ylabel("objective $f = \\overline{|p_{model} - p_{obs}|^2} \\,/\\, 2L^2$")
    axes.grid(alpha=0.3)
    title = "The least-squares objective against $\\log_{10} K_\\theta$"
    axes.set_title(title, fontsize=10)
    legend_outside(axes, handles, title="order: fitted $K_\\theta$")
    caption = (
        "The objective the fit minimises, on the decade grid (dots) and at IPOPT's optimum (star), per "
        "order. Look for a clear valley around each star: a flat curve means the data hardly constrain "
        "K_theta (the interval in the table is then wide), and a second valley means the grid was needed."
    )
    return _finish(figure, "objective.png", "The least-squares objective against log10 K_theta", caption)


def figure_against_truth(
    name: str, title: str, t_s: np.ndarray, distance: np.ndarray, unit: str, caption: str
) -> Figure:
    """Mean and maximum over stations of a distance to the truth, over time.

    Parameters
    ----------
    t_s : (T,) float64
    distance : (T, S) float64
        In ``unit``; NaN where a station was not seen.
    """
    figure, axes = _new_figure(3.2)
    with np.errstate(all="ignore"):
        mean = average_error_percent(distance)
        worst = maximum_error_percent(distance)
    _plot(axes, t_s, mean, "mean", "-", color="#1f77b4", lw=1.5)
    _plot(axes, t_s, worst, "maximum", "--", color="#1f77b4", lw=1.0)
    axes.set_xlabel(TIME_LABEL)
    axes.set_ylabel(unit)
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    axes.set_title(title, fontsize=10)
    legend_outside(
        axes,
        [
            _key("#1f77b4", "mean over stations", lw=1.5),
            _key("#1f77b4", "maximum over stations", lw=1.0, ls="--"),
        ],
    )
    return _finish(figure, name, title, caption)


def figure_calibration(camera: CameraModel) -> Figure:
    """The calibration at a glance: per-view errors, residual vectors and where corners were seen.

    Left: each view's reprojection RMS (views dropped for errors far above
    the rest are counted). Middle: the mean residual vector (projected -
    detected) in each cell of the image, magnified. Right: how many views'
    corners cover each cell (0: the distortion is extrapolated there), with
    the swing area's outline and the pixel -> plane uncertainty.
    """
    plt = _pyplot()
    figure = plt.figure(figsize=(FIGURE_WIDTH_IN, 6.0), layout="constrained")
    panels = figure.subplot_mosaic([["bars", "bars"], ["arrows", "cover"]], height_ratios=[1.0, 1.3])
    bars, arrows, cover = panels["bars"], panels["arrows"], panels["cover"]
    names = list(camera.views_used)
    errors = [camera.per_view_rms_px.get(name, np.nan) for name in names]
    if names:
        _plot(bars, np.arange(len(names)), errors, "per-view RMS", "o", color="tab:blue", markersize=4)
        bars.axhline(camera.rms_px, color="k", lw=1, ls="--")
        bars.set_xticks(np.arange(len(names)), names, rotation=90, fontsize=6)
    dropped = [name for name, reason in camera.views_rejected if "reprojection error" in reason]
    missing = len(camera.views_rejected) - len(dropped)
    bars.set_title(
        f"{len(names)} views used, {len(dropped)} dropped, {missing} without the board", fontsize=9
    )
    bars.set_ylabel("reprojection RMS (px)")
    width, height = camera.image_size
    coverage = camera.coverage
    caption = (
        f"Left: each view's reprojection RMS (dashed: overall {camera.rms_px:.3f} px); a view far above the "
        "rest would have been dropped. "
    )
    if coverage is None:
        for axes in (arrows, cover):
            axes.text(0.5, 0.5, "no calibration record\n(camera given, not calibrated here)", ha="center")
        caption += "The camera model was given, so there are no residuals or coverage to show."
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
            cover.plot(*np.r_[outline, outline[:1]].T, "r-", lw=1.2)
            caption += (
                f"Bottom right: red, the {u.region}, where pixels map to the plane to {u.max_mm:.2f} mm "
                "at worst (1 sigma). "
            )
        cover.set_title(f"coverage: {coverage.counts.sum()} corners", fontsize=9)
        caption += (
            "Bottom left: residuals that line up in a pattern mean the distortion model misses the lens; "
            "where the coverage panel is dark, no corner was seen and the distortion is extrapolated."
        )
    for axes in (arrows, cover):
        axes.set_xlim(-0.5, width - 0.5)
        axes.set_ylim(height - 0.5, -0.5)
        axes.set_aspect("equal")
        axes.set_xlabel("x (px)")
    return _finish(figure, "calibration.png", "Calibration: per-view errors, residuals and coverage", caption)


_LAW_STYLES = {"eq12": "-o", "consistent": "-s", "kelvin-voigt": "-^", "off": "-v"}


def figure_damping_study(study: DampingStudy) -> Figure:
    """K_theta against N under each damping law (left) and each law's held-out RMS against N (right)."""
    plt = _pyplot()
    figure, (left, right) = plt.subplots(1, 2, figsize=(FIGURE_WIDTH_IN, 3.4), layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    handles = []
    for index, law in enumerate(study.laws):
        fits = [fit for fit in study.of(law) if fit.success]
        colour = colours[index % len(colours)]
        style = _LAW_STYLES.get(law, "-D")
        orders = [fit.order for fit in fits]
        _plot(left, orders, [fit.k_theta for fit in fits], f"{law} K_theta", style, color=colour, ms=4)
        held = [1000 * fit.holdout_rms_m for fit in fits]
        _plot(right, orders, held, f"{law} held-out", style, color=colour, ms=4)
        handles.append(_key(colour, law, marker=style[-1], lw=1.0))
    for axes in (left, right):
        axes.set_xscale("log")
        axes.set_yscale("log")
        axes.set_xlabel("order N")
        axes.grid(alpha=0.3, which="both")
    left.set_ylabel("fitted $K_\\theta$")
    right.set_ylabel(f"RMS on the last {study.holdout_s:g} s, not fitted (mm)")
    left.set_title("$K_\\theta$ against N", fontsize=10)
    right.set_title("held-out error against N", fontsize=10)
    legend_outside(right, handles, title="damping law")
    caption = (
        f"Every order fitted under each damping law to the same tracks (left), and the RMS station error "
        f"over the window's last {study.holdout_s:g} s of each law's fit made without them (right). Look for "
        "a law whose K_theta flattens as N grows (a property of the whip, not of the discretisation) and "
        "for the law with the lowest held-out error: the one the data prefer."
    )
    return _finish(
        figure, "damping_study.png", "The damping-law study: K_theta and held-out error against N", caption
    )
