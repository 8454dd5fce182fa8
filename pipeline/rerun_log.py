"""The rerun recording: video, tracked stations, fitted models and the truth, playing together.

The only module that imports rerun (0.41). The video is logged once as an
``AssetVideo`` with a ``VideoFrameReference`` per frame; everything per frame
goes in with ``send_columns`` on two timelines: ``frame`` (sequence) and
``time`` (seconds from release; negative before it).

Colours and labels are not set by hand on each point: one static
``AnnotationContext`` at the root describes every class. A tracked frame's
stations carry its quality as their class id and their station index as
keypoint id, and each class joins keypoint k to k + 1, so the viewer draws
the centreline, colours it by quality and labels every station. The fitted
models (one class per order, coloured as in the report's figures), the
rendered truth and the segmentation mask are classes of the same context.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb

from pipeline.camera import Anchor, CameraModel, world_to_pixel
from pipeline.records import StationTracks
from pipeline.stations import QUALITIES

APPLICATION_ID = "whip_pipeline"
VIDEO = "video"
MASK_PX = "video/mask"
TRACKED_PX = "video/tracked"
TRUTH_PX = "video/truth"
MODEL_PX = "video/model"  # + /N{order}
WORLD = "world"
WORLD_OBSERVED = "world/observed"
WORLD_TRUTH = "world/truth"
WORLD_MODEL = "world/model"  # + /N{order}
ERRORS = "errors"  # + /N{order}/average, /N{order}/maximum, /N{order}/station/{k}
REPORT = "report"

# Class ids of the annotation context. 0 is the mask's background (drawn transparent).
BACKGROUND_CLASS = 0
QUALITY_CLASSES = {quality: 1 + index for index, quality in enumerate(QUALITIES)}
MASK_CLASS = 6
TRUTH_CLASS = 7
MODEL_CLASS_BASE = 100  # + order (orders are 1..199)

QUALITY_COLOURS = {
    "ok": (40, 200, 80),
    "occluded": (255, 150, 0),
    "truncated": (60, 140, 255),
    "not_found": (150, 150, 150),
    "bad_length": (230, 40, 40),
}
TRUTH_COLOUR = (255, 255, 255)
MASK_COLOUR = (255, 0, 255, 110)  # translucent magenta over the video
DEFAULT_MODEL_COLOUR = (230, 60, 200)
STATIONS = 11
TRACKED_RADIUS_PX = 3.0
MODEL_RADIUS_PX = 2.0
WORLD_RADIUS_M = 0.008
MASK_OPACITY = 0.6


def model_class(order: int) -> int:
    """The class id of an order's model."""
    return MODEL_CLASS_BASE + order


@dataclass(frozen=True)
class RecordingInputs:
    """What goes into a recording (all loaded by the runner).

    Attributes
    ----------
    video : Path
        An MP4 with H.264 (re-encoded by the job if needed).
    tracks : StationTracks
        The tracked stations of every frame (with frames, pixels and quality).
    camera : CameraModel
        The tracking camera.
    anchor : Anchor
        The world frame of the tracks.
    models : dict of int to StationTracks
        Fitted model stations per order, at tracked frames' times.
    errors : pandas.DataFrame
        errors.csv (order, t_s, station, error_percent).
    report_markdown : str
    truth : StationTracks or None
        The rendered truth of a synthetic video (frames and pixels), or None.
    order_colours : dict of int to (r, g, b)
        Each order's colour, as in the report's figures.
    preferred_order : int or None
        The order whose per-station errors the default layout shows.
    masks : iterable of (int, (H, W) bool) or None
        The segmentation mask of each frame, by frame index, read once.
    """

    video: Path
    tracks: StationTracks
    camera: CameraModel
    anchor: Anchor
    models: dict[int, StationTracks]
    errors: pd.DataFrame
    report_markdown: str
    truth: StationTracks | None = None
    order_colours: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    preferred_order: int | None = None
    masks: Iterable[tuple[int, np.ndarray]] | None = None


def _station_labels(count: int) -> list[tuple[int, str]]:
    return [(k, f"{k} pivot" if k == 0 else f"{k} tip" if k == count - 1 else str(k)) for k in range(count)]


def _chain_class(class_id: int, label: str, colour) -> rr.ClassDescription:
    """A class whose keypoints are the stations, joined k -> k + 1."""
    return rr.ClassDescription(
        info=rr.AnnotationInfo(id=class_id, label=label, color=colour),
        keypoint_annotations=[rr.AnnotationInfo(id=k, label=text) for k, text in _station_labels(STATIONS)],
        keypoint_connections=[(k, k + 1) for k in range(STATIONS - 1)],
    )


def annotation_context(order_colours: dict[int, tuple[int, int, int]]) -> rr.AnnotationContext:
    """Every class of the recording: mask background and whip, the quality flags, the truth, each order."""
    classes = [
        rr.ClassDescription(
            info=rr.AnnotationInfo(id=BACKGROUND_CLASS, label="background", color=(0, 0, 0, 0))
        ),
        rr.ClassDescription(
            info=rr.AnnotationInfo(id=MASK_CLASS, label="whip (segmented)", color=MASK_COLOUR)
        ),
        *[
            _chain_class(class_id, f"tracked: {quality.replace('_', ' ')}", QUALITY_COLOURS[quality])
            for quality, class_id in QUALITY_CLASSES.items()
        ],
        _chain_class(TRUTH_CLASS, "truth (rendered)", TRUTH_COLOUR),
        *[
            _chain_class(model_class(order), f"{order}R model", colour)
            for order, colour in sorted(order_colours.items())
        ],
    ]
    return rr.AnnotationContext(classes)


def blueprint(orders: Iterable[int], preferred_order: int | None) -> rrb.Blueprint:
    """The default layout: the video with its overlays beside the error plot.

    Under the error plot, tabs: the preferred order's error per station (open), the world view, the report.
    """
    orders = sorted(orders)
    summary = rrb.TimeSeriesView(
        origin=ERRORS,
        contents=["+ $origin/**", *[f"- $origin/N{order}/station/**" for order in orders]],
        name="error per order: average (thick), maximum (thin), % of L",
    )
    tabs: list[rrb.View] = []
    if preferred_order is not None:
        tabs.append(
            rrb.TimeSeriesView(
                origin=f"{ERRORS}/N{preferred_order}/station",
                name=f"{preferred_order}R error per station, % of L",
            )
        )
    tabs += [
        rrb.Spatial3DView(origin=WORLD, name="world (m, pivot at origin, y up)"),
        rrb.TextDocumentView(origin=REPORT, name="report"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin=VIDEO, name="video: tracked (by quality), models, truth"),
            rrb.Vertical(summary, rrb.Tabs(*tabs, active_tab=0), row_shares=[1, 1]),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded"),
    )


def write_recording(inputs: RecordingInputs, path: Path) -> None:
    """Write the ``.rrd`` at ``path`` (the caller makes it atomic)."""
    tracks = inputs.tracks
    if tracks.frame is None or tracks.stations_px is None or tracks.quality is None:
        raise ValueError("a recording needs tracked stations with frames, pixels and quality")
    recording = rr.RecordingStream(APPLICATION_ID, recording_id=f"whip-{Path(inputs.video).stem}")
    colours = {order: inputs.order_colours.get(order, DEFAULT_MODEL_COLOUR) for order in inputs.models}
    recording.save(str(path), default_blueprint=blueprint(inputs.models, inputs.preferred_order))
    recording.log("/", annotation_context(colours), static=True)
    recording.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    frame_index, time_s = tracks.frame, tracks.t_s
    _log_video(recording, inputs.video, frame_index, time_s)
    _log_chain(recording, TRACKED_PX, WORLD_OBSERVED, tracks, frame_index, time_s, _quality_classes(tracks))
    if inputs.truth is not None:
        _log_truth(recording, inputs.truth, tracks)
    for order, model in sorted(inputs.models.items()):
        _log_model(recording, inputs.camera, inputs.anchor, order, model, tracks)
    _log_errors(recording, inputs.errors, tracks, colours)
    if inputs.masks is not None:
        _log_masks(recording, inputs.masks, tracks)
    recording.log(
        REPORT, rr.TextDocument(inputs.report_markdown, media_type=rr.MediaType.MARKDOWN), static=True
    )
    recording.flush()
    recording.disconnect()


def _indexes(frame_index: np.ndarray, time_s: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn("frame", sequence=frame_index), rr.TimeColumn("time", duration=time_s)]


def _log_video(
    recording: rr.RecordingStream, video: Path, frame_index: np.ndarray, time_s: np.ndarray
) -> None:
    asset = rr.AssetVideo(path=str(video))
    recording.log(VIDEO, asset, static=True)
    timestamps_ns = asset.read_frame_timestamps_nanos()
    usable = frame_index < timestamps_ns.size
    recording.send_columns(
        VIDEO,
        indexes=_indexes(frame_index[usable], time_s[usable]),
        columns=rr.VideoFrameReference.columns_nanos(timestamps_ns[frame_index[usable]]),
    )


def _quality_classes(tracks: StationTracks) -> np.ndarray:
    assert tracks.quality is not None  # checked by write_recording
    return np.array([QUALITY_CLASSES.get(str(q), QUALITY_CLASSES["not_found"]) for q in tracks.quality])


def _log_chain(
    recording: rr.RecordingStream,
    image_entity: str,
    world_entity: str,
    stations: StationTracks,
    frame_index: np.ndarray,
    time_s: np.ndarray,
    class_per_time: np.ndarray,
    *,
    image_radius_px: float = TRACKED_RADIUS_PX,
) -> None:
    """A chain of stations per frame in the image and in the world: keypoints of one class per frame.

    Only stations with a position are logged (the truth has every one, hidden or not).
    """
    assert stations.stations_px is not None  # the callers' records carry pixels
    pixels, world = stations.stations_px, stations.stations_m
    seen = np.all(np.isfinite(pixels), axis=2)
    keypoints = np.broadcast_to(np.arange(stations.n_stations), seen.shape)[seen]
    classes = np.broadcast_to(class_per_time[:, None], seen.shape)[seen]
    recording.log(image_entity, rr.Points2D.from_fields(radii=image_radius_px), static=True)
    recording.send_columns(
        image_entity,
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points2D.columns(
            positions=pixels[seen], class_ids=classes, keypoint_ids=keypoints
        ).partition(seen.sum(axis=1)),
    )
    in_world = np.all(np.isfinite(world), axis=2) & seen
    recording.log(world_entity, rr.Points3D.from_fields(radii=WORLD_RADIUS_M), static=True)
    recording.send_columns(
        world_entity,
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points3D.columns(
            positions=np.c_[world[in_world], np.zeros(int(in_world.sum()))],
            class_ids=np.broadcast_to(class_per_time[:, None], seen.shape)[in_world],
            keypoint_ids=np.broadcast_to(np.arange(stations.n_stations), seen.shape)[in_world],
        ).partition(in_world.sum(axis=1)),
    )


def _log_truth(recording: rr.RecordingStream, truth: StationTracks, tracks: StationTracks) -> None:
    """The rendered truth at the tracked frames, on the tracks' clock (so it lines up with the video)."""
    assert tracks.frame is not None  # checked by write_recording
    if truth.frame is None or truth.stations_px is None:
        return
    rows = {int(frame): row for row, frame in enumerate(truth.frame)}
    pairs = [(row, rows[int(frame)]) for row, frame in enumerate(tracks.frame) if int(frame) in rows]
    if not pairs:
        return
    tracked_rows, truth_rows = (np.array(column) for column in zip(*pairs, strict=True))
    subset = StationTracks(
        t_s=tracks.t_s[tracked_rows],
        station_s_m=truth.station_s_m,
        stations_m=truth.stations_m[truth_rows],
        frame=tracks.frame[tracked_rows],
        stations_px=truth.stations_px[truth_rows],
    )
    assert subset.frame is not None
    _log_chain(
        recording,
        TRUTH_PX,
        WORLD_TRUTH,
        subset,
        subset.frame,
        subset.t_s,
        np.full(subset.n_times, TRUTH_CLASS),
        image_radius_px=1.5,
    )


def _frames_at(tracks: StationTracks, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tracked frames (indices, times) at ``t_s``: the model was simulated at those frames' times."""
    assert tracks.frame is not None  # checked by write_recording
    row = np.clip(np.searchsorted(tracks.t_s, t_s - 1e-9), 0, tracks.n_times - 1)
    return tracks.frame[row], tracks.t_s[row]


def _log_model(
    recording: rr.RecordingStream,
    camera: CameraModel,
    anchor: Anchor,
    order: int,
    model: StationTracks,
    tracks: StationTracks,
) -> None:
    """One order's model over the video (projected through the camera) and in the world view."""
    world = model.stations_m
    frame_index, time_s = _frames_at(tracks, model.t_s)
    pixels = world_to_pixel(camera, anchor, world.reshape(-1, 2)).reshape(world.shape)
    projected = StationTracks(
        t_s=model.t_s, station_s_m=model.station_s_m, stations_m=world, stations_px=pixels
    )
    _log_chain(
        recording,
        f"{MODEL_PX}/N{order}",
        f"{WORLD_MODEL}/N{order}",
        projected,
        frame_index,
        time_s,
        np.full(model.n_times, model_class(order)),
        image_radius_px=MODEL_RADIUS_PX,
    )


def _station_colour(station: int, count: int) -> tuple[int, int, int]:
    """Dark blue at the pivot to orange at the tip."""
    share = station / max(count - 1, 1)
    low, high = np.array([30, 60, 170]), np.array([250, 150, 20])
    return tuple(int(v) for v in np.round(low + share * (high - low)))  # type: ignore[return-value]


def _log_errors(
    recording: rr.RecordingStream,
    errors: pd.DataFrame,
    tracks: StationTracks,
    colours: dict[int, tuple[int, int, int]],
) -> None:
    """Per order: the average and maximum error over stations, and each station's error, over time."""
    if errors.empty:
        return
    for order in sorted(errors.order.unique()):
        table = errors[errors.order == order].pivot_table(
            index="t_s", columns="station", values="error_percent", dropna=False
        )
        t_s = table.index.to_numpy()
        indexes = _indexes(_frames_at(tracks, t_s)[0], t_s)
        values = table.to_numpy()
        with warnings.catch_warnings():  # a frame without any observed station has no average: NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            summaries = {"average": np.nanmean(values, axis=1), "maximum": np.nanmax(values, axis=1)}
        colour = colours.get(int(order), DEFAULT_MODEL_COLOUR)
        for name, series in summaries.items():
            entity = f"{ERRORS}/N{order}/{name}"
            width = 2.5 if name == "average" else 1.0
            recording.log(
                entity, rr.SeriesLines(colors=colour, widths=width, names=f"{order}R {name}"), static=True
            )
            recording.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=series))
        for station in table.columns:
            entity = f"{ERRORS}/N{order}/station/{station}"
            recording.log(
                entity,
                rr.SeriesLines(
                    colors=_station_colour(int(station), table.shape[1]), names=f"station {station}"
                ),
                static=True,
            )
            recording.send_columns(
                entity, indexes=indexes, columns=rr.Scalars.columns(scalars=table[station].to_numpy())
            )


def _log_masks(
    recording: rr.RecordingStream, masks: Iterable[tuple[int, np.ndarray]], tracks: StationTracks
) -> None:
    """Each frame's segmentation as a class image over the video (one frame in memory at a time)."""
    assert tracks.frame is not None  # checked by write_recording
    times = dict(zip(tracks.frame.tolist(), tracks.t_s.tolist(), strict=True))
    for frame, mask in masks:
        if frame not in times:
            continue
        recording.set_time("frame", sequence=frame)
        recording.set_time("time", duration=times[frame])
        image = np.where(mask, np.uint8(MASK_CLASS), np.uint8(BACKGROUND_CLASS))
        recording.log(MASK_PX, rr.SegmentationImage(image, opacity=MASK_OPACITY))
    recording.reset_time()
