"""Small numerical helpers shared by several stages (so that no stage imports another)."""

from __future__ import annotations

import numpy as np


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative length along a polyline.

    Parameters
    ----------
    points : (P, 2) float64
        Vertices, in any length unit.

    Returns
    -------
    (P,) float64
        Length from the first vertex to each vertex, starting at 0, same unit.
    """
    # The same sums as np.diff and a sum over the two columns, without their overhead (called many
    # times a frame on short polylines).
    steps = points[1:] - points[:-1]
    out = np.zeros(max(len(points), 1))  # [0.0] for no points, as the concatenation gave
    np.cumsum(np.sqrt(steps[:, 0] ** 2 + steps[:, 1] ** 2), out=out[1:])
    return out


def quantile(values: np.ndarray, fraction: float) -> float:
    """The ``fraction`` quantile of ``values`` (any shape), interpolated linearly as ``np.quantile``.

    By partial sorting: about five times faster than ``np.percentile`` on the
    few thousand values of a frame's samples, where its set-up dominates.

    Raises
    ------
    ValueError
        For an empty array.
    """
    flat = np.ravel(values)
    if flat.size == 0:
        raise ValueError("quantile of no values")
    position = fraction * (flat.size - 1)
    below = int(position)
    above = min(below + 1, flat.size - 1)
    # One partition: everything after ``below`` is at least its value, so the next order statistic is
    # their least. (Asking np.partition for both is several times slower on values with many ties.)
    part = np.partition(flat, below)
    low = float(part[below])
    high = float(part[below + 1 :].min()) if above != below else low
    return low + (position - below) * (high - low)


def median(values: np.ndarray) -> float:
    """The median of ``values`` (any shape), the same number as ``np.median``: the middle order
    statistic, or the two middle ones' mean (their sum halved, as ``np.mean`` takes it); NaN if any
    value is NaN.

    By one partial sort: about four times faster than ``np.median`` on the few dozen values of a
    whip's last widths, where its set-up dominates.

    Raises
    ------
    ValueError
        For an empty array.
    """
    flat = np.ravel(values)
    if flat.size == 0:
        raise ValueError("median of no values")
    half = flat.size // 2
    # The last place too, as np.median asks for it: the largest value, NaN in numpy's order, is then
    # at the end by partition's definition (not by how one numpy happens to place the rest).
    part = np.partition(flat, (half, flat.size - 1))
    if np.isnan(part[-1]):
        return float("nan")
    if flat.size % 2:
        return float(part[half])
    return float((part[:half].max() + part[half]) / 2.0)
