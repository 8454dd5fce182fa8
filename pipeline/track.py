"""Tracking: segment -> skeleton -> stations for every frame, then the release instant.

The stage functions here are pure: the runner decodes the video, feeds the
frames in and writes the table. ``prepare`` needs a sample of frames spread
over the video (for the background); ``track_frame`` is called once per
frame; ``finish`` turns the per-frame results into the tidy tracks table.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.camera import Anchor, CameraModel, board_to_world, undistorted
from pipeline.config import TrackParams, WhipSpec
from pipeline.numerics import arc_length
from pipeline.pivot import PivotReport, TrackError, locate_pivot
from pipeline.records import PlanarFrame, StationTracks, bgr_pixels, default_station_s_m
from pipeline.segment import NoiseMap, background_model, noise_map, segment_frame, uncut_radius_px
from pipeline.skeleton import centreline
from pipeline.stations import (
    QUALITY_NOT_FOUND,
    QUALITY_OCCLUDED,
    QUALITY_OK,
    QUALITY_TRUNCATED,
    Release,
    find_release,
    frame_quality,
    place_stations,
)
from pipeline.track_kernels import plane_points

__all__ = ["PivotReport", "TrackError"]  # re-exported: the errors and report of tracking as a whole

USABLE_QUALITIES = (QUALITY_OK, QUALITY_OCCLUDED, QUALITY_TRUNCATED)
# A whole whip measured short has its tip station placed straight on along the last segment, beyond the
# visible end. Farther than this many whip widths beyond, that is a guess, not a measurement: where the
# smear of a fast tip is faint (its contrast spread over the blur), compression wipes its end out, the
# visible end falls short and the last segment's direction across the smear sends the tip several
# pixels off. On sharp footage the visible end is within a fifth of a width of s = L.
MAX_TIP_GAP_WIDTHS = 1.0
# A tip is the centre of its smear (the whip at mid-exposure). The ridge across a sharp whip, or a smear
# seen whole, is centred to a fraction of a pixel; a tip that may be farther than half a whip width from
# that centre (off the centre of the run seen across its end, or with so much of the smear unseen) is
# not told. Half a width, not MAX_TIP_GAP_WIDTHS' whole one: a tip's error across the whip counts in
# full, and on rendered 1/240 s CRF 28 clips a whole width let tips 4-5 px off stay valid (seed 7 b2:
# tip p95 3.17 px, 2.91 at half a width, 3 of 94 accurate tips more rejected).
TIP_OFF_CENTRE_WIDTHS = 0.5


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
    tip_ambiguous : bool
        The centreline's end strays from the whip's continuation
        (:func:`pipeline.skeleton.end_strays`): the tip station (s = L) is
        kept in the table but not valid, and the fit uses the other ten.
    tip_span_px, tip_offset_px : float
        The run across the whip's end above a quarter of its peak, pixels, and
        how far the centreline's end lies across from its centre, pixels
        (:func:`pipeline.skeleton.end_run`; NaN if not measured, or not asked
        for: ``tip_run`` of :func:`track_frame`).
    tip_short : bool
        The whole whip was seen but for its end, which stops over
        MAX_TIP_GAP_WIDTHS whip widths short of s = L (quality occluded).
    """

    stations_px: np.ndarray
    stations_m: np.ndarray
    length_m: float
    quality: str
    tip_smear_px: float = float("nan")
    tip_ambiguous: bool = False
    tip_span_px: float = float("nan")
    tip_offset_px: float = float("nan")
    tip_short: bool = False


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
    located = locate_pivot(camera, spec, frames, background, noise, params, anchor=anchor)
    return TrackContext(
        camera=camera,
        anchor=located.anchor,
        background=background,
        noise=noise,
        pivot_px=located.pivot_px,
        whip_width_px=located.whip_width_px,
        # The whip comes into view hidden_px from the pivot; two widths more for where that varies.
        seed_radius_px=located.report.hidden_px + 2.0 * located.whip_width_px,
        whip_bgr=located.whip_bgr,
        spec=spec,
        pivot=located.report,
    )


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
    *,
    tip_run: bool = True,
) -> FrameTrack:
    """The 11 stations of the whip in one frame (searching near ``previous`` first, if given).

    The stations sit at their arc lengths s_k = k L / 10 from the pivot along
    the centreline: straight from the pivot to where the whip comes into view
    (through a hub, a clamp, or the background's own share of the whip at the
    pivot), then along the visible centreline. In a frame where the whole
    whip is seen (quality ok), all of them are placed, the tip at s = L; in
    others only those up to the end of what is seen.

    The window near ``previous`` only saves time: its result is kept when it
    holds the whole whip (quality ok). Anything less is decided as the whole
    frame decides it: the window's thresholds scale with its own median
    contrast, which the whip's smear and halo fill more of than they do the
    frame's (on rendered CRF 28 footage a grey level more, thresholds 15-27 %
    higher), and can break a faint tip off a whip that the whole frame shows
    whole; the piece left touches no edge of the window to call for a wider
    search. So the window is searched again with the whole frame's gain and
    noise scale (:func:`pipeline.segment.frame_levels`), which gives the whole
    frame's result (the whole frame is searched where the whip reaches the
    window's edge) for a window's cost. (The frame's thresholds for every
    frame were tried: lower on most windows, they let compression noise
    lengthen smeared tips on CRF 28 footage.) A whip seen whole but for its
    end (stopping over MAX_TIP_GAP_WIDTHS short of s = L) is searched for
    again over the whole frame with its faint end followed down to the wall's
    own noise (:data:`pipeline.segment.TAIL_NOISE_FACTOR`), kept if whole
    then: asked of every frame, that level follows compression's ringing past
    sharp tips. That search too keeps to the window, with the whole frame's
    levels: the whole frame's result for a window's cost, as above.

    ``tip_run`` measures the run across the whip's end
    (:func:`pipeline.skeleton.end_run`), which only a known exposure uses
    (:func:`finish`); without it ``tip_span_px`` and ``tip_offset_px`` are NaN.
    """
    window = search_window(previous, context)
    found = _measure(frame, context, params, window, tip_run=tip_run)
    if window is not None and found.quality != QUALITY_OK:
        found = _measure(frame, context, params, window, frame_thresholds=True, tip_run=tip_run)
    if found.tip_short:  # the whip's faint end followed down to the wall's noise (kept if whole then)
        faint = _measure(
            frame, context, params, window, faint_end=True, frame_thresholds=True, tip_run=tip_run
        )
        found = faint if faint.quality == QUALITY_OK else found
    return found


def _measure(
    frame: np.ndarray | PlanarFrame,
    context: TrackContext,
    params: TrackParams,
    roi: tuple[int, int, int, int] | None,
    *,
    faint_end: bool = False,
    frame_thresholds: bool = False,
    tip_run: bool = True,
) -> FrameTrack:
    """The stations of one frame searched in ``roi`` (x0, y0, x1, y1) pixels, or the whole frame (None);
    ``faint_end`` as for :func:`pipeline.segment.segment_frame`; with ``frame_thresholds``, ``roi`` is
    thresholded as the whole frame is; ``tip_run`` as for :func:`track_frame`."""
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
        roi=roi,
        noise=context.noise,
        seed_radius_px=context.seed_radius_px,
        whip_bgr=context.whip_bgr,
        faint_end=faint_end,
        frame_thresholds=frame_thresholds,
    )
    if seg is None:
        return not_found
    line = centreline(seg, context.pivot_px, context.whip_width_px, params.skeleton, tip_run=tip_run)
    if line is None:
        return not_found
    visible_px = line.points_px
    if seg.touches_wide and not _leaves_uncut_disc(visible_px, context, params):
        # Nothing is cut for being wide near the pivot, so a whip confined there that touches a cut-away
        # occluder may be the occluder's own piece: only the pivot counts as seen.
        visible_px = visible_px[:0]
    points_px = np.vstack([context.pivot_px, visible_px])
    points_m = _to_world(context.camera, context.anchor, points_px)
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
    tip_short = quality == QUALITY_OK and _tip_unseen(length_m, spec)
    if tip_short:
        quality = QUALITY_OCCLUDED  # the tip's end is not seen: the stations reach only what is
    # A whole whip reaches s = L even when measured a little short; a part of one reaches what is seen
    # (a rounded tip's cap is the whip's end only when the whole whip is seen).
    reach_m = spec.length_m if quality == QUALITY_OK else length_m
    stations_m = place_stations(points_m, station_s_m, reach_m=reach_m)
    stations_px = np.full_like(stations_m, np.nan)
    seen = np.all(np.isfinite(stations_m), axis=1)
    if seen.any():
        stations_px[seen] = _pixels_at(points_px, s_m, station_s_m[seen])
    return FrameTrack(
        stations_px,
        stations_m,
        length_m,
        quality,
        line.tip_width_px,
        line.tip_strays,
        line.tip_span_px,
        line.tip_offset_px,
        tip_short,
    )


def _to_world(camera: CameraModel, anchor: Anchor, points_px: np.ndarray) -> np.ndarray:
    """World metres (M, 2) of finite image points (M, 2): :func:`pipeline.camera.pixel_to_world`'s
    numbers, the rays met with the plane in one compiled pass
    (:func:`pipeline.track_kernels.plane_points`) instead of two dozen numpy calls on a few hundred
    points (0.19 against 0.08 ms a frame, most of what is left the undistortion's own)."""
    plane = camera.require_plane()
    reach = float(plane.rotation[:, 2] @ plane.translation_m)  # as rays_to_board sums it
    board_m = plane_points(undistorted(camera, points_px), plane.rotation, plane.translation_m, reach)
    return board_to_world(anchor, board_m)


def _tip_unseen(length_m: float, spec: WhipSpec) -> bool:
    """Whether the visible end (``length_m`` from the pivot, metres) stops more than MAX_TIP_GAP_WIDTHS
    whip widths short of the whip's end (s = L, plus a rounded tip's cap)."""
    return spec.length_m + spec.tip_cap_m - length_m > MAX_TIP_GAP_WIDTHS * 2.0 * spec.radius_m


def _pixels_at(points_px: np.ndarray, s_m: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """Image points (M, 2) at arc lengths ``targets_m`` measured in the plane along ``points_px`` (P, 2),
    continued straight along the last segment beyond its end."""
    out = np.column_stack([np.interp(targets_m, s_m, points_px[:, axis]) for axis in range(2)])
    beyond = targets_m > s_m[-1]
    # The last segment of non-zero length (a tip found where the curve ends repeats its last point).
    before = np.flatnonzero(s_m < s_m[-1])
    if beyond.any() and before.size:
        last = int(before[-1])
        rate = (points_px[-1] - points_px[last]) / (s_m[-1] - s_m[last])
        out[beyond] = points_px[-1] + (targets_m[beyond] - s_m[-1])[:, None] * rate
    return out


def _leaves_uncut_disc(points_px: np.ndarray, context: TrackContext, params: TrackParams) -> bool:
    """Whether a centreline (P, 2) reaches a whip width beyond the disc where nothing wide is cut."""
    radius_px = uncut_radius_px(context.whip_width_px, params.segment) + context.whip_width_px
    return bool(np.any(np.hypot(*(points_px - context.pivot_px).T) > radius_px))


def track_chunk(
    frames: Iterable[np.ndarray | PlanarFrame],
    context: TrackContext,
    params: TrackParams,
    *,
    tip_run: bool = True,
) -> list[FrameTrack]:
    """Track consecutive frames (read lazily), each searched near the previous one's whip; ``tip_run``
    as for :func:`track_frame` (pass ``exposure_s > 0``: only a known exposure uses it)."""
    tracked, previous = [], None
    for frame in frames:
        previous = track_frame(frame, context, params, previous, tip_run=tip_run)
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

    ``exposure_s`` is the shutter time if known (0: unknown); the frames must then have been tracked
    with ``tip_run`` (:func:`track_frame`).

    Raises
    ------
    TrackError
        If no frame shows the whip, or the whip never falls.
    ValueError
        If ``exposure_s`` is given but no whole whip's end run was measured (tracked without ``tip_run``).
    """
    if not frames:
        raise TrackError("the video has no frames")
    whole = [f for f in frames if f.quality == QUALITY_OK]
    if exposure_s > 0 and whole and not any(np.isfinite(f.tip_span_px) for f in whole):
        # A whole whip's end is always measured when asked for: none means the frames were tracked without.
        raise ValueError("finish with an exposure needs frames tracked with tip_run=True")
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
    valid = np.all(np.isfinite(stations_m), axis=2) & usable[:, None]
    # Where the tip cannot be told, its station stays in the table for inspection but is not valid.
    valid[:, -1] &= ~np.array([f.tip_ambiguous for f in frames])
    valid[:, -1] &= ~_smear_unseen(frames, stations_px, context.whip_width_px, fps, exposure_s)
    tracks = StationTracks(
        t_s=frame_time_s - release.time_s,
        station_s_m=default_station_s_m(context.spec.length_m),
        stations_m=stations_m,
        valid=valid,
        frame=np.arange(len(frames)),
        stations_px=stations_px,
        quality=np.array([f.quality for f in frames], dtype=object),
        length_m=np.array([f.length_m for f in frames]),
    )
    blur = _blur(frames, stations_px[:, -1], release.frame, context.whip_width_px, fps, exposure_s)
    return Tracks(stations=tracks, release=release, anchor=anchor, fps=fps, pivot=context.pivot, blur=blur)


def _smear_unseen(
    frames: Sequence[FrameTrack], stations_px: np.ndarray, whip_width_px: float, fps: float, exposure_s: float
) -> np.ndarray:
    """Which frames' tip sits where in its smear the whip was at mid-exposure cannot be told, (F,) bool,
    from the stations (F, 11, 2) pixels (all False when the exposure is unknown, ``exposure_s`` 0).

    In one exposure the tip moves b = its speed across the whip x the exposure (motion along the whip
    only lengthens the smear's end), and its smear spans b + w / 2 across above a quarter of its peak (a
    whip w wide, :class:`BlurReport`). The run measured across the end (``FrameTrack.tip_span_px``)
    tells two ways the tip can be wrong:
    - less of the smear is seen than that (the wall nearly the whip's colour, or compression wiping the
      smear's faint edge out), and the whip's centre is anywhere within half of what is not of the
      centre of what is;
    - the centreline's end lies off the centre of the run seen (``FrameTrack.tip_offset_px``): it
      followed one side of the smear (a lopsided mask), not the whip at mid-exposure;
    either farther than TIP_OFF_CENTRE_WIDTHS whip widths.
    The speed is the tracked tip's, between the nearest frames where it was placed (a tip a few pixels
    off changes a smear of several widths little), across the chord from the station before it.
    """
    unseen = np.zeros(len(frames), bool)
    tip_px = stations_px[:, -1]
    placed = np.flatnonzero(np.all(np.isfinite(stations_px[:, -2:]), axis=(1, 2)))
    if exposure_s <= 0 or placed.size < 2:
        return unseen
    velocity_px = np.gradient(tip_px[placed], placed, axis=0)  # per frame, central where both sides exist
    chord_px = tip_px[placed] - stations_px[placed, -2]
    along = chord_px / np.maximum(np.hypot(*chord_px.T), 1e-12)[:, None]
    across_px = np.abs(velocity_px[:, 0] * along[:, 1] - velocity_px[:, 1] * along[:, 0])
    expected_px = across_px * fps * exposure_s + 0.5 * whip_width_px
    span_px = np.array([frame.tip_span_px for frame in frames])[placed]
    offset_px = np.array([frame.tip_offset_px for frame in frames])[placed]
    # NaN (nothing measured) compares false: such a tip is left as the centreline placed it.
    unseen[placed] = (0.5 * (expected_px - span_px) > TIP_OFF_CENTRE_WIDTHS * whip_width_px) | (
        np.abs(offset_px) > TIP_OFF_CENTRE_WIDTHS * whip_width_px
    )
    return unseen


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
    """One-screen numbers: frames, fps, release, share ok, share of those whose tip is valid, median
    length."""
    stations = tracks.stations
    assert stations.quality is not None and stations.length_m is not None  # tracking always sets them
    ok = stations.quality == QUALITY_OK
    return {
        "frames": stations.n_times,
        "fps": float(tracks.fps),
        "release_frame": int(tracks.release.frame),
        "release_time_s": float(tracks.release.time_s),
        "share_ok": float(np.mean(ok)),
        # A tip whose position cannot be told is not valid in a frame otherwise ok.
        "share_ok_tip_valid": float(np.mean(stations.valid[ok, -1])) if ok.any() else 0.0,
        "median_length_ratio": float(np.nanmedian(stations.length_m) / spec.length_m),
    }
