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


def place_stations(points_m: np.ndarray, station_s_m: np.ndarray, *, reach_m: float) -> np.ndarray:
    """Points at the stations' arc lengths from the pivot along a centreline, up to ``reach_m``.

    Parameters
    ----------
    points_m : (P, 2) float64
        Dense centreline in the plane from the pivot (its first point), metres.
    station_s_m : (S,) float64
        Arc lengths of the stations from the pivot, metres (s_k = k L / 10).
    reach_m : float
        Arc length up to which the whip is seen, metres. Beyond the
        centreline's end (a whole whip measured a little short, within the
        length tolerance) the stations continue straight along its end tangent.

    Returns
    -------
    (S, 2) float64, NaN beyond ``reach_m``: never extrapolated past what is seen.
    """
    out = np.full((station_s_m.size, 2), np.nan)
    seen = station_s_m <= reach_m + 1e-12
    out[seen] = along_polyline(points_m, station_s_m[seen])
    return out


def along_polyline(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Points (M, 2) at arc lengths ``targets`` (M,) along a polyline (P, 2), linear between vertices
    and continued straight along the last segment beyond the end (same unit as the points)."""
    s = arc_length(points)
    out = np.column_stack([np.interp(targets, s, points[:, axis]) for axis in range(2)])
    beyond = targets > s[-1]
    if beyond.any() and len(points) >= 2:
        step = points[-1] - points[-2]
        length = float(np.hypot(*step))
        if length > 0:
            out[beyond] = points[-1] + (targets[beyond] - s[-1])[:, None] * (step / length)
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
    # From the differences between consecutive frames (robust median, over sqrt 2 for the difference of
    # two): the still frames may already include the slow start of the fall, or a frame whose tip was
    # mis-found, and neither then passes for noise.
    noise = 1.4826 * float(np.median(np.abs(np.diff(np.mean(still, axis=1))))) / np.sqrt(2.0)
    threshold = max(6.0 * noise, min_drop_m)
    drop = np.mean(y0 - y, axis=1)
    dropped = _sustained(drop > threshold)
    if dropped.size == 0:
        return None
    # Released from rest, every point of the whip starts to fall: a station that rises after the coarse
    # release, before the whip has fallen by fit_drop_m, was resting on something taken away (or was
    # mis-found), so it is left out.
    coarse = int(dropped[0])
    reach_fit = np.flatnonzero(drop > fit_drop_m)
    early = y[coarse : max(int(reach_fit[0]) if reach_fit.size else t.size, coarse + 1)]
    falling = ~np.any(early - y0 > threshold, axis=0)
    if not falling.any():
        return None
    if not falling.all():
        y, y0 = y[:, falling], y0[falling]
        drop = np.mean(y0 - y, axis=1)
        dropped = _sustained(drop > threshold)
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


def _sustained(above: np.ndarray, frames: int = 3) -> np.ndarray:
    """Indices where ``above`` (F,) bool starts a run of at least ``frames`` True values: a whip that
    has been let go keeps falling, while a glitch in one frame does not last."""
    runs = np.convolve(above.astype(int), np.ones(frames, int), mode="valid") == frames
    return np.flatnonzero(runs)


@dataclass(frozen=True)
class PivotFit:
    """The whip's centre of rotation, from the lines its base lies on over many frames.

    Attributes
    ----------
    pivot_px : (2,) float64
        Image (x, y), pixels.
    sigma_px : float
        Standard uncertainty along its least-determined direction, pixels:
        from the scatter of the lines about it, so it omits errors common to
        every frame (a whip not mounted radially, the camera model).
    swing_rad : float
        Angle the base turns through over the frames that agree with the fit.
    frames : int
        Frames that agree with the fit (robust weight above one half).
    rms_px : float
        Weighted RMS distance from the pivot to those frames' lines, pixels.
    """

    pivot_px: np.ndarray
    sigma_px: float
    swing_rad: float
    frames: int
    rms_px: float


# Tukey's biweight constant: 95 % efficiency for Gaussian scatter of the lines.
_TUKEY = 4.685
# Fewest points of a base (2 px apart) that fix its line, its slope and the bend of a pinned rod.
_MIN_BASE_POINTS = 8


def fit_pivot(
    bases_px: list[np.ndarray], start_px: np.ndarray, *, scale_floor_px: float, iterations: int = 20
) -> PivotFit | None:
    """The point the whip's base lines all pass through: robust least squares over frames.

    The whip is pinned at the pivot and free to turn there, so its bending
    moment, and with it its curvature, vanish at the pivot. The moment then
    grows as M'(0) x + q x^2 / 2 under the load q spread along the whip (its
    weight, its inertia), so near the pivot the centreline is
    y = a + b x + c x^3 + d x^4 in a frame at the pivot with x along the whip
    (no x^2 term), and its tangent at x = 0 passes through the pivot even
    where a hub hides the base. Each frame's base is fitted so, in the frame
    of the current estimate; the estimate moves to the point nearest (in
    least squares, Tukey-weighted so that frames whose whip was mis-found do
    not count) to every tangent, and so on until it stays put.

    Parameters
    ----------
    bases_px : list of (Q, 2) float64
        Each frame's visible centreline near the base, ordered from the base
        outward, image pixels.
    start_px : (2,) float64
        A first estimate (within a few whip widths).
    scale_floor_px : float
        Least scatter assumed for the lines, pixels (the ridge's precision):
        many frames of a whip at rest lie on one line, which must not make
        every moving frame look like an outlier.

    Returns
    -------
    PivotFit, or None with fewer than three usable frames.
    """
    bases = [np.asarray(b, float) for b in bases_px if len(b) >= _MIN_BASE_POINTS]
    if len(bases) < 3:
        return None
    pivot = np.asarray(start_px, float).copy()
    weights = np.ones(len(bases))  # the first solve is plain least squares, from wherever it starts
    for _ in range(iterations):
        points, normals = _tangents_at(bases, pivot)
        normal_matrix = np.einsum("i,ij,ik->jk", weights, normals, normals)
        if np.linalg.cond(normal_matrix) > 1e12:
            return None
        target = np.einsum("i,ij,ik,ik->j", weights, normals, normals, points)
        moved = np.linalg.solve(normal_matrix, target)
        done = np.hypot(*(moved - pivot)) < 1e-4
        pivot = moved
        residual = np.einsum("ij,ij->i", normals, pivot - points)
        scale = max(1.4826 * float(np.median(np.abs(residual))), scale_floor_px)
        weights = np.clip(1.0 - (residual / (_TUKEY * scale)) ** 2, 0.0, None) ** 2
        if done:
            break
    points, normals = _tangents_at(bases, pivot)
    residual = np.einsum("ij,ij->i", normals, pivot - points)
    used = weights > 0.5
    dof = max(float(weights.sum()) - 2.0, 1.0)
    variance = float(np.sum(weights * residual**2)) / dof
    normal_matrix = np.einsum("i,ij,ik->jk", weights, normals, normals)
    covariance = variance * np.linalg.inv(normal_matrix)
    directions = np.stack([-normals[:, 1], normals[:, 0]], axis=1)[used]
    return PivotFit(
        pivot_px=pivot,
        sigma_px=float(np.sqrt(np.linalg.eigvalsh(covariance)[-1])),
        swing_rad=_angular_range(directions),
        frames=int(used.sum()),
        rms_px=float(np.sqrt(np.sum(weights * residual**2) / max(float(weights.sum()), 1e-12))),
    )


def _tangents_at(bases: list[np.ndarray], pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each base's tangent at the pivot's foot: a point on it and its unit normal, (F, 2) each."""
    points, normals = np.empty((len(bases), 2)), np.empty((len(bases), 2))
    for index, base in enumerate(bases):
        along = base[-1] - pivot
        along = along / max(float(np.hypot(*along)), 1e-12)
        across = np.array([-along[1], along[0]])
        x, y = (base - pivot) @ along, (base - pivot) @ across
        # Scale x to about 1, so that the bend's columns are as well conditioned as the others.
        reach = max(float(np.abs(x).max()), 1e-12)
        scaled = x / reach
        design = np.column_stack([np.ones_like(x), scaled, scaled**3, scaled**4])
        (a, b, _, _), *_ = np.linalg.lstsq(design, y, rcond=None)
        slope = b / reach
        direction = (along + slope * across) / np.hypot(1.0, slope)
        points[index] = pivot + a * across
        normals[index] = (-direction[1], direction[0])
    return points, normals


def _angular_range(directions: np.ndarray) -> float:
    """Angle (rad) spanned by unit directions (F, 2) about their mean direction."""
    if len(directions) == 0:
        return 0.0
    mean = directions.sum(axis=0)
    if np.hypot(*mean) < 1e-9:
        return float(np.pi)
    reference = np.arctan2(mean[1], mean[0])
    angles = np.angle(np.exp(1j * (np.arctan2(directions[:, 1], directions[:, 0]) - reference)))
    return float(angles.max() - angles.min())
