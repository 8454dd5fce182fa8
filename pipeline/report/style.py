"""Figure style and the Figure record (what a figure drew, so that an empty one is caught).

Only this module and :mod:`pipeline.report.figures` import matplotlib, lazily."""

from __future__ import annotations

import io
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import PAPER_ORDERS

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
        # The layout the PNG's draw found, kept for the SVG (positions are fractions of the figure, the
        # same at any resolution): constrained layout would measure every text again (8 % of a report).
        figure.set_layout_engine("none")
        figure.savefig(svg, format="svg", metadata={"Date": None})
    plt.close(figure)
    return Figure(name, png.getvalue(), svg.getvalue(), title, caption, drawn, colours)


def legend_outside(axes, handles=None, title: str | None = None) -> None:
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


def plain_log_ticks(axes) -> None:
    """Log-axis ticks as plain numbers (0.5, 1, 2, 5), not 5x10^-1."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axes.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axes.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axes.yaxis.set_minor_formatter(NullFormatter())


def _whip_axes(axes) -> None:
    axes.plot([0], [0], "ks", markersize=6, zorder=5)  # the pivot O
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.grid(alpha=0.3)


def _station_axis(axes, *, first: int = 0, last: int = 10) -> None:
    axes.set_xlabel("station k (0 = pivot, 10 = tip; sₖ = kL/10)")
    axes.set_xticks(range(first, last + 1))
    axes.grid(alpha=0.3)


# Labels drawn on many figures and legend entries are plain Unicode (DejaVu Sans, matplotlib's own font,
# has the sub- and superscripts): matplotlib parses a mathtext string again at every draw once its small
# cache (50 strings) is full, which cost a third of a report's CPU with every label in mathtext. Mathtext
# stays where Unicode has no glyph (K_theta's subscript theta), in strings drawn once per figure.
ERROR_LABEL = "relative error e\u2096 = |model \u2212 observed| / L (%)"
MEAN_ERROR_LABEL = "mean over time of e\u2096 (% of L)"
TIME_LABEL = "time from release t (s)"
_SUPERSCRIPTS = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def power_of_ten(exponent: float) -> str:
    """``10⁻³`` for -3: a decade as plain text (rounded to an integer exponent)."""
    return "10" + str(round(exponent)).translate(_SUPERSCRIPTS)
