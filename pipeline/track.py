"""Tracking: segment -> skeleton -> stations for every frame, then the release instant.

The stage functions here are pure: the runner decodes the video, feeds the
frames in and writes the table. ``prepare`` needs a sample of frames spread
over the video (for the background); ``track_frame`` is called once per
frame; ``finish`` turns the per-frame results into the tidy tracks table.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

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
from pipeline.segment import background_model, segment_frame, uncut_radius_px
from pipeline.skeleton import centreline, pivot_path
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

USABLE_QUALITIES = (QUALITY_OK, QUALITY_OCCLUDED, QUALITY_TRUNCATED)


class TrackError(PipelineError):
    """The video cannot be tracked (no whip, no release, wrong camera)."""


@dataclass(frozen=True)
class TrackContext:
    """What every frame's tracking needs: background, pivot, scale.

    Attributes
    ----------
    camera : CameraModel
    anchor : Anchor
        The whip's world frame (pivot from the board or found here).
    background : (H, W, 3) uint8
    pivot_px : (2,) float64
    whip_width_px : float
        Apparent whip diameter at the pivot, pixels.
    spec : WhipSpec
    """

    camera: CameraModel
    anchor: Anchor
    background: np.ndarray
    pivot_px: np.ndarray
    whip_width_px: float
    spec: WhipSpec


@dataclass(frozen=True)
class FrameTrack:
    """One frame's stations.

    Attributes
    ----------
    stations_px, stations_m : (11, 2) float64
        Image (x, y) pixels and world metres; NaN where not seen.
    length_m : float
        Measured length of the seen centreline (NaN if not found).
    quality : str
        One of :data:`pipeline.stations.QUALITIES`.
    """

    stations_px: np.ndarray
    stations_m: np.ndarray
    length_m: float
    quality: str


def prepare(
    camera: CameraModel,
    spec: WhipSpec,
    sample_frames: Sequence[np.ndarray | PlanarFrame],
    params: TrackParams,
    *,
    anchor: Anchor | None = None,
) -> TrackContext:
    """Background, pivot and whip width from frames sampled through the video.

    The frames are arrays or PlanarFrames, read as the tracked frames will be
    (the background must be converted to BGR the same way as they are).
    Without an ``anchor`` (board.toml gave no pivot), the pivot is found from
    the frames.

    Raises
    ------
    TrackError
        If the frames' size differs from the camera's, or the pivot cannot be found.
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
    if anchor is None:
        centre = np.array([width / 2.0, height / 2.0])
        width_px = 2.0 * spec.radius_m / pixel_size_m(camera, centre)
        pivot_px = _find_pivot(frames, background, width_px, params)
        anchor = anchor_at(camera, pixel_to_board(camera, pivot_px[None])[0], "silhouette")
    pivot_px = pivot_pixel(camera, anchor)
    if not np.all(np.isfinite(pivot_px)):
        raise TrackError("the pivot does not project into the image; check the calibration")
    width_px = 2.0 * spec.radius_m / pixel_size_m(camera, pivot_px)
    return TrackContext(
        camera=camera,
        anchor=anchor,
        background=background,
        pivot_px=pivot_px,
        whip_width_px=width_px,
        spec=spec,
    )


def _find_pivot(
    frames: Sequence[np.ndarray], background: np.ndarray, width_px: float, params: TrackParams
) -> np.ndarray:
    """The whip's fixed end: the skeleton end that stays put across sampled frames, pixels."""
    ends = []
    for frame in frames:
        # With the pivot unknown, take the largest thin component and both of its path ends.
        height, width = frame.shape[:2]
        seg = segment_frame(
            frame,
            background,
            np.array([width / 2, height / 2]),
            width_px,
            replace(params.segment, pivot_radius_px=float(max(height, width))),
        )
        if seg is None:
            continue
        path = pivot_path(seg.mask, np.array([0.0, 0.0]))
        if path is None or len(path) < 10:
            continue
        far = pivot_path(seg.mask, path[-1])
        if far is not None:
            ends.extend([far[0] + seg.offset_px, far[-1] + seg.offset_px])
    if len(ends) < 4:
        raise TrackError(
            "no whip found to locate the pivot; give pivot_mm in board.toml or check the video shows the whip"
        )
    points = np.array(ends)
    tolerance = max(3.0, 1.5 * width_px)
    counts = (np.linalg.norm(points[:, None] - points[None], axis=-1) < tolerance).sum(axis=1)
    best = points[np.linalg.norm(points - points[np.argmax(counts)], axis=1) < tolerance]
    if counts.max() < max(3, len(frames) // 3):
        raise TrackError("the whip has no fixed end in this video; give pivot_mm in board.toml")
    return best.mean(axis=0)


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
    """The 11 stations of the whip in one frame (searching near ``previous`` first, if given)."""
    station_s_m = default_station_s_m(context.spec.length_m)
    missing = np.full((station_s_m.size, 2), np.nan)
    not_found = FrameTrack(missing, missing, float("nan"), QUALITY_NOT_FOUND)
    seg = segment_frame(
        frame,
        context.background,
        context.pivot_px,
        context.whip_width_px,
        params.segment,
        roi=search_window(previous, context),
    )
    if seg is None:
        return not_found
    line = centreline(seg, context.pivot_px, context.whip_width_px, params.skeleton)
    if line is None:
        return not_found
    points_px = line.points_px
    if seg.touches_wide and not _leaves_uncut_disc(points_px, context, params):
        # Nothing is cut for being wide near the pivot, so a whip confined there that touches a cut-away
        # occluder may be the occluder's own piece: only the pivot counts as seen.
        points_px = points_px[:1]
    points_m = pixel_to_world(context.camera, context.anchor, points_px)
    points_m[0] = 0.0  # the centreline starts at the pivot by construction
    finite = np.all(np.isfinite(points_m), axis=1)
    points_m, points_px = points_m[finite], points_px[finite]
    s_m = arc_length(points_m)
    length_m = float(s_m[-1])
    quality = frame_quality(
        length_m / context.spec.length_m,
        tip_at_border=line.tip_at_border,
        touches_wide=seg.touches_wide,
        params=params.stations,
    )
    stations_m = place_stations(points_m, station_s_m, context.spec.length_m, whole=quality == QUALITY_OK)
    stations_px = np.full_like(stations_m, np.nan)
    seen = np.all(np.isfinite(stations_m), axis=1)
    if seen.any():
        target = station_s_m * (length_m / context.spec.length_m) if quality == QUALITY_OK else station_s_m
        for axis in range(2):
            stations_px[seen, axis] = np.interp(target[seen], s_m, points_px[:, axis])
    return FrameTrack(stations_px, stations_m, length_m, quality)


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
    """

    stations: StationTracks
    release: Release
    anchor: Anchor
    fps: float


def finish(frames: Sequence[FrameTrack], context: TrackContext, fps: float) -> Tracks:
    """Release instant, world x towards the starting side, and the stations of every frame.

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
    # A frame whose length is off cannot say which station is wrong: keep it for inspection only, and
    # keep it out of the release (a tip support taken for the whip would fake a jump at release).
    usable = np.array([f.quality in USABLE_QUALITIES for f in frames])
    usable_m = np.where(usable[:, None, None], stations_m, np.nan)
    release = find_release(frame_time_s, usable_m[:, 2 : _release_station(usable_m) + 1, 1])
    if release is None:
        raise TrackError("the whip's tip never falls in this video, so the release cannot be found")
    tracks = StationTracks(
        t_s=frame_time_s - release.time_s,
        station_s_m=default_station_s_m(context.spec.length_m),
        stations_m=stations_m,
        valid=np.all(np.isfinite(stations_m), axis=2) & usable[:, None],
        frame=np.arange(len(frames)),
        stations_px=np.stack([f.stations_px for f in frames]),
        quality=np.array([f.quality for f in frames], dtype=object),
        length_m=np.array([f.length_m for f in frames]),
    )
    return Tracks(stations=tracks, release=release, anchor=anchor, fps=fps)


def _release_station(stations_m: np.ndarray) -> int:
    """The outermost station seen in most early frames (the tip may rest on a hidden support)."""
    early = np.isfinite(stations_m[: max(10, len(stations_m) // 5), :, 1])
    for station in range(stations_m.shape[1] - 1, 0, -1):
        if early[:, station].mean() >= 0.8:
            return station
    return stations_m.shape[1] - 1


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
