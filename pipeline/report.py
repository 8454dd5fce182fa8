"""Figures and reports. The only module that imports matplotlib (lazily)."""

from __future__ import annotations

import io

import numpy as np

from pipeline.records import SimResult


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
    plt = _pyplot()
    instants = np.arange(result.t_s[0], result.t_s[-1] + 1e-9, every_s)
    rows = np.unique([int(np.argmin(np.abs(result.t_s - t))) for t in instants])
    figure, axes = plt.subplots(figsize=(7, 4.5), dpi=120)
    colours = plt.cm.viridis(np.linspace(0, 1, rows.size))
    for colour, row in zip(colours, rows, strict=True):
        xy = result.stations_m[row]
        axes.plot(
            xy[:, 0],
            xy[:, 1],
            "-o",
            color=colour,
            markersize=2.5,
            lw=1.4,
            label=f"t = {result.t_s[row]:.1f} s",
        )
    axes.plot([0], [0], "ks", markersize=6)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    axes.set_title(
        title or f"{result.order}R PRBM, K_theta = {result.k_theta:g}: positions every {every_s:g} s"
    )
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    return buffer.getvalue()
