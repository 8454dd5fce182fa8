"""The pivot from the motion: the whip's centre of rotation, found in frames sampled through a video.

Pure (no disk): given the sampled frames, their background and noise, it finds
a first pivot where the whip's end lines meet (none need be given), then each
frame's visible base, and the robust least-squares point every base's tangent
passes through (:func:`pipeline.stations.fit_pivot`), with its uncertainty.
A pivot given on the board (``pivot_mm``) overrides it, and the two are
compared. :func:`locate_pivot` is the entry point; ``pipeline.track`` builds
its per-frame context on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.camera import Anchor, CameraModel, anchor_at, pivot_pixel, pixel_size_m, pixel_to_board
from pipeline.config import TrackParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.numerics import arc_length
from pipeline.segment import NoiseMap, segment_frame
from pipeline.skeleton import centreline, pivot_path
from pipeline.stations import PivotFit, along_polyline, fit_pivot

# The visible base fitted for the pivot, in whip widths of arc from where the whip comes into view: long
# enough to fix its slope and bend, short enough that a pinned rod's centreline is still
# y = a + b x + c x^3 + d x^4 there (on the rendered Cosserat rod, the pivot from the exact centrelines of
# 31 frames of its fall is then within 0.09 px; without the x^4 term, 0.7 px).
BASE_WIDTHS = 30.0
# Below this swing, a displacement common to every frame's base line (a whip not quite mounted
# radially, the ridge's own bias) moves their intersection by over 2.6 times itself (1 / sin(swing / 2)).
MIN_SWING_RAD = np.radians(45.0)
# The pivot from the motion counts as fixed when its standard uncertainty is under a quarter of the whip's
# width: the stations' own error on sharp footage.
MAX_PIVOT_SIGMA_WIDTHS = 0.25
# Least scatter assumed for the base lines, in whip widths: the ridge finds a sharp whip's centre to
# about a twentieth of its width.
BASE_LINE_FLOOR_WIDTHS = 0.05
# Two lines closer in direction than this meet too far from where they cross to seed the pivot (an end
# wandering by half a width moves their intersection by more than two widths).
PAIR_MIN_ANGLE_DEG = 15.0
# The whip's colour is the median over every this-many-th sampled frame (a few frames suffice).
COLOUR_STRIDE = 5
# A hub, clamp or bearing may hide the whip's base up to this many whip widths from the axis.
MAX_HIDDEN_WIDTHS = 8.0


class TrackError(PipelineError):
    """The video cannot be tracked (no whip, no release, wrong camera)."""


@dataclass(frozen=True)
class PivotReport:
    """Where the pivot came from, how well it is known, and how the estimates agree.

    Attributes
    ----------
    source : {"board", "motion"}
        ``pivot_mm`` in board.toml (which overrides), or the whip's centre of rotation.
    pivot_px : (2,) float64
        The pivot used, image pixels.
    sigma_px, sigma_mm : float or None
        Its standard uncertainty (from the motion; None for the board's).
    motion : PivotFit or None
        The centre of rotation from the motion, when it could be fixed.
    motion_note : str or None
        Why it could not, when it could not.
    board_offset_px, board_offset_mm : float or None
        Distance between the board's pivot and the motion's, when both exist.
    hidden_px : float
        How far from the pivot the whip comes into view (a hub's radius), pixels.
    warning : str or None
        When the board's and the motion's pivots disagree.
    """

    source: str
    pivot_px: np.ndarray
    sigma_px: float | None
    sigma_mm: float | None
    motion: PivotFit | None
    motion_note: str | None
    board_offset_px: float | None
    board_offset_mm: float | None
    hidden_px: float
    warning: str | None

    def to_json(self) -> dict:
        """The ``pivot`` section of track.json."""
        motion = None
        if self.motion is not None:
            motion = {
                "pivot_px": self.motion.pivot_px.tolist(),
                "sigma_px": self.motion.sigma_px,
                "swing_deg": float(np.degrees(self.motion.swing_rad)),
                "frames": self.motion.frames,
                "line_rms_px": self.motion.rms_px,
            }
        return {
            "source": self.source,
            "pivot_px": self.pivot_px.tolist(),
            "sigma_px": self.sigma_px,
            "sigma_mm": self.sigma_mm,
            "from_motion": motion,
            "from_motion_note": self.motion_note,
            "board_vs_motion_px": self.board_offset_px,
            "board_vs_motion_mm": self.board_offset_mm,
            "hidden_base_px": self.hidden_px,
            "warning": self.warning,
        }


@dataclass(frozen=True)
class LocatedPivot:
    """The pivot used and what was learnt finding it.

    Attributes
    ----------
    anchor : Anchor
        The whip's world frame (the board's pivot, or the centre of rotation).
    pivot_px : (2,) float64
        The pivot, image pixels.
    whip_width_px : float
        Apparent whip diameter at the pivot, pixels.
    whip_bgr : (3,) float64 or None
        The whip's colour (BGR), None if the samples never showed it.
    report : PivotReport
    """

    anchor: Anchor
    pivot_px: np.ndarray
    whip_width_px: float
    whip_bgr: np.ndarray | None
    report: PivotReport


def locate_pivot(
    camera: CameraModel,
    spec: WhipSpec,
    frames: Sequence[np.ndarray],
    background: np.ndarray,
    noise: NoiseMap,
    params: TrackParams,
    *,
    anchor: Anchor | None = None,
) -> LocatedPivot:
    """The pivot: the whip's centre of rotation over ``frames`` (BGR (H, W, 3) uint8), or ``anchor``'s.

    Raises
    ------
    TrackError
        If the pivot is outside the image, or (with no ``anchor``) the motion cannot fix it.
    """
    height, width = frames[0].shape[:2]
    if anchor is not None:
        start_px = pivot_pixel(camera, anchor)
        _require_in_image(start_px, (width, height), "the pivot of board.toml (pivot_mm)", "check pivot_mm")
        width_px = 2.0 * spec.radius_m / pixel_size_m(camera, start_px)
        hidden_px = MAX_HIDDEN_WIDTHS * width_px
    else:
        centre = np.array([width / 2.0, height / 2.0])
        width_px = 2.0 * spec.radius_m / pixel_size_m(camera, centre)
        start_px, hidden_px = _fixed_end(frames, background, noise, width_px, params)
    bases, hidden_px, whip_bgr = _bases_and_colour(
        frames, background, noise, start_px, width_px, hidden_px, params
    )
    motion, note = _motion_pivot(bases, start_px, width_px)
    if anchor is None:
        if motion is None:
            raise TrackError(f"{note}; give pivot_mm in board.toml")
        _require_in_image(
            motion.pivot_px, (width, height), "the whip's centre of rotation", "film with the pivot in view"
        )
        board_m = pixel_to_board(camera, motion.pivot_px[None])[0]
        anchor = anchor_at(camera, board_m, "motion", pivot_sigma_px=motion.sigma_px)
    pivot_px = pivot_pixel(camera, anchor)
    if not np.all(np.isfinite(pivot_px)):
        raise TrackError("the pivot does not project into the image; check the calibration")
    width_px = 2.0 * spec.radius_m / pixel_size_m(camera, pivot_px)
    report = _pivot_report(camera, anchor, pivot_px, motion, note, hidden_px, width_px)
    return LocatedPivot(
        anchor=anchor, pivot_px=pivot_px, whip_width_px=width_px, whip_bgr=whip_bgr, report=report
    )


def _require_in_image(point_px: np.ndarray, size: tuple[int, int], what: str, fix: str) -> None:
    width, height = size
    x, y = (float(v) for v in point_px)
    if not (np.isfinite(x) and np.isfinite(y) and 0 <= x <= width - 1 and 0 <= y <= height - 1):
        raise TrackError(f"{what} is at ({x:.0f}, {y:.0f}) px, outside the {width}x{height} image; {fix}")


def _pivot_report(
    camera: CameraModel,
    anchor: Anchor,
    pivot_px: np.ndarray,
    motion: PivotFit | None,
    note: str | None,
    hidden_px: float,
    width_px: float,
) -> PivotReport:
    """How the pivot used compares with the motion's, and a warning when the board's disagrees."""
    pixel_mm = 1000.0 * pixel_size_m(camera, pivot_px)
    sigma_px = anchor.pivot_sigma_px
    offset_px = warning = None
    if anchor.source == "board" and motion is not None:
        offset_px = float(np.hypot(*(motion.pivot_px - pivot_px)))
        # The two disagree when they are farther apart than three combined standard uncertainties
        # (the motion's, and the plane pose's reprojection RMS for the board's) can explain, and by
        # more than half the whip's width: a pivot marked by hand on a board is no closer than that.
        plane_px = camera.plane.plane_rms_px if camera.plane is not None else 0.0
        threshold_px = max(3.0 * float(np.hypot(motion.sigma_px, plane_px)), 0.5 * width_px)
        if offset_px > threshold_px:
            warning = (
                f"the pivot of board.toml (pivot_mm) is {offset_px:.1f} px ({offset_px * pixel_mm:.1f} mm) "
                f"from the whip's centre of rotation (+-{motion.sigma_px:.2f} px), more than the "
                f"{threshold_px:.1f} px they can differ by; check pivot_mm, "
                "or leave it out to use the motion's"
            )
    return PivotReport(
        source=anchor.source,
        pivot_px=pivot_px,
        sigma_px=sigma_px,
        sigma_mm=None if sigma_px is None else sigma_px * pixel_mm,
        motion=motion,
        motion_note=note,
        board_offset_px=offset_px,
        board_offset_mm=None if offset_px is None else offset_px * pixel_mm,
        hidden_px=hidden_px,
        warning=warning,
    )


def _whole_frame_whip(
    frame: np.ndarray, background: np.ndarray, noise: NoiseMap, width_px: float, params: TrackParams
) -> np.ndarray | None:
    """With the pivot unknown: the skeleton path (P, 2) image px from end to end of the largest thin
    foreground component, or None."""
    height, width = frame.shape[:2]
    seg = segment_frame(
        frame,
        background,
        np.array([width / 2, height / 2]),
        width_px,
        replace(params.segment, pivot_radius_px=float(max(height, width))),
        noise=noise,
    )
    if seg is None:
        return None
    path = pivot_path(seg.mask, np.array([0.0, 0.0]))
    if path is None or arc_length(path)[-1] < BASE_WIDTHS * width_px:
        return None
    far = pivot_path(seg.mask, path[-1])
    if far is None or arc_length(far)[-1] < BASE_WIDTHS * width_px:
        return None
    return far + seg.offset_px


def _end_lines(path: np.ndarray, width_px: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Both ends of a path: each end point and the unit direction pointing out of the whip there."""
    s = arc_length(path)
    ends = []
    for points, length in ((path, s), (path[::-1], s[-1] - s[::-1])):
        inner = along_polyline(points, np.array([min(6.0 * width_px, 0.5 * length[-1])]))[0]
        direction = points[0] - inner
        ends.append((points[0], direction / max(float(np.hypot(*direction)), 1e-12)))
    return ends


def _fixed_end(
    frames: Sequence[np.ndarray],
    background: np.ndarray,
    noise: NoiseMap,
    width_px: float,
    params: TrackParams,
) -> tuple[np.ndarray, float]:
    """A first pivot with none given: the point that one end line of the whip passes through, close
    beyond that end, in the most frames (a hub may hide the base, so the end itself need not stay put).

    Returns the point (image px) and how far from it the whip's ends are (median, px).
    """
    lines: list[tuple[int, np.ndarray, np.ndarray]] = []
    for index, frame in enumerate(frames):
        path = _whole_frame_whip(frame, background, noise, width_px, params)
        if path is not None:
            lines.extend((index, end, direction) for end, direction in _end_lines(path, width_px))
    if len(lines) < 6:
        raise TrackError(
            "no whip found to locate the pivot; give pivot_mm in board.toml or check the video shows the whip"
        )
    frame_of = np.array([line[0] for line in lines])
    ends = np.array([line[1] for line in lines])
    directions = np.array([line[2] for line in lines])
    candidates = _intersections(ends, directions, frame_of, width_px)
    if len(candidates) == 0:
        raise TrackError(
            f"the whip's base turns through less than {PAIR_MIN_ANGLE_DEG:.0f} degrees in this video, "
            f"too little to fix the pivot from its motion (it needs {np.degrees(MIN_SWING_RAD):.0f}); "
            "give pivot_mm in board.toml"
        )
    tolerance_px = max(2.0, 0.5 * width_px)  # a line's ends wander by less than half a width
    fits = _line_fits(candidates, ends, directions, width_px, tolerance_px)
    support = np.array([len(np.unique(frame_of[fit])) for fit in fits])
    best = int(np.argmax(support))
    if support[best] < max(3, len(frames) // 3):
        raise TrackError("the whip has no fixed end in this video; give pivot_mm in board.toml")
    inliers = fits[best]
    point = _nearest_to_lines(ends[inliers], directions[inliers])
    return point, float(np.median(np.hypot(*(ends[inliers] - point).T)))


def _intersections(
    ends: np.ndarray, directions: np.ndarray, frame_of: np.ndarray, width_px: float
) -> np.ndarray:
    """Points (C, 2) where two end lines of different frames, at least PAIR_MIN_ANGLE_DEG apart, meet
    beyond both ends (within MAX_HIDDEN_WIDTHS)."""
    first, second = np.triu_indices(len(ends), k=1)
    keep = frame_of[first] != frame_of[second]
    first, second = first[keep], second[keep]
    cross = directions[first, 0] * directions[second, 1] - directions[first, 1] * directions[second, 0]
    keep = np.abs(cross) > np.sin(np.radians(PAIR_MIN_ANGLE_DEG))
    first, second, cross = first[keep], second[keep], cross[keep]
    gap = ends[second] - ends[first]
    t = (gap[:, 0] * directions[second, 1] - gap[:, 1] * directions[second, 0]) / cross
    u = (gap[:, 0] * directions[first, 1] - gap[:, 1] * directions[first, 0]) / cross
    reach = MAX_HIDDEN_WIDTHS * width_px
    ahead = (t > -width_px) & (t < reach) & (u > -width_px) & (u < reach)
    return ends[first[ahead]] + t[ahead, None] * directions[first[ahead]]


def _line_fits(
    candidates: np.ndarray, ends: np.ndarray, directions: np.ndarray, width_px: float, tolerance_px: float
) -> list[np.ndarray]:
    """For each candidate point, the end lines that pass within ``tolerance_px`` of it, ahead of their end."""
    relative = candidates[:, None, :] - ends[None]
    along = np.einsum("cij,ij->ci", relative, directions)
    across = np.abs(relative[..., 0] * directions[None, :, 1] - relative[..., 1] * directions[None, :, 0])
    agree = (across < tolerance_px) & (along > -width_px) & (along < MAX_HIDDEN_WIDTHS * width_px)
    return [np.flatnonzero(row) for row in agree]


def _nearest_to_lines(points: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The point (2,) nearest in least squares to lines through ``points`` along ``directions`` (L, 2)."""
    normals = np.stack([-directions[:, 1], directions[:, 0]], axis=1)
    matrix = normals.T @ normals
    return np.linalg.solve(matrix, normals.T @ np.einsum("ij,ij->i", normals, points)[:, None]).ravel()


def _bases(
    frames: Sequence[np.ndarray],
    background: np.ndarray,
    noise: NoiseMap,
    pivot_px: np.ndarray,
    width_px: float,
    hidden_px: float,
    params: TrackParams,
    *,
    whip_bgr: np.ndarray | None = None,
) -> tuple[list[np.ndarray], float, np.ndarray]:
    """Each frame's visible centreline near the base (px, from the base outward), how far from
    ``pivot_px`` the whip comes into view (median, px), and the whip's colour: the median BGR of
    the frames along its inner half (sharp there), where it covers the pixels whole (NaN if never found)."""
    bases, starts, colours = [], [], []
    reach_px = hidden_px + 2.0 * width_px
    for frame in frames:
        seg = segment_frame(
            frame,
            background,
            pivot_px,
            width_px,
            params.segment,
            roi=_around(pivot_px, reach_px + (BASE_WIDTHS + 4.0) * width_px, frame.shape),
            noise=noise,
            seed_radius_px=reach_px,
            whip_bgr=whip_bgr,
            within_roi=True,
        )
        line = None if seg is None else centreline(seg, pivot_px, width_px, params.skeleton)
        if line is None:
            continue
        start = float(np.hypot(*(line.points_px[0] - pivot_px)))
        if start > reach_px + width_px:
            continue  # not the whip's base: something else near the pivot
        s = arc_length(line.points_px)
        bases.append(line.points_px[s <= BASE_WIDTHS * width_px])
        starts.append(start)
        colours.append(_colours_at(frame, line.points_px[s <= 0.5 * s[-1]]))
    if not starts:
        return bases, hidden_px, np.full(3, np.nan)
    return bases, float(np.median(starts)), np.median(np.concatenate(colours), axis=0)


def _finite_or_none_array(values: np.ndarray) -> np.ndarray | None:
    return values if np.all(np.isfinite(values)) else None


def _around(point_px: np.ndarray, radius_px: float, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """The window (x0, y0, x1, y1) of the image ``shape`` within ``radius_px`` of a point."""
    height, width = shape[:2]
    x, y = (float(v) for v in point_px)
    return (
        max(0, int(x - radius_px)),
        max(0, int(y - radius_px)),
        min(width, int(np.ceil(x + radius_px)) + 1),
        min(height, int(np.ceil(y + radius_px)) + 1),
    )


def _bases_and_colour(
    frames: Sequence[np.ndarray],
    background: np.ndarray,
    noise: NoiseMap,
    pivot_px: np.ndarray,
    width_px: float,
    hidden_px: float,
    params: TrackParams,
) -> tuple[list[np.ndarray], float, np.ndarray | None]:
    """:func:`_bases` of every frame, found on the whip's coverage: its colour comes first, from a few."""
    _, _, colour = _bases(frames[::COLOUR_STRIDE], background, noise, pivot_px, width_px, hidden_px, params)
    whip_bgr = _finite_or_none_array(colour)
    bases, hidden_px, _ = _bases(
        frames, background, noise, pivot_px, width_px, hidden_px, params, whip_bgr=whip_bgr
    )
    return bases, hidden_px, whip_bgr


def _colours_at(frame: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Bilinear BGR colours (M, 3) of ``frame`` at image points (M, 2)."""
    map_x = points_px[:, 0:1].astype(np.float32)
    map_y = points_px[:, 1:2].astype(np.float32)
    return cv2.remap(frame, map_x, map_y, cv2.INTER_LINEAR).reshape(-1, 3).astype(np.float64)


def _motion_pivot(
    bases: list[np.ndarray], start_px: np.ndarray, width_px: float
) -> tuple[PivotFit | None, str | None]:
    """The centre of rotation, or None and a one-line reason it cannot be fixed."""
    fit = fit_pivot(bases, start_px, scale_floor_px=BASE_LINE_FLOOR_WIDTHS * width_px)
    if fit is None:
        return (
            None,
            f"the whip's base was found in only {len(bases)} of the frames sampled, "
            "too few to fix the pivot from its motion",
        )
    if fit.swing_rad < MIN_SWING_RAD:
        return None, (
            f"the whip's base turns through only {np.degrees(fit.swing_rad):.0f} degrees in this video, "
            f"too little to fix the pivot from its motion (it needs {np.degrees(MIN_SWING_RAD):.0f})"
        )
    if fit.sigma_px > MAX_PIVOT_SIGMA_WIDTHS * width_px:
        return None, (
            f"the whip's base lines meet only to +-{fit.sigma_px:.1f} px, too loosely to fix the pivot "
            "from its motion"
        )
    return fit, None
