"""Figures and reports. The only module that imports matplotlib (lazily).

A report opens with its verdict and a summary whose every sentence is
computed from the numbers it states; then the fitted orders, the paper's
Tab. 2 beside them, the quality gates, the paper's Figs. 3-9 redrawn from
this run (each with a caption saying what to look for), the comparison with
the rendered truth on synthetic footage, the calibration, and the
configuration and provenance. It is built as a list of blocks rendered twice:
``report.md`` (PNG figures in ``figures/``) and a self-contained
``report.html`` (SVG figures inside, so they stay sharp at any zoom).

Every figure function returns a :class:`Figure` that says what it drew (the
finite data points of each series), so that an empty figure is caught by
the report, which says why it is missing, and by the tests.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.camera import Anchor, CameraModel, pivot_pixel, pixel_size_m
from pipeline.config import DAMPING_LAWS, PAPER_ORDERS
from pipeline.gates import Check, Verdict
from pipeline.metrics import (
    PAPER_TIMES_S,
    average_error_percent,
    errors_at_times,
    maximum_error_percent,
    relative_error_by_arc_percent,
    relative_error_percent,
)
from pipeline.records import FitResult, SimResult, StationTracks
from pipeline.stations import QUALITY_OK
from pipeline.tables import sweep_table

# ---------------------------------------------------------------- the paper's printed values


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's Tab. 2, as printed.

    Attributes
    ----------
    order : int
    k_theta : float
        The optimal K_theta of the paper's decade grid.
    k_n_m_per_rad : float
        The joint stiffness K it gives (Eq. 3), N m/rad.
    sum_of_squares : float
        Sum of squares of the average relative error at 0.1, 0.3, ..., 0.9 s, %^2.
    """

    order: int
    k_theta: float
    k_n_m_per_rad: float
    sum_of_squares: float


# Kwok, Zhong & Du, CAD'18, Tab. 2 (from their own footage of their own whip, not this video).
PAPER_TAB2: tuple[PaperRow, ...] = (
    PaperRow(1, 1e-7, 2.07e-9, 137.23),
    PaperRow(4, 1e-4, 5.18e-6, 106.65),
    PaperRow(9, 1e-3, 1.04e-4, 111.92),
    PaperRow(19, 1e-2, 2.07e-3, 112.45),
    PaperRow(29, 1e-2, 3.11e-3, 115.18),
    PaperRow(39, 1e-2, 4.15e-3, 118.48),
    PaperRow(49, 1e-1, 0.05, 111.54),
    PaperRow(59, 1e-1, 0.06, 111.27),
    PaperRow(69, 1e-1, 0.07, 111.32),
    PaperRow(79, 1e-1, 0.08, 111.72),
    PaperRow(89, 1e-1, 0.09, 112.41),
    PaperRow(99, 1e-1, 0.10, 113.26),
)
# The same paper, Fig. 9 and its conclusions: the preferred 4R model (K_theta = 1e-4) on its footage.
PAPER_PREFERRED_ORDER = 4
PAPER_MAX_ERROR_PERCENT = 11.08
PAPER_AVERAGE_ERROR_PERCENT = 5.25
PAPER_NOTE = (
    "The paper's numbers come from its own footage of its own whip, not from this video: compare the "
    "trends (which order fits best, how K_theta grows with the order, the size of the errors), "
    "not the digits."
)

# ---------------------------------------------------------------- figure style

PNG_DPI = 150  # figures/*.png (the markdown report, the README); the HTML carries SVG
FIGURE_WIDTH_IN = 7.5
SVG_SALT = "whip-pipeline"  # fixed ids inside the SVG, so a rebuilt report is byte-identical
# One colour per order in every figure (and the recording): the paper's twelve orders keep theirs.
_PAPER_ORDER_COLOURS = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
    "#393b79",
    "#637939",
)
_OTHER_ORDER_COLOURS = ("#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354", "#756bb1", "#636363")
INSTANT_TOLERANCE_S = 0.02  # a model time this close to one of the paper's instants stands for it


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def order_colours(orders: Iterable[int]) -> dict[int, str]:
    """One colour (``#rrggbb``) per order: the paper's orders a fixed one each, others the next free."""
    unique = sorted(set(orders))
    others = iter([*_OTHER_ORDER_COLOURS, *_more_colours(len(unique))])
    return {
        order: _PAPER_ORDER_COLOURS[PAPER_ORDERS.index(order)] if order in PAPER_ORDERS else next(others)
        for order in unique
    }


def _more_colours(count: int) -> list[str]:
    """``count`` further distinct colours: hues a golden angle apart, mid saturation and value."""
    import colorsys

    hues = [(0.11 + k * 0.618034) % 1.0 for k in range(count)]
    return ["#" + "".join(f"{round(255 * c):02x}" for c in colorsys.hsv_to_rgb(h, 0.7, 0.7)) for h in hues]


def rgb(colour: str) -> tuple[int, int, int]:
    """``#rrggbb`` as (r, g, b) integers 0..255."""
    value = colour.lstrip("#")
    return int(value[0:2], 16), int(value[2:4], 16), int(value[4:6], 16)


def _instant_colours(count: int) -> list:
    plt = _pyplot()
    return list(plt.cm.plasma(np.linspace(0.0, 0.85, count)))


@dataclass(frozen=True)
class Figure:
    """A rendered figure and what it drew.

    Attributes
    ----------
    name : str
        File name in ``figures/`` (``.png``).
    png : bytes
        At :data:`PNG_DPI`.
    svg : bytes
        The same figure as SVG, for the HTML.
    title : str
        Short title, e.g. "Fig. 4: observed whip and the 4R model".
    caption : str
        What the figure shows and what to look for, with its numbers.
    drawn : dict of str to int
        Finite data points drawn, per series (e.g. ``"observed 0.5 s": 11``).
    colours : dict of str to str
        Each series' colour, ``#rrggbb``.
    """

    name: str
    png: bytes
    svg: bytes
    title: str
    caption: str
    drawn: dict[str, int] = field(default_factory=dict)
    colours: dict[str, str] = field(default_factory=dict)

    @property
    def empty(self) -> bool:
        """Nothing was drawn."""
        return not any(self.drawn.values())


def _new_figure(height_in: float, width_in: float = FIGURE_WIDTH_IN):
    plt = _pyplot()
    figure = plt.figure(figsize=(width_in, height_in), layout="constrained")
    return figure, figure.add_subplot()


def _plot(axes, x, y, series: str, *args, **kwargs):
    """Plot one data series, tagged so that :func:`_finish` can count what was drawn."""
    return axes.plot(x, y, *args, gid=f"data:{series}", label="_nolegend_", **kwargs)


def _drawn(figure) -> tuple[dict[str, int], dict[str, str]]:
    """The finite points and the colour of every data series, as matplotlib holds them."""
    from matplotlib.colors import to_hex

    counts: dict[str, int] = {}
    colours: dict[str, str] = {}
    for axes in figure.axes:
        for line in axes.get_lines():
            gid = line.get_gid() or ""
            if gid.startswith("data:"):
                xy = np.asarray(line.get_xydata(), float).reshape(-1, 2)
                finite = np.all(np.isfinite(xy), axis=1)
                if axes.get_yscale() == "log":
                    finite &= xy[:, 1] > 0
                counts[gid[5:]] = counts.get(gid[5:], 0) + int(finite.sum())
                colours[gid[5:]] = to_hex(line.get_color())
    return counts, colours


def _finish(figure, name: str, title: str, caption: str) -> Figure:
    plt = _pyplot()
    drawn, colours = _drawn(figure)
    with plt.rc_context({"svg.hashsalt": SVG_SALT}):
        png, svg = io.BytesIO(), io.BytesIO()
        figure.savefig(png, format="png", dpi=PNG_DPI)
        figure.savefig(svg, format="svg", metadata={"Date": None})
    plt.close(figure)
    return Figure(name, png.getvalue(), svg.getvalue(), title, caption, drawn, colours)


def _legend_outside(axes, handles=None, title: str | None = None) -> None:
    """The legend to the right of the axes, never over the data."""
    axes.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        borderaxespad=0.0,
        fontsize=8,
        title=title,
        title_fontsize=8,
        frameon=False,
    )


def _key(colour, label: str, **style):
    from matplotlib.lines import Line2D

    return Line2D([], [], color=colour, label=label, **style)


def _plain_log_ticks(axes) -> None:
    """Log-axis ticks as plain numbers (0.5, 1, 2, 5), not 5x10^-1."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axes.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axes.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axes.yaxis.set_minor_formatter(NullFormatter())


def _whip_axes(axes) -> None:
    axes.plot([0], [0], "ks", markersize=6, zorder=5)  # the pivot O
    axes.set_aspect("equal")
    axes.set_xlabel("$x$ (m)")
    axes.set_ylabel("$y$ (m)")
    axes.grid(alpha=0.3)


def _station_axis(axes, *, first: int = 0, last: int = 10) -> None:
    axes.set_xlabel("station $k$ (0 = pivot, 10 = tip; $s_k = kL/10$)")
    axes.set_xticks(range(first, last + 1))
    axes.grid(alpha=0.3)


ERROR_LABEL = "relative error $e_k = |p_{model} - p_{obs}| / L$ (%)"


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
        label = f"$t$ = {t_s[row]:.1f} s"
        _plot(axes, *stations_m[row].T, label, "-o", color=colour, markersize=2.5, lw=1.4)
        handles.append(_key(colour, label, marker="o", markersize=3))
    _whip_axes(axes)
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles)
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
        handles.append(_key(colour, f"$t$ = {time:.1f} s", lw=1.6))
        drawn_at.append(time)
    handles += [
        _key("0.4", "observed (dots)", marker="o", linestyle="none", markersize=4),
        _key("0.4", f"{order}R model (lines)", lw=1.6),
    ]
    _whip_axes(axes)
    title = f"Fig. 4: the observed whip and the fitted {order}R model at the paper's instants"
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles)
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
        handles.append(_key(colour, f"$t$ = {time:.1f} s", marker="o", markersize=3))
    _station_axis(axes, last=at.shape[1] - 1)
    axes.set_ylabel(ERROR_LABEL)
    title = f"Fig. 5: {order}R, relative error of each station at the paper's instants"
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles)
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
        label = f"$K_\\theta = 10^{{{point.log10_k_theta:.0f}}}$"
        _plot(axes, station[keep], value[keep], label, "-o", color=colour, markersize=3)
        handles.append(_key(colour, label, marker="o", markersize=3))
    axes.set_yscale("log")
    _plain_log_ticks(axes)
    count = max((v.size for v in values), default=11)
    _station_axis(axes, first=1, last=count - 1)
    axes.set_xlim(0.5, count - 0.5)
    axes.set_ylabel("mean over time of $e_k$ (% of L)")
    title = f"Figs. 6-7: {fit.order}R, mean error per station for each $K_\\theta$ of the decade grid"
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles, title="grid point")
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
    axes.set_ylabel("mean over time of $e_k$ (% of L)")
    title = "Fig. 8: every order at its fitted $K_\\theta$, mean error per station"
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles, title="order")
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
    axes.set_xlabel("time from release $t$ (s)")
    axes.set_ylabel(ERROR_LABEL)
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    title = "Fig. 9: maximum and average relative error over time"
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles)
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
        handles.append(_key(colours[fit.order], f"{fit.order}R: $K_\\theta$ = {_sci(fit.k_theta)}", lw=1.0))
    handles.append(_key("0.3", "IPOPT's optimum", marker="*", linestyle="none", markersize=10))
    axes.set_yscale("log")
    _plain_log_ticks(axes)
    axes.set_xlabel("$\\log_{10} K_\\theta$")
    axes.set_ylabel("objective $f = \\overline{|p_{model} - p_{obs}|^2} \\,/\\, 2L^2$")
    axes.grid(alpha=0.3)
    title = "The least-squares objective against $\\log_{10} K_\\theta$"
    axes.set_title(title, fontsize=10)
    _legend_outside(axes, handles)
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
    axes.set_xlabel("time from release $t$ (s)")
    axes.set_ylabel(unit)
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    axes.set_title(title, fontsize=10)
    _legend_outside(
        axes,
        [
            _key("#1f77b4", "mean over stations", lw=1.5),
            _key("#1f77b4", "maximum over stations", lw=1.0, ls="--"),
        ],
    )
    return _finish(figure, name, title, caption)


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


def build_report(inputs: ReportInputs) -> Report:
    """Tables, figures and the report text, from the saved results alone."""
    errors = error_table(inputs)
    sweep = sweep_table(inputs.fits)
    preferred = inputs.verdict.preferred_order or best_order(inputs.fits)
    colours = order_colours([fit.order for fit in inputs.fits] or [1])
    figures, missing = _figures(inputs, errors, preferred, colours)
    truth = _truth_comparison(inputs, preferred)
    summary = _summary(inputs, errors, preferred, truth)
    blocks: list[tuple] = [("h1", f"whip-pipeline report: {inputs.name}")]
    blocks += verdict_blocks(inputs.verdict)
    blocks += [("h2", "Summary", "summary"), ("items", summary), ("nav", _SECTIONS)]
    blocks += _fits_blocks(inputs, errors, preferred)
    blocks += _paper_blocks(inputs, errors, preferred)
    blocks += _gates_blocks(inputs.verdict)
    blocks += _figure_blocks(figures, missing, truth)
    calibration = figure_calibration(inputs.camera)
    blocks += _calibration_blocks(inputs, calibration)
    blocks += _provenance_blocks(inputs)
    every_figure = {**figures, **{f.name: f for f in (truth.figures if truth is not None else ())}}
    if not calibration.empty:
        every_figure[calibration.name] = calibration
    return Report(
        markdown=_to_markdown(blocks),
        html=_to_html(blocks, inputs.name),
        figures=every_figure,
        errors=errors,
        sweep=sweep,
        summary=tuple(f"{lead} {text}" for lead, text in summary),
    )


_SECTIONS = (
    ("fitted-orders", "Fitted orders"),
    ("beside-the-paper", "Beside the paper"),
    ("quality-gates", "Quality gates"),
    ("figures", "Figures"),
    ("calibration", "Calibration"),
    ("configuration-and-provenance", "Configuration and provenance"),
)


def verdict_blocks(verdict: Verdict) -> list[tuple]:
    """The report's first lines: reliable or not, and why."""
    notes = [f"Note: {check.message}." for check in verdict.notes]
    if verdict.reliable:
        order = verdict.preferred_order
        head = f"Result: reliable (every gate passed for the preferred order, {order}R)."
        return [("verdict", True, head, notes)]
    head = "RESULT UNRELIABLE: do not cite these numbers until the causes below are fixed."
    return [("verdict", False, head, [f"- {check.message}" for check in verdict.failed] + notes)]


# ---------------------------------------------------------------- numbers as text


def _sci(value: float, digits: int = 3) -> str:
    """``digits`` significant figures in compact scientific form, e.g. 2.16e-3 (NaN: a dash)."""
    if value is None or not np.isfinite(value):
        return "-"
    if value == 0:
        return "0"
    mantissa, exponent = f"{value:.{digits - 1}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _printed(value: float) -> str:
    """A value as the paper printed it: its significant digits only (1e-7, 5.18e-6, 0.05)."""
    if 1e-2 <= abs(value) < 1e3:
        return f"{value:g}"
    mantissa, exponent = f"{value:.2e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def _from_log10(value: float) -> float:
    """10 ** value, inf beyond the float range (an unconstrained interval can span hundreds of decades)."""
    with np.errstate(over="ignore"):
        return float(np.power(10.0, value))


def _fixed(value: float, decimals: int = 2) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{decimals}f}"


def _argmax_2d(values: np.ndarray) -> tuple[int, int] | None:
    if not np.isfinite(values).any():
        return None
    index = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(values), values, -np.inf))), values.shape)
    return int(index[0]), int(index[1])


def _list_of_times(times: Sequence[float]) -> str:
    if not times:
        return "none of the paper's instants"
    texts = [f"{t:.1f}" for t in times]
    return texts[0] if len(texts) == 1 else ", ".join(texts[:-1]) + " and " + texts[-1]


def _order_list(values: dict[int, float], *, lowest: bool) -> str:
    """'4R is lowest (1.2 %), then 9R (1.4 %), ...' from order -> value in %."""
    ranked = sorted(values.items(), key=lambda item: item[1], reverse=not lowest)
    first, *rest = ranked
    text = f"{first[0]}R is {'lowest' if lowest else 'highest'} ({first[1]:.2f} %)"
    return text + (", then " + ", ".join(f"{o}R ({v:.2f} %)" for o, v in rest) if rest else "")


def _compare(value: float, reference: float) -> str:
    if not np.isfinite(value):
        return "not measured against"
    if abs(value - reference) <= 0.05 * reference:
        return "about the same as"
    return "below" if value < reference else "above"


def _compare_both(maximum: tuple[float, float], average: tuple[float, float]) -> str:
    """'both below the paper's 11.08 % and 5.25 %', or each said when they differ."""
    first, second = _compare(*maximum), _compare(*average)
    if first == second:
        both = "both " if first in ("below", "above") else ""
        return f"{both}{first} the paper's {maximum[1]:g} % and {average[1]:g} %"
    return f"{first} the paper's {maximum[1]:g} % maximum and {second} its {average[1]:g} % average"


# ---------------------------------------------------------------- the summary


def _summary(
    inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None, truth: TruthComparison | None
) -> list[tuple[str, str]]:
    """(lead, sentence) pairs, each sentence made from the numbers it states."""
    items = [("Filmed:", _filmed(inputs)), ("Found:", _found(inputs))]
    fit = next((f for f in inputs.fits if f.order == preferred), None)
    if fit is None:
        items.append(("Model:", "no fit in this results folder yet: run whip fit (or whip process)."))
    else:
        items.append(("Model:", _model(inputs, fit)))
        if not errors.empty:
            items.append(("Against the paper:", _against_paper(inputs, errors, fit)))
    if truth is not None:
        items.append(("Against the truth:", truth.sentence))
    items.append(("Gates:", _gates_sentence(inputs.verdict)))
    return items


def _video(inputs: ReportInputs) -> dict:
    return dict(inputs.track_info.get("video", {}))


def _filmed(inputs: ReportInputs) -> str:
    video, summary = _video(inputs), inputs.track_info.get("summary", {})
    fps = float(summary.get("fps") or video.get("fps") or math.nan)
    frames = int(summary.get("frames", inputs.tracks.n_times))
    camera = inputs.camera
    pixel_mm = 1000 * pixel_size_m(camera, pivot_pixel(camera, inputs.anchor))
    views = len(camera.views_used)
    uncertainty = None if camera.plane is None else camera.plane.uncertainty
    plane = (
        f"about {camera.rms_px * pixel_mm:.2f} mm in the swing plane at the pivot"
        if uncertainty is None
        else f"so that pixels map to the swing plane to {uncertainty.max_mm:.2f} mm at worst over the "
        f"{uncertainty.region} (1 sigma)"
    )
    return (
        f"{Path(str(video.get('path', '?'))).name}, {frames} frames at {fps:g} fps "
        f"({frames / fps:.2f} s, {video.get('width')}x{video.get('height')} px), through a camera "
        f"calibrated from {views} board views to {camera.rms_px:.2f} px RMS reprojection error, {plane}, "
        f"where a pixel spans {pixel_mm:.2f} mm at the pivot; {_pivot_phrase(inputs.anchor, pixel_mm)}."
    )


_PIVOT_SOURCES = {
    "board": "the pivot is where board.toml puts it",
    "silhouette": "the pivot was found as the whip's fixed end",
    "motion": "the pivot was found as the whip's centre of rotation",
}


def _pivot_phrase(anchor: Anchor, pixel_mm: float) -> str:
    phrase = _PIVOT_SOURCES.get(anchor.source, f"the pivot comes from the {anchor.source}")
    if anchor.pivot_sigma_px is not None:
        phrase += f" (to {anchor.pivot_sigma_px:.2f} px, {anchor.pivot_sigma_px * pixel_mm:.2f} mm)"
    return phrase


def _found(inputs: ReportInputs) -> str:
    summary = inputs.track_info.get("summary", {})
    tracks = inputs.tracks
    after = tracks.t_s >= 0
    quality = tracks.quality if tracks.quality is not None else np.full(tracks.n_times, QUALITY_OK)
    ok_after = int(np.sum(quality[after] == QUALITY_OK))
    others = {
        str(name): int(count)
        for name, count in zip(*np.unique(quality.astype(str), return_counts=True), strict=True)
    }
    others.pop(QUALITY_OK, None)
    flagged = (
        "; flagged in the whole video: "
        + ", ".join(f"{count} {name.replace('_', ' ')}" for name, count in others.items())
        if others
        else "; no frame flagged"
    )
    release_frame = summary.get("release_frame")
    release_s = float(summary.get("release_time_s", math.nan))
    return (
        f"the release at frame {release_frame}, {release_s:.3f} s into the video; after it, {ok_after} of "
        f"{int(after.sum())} frames ({100 * ok_after / max(int(after.sum()), 1):.0f} %) tracked whole, "
        f"the whip measuring a median {100 * float(summary.get('median_length_ratio', math.nan)):.1f} % of "
        f"its {inputs.length_m:g} m{flagged}."
    )


def _model(inputs: ReportInputs, fit: FitResult) -> str:
    length_m = inputs.length_m
    links = fit.order + 1
    rigidity = fit.k_n_m_per_rad * length_m / links  # Eq. 3: K = K_theta E I / (gamma L), gamma = 1/(N+1)
    low, high = (_from_log10(v) for v in fit.interval_log10)
    others = sorted((f for f in inputs.fits if f.order != fit.order), key=lambda f: f.order)
    rest = " (" + ", ".join(f"{f.order}R {1000 * f.rms_m:.1f} mm" for f in others) + ")" if others else ""
    damping = _damping_phrase(inputs)
    which = (
        "the converged order with the smallest RMS station error"
        if fit.success
        else "the order with the smallest RMS station error, FLAGGED: IPOPT did not converge for any order"
    )
    return (
        f"{fit.order}R, {which}, "
        f"{1000 * fit.rms_m:.1f} mm ({100 * fit.rms_m / length_m:.2f} % of L){rest}: "
        f"K_theta = {_sci(fit.k_theta)} (95 % interval {_sci(low)} to {_sci(high)}), a joint stiffness "
        f"K = {_sci(fit.k_n_m_per_rad)} N m/rad (Eq. 3) and an effective bending stiffness "
        f"K_theta E I = {_sci(rigidity)} N m²{damping}."
    )


def _damping_phrase(inputs: ReportInputs) -> str:
    if inputs.provenance is None:
        return ""
    law = str(inputs.provenance.config.get("simulation", {}).get("damping", "?"))
    summary = DAMPING_LAWS[law].summary if law in DAMPING_LAWS else law
    return f", simulated with damping law {law} ({summary})"


def _against_paper(inputs: ReportInputs, errors: pd.DataFrame, fit: FitResult) -> str:
    at = instant_errors(errors, fit.order)
    if not at.times_s:
        return "no model time falls on the paper's instants (0.1 to 0.9 s): the video ends too soon."
    instants = (
        "the paper's instants (" + _list_of_times(at.times_s) + " s)"
        if len(at.times_s) == len(PAPER_TIMES_S)
        else f"{len(at.times_s)} of the paper's 5 instants ({_list_of_times(at.times_s)} s; "
        "the video ends before the others)"
    )
    paper_best = min(PAPER_TAB2, key=lambda row: row.sum_of_squares)
    sums = {f.order: f.sum_of_squares for f in inputs.fits if np.isfinite(f.sum_of_squares)}
    ranking = ""
    if sums:
        here = min(sums, key=sums.__getitem__)
        ranking = (
            f" By Tab. 2's measure (the sum of squared average errors at those instants) the best order "
            f"here is {here}R ({sums[here]:.2f} %²), "
            + ("as in the paper" if here == paper_best.order else "where the paper found")
            + f" ({paper_best.order}R, {paper_best.sum_of_squares:g} %²)."
        )
    return (
        f"at {instants}, {fit.order}R's largest station error is {at.maximum_percent:.2f} % of L and its "
        f"average {at.average_percent:.2f} %: "
        + _compare_both(
            (at.maximum_percent, PAPER_MAX_ERROR_PERCENT), (at.average_percent, PAPER_AVERAGE_ERROR_PERCENT)
        )
        + f" for its {PAPER_PREFERRED_ORDER}R on its own footage.{ranking}"
    )


def _deciding(verdict: Verdict) -> list[Check]:
    return [c for c in verdict.checks if not c.advisory and c.order in (None, verdict.preferred_order)]


def _gates_sentence(verdict: Verdict) -> str:
    deciding = _deciding(verdict)
    failed = [c for c in deciding if not c.passed]
    scope = "the tracking" + (f" and the {verdict.preferred_order}R fit" if verdict.preferred_order else "")
    notes = f"; {len(verdict.notes)} note(s) above" if verdict.notes else ""
    if not failed:
        return f"all {len(deciding)} gates that decide the verdict passed ({scope}){notes}."
    names = ", ".join(c.name for c in failed)
    return f"{len(failed)} of the {len(deciding)} gates that decide the verdict failed ({names}){notes}."


# ---------------------------------------------------------------- the tables


def _table(key: str, columns: Sequence[tuple[str, bool]], rows: Iterable[Sequence[str]]) -> tuple:
    return (
        "table",
        Table(
            key=key,
            columns=tuple(name for name, _ in columns),
            rows=tuple(tuple(row) for row in rows),
            numeric=tuple(numeric for _, numeric in columns),
        ),
    )


def _status(fit: FitResult) -> str:
    if fit.success:
        return f"converged, {fit.iterations} iterations"
    return f"FLAGGED: not converged ({fit.status})"


def _fits_blocks(inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None) -> list[tuple]:
    if not inputs.fits:
        return [("h2", "Fitted orders", "fitted-orders"), ("p", "No fit yet: run whip fit on this folder.")]
    columns = [
        ("order", False),
        ("K_theta", True),
        ("95 % interval", True),
        ("K (N m/rad)", True),
        ("RMS (mm)", True),
        ("average (% of L)", True),
        ("maximum (% of L)", True),
        ("Tab. 2 sum of squares (%²)", True),
        ("IPOPT", False),
    ]
    rows = []
    for fit in sorted(inputs.fits, key=lambda f: f.order):
        low, high = (_from_log10(v) for v in fit.interval_log10)
        rows.append(
            (
                f"{fit.order}R" + (" (preferred)" if fit.order == preferred else ""),
                _sci(fit.k_theta),
                f"{_sci(low)} to {_sci(high)}",
                _sci(fit.k_n_m_per_rad),
                _fixed(1000 * fit.rms_m, 1),
                _fixed(fit.mean_average_percent),
                _fixed(fit.max_maximum_percent),
                _fixed(fit.sum_of_squares),
                _status(fit),
            )
        )
    window = ""
    if inputs.provenance is not None:
        fit_params = inputs.provenance.config.get("fit", {})
        window = f" from release to {fit_params.get('window_s', '?')} s"
    text = (
        f"Each order's K_theta fitted by least squares over every valid station of every frame{window}; "
        "the errors are over the same frames (average: the mean over stations at a time, then over time; "
        "maximum: the largest station error at any time). All rows of sweep.csv, and every station at "
        "every time in errors.csv."
    )
    blocks = [("h2", "Fitted orders", "fitted-orders"), ("p", text), _table("fits", columns, rows)]
    if preferred is not None and not errors.empty and preferred in set(errors.order):
        at = instant_errors(errors, preferred).by_time
        stations = at.shape[1]
        columns = [
            ("t (s)", True),
            *[(f"s{k}", True) for k in range(stations)],
            ("average", True),
            ("maximum", True),
        ]
        instant_rows = [
            (
                f"{time:.1f}",
                *[_fixed(v) for v in row],
                _fixed(float(average_error_percent(row[None])[0])),
                _fixed(float(maximum_error_percent(row[None])[0])),
            )
            for time, row in zip(PAPER_TIMES_S, at, strict=True)
        ]
        blocks += [
            (
                "h3",
                f"The {preferred}R model's error at the paper's instants "
                "(% of L, station s0 = pivot to s10 = tip)",
            ),
            _table("instants", columns, instant_rows),
        ]
    return blocks


def _paper_blocks(inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None) -> list[tuple]:
    paper = {row.order: row for row in PAPER_TAB2}
    ours = {fit.order: fit for fit in inputs.fits}
    columns = [
        ("order", False),
        ("K_theta, paper", True),
        ("K_theta, this run", True),
        ("K (N m/rad), paper", True),
        ("K (N m/rad), this run", True),
        ("sum of squares (%²), paper", True),
        ("sum of squares (%²), this run", True),
    ]
    rows = []
    for order in sorted(set(ours) | {PAPER_PREFERRED_ORDER}):
        row, fit = paper.get(order), ours.get(order)
        rows.append(
            (
                f"{order}R",
                _printed(row.k_theta) if row else "not in Tab. 2",
                _sci(fit.k_theta) if fit else "not fitted",
                _printed(row.k_n_m_per_rad) if row else "-",
                _sci(fit.k_n_m_per_rad) if fit else "-",
                f"{row.sum_of_squares:g}" if row else "-",
                _fixed(fit.sum_of_squares) if fit else "-",
            )
        )
    unfitted = [o for o in paper if o not in ours and o != PAPER_PREFERRED_ORDER]
    more = (
        f" Tab. 2 also lists {', '.join(f'{o}R' for o in unfitted)}: fit them with --orders paper."
        if unfitted
        else ""
    )
    blocks = [
        ("h2", "Beside the paper", "beside-the-paper"),
        (
            "p",
            "The paper's Tab. 2 (its optimal K_theta on the decade grid, the K it gives and its sum of "
            "squares of the average relative error at 0.1, 0.3, 0.5, 0.7 and 0.9 s) next to this run's. "
            + PAPER_NOTE
            + more,
        ),
        _table("tab2", columns, rows),
    ]
    if preferred is not None and not errors.empty and preferred in set(errors.order):
        at = instant_errors(errors, preferred)
        blocks += [
            (
                "p",
                f"The paper's headline (Fig. 9, its {PAPER_PREFERRED_ORDER}R at K_theta = 1e-4): maximum "
                f"relative error {PAPER_MAX_ERROR_PERCENT:g} %, average {PAPER_AVERAGE_ERROR_PERCENT:g} %. "
                f"This run's {preferred}R at the same instants: maximum {at.maximum_percent:.2f} %, average "
                f"{at.average_percent:.2f} %.",
            )
        ]
    return blocks


_STAGE_NAMES = {"footage": "footage", "track": "tracking", "fit": "fit"}


def _gate_result(check: Check, verdict: Verdict) -> str:
    if check.passed:
        return "passed"
    if check.advisory:
        return "note"
    if check.order not in (None, verdict.preferred_order):
        return "failed (not the preferred order)"
    return "FAILED"


def _gates_blocks(verdict: Verdict) -> list[tuple]:
    columns = [
        ("gate", False),
        ("applies to", False),
        ("result", False),
        ("limit", False),
        ("what was found", False),
    ]
    rows = [
        (
            check.name.replace("_", " "),
            f"{check.order}R fit" if check.order is not None else _STAGE_NAMES.get(check.stage, check.stage),
            _gate_result(check, verdict),
            check.limit,
            check.message,
        )
        for check in verdict.checks
    ]
    text = (
        "Every check of the footage, the tracking and each order's fit. The verdict is decided by the "
        "tracking's gates and the preferred order's; notes are said, never deciding. The thresholds are in "
        "[gates] and the README says why."
    )
    return [("h2", "Quality gates", "quality-gates"), ("p", text), _table("gates", columns, rows)]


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


def _truth_comparison(inputs: ReportInputs, preferred: int | None) -> TruthComparison | None:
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
    figures = [
        figure_against_truth(
            "tracked_vs_truth.png",
            "Tracked stations against the rendered truth",
            tracks.t_s[known][seen],
            distance[seen],
            "distance from the truth (px)",
            f"The video is synthetic, so the true stations are known: the tracked stations' distance from "
            f"them, mean {mean_px:.2f} px and 95th percentile {p95_px:.2f} px over every valid station. Look "
            "for spikes: frames where the tracker's centreline left the whip.",
        )
    ]
    model_rms_mm = None
    if preferred is not None and preferred in inputs.models:
        model = inputs.models[preferred]
        index = np.clip(np.searchsorted(truth.t_s, model.t_s - 1e-9), 0, truth.n_times - 1)
        distance_mm = 1000 * np.linalg.norm(model.stations_m - truth.stations_m[index], axis=-1)
        model_rms_mm = float(np.sqrt(np.nanmean(distance_mm**2)))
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


def _figure_blocks(
    figures: dict[str, Figure], missing: list[str], truth: TruthComparison | None
) -> list[tuple]:
    blocks: list[tuple] = [
        ("h2", "Figures", "figures"),
        ("p", "The paper's Figs. 3-9 redrawn from this run, one colour per order throughout."),
        *[("figure", figure) for figure in figures.values()],
        *[("p", text) for text in missing],
    ]
    if truth is not None and truth.figures:
        blocks += [("h3", "Against the rendered truth"), *[("figure", figure) for figure in truth.figures]]
    return blocks


# ---------------------------------------------------------------- calibration and provenance


def _board_phrase(camera: CameraModel) -> str:
    board = camera.board
    size, unit_mm = f"{board.columns}x{board.rows}", 1000 * board.square_m
    if board.pattern == "chessboard":
        return f"chessboard ({size} inner corners, {unit_mm:g} mm squares)"
    return f"{board.pattern} board ({size} points, {unit_mm:g} mm spacing unit)"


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


def _calibration_blocks(inputs: ReportInputs, figure: Figure | None) -> list[tuple]:
    camera = inputs.camera
    pixel_mm = 1000 * pixel_size_m(camera, pivot_pixel(camera, inputs.anchor))
    worst = max(camera.per_view_rms_px.items(), key=lambda item: item[1], default=None)
    lines = [
        f"Intrinsics and distortion from {len(camera.views_used)} views of a {_board_phrase(camera)} "
        f"at {camera.rms_px:.3f} px RMS reprojection error"
        + (f" (worst view {worst[0]}, {worst[1]:.3f} px)" if worst else "")
        + ".",
    ]
    if camera.views_rejected:
        lines.append(
            "Rejected views: " + "; ".join(f"{name} ({why})" for name, why in camera.views_rejected) + "."
        )
    if camera.plane is not None:
        lines.append(
            f"Swing plane from the board lying in it, at {camera.plane.plane_rms_px:.3f} px RMS "
            f"({camera.plane.plane_rms_px * pixel_mm:.2f} mm at the pivot, where a pixel spans "
            f"{pixel_mm:.2f} mm)."
        )
    uncertainty = None if camera.plane is None else camera.plane.uncertainty
    if uncertainty is not None:
        tip = (
            ""
            if not math.isfinite(uncertainty.tip_mm)
            else f", {uncertainty.tip_mm:.2f} mm along the tip's path"
        )
        lines.append(
            f"Pixels map to the swing plane to {uncertainty.median_mm:.2f} mm (median) and "
            f"{uncertainty.max_mm:.2f} mm (worst) over the {uncertainty.region}{tip}, 1 sigma, from the "
            "intrinsics' covariance and the plane view's corner noise."
        )
    if camera.uncertainty is not None:
        sigma = 3.0 * camera.uncertainty.sigma_matrix_px
        k = camera.camera_matrix
        lines.append(
            f"Focal lengths fx {k[0, 0]:.2f} +- {sigma[0]:.2f} px, fy {k[1, 1]:.2f} +- {sigma[1]:.2f} px; "
            f"principal point ({k[0, 2]:.2f} +- {sigma[2]:.2f}, {k[1, 2]:.2f} +- {sigma[3]:.2f}) px "
            "(3 sigma); "
            f"distortion model {camera.distortion_model or 'k1k2p1p2k3'}."
        )
    lines.append(_pivot_phrase(inputs.anchor, pixel_mm).capitalize() + ".")
    blocks: list[tuple] = [("h2", "Calibration", "calibration"), *[("p", line) for line in lines]]
    return blocks + ([("figure", figure)] if figure is not None and not figure.empty else [])


def _flatten(mapping: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    items = []
    for key, value in mapping.items():
        if isinstance(value, dict):
            items += _flatten(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", value))
    return items


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _provenance_blocks(inputs: ReportInputs) -> list[tuple]:
    provenance = inputs.provenance
    if provenance is None:
        return [
            ("h2", "Configuration and provenance", "configuration-and-provenance"),
            ("p", "Not given to this report."),
        ]
    config = provenance.config
    law = str(config.get("simulation", {}).get("damping", "?"))
    value = {key: _toml_value(v) for key, v in _flatten(config)}
    revision = provenance.git_revision or "unknown (not a git checkout)"
    lines = [
        f"Damping law: {law} ({DAMPING_LAWS[law].summary if law in DAMPING_LAWS else 'unknown'}).",
        f"Simulation: CVODES rtol {value['simulation.rtol']}, atol {value['simulation.atol']}, "
        f"at most {value['simulation.max_num_steps']} steps between outputs.",
        f"Fit: orders {value['fit.orders']} over 0 to {value['fit.window_s']} s; log10 K_theta in "
        f"[{value['fit.lower_log10']}, {value['fit.upper_log10']}], decade grid {value['fit.grid_log10']}; "
        f"damping scale fitted: {value['fit.fit_damping']}; release offset fitted: "
        f"{value['fit.fit_release_offset']}; IPOPT tol {value['fit.tol']}, at most {value['fit.max_iter']} "
        "iterations.",
        f"whip-pipeline {provenance.version}, git revision {revision}.",
    ]
    hashes = _table(
        "inputs",
        [("file", False), ("SHA-256", False)],
        sorted(provenance.inputs_sha256.items()),
    )
    settings = _table(
        "config",
        [("option", False), ("value", False)],
        [(key, _toml_value(v)) for key, v in _flatten(config)],
    )
    inner = [
        *[("p", line) for line in lines],
        ("p", "Input files:"),
        hashes,
        ("p", "Every option:"),
        settings,
    ]
    return [
        ("h2", "Configuration and provenance", "configuration-and-provenance"),
        ("details", "Show the configuration", inner),
    ]


# ---------------------------------------------------------------- rendering


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def _markdown_table(table: Table) -> str:
    header = "| " + " | ".join(map(_md_cell, table.columns)) + " |"
    rule = "|" + "|".join("---:" if numeric else "---" for numeric in table.numeric) + "|"
    rows = ["| " + " | ".join(_md_cell(cell) for cell in row) + " |" for row in table.rows]
    return "\n".join([header, rule, *rows])


def _markdown_block(block: tuple) -> str:
    kind = block[0]
    if kind == "h1":
        return f"# {block[1]}"
    if kind == "h2":
        return f"## {block[1]}"
    if kind == "h3":
        return f"### {block[1]}"
    if kind == "p":
        return block[1]
    if kind == "verdict":
        return "\n\n".join([block[2], *block[3]])
    if kind == "items":
        return "\n".join(f"- **{lead}** {text}" for lead, text in block[1])
    if kind == "nav":
        return " · ".join(f"[{title}](#{key})" for key, title in block[1])
    if kind == "table":
        return _markdown_table(block[1])
    if kind == "figure":
        figure = block[1]
        return f"![{figure.title}](figures/{figure.name})\n\n*{figure.title}.* {figure.caption}"
    if kind == "details":
        inner = "\n\n".join(_markdown_block(b) for b in block[2])
        return f"<details><summary>{block[1]}</summary>\n\n{inner}\n\n</details>"
    raise ValueError(f"unknown report block {kind!r}")


def _to_markdown(blocks: list[tuple]) -> str:
    return "\n\n".join(_markdown_block(block) for block in blocks) + "\n"


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;max-width:64rem;
margin:1rem auto;padding:0 1rem;line-height:1.4;color:#1b1b1b;font-size:15px}
h1{font-size:1.5rem;margin:.3rem 0 .5rem}
h2{font-size:1.2rem;margin:1.8rem 0 .5rem;border-bottom:1px solid #ccc;padding-bottom:.15rem}
h3{font-size:1rem;margin:1.2rem 0 .4rem}
.verdict{padding:.45rem .8rem;border-radius:3px;margin:.4rem 0}
.verdict p{margin:.15rem 0}
.reliable{background:#e8f5e9;border-left:5px solid #2e7d32}
.unreliable{background:#ffebee;border-left:5px solid #c62828;font-weight:600}
ul.summary{padding-left:1.2rem;margin:.3rem 0}
ul.summary li{margin:.2rem 0}
nav{font-size:.9rem;margin:.5rem 0}
nav a{margin-right:.9rem}
table{border-collapse:collapse;font-size:.82rem;margin:.4rem 0 .8rem;max-width:100%}
th{text-align:left;border-bottom:2px solid #888;padding:.2rem .45rem;vertical-align:bottom;font-weight:600}
td{padding:.18rem .45rem;border-bottom:1px solid #e2e2e2;vertical-align:top}
td.num{text-align:right;white-space:nowrap;font-variant-numeric:tabular-nums}
th.num{text-align:right}
table#config td,table#inputs td{font-family:ui-monospace,monospace;font-size:.78rem;overflow-wrap:anywhere}
figure{margin:1rem 0 1.4rem}
figure img{width:100%;height:auto;display:block}
figcaption{font-size:.88rem;color:#333;margin-top:.2rem}
details summary{cursor:pointer;font-weight:600;margin:.3rem 0}
"""


def _html_table(table: Table) -> str:
    def cells(tag: str, values: Sequence[str]) -> str:
        return "".join(
            f"<{tag}{' class=num' if numeric else ''}>{html.escape(value)}</{tag}>"
            for value, numeric in zip(values, table.numeric, strict=True)
        )

    body = "".join(f"<tr>{cells('td', row)}</tr>" for row in table.rows)
    head = f"<thead><tr>{cells('th', table.columns)}</tr></thead>"
    return f"<table id='{table.key}'>{head}<tbody>{body}</tbody></table>"


def _html_block(block: tuple) -> str:
    kind = block[0]
    if kind == "h1":
        return f"<h1>{html.escape(block[1])}</h1>"
    if kind == "h2":
        return f"<h2 id='{block[2]}'>{html.escape(block[1])}</h2>"
    if kind == "h3":
        return f"<h3>{html.escape(block[1])}</h3>"
    if kind == "p":
        return f"<p>{html.escape(block[1])}</p>"
    if kind == "verdict":
        lines = "".join(f"<p>{html.escape(line)}</p>" for line in [block[2], *block[3]])
        return f"<div class='verdict {'reliable' if block[1] else 'unreliable'}'>{lines}</div>"
    if kind == "items":
        items = "".join(
            f"<li><strong>{html.escape(lead)}</strong> {html.escape(text)}</li>" for lead, text in block[1]
        )
        return f"<ul class='summary'>{items}</ul>"
    if kind == "nav":
        return (
            "<nav>"
            + "".join(f"<a href='#{key}'>{html.escape(title)}</a>" for key, title in block[1])
            + "</nav>"
        )
    if kind == "table":
        return _html_table(block[1])
    if kind == "figure":
        figure = block[1]
        data = base64.b64encode(figure.svg).decode()
        title = html.escape(figure.title)
        return (
            f"<figure id='{html.escape(Path(figure.name).stem)}'><img alt='{title}' "
            f"src='data:image/svg+xml;base64,{data}'><figcaption><strong>{title}.</strong> "
            f"{html.escape(figure.caption)}</figcaption></figure>"
        )
    if kind == "details":
        inner = "\n".join(_html_block(b) for b in block[2])
        return f"<details><summary>{html.escape(block[1])}</summary>\n{inner}\n</details>"
    raise ValueError(f"unknown report block {kind!r}")


def _to_html(blocks: list[tuple], name: str) -> str:
    parts = [
        "<!DOCTYPE html>",
        "<html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>whip-pipeline report: {html.escape(name)}</title>",
        f"<style>{_CSS}</style>",
        "</head><body>",
        *[_html_block(block) for block in blocks],
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
