"""The 11 arc-length stations on a centreline, quality flags, and the release instant.

Arc length is measured in the swing plane (metres, through the camera
model), not in pixels, so perspective and lens distortion do not bend it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.config import StationParams
from pipeline.numerics import arc_length

QUALITY_OK = "ok"
QUALITY_OCCLUDED = "occluded"
QUALITY_TRUNCATED = "truncated"
QUALITY_NOT_FOUND = "not_found"
QUALITY_BAD_LENGTH = "bad_length"
QUALITIES = (QUALITY_OK, QUALITY_OCCLUDED, QUALITY_TRUNCATED, QUALITY_NOT_FOUND, QUALITY_BAD_LENGTH)


def place_stations(
    points_m: np.ndarray, station_s_m: np.ndarray, length_m: float, *, whole: bool
) -> np.ndarray:
    """Points at the stations' arc lengths along a centreline.

    Parameters
    ----------
    points_m : (P, 2) float64
        Dense centreline in the plane, from the pivot, metres.
    station_s_m : (S,) float64
        Nominal arc lengths 0..L.
    length_m : float
        Nominal whip length L.
    whole : bool
        The whole whip is seen: stations sit at the same fractions of the
        measured length (the whip does not stretch; the length error is the
        tracker's). Otherwise stations sit at the nominal arc lengths and
        those beyond the seen part are NaN, never extrapolated.

    Returns
    -------
    (S, 2) float64, NaN where not seen.
    """
    s = arc_length(points_m)
    targets = station_s_m * (s[-1] / length_m) if whole else station_s_m
    out = np.full((station_s_m.size, 2), np.nan)
    seen = targets <= s[-1] + 1e-12
    out[seen, 0] = np.interp(targets[seen], s, points_m[:, 0])
    out[seen, 1] = np.interp(targets[seen], s, points_m[:, 1])
    return out


def frame_quality(
    length_ratio: float, *, tip_at_border: bool, touches_wide: bool, params: StationParams
) -> str:
    """Quality flag of one frame from its measured/nominal length ratio and what the tip ran into."""
    low, high = params.length_tolerance
    if not np.isfinite(length_ratio):
        return QUALITY_NOT_FOUND
    if tip_at_border and length_ratio < high:
        return QUALITY_TRUNCATED
    if low <= length_ratio <= high:
        return QUALITY_OK
    if length_ratio < low:
        return QUALITY_OCCLUDED if touches_wide or length_ratio > 0 else QUALITY_NOT_FOUND
    return QUALITY_BAD_LENGTH


@dataclass(frozen=True)
class Release:
    """When the whip was let go.

    Attributes
    ----------
    time_s : float
        Release instant on the video's clock (frame k's exposure centre is
        at k / fps), seconds.
    frame : int
        First frame at or after the release instant.
    drop_threshold_m : float
        Tip drop that marked the coarse release.
    """

    time_s: float
    frame: int
    drop_threshold_m: float


def find_release(
    frame_time_s: np.ndarray, heights_m: np.ndarray, *, fit_drop_m: float = 0.02, min_drop_m: float = 0.002
) -> Release | None:
    """The release instant, refined below a frame from the whip's early fall.

    Each station k rests at height y0_k until release at t0 and then falls as
    y0_k - c_k (t - t0)^2 at first. The coarse release is the first frame in
    which the stations have dropped on average by more than the larger of 6
    times the still-frame noise and ``min_drop_m``; t0 (common to all
    stations) is then fitted by a grid over t0 (1/50 frame, back to the first
    frame) with linear least squares for the y0_k and c_k, over the frames
    until the mean drop reaches ``fit_drop_m``.

    Parameters
    ----------
    frame_time_s : (F,) float64
        Exposure-centre time of each frame on the video's clock.
    heights_m : (F, K) float64
        World heights (y up) of K stations, NaN where not seen.

    Returns
    -------
    Release, or None when the whip never falls.
    """
    heights_m = np.asarray(heights_m, float).reshape(len(frame_time_s), -1)
    valid = np.all(np.isfinite(heights_m), axis=1)
    t, y = frame_time_s[valid], heights_m[valid]
    if t.size < 4:
        return None
    still = y[: max(3, min(8, t.size // 10))]
    y0 = np.median(still, axis=0)
    drop = np.mean(y0 - y, axis=1)
    noise = 1.4826 * float(np.median(np.abs(np.mean(still - y0, axis=1))))
    threshold = max(6.0 * noise, min_drop_m)
    dropped = np.flatnonzero(drop > threshold)
    if dropped.size == 0:
        return None
    first = int(dropped[0])
    reach = np.flatnonzero(drop > fit_drop_m)
    last = max(int(reach[0]) if reach.size else t.size - 1, first + 3)
    tw, yw = t[: last + 1], y[: last + 1]
    step = float(np.median(np.diff(t)))
    # The coarse detection lags the release by the frames the drop needs to
    # exceed the noise, so search all the way back to the first frame.
    candidates = np.arange(t[0] - 2 * step, t[first], step / 50.0)
    best_time, best_residual = float(t[first]), np.inf
    for t0 in candidates:
        design = np.c_[np.ones(tw.size), -(np.maximum(tw - t0, 0.0) ** 2)]
        coefficients, *_ = np.linalg.lstsq(design, yw, rcond=None)
        residual = float(np.sum((design @ coefficients - yw) ** 2))
        if residual < best_residual and np.all(coefficients[1] > 0):
            best_time, best_residual = float(t0), residual
    frame_index = int(np.searchsorted(frame_time_s, best_time - 1e-12))
    return Release(time_s=best_time, frame=frame_index, drop_threshold_m=threshold)
