"""Tracking: segment -> skeleton -> stations for every frame, then the release instant.

The stage functions here are pure: the runner decodes the video, feeds the
frames in and writes the table. ``prepare`` needs a sample of frames spread
over the video (for the background); ``track_frame`` is called once per
frame; ``finish`` turns the per-frame results into the tidy tracks table.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.camera import (
    Anchor,
    CameraModel,
    anchor_at,
    pivot_pixel,
    pixel_size_m,
    pixel_to_board,
    pixel_to_world,
)
from pipeline.config import TrackParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.numerics import arc_length
from pipeline.records import PlanarFrame, StationTracks, bgr_pixels, default_station_s_m
from pipeline.segment import NoiseMap, background_model, noise_map, segment_frame, uncut_radius_px
from pipeline.skeleton import centreline, pivot_path
from pipeline.stations import (
    QUALITY_NOT_FOUND,
    QUALITY_OCCLUDED,
    QUALITY_OK,
    QUALITY_TRUNCATED,
    PivotFit,
    Release,
    along_polyline,
    find_release,
    fit_pivot,
    frame_quality,
    place_stations,
)

USABLE_QUALITIES = (QUALITY_OK, QUALITY_OCCLUDED, QUALITY_TRUNCATED)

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
class TrackContext:
    """What every frame's tracking needs: background, noise, pivot, scale.

    Attributes
    ----------
    camera : CameraModel
    anchor : Anchor
        The whip's world frame (pivot from the board or from the motion).
    background : (H, W, 3) uint8
    noise : NoiseMap
        Per-pixel noise of the video (for the thresholds).
    pivot_px : (2,) float64
    whip_width_px : float
        Apparent whip diameter at the pivot, pixels.
    seed_radius_px : float
        The whip's component must come this close to the pivot (beyond what hides its base).
    whip_bgr : (3,) float64 or None
        The whip's colour (BGR): a smear of it over the wall is not an occluder
        (None if the samples never showed it).
    spec : WhipSpec
    pivot : PivotReport
    """

    camera: CameraModel
    anchor: Anchor
    background: np.ndarray
    noise: NoiseMap
    pivot_px: np.ndarray
    whip_width_px: float
    seed_radius_px: float
    whip_bgr: np.ndarray | None
    spec: WhipSpec
    pivot: PivotReport


@dataclass(frozen=True)
class FrameTrack:
    """One frame's stations.

    Attributes
    ----------
    stations_px, stations_m : (11, 2) float64
        Image (x, y) pixels and world metres; NaN where not seen.
    length_m : float
        Measured visible length: arc length from the pivot to the whip's
        visible end, metres (NaN if not found); L, plus the cap of a rounded tip.
    quality : str
        One of :data:`pipeline.stations.QUALITIES`.
    tip_smear_px : float
        Width across the whip over its last two widths (the whip's width when
        sharp; the smear's, above a quarter of its peak, when motion blurs it),
        pixels; NaN if not measured.
    """

    stations_px: np.ndarray
    stations_m: np.ndarray
    length_m: float
    quality: str
    tip_smear_px: float = float("nan")


def prepare(
    camera: CameraModel,
    spec: WhipSpec,
    sample_frames: Sequence[np.ndarray | PlanarFrame],
    params: TrackParams,
    *,
    anchor: Anchor | None = None,
) -> TrackContext:
    """Background, noise, pivot and whip width from frames sampled through the video.

    The frames are arrays or PlanarFrames, read as the tracked frames will be
    (the background must be converted to BGR the same way as they are). The
    pivot is found as the whip's centre of rotation from its motion over the
    frames; an ``anchor`` (``pivot_mm`` in board.toml) overrides it, and the
    two are compared.

    Raises
    ------
    TrackError
        If the frames' size differs from the camera's, the pivot is outside the
        image, or (with no ``anchor``) the motion cannot fix it.
    """
    if not sample_frames:
        raise TrackError("the video has no frames to track")
    frames = [bgr_pixels(frame) for frame in sample_frames]
    height, width = frames[0].shape[:2]
    if (width, height) != tuple(camera.image_size):
        raise TrackError(
            f"the video is {width}x{height} but the camera model is "
            f"{camera.image_size[0]}x{camera.image_size[1]}; calibrate with this camera at this resolution"
        )
    camera.require_plane()
    background = background_model(frames)
    noise = noise_map(frames, background, params.segment)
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
    return TrackContext(
        camera=camera,
        anchor=anchor,
        background=background,
        noise=noise,
        pivot_px=pivot_px,
        whip_width_px=width_px,
        # The whip comes into view hidden_px from the pivot; two widths more for where that varies.
        seed_radius_px=hidden_px + 2.0 * width_px,
        whip_bgr=whip_bgr,
        spec=spec,
        pivot=report,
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


def search_window(previous: FrameTrack | None, context: TrackContext) -> tuple[int, int, int, int] | None:
    """Where to look for the whip given the previous frame: its stations' box grown by 8 whip widths.

    None (search the whole frame) when the previous frame did not see the whip; the
    segmentation also searches the whole frame when the whip reaches the window's edge.
    """
    if previous is None or previous.quality == QUALITY_NOT_FOUND:
        return None
    points = np.vstack([previous.stations_px, context.pivot_px])
    points = points[np.all(np.isfinite(points), axis=1)]
    margin = 8.0 * context.whip_width_px
    width, height = context.background.shape[1], context.background.shape[0]
    low = np.floor(points.min(axis=0) - margin).astype(int)
    high = np.ceil(points.max(axis=0) + margin).astype(int)
    return (max(0, low[0]), max(0, low[1]), min(width, high[0]), min(height, high[1]))


def track_frame(
    frame: np.ndarray | PlanarFrame,
    context: TrackContext,
    params: TrackParams,
    previous: FrameTrack | None = None,
) -> FrameTrack:
    """The 11 stations of the whip in one frame (searching near ``previous`` first, if given).

    The stations sit at their arc lengths s_k = k L / 10 from the pivot along
    the centreline: straight from the pivot to where the whip comes into view
    (through a hub, a clamp, or the background's own share of the whip at the
    pivot), then along the visible centreline. In a frame where the whole
    whip is seen (quality ok), all of them are placed, the tip at s = L; in
    others only those up to the end of what is seen.
    """
    spec = context.spec
    station_s_m = default_station_s_m(spec.length_m)
    missing = np.full((station_s_m.size, 2), np.nan)
    not_found = FrameTrack(missing, missing, float("nan"), QUALITY_NOT_FOUND)
    seg = segment_frame(
        frame,
        context.background,
        context.pivot_px,
        context.whip_width_px,
        params.segment,
        roi=search_window(previous, context),
        noise=context.noise,
        seed_radius_px=context.seed_radius_px,
        whip_bgr=context.whip_bgr,
    )
    if seg is None:
        return not_found
    line = centreline(seg, context.pivot_px, context.whip_width_px, params.skeleton)
    if line is None:
        return not_found
    visible_px = line.points_px
    if seg.touches_wide and not _leaves_uncut_disc(visible_px, context, params):
        # Nothing is cut for being wide near the pivot, so a whip confined there that touches a cut-away
        # occluder may be the occluder's own piece: only the pivot counts as seen.
        visible_px = visible_px[:0]
    points_px = np.vstack([context.pivot_px, visible_px])
    points_m = pixel_to_world(context.camera, context.anchor, points_px)
    points_m[0] = 0.0  # the pivot is the world origin
    finite = np.all(np.isfinite(points_m), axis=1)
    points_m, points_px = points_m[finite], points_px[finite]
    s_m = arc_length(points_m)
    length_m = float(s_m[-1])
    quality = frame_quality(
        (length_m - spec.tip_cap_m) / spec.length_m,
        tip_at_border=line.tip_at_border,
        touches_wide=seg.touches_wide,
        params=params.stations,
    )
    # A whole whip reaches s = L even when measured a little short; a part of one reaches what is seen
    # (a rounded tip's cap is the whip's end only when the whole whip is seen).
    reach_m = spec.length_m if quality == QUALITY_OK else length_m
    stations_m = place_stations(points_m, station_s_m, reach_m=reach_m)
    stations_px = np.full_like(stations_m, np.nan)
    seen = np.all(np.isfinite(stations_m), axis=1)
    if seen.any():
        stations_px[seen] = _pixels_at(points_px, s_m, station_s_m[seen])
    return FrameTrack(stations_px, stations_m, length_m, quality, line.tip_width_px)


def _pixels_at(points_px: np.ndarray, s_m: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """Image points (M, 2) at arc lengths ``targets_m`` measured in the plane along ``points_px`` (P, 2),
    continued straight along the last segment beyond its end."""
    out = np.column_stack([np.interp(targets_m, s_m, points_px[:, axis]) for axis in range(2)])
    beyond = targets_m > s_m[-1]
    step_m = s_m[-1] - s_m[-2] if len(s_m) >= 2 else 0.0
    if beyond.any() and step_m > 0:
        rate = (points_px[-1] - points_px[-2]) / step_m
        out[beyond] = points_px[-1] + (targets_m[beyond] - s_m[-1])[:, None] * rate
    return out


def _leaves_uncut_disc(points_px: np.ndarray, context: TrackContext, params: TrackParams) -> bool:
    """Whether a centreline (P, 2) reaches a whip width beyond the disc where nothing wide is cut."""
    radius_px = uncut_radius_px(context.whip_width_px, params.segment) + context.whip_width_px
    return bool(np.any(np.hypot(*(points_px - context.pivot_px).T) > radius_px))


def track_chunk(
    frames: Iterable[np.ndarray | PlanarFrame], context: TrackContext, params: TrackParams
) -> list[FrameTrack]:
    """Track consecutive frames (read lazily), each searched near the previous one's whip."""
    tracked, previous = [], None
    for frame in frames:
        previous = track_frame(frame, context, params, previous)
        tracked.append(previous)
    return tracked


@dataclass(frozen=True)
class BlurReport:
    """How far motion blur smears the tip.

    Attributes
    ----------
    exposure_s : float or None
        The shutter time given (``[video] exposure_s``), or None when unknown.
    whip_width_px : float
        The whip's apparent width at the pivot, pixels.
    tip_speed_px_s : float
        95th percentile of the tip's speed over the frames where it is seen, px/s.
    tip_blur_px : float or None
        That speed times the exposure: how far the tip moves in one exposure.
    tip_smear_px : float
        95th percentile of the tip's measured width across over the frames
        tracked whole, pixels: the whip's width while sharp, b + w / 2 for a
        blur b over more than about two widths (NaN if never measured).
    exceeds_width : bool
        The blur at the tip exceeds the whip's width: from ``tip_blur_px``
        when the exposure is known, else from the measured smear (wider than
        1.5 whip widths, so b > w).
    """

    exposure_s: float | None
    whip_width_px: float
    tip_speed_px_s: float
    tip_blur_px: float | None
    tip_smear_px: float
    exceeds_width: bool

    def note(self) -> str | None:
        """One line saying that the tip is smeared, when it is."""
        if not self.exceeds_width:
            return None
        if self.tip_blur_px is not None:
            size = f"moves up to {self.tip_blur_px:.1f} px in one exposure of {self.exposure_s:g} s"
        else:
            size = f"is smeared up to {self.tip_smear_px:.1f} px wide"
        return (
            f"motion blur: the tip {size}, more than the whip's width ({self.whip_width_px:.1f} px); "
            "its stations are the smear's centre (the whip at mid-exposure), less precise than sharp ones"
        )

    def to_json(self) -> dict:
        """The ``blur`` section of track.json."""
        return {
            "exposure_s": self.exposure_s,
            "whip_width_px": self.whip_width_px,
            "tip_speed_px_s": _finite_or_none(self.tip_speed_px_s),
            "tip_blur_px": self.tip_blur_px,
            "tip_smear_px": _finite_or_none(self.tip_smear_px),
            "exceeds_whip_width": self.exceeds_width,
            "note": self.note(),
        }


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


@dataclass(frozen=True)
class Tracks:
    """The tracking result.

    Attributes
    ----------
    stations : StationTracks
        Every frame: times from release, stations in pixels and metres,
        validity, quality and measured length.
    release : Release
        On the video's clock.
    anchor : Anchor
        The world frame used (x towards the side the whip starts on).
    fps : float
    pivot : PivotReport
        Where the pivot came from and how well it is known.
    blur : BlurReport
        How far motion blur smears the tip.
    """

    stations: StationTracks
    release: Release
    anchor: Anchor
    fps: float
    pivot: PivotReport
    blur: BlurReport


def finish(
    frames: Sequence[FrameTrack], context: TrackContext, fps: float, *, exposure_s: float = 0.0
) -> Tracks:
    """Release instant, world x towards the starting side, the stations of every frame, and the blur.

    ``exposure_s`` is the shutter time if known (0: unknown).

    Raises
    ------
    TrackError
        If no frame shows the whip, or the whip never falls.
    """
    if not frames:
        raise TrackError("the video has no frames")
    stations_m = np.stack([f.stations_m for f in frames])
    found = np.array([f.quality != QUALITY_NOT_FOUND for f in frames])
    if found.mean() < 0.2:
        raise TrackError(
            f"the whip was found in only {found.sum()} of {len(frames)} frames; check that the video shows "
            "the whip against a contrasting background and that the calibration's pivot is right"
        )
    anchor = context.anchor
    # Which side the whip starts on: any seen station of the first frames will do.
    early = stations_m[: max(5, len(frames) // 10), 1:, 0]
    if np.isfinite(early).any() and np.nanmedian(early) < 0:
        anchor = anchor.mirrored()
        stations_m = stations_m * np.array([-1.0, 1.0])
    frame_time_s = np.arange(len(frames)) / fps
    # A frame whose length is off cannot say which station is wrong: keep it for inspection only (and out
    # of the release, where a tip bent down a support it rests on would pass for a fall).
    usable = np.array([f.quality in USABLE_QUALITIES for f in frames])
    heights_m = np.where(usable[:, None], stations_m[:, :, 1], np.nan)
    release = find_release(frame_time_s, heights_m[:, 2 : _release_station(heights_m) + 1])
    if release is None:
        raise TrackError("the whip's tip never falls in this video, so the release cannot be found")
    stations_px = np.stack([f.stations_px for f in frames])
    tracks = StationTracks(
        t_s=frame_time_s - release.time_s,
        station_s_m=default_station_s_m(context.spec.length_m),
        stations_m=stations_m,
        valid=np.all(np.isfinite(stations_m), axis=2) & usable[:, None],
        frame=np.arange(len(frames)),
        stations_px=stations_px,
        quality=np.array([f.quality for f in frames], dtype=object),
        length_m=np.array([f.length_m for f in frames]),
    )
    blur = _blur(frames, stations_px[:, -1], release.frame, context.whip_width_px, fps, exposure_s)
    return Tracks(stations=tracks, release=release, anchor=anchor, fps=fps, pivot=context.pivot, blur=blur)


def _blur(
    frames: Sequence[FrameTrack],
    tip_px: np.ndarray,
    release_frame: int,
    whip_width_px: float,
    fps: float,
    exposure_s: float,
) -> BlurReport:
    """The tip's speed and smear over the video, and whether the blur exceeds the whip's width."""
    widths = np.array([f.tip_smear_px if f.quality == QUALITY_OK else np.nan for f in frames])[release_frame:]
    step = np.hypot(*np.diff(tip_px, axis=0).T) * fps  # speed between consecutive frames, px/s
    speed = float(np.nanpercentile(step, 95)) if np.isfinite(step).any() else float("nan")
    smear = float(np.nanpercentile(widths, 95)) if np.isfinite(widths).any() else float("nan")
    blur_px = None if exposure_s <= 0 or not np.isfinite(speed) else speed * exposure_s
    if blur_px is not None:
        exceeds = blur_px > whip_width_px
    else:
        # Above a quarter of its peak, a smear b wide of a whip w wide spans b + w / 2.
        exceeds = bool(np.isfinite(smear) and smear > 1.5 * whip_width_px)
    return BlurReport(
        exposure_s=exposure_s if exposure_s > 0 else None,
        whip_width_px=whip_width_px,
        tip_speed_px_s=speed,
        tip_blur_px=blur_px,
        tip_smear_px=smear,
        exceeds_width=bool(exceeds),
    )


def _release_station(heights_m: np.ndarray) -> int:
    """The outermost station seen in most early frames that show the whip (its tip may rest on a
    hidden support), from heights (F, S)."""
    early = np.isfinite(heights_m[: max(10, len(heights_m) // 5)])
    early = early[early.any(axis=1)]
    for station in range(heights_m.shape[1] - 1, 0, -1):
        if early.size and early[:, station].mean() >= 0.8:
            return station
    return heights_m.shape[1] - 1


def quality_counts(tracks: Tracks) -> dict[str, int]:
    """How many frames have each quality flag."""
    assert tracks.stations.quality is not None  # tracking always sets it
    names, counts = np.unique(tracks.stations.quality.astype(str), return_counts=True)
    return {str(name): int(count) for name, count in zip(names, counts, strict=True)}


def summary(tracks: Tracks, spec: WhipSpec) -> dict[str, float]:
    """One-screen numbers: frames, fps, release, share ok, median length."""
    stations = tracks.stations
    assert stations.quality is not None and stations.length_m is not None  # tracking always sets them
    return {
        "frames": stations.n_times,
        "fps": float(tracks.fps),
        "release_frame": int(tracks.release.frame),
        "release_time_s": float(tracks.release.time_s),
        "share_ok": float(np.mean(stations.quality == QUALITY_OK)),
        "median_length_ratio": float(np.nanmedian(stations.length_m) / spec.length_m),
    }
