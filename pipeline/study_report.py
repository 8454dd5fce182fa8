"""The study's report across its videos: ``study.html``, self-contained (figures inlined).

Figures: K_theta against each numeric label (one series per order, with its
95 % interval), the average error per video and order, and the order each
video's verdict prefers. Tables: one line per video, then every row of
``study.csv``. Matplotlib is imported lazily and used through its object
API (no pyplot state), so building a report leaves no global state behind.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Sequence

import numpy as np
import pandas as pd

from pipeline.report.style import FIGURE_WIDTH_IN, PNG_DPI, legend_outside, order_colours, plain_log_ticks
from pipeline.study import BUG, CRASHED, ERROR, RELIABLE, UNRELIABLE, numeric_labels

STATUS_COLOURS = {
    RELIABLE: "#2a9d3f",
    UNRELIABLE: "#e08a00",
    ERROR: "#888888",
    BUG: "#c0392b",
    CRASHED: "#6c3483",
}
FIGURE_SIZE_IN = (FIGURE_WIDTH_IN, 4.0)  # the report's width, so both read alike side by side
MAX_BAR_DECADES = 3.0  # intervals of K_theta wider than this are left out of the plots (the table has them)


def _figure(size_in: tuple[float, float] = FIGURE_SIZE_IN):
    from matplotlib.figure import Figure

    # A Figure, not pyplot: a study's report may be built on a thread that is not the main one.
    figure = Figure(figsize=size_in, layout="constrained")
    return figure, figure.subplots()


def _png(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=PNG_DPI)
    return buffer.getvalue()


def _fitted(table: pd.DataFrame) -> pd.DataFrame:
    """The rows with a finite fitted K_theta."""
    values = pd.to_numeric(table["k_theta"], errors="coerce")
    return table[np.isfinite(values.to_numpy(dtype=float, na_value=np.nan))]


def figure_k_theta_against(table: pd.DataFrame, label: str) -> bytes:
    """K_theta against one numeric label: a series per order, bars for the 95 % interval, log scale."""
    figure, axes = _figure()
    fitted = _fitted(table)
    orders = sorted(int(o) for o in fitted["order"].dropna().unique())
    colours = order_colours(orders)  # each order in the colour the per-video reports give it
    offsets = np.linspace(-0.15, 0.15, len(orders)) if len(orders) > 1 else [0.0]
    values = pd.to_numeric(fitted[label], errors="coerce").astype(float)
    spread = float(np.ptp(values.dropna())) if values.notna().any() else 1.0
    for order, offset in zip(orders, offsets, strict=True):
        rows = fitted[fitted["order"] == order]
        x = pd.to_numeric(rows[label], errors="coerce").astype(float) + offset * 0.1 * (spread or 1.0)
        k = rows["k_theta"].astype(float)
        low_k, high_k = rows["k_theta_low95"].astype(float), rows["k_theta_high95"].astype(float)
        # An interval many decades wide (the data do not pin K_theta down) would flatten the plot: no bar.
        drawn = np.isfinite(low_k) & np.isfinite(high_k) & (high_k < k * 10**MAX_BAR_DECADES)
        low = (k - low_k).where(drawn, 0.0).clip(lower=0)
        high = (high_k - k).where(drawn, 0.0).clip(lower=0)
        preferred = rows["preferred"].fillna(False).astype(bool)
        colour = colours[order]
        axes.errorbar(x, k, yerr=[low, high], fmt="o", capsize=3, label=f"{order}R", color=colour)
        axes.scatter(x[preferred], k[preferred], s=90, facecolors="none", edgecolors=colour)
    axes.set_yscale("log")
    plain_log_ticks(axes)
    axes.set_xlabel(label)
    axes.set_ylabel("K_theta")
    axes.set_title(f"K_theta against {label} (ringed: the order each video's verdict judges)")
    axes.grid(True, which="both", alpha=0.3)
    if orders:
        legend_outside(axes, title="order")
    return _png(figure)


def figure_error_per_video(table: pd.DataFrame) -> bytes:
    """The average station error (% of L) of each video, a bar per order."""
    videos = list(dict.fromkeys(table["video"]))
    fitted = _fitted(table)
    orders = sorted(int(o) for o in fitted["order"].dropna().unique())
    figure, axes = _figure((max(7.5, 0.6 * len(videos) * max(1, len(orders)) ** 0.5), 4.0))
    colours = order_colours(orders)
    width = 0.8 / max(1, len(orders))
    positions = np.arange(len(videos))
    for index, order in enumerate(orders):
        rows = fitted[fitted["order"] == order].set_index("video")
        heights = [float(rows.loc[v, "average_error_percent"]) if v in rows.index else np.nan for v in videos]
        axes.bar(
            positions + (index - (len(orders) - 1) / 2) * width,
            heights,
            width,
            label=f"{order}R",
            color=colours[order],
        )
    for position, video in zip(positions, videos, strict=True):
        status = table.loc[table["video"] == video, "status"].iloc[0]
        if status not in (RELIABLE, UNRELIABLE):
            axes.annotate(status, (position, 0), ha="center", va="bottom", color=STATUS_COLOURS[status])
    axes.set_xticks(positions, videos, rotation=45, ha="right")
    axes.set_ylabel("average station error, % of L")
    axes.set_title("Error per video (time mean of the average station error)")
    axes.grid(True, axis="y", alpha=0.3)
    if orders:
        legend_outside(axes, title="order")
    return _png(figure)


def figure_preferred_order(table: pd.DataFrame) -> bytes:
    """The order each video's verdict judges, coloured by the video's status."""
    videos = list(dict.fromkeys(table["video"]))
    figure, axes = _figure((max(7.5, 0.5 * len(videos)), 4.0))
    positions = np.arange(len(videos))
    for position, video in zip(positions, videos, strict=True):
        rows = table[table["video"] == video]
        status = rows["status"].iloc[0]
        preferred = rows[rows["preferred"].fillna(False).astype(bool)]
        height = float(preferred["order"].iloc[0]) if len(preferred) else 0.0
        axes.bar(position, height, 0.6, color=STATUS_COLOURS[status])
        if not len(preferred):
            axes.annotate(status, (position, 0), ha="center", va="bottom", color=STATUS_COLOURS[status])
    from matplotlib.patches import Patch

    shown = [status for status in STATUS_COLOURS if status in set(table["status"])]
    axes.set_xticks(positions, videos, rotation=45, ha="right")
    axes.set_ylabel("preferred order N")
    axes.set_title("Order preferred per video (converged, smallest RMS)")
    axes.grid(True, axis="y", alpha=0.3)
    legend_outside(axes, [Patch(color=STATUS_COLOURS[status], label=status) for status in shown])
    return _png(figure)


def summary_table(table: pd.DataFrame, label_names: Sequence[str]) -> pd.DataFrame:
    """One line per video: its labels, status, preferred order and that order's numbers, or its error."""
    lines = []
    for video in dict.fromkeys(table["video"]):
        rows = table[table["video"] == video]
        preferred = rows[rows["preferred"].fillna(False).astype(bool)]
        row = preferred.iloc[0] if len(preferred) else rows.iloc[0]
        lines.append(
            {
                "video": video,
                **{label: row[label] for label in label_names},
                "status": row["status"],
                "order": row["order"],
                "K_theta": row["k_theta"],
                "95% interval": (
                    f"[{row['k_theta_low95']:.4g}, {row['k_theta_high95']:.4g}]"
                    if pd.notna(row["k_theta_low95"])
                    else ""
                ),
                "E equivalent (GPa)": row["e_equivalent_pa"] / 1e9
                if pd.notna(row["e_equivalent_pa"])
                else np.nan,
                "average error (% of L)": row["average_error_percent"],
                "message": row["message"],
            }
        )
    return pd.DataFrame(lines)


def _html_table(table: pd.DataFrame) -> str:
    return table.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="", border=0)


def build_study_html(
    table: pd.DataFrame, *, name: str, label_names: Sequence[str], lines: Sequence[str] = ()
) -> str:
    """The self-contained ``study.html`` of a results table (:func:`pipeline.study.study_table`).

    Parameters
    ----------
    table : DataFrame
        The study's results table.
    name : str
        The study's name, for the title.
    label_names : sequence of str
        The study's label columns; those holding numbers get a K_theta figure.
    lines : sequence of str
        Paragraphs said first (how many videos were reliable, where the files are).
    """
    figures: list[tuple[str, bytes]] = []
    if len(_fitted(table)):
        figures += [
            (f"K_theta against {label}", figure_k_theta_against(table, label))
            for label in numeric_labels(table, label_names)
        ]
        figures.append(("Error per video", figure_error_per_video(table)))
    if len(table):
        figures.append(("Order preferred per video", figure_preferred_order(table)))
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>whip-pipeline study: {html.escape(name)}</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse;"
        "font-size:12px}td,th{padding:2px 6px;border-bottom:1px solid #ddd}img{max-width:100%}</style>",
        "</head><body>",
        f"<h1>Study {html.escape(name)}</h1>",
        *[f"<p>{html.escape(line)}</p>" for line in lines],
        "<h2>Videos</h2>",
        _html_table(summary_table(table, label_names)),
    ]
    for title, png in figures:
        data = base64.b64encode(png).decode()
        parts += [
            f"<h2>{html.escape(title)}</h2>",
            f"<figure><img alt='{html.escape(title)}' src='data:image/png;base64,{data}'></figure>",
        ]
    parts += [
        "<h2>Every video and order (study.csv)</h2>",
        "<details><summary>show</summary>",
        _html_table(table),
        "</details>",
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
