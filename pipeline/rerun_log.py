"""The rerun recording: video, tracked stations and fitted models, playing together.

The only module that imports rerun (0.41). The video is logged once as an
``AssetVideo`` with a ``VideoFrameReference`` per frame; everything per frame
goes in with ``send_columns`` on two timelines: ``frame`` (sequence) and
``time`` (seconds from release; negative before it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb

from pipeline.camera import Anchor, CameraModel, world_to_pixel
from pipeline.records import StationTracks

APPLICATION_ID = "whip_pipeline"
VIDEO = "video"
TRACKED_PX = "video/tracked"
CENTRELINE_PX = "video/tracked/centreline"
MODEL_PX = "video/model"  # + /N{order} (links between stations), /N{order}/stations
WORLD_OBSERVED = "world/observed"
WORLD_MODEL = "world/model"  # + /N{order}
ERRORS = "errors"  # + /N{order}/average, /N{order}/maximum
REPORT = "report"

# One colour per quality flag (ok green, occluded orange, truncated blue, not found grey, bad length red).
QUALITY_COLOURS = {
    "ok": (40, 200, 80),
    "occluded": (255, 150, 0),
    "truncated": (60, 140, 255),
    "not_found": (150, 150, 150),
    "bad_length": (230, 40, 40),
}
MODEL_COLOURS = [(230, 60, 200), (0, 200, 220), (250, 220, 40), (140, 90, 255), (255, 110, 80)]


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
    """

    video: Path
    tracks: StationTracks
    camera: CameraModel
    anchor: Anchor
    models: dict[int, StationTracks]
    errors: pd.DataFrame
    report_markdown: str


def blueprint() -> rrb.Blueprint:
    """Video + overlay, the world view, the error plots and the report."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin=VIDEO, name="video + tracking + models"),
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="world (m, pivot at origin)"),
                rrb.TimeSeriesView(origin=ERRORS, name="relative error (% of L)"),
            ),
            rrb.TextDocumentView(origin=REPORT, name="report"),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def write_recording(inputs: RecordingInputs, path: Path) -> None:
    """Write the ``.rrd`` at ``path`` (the caller makes it atomic)."""
    recording = rr.RecordingStream(APPLICATION_ID, recording_id=f"whip-{Path(inputs.video).stem}")
    recording.save(str(path), default_blueprint=blueprint())
    tracks = inputs.tracks
    if tracks.frame is None or tracks.stations_px is None or tracks.quality is None:
        raise ValueError("a recording needs tracked stations with frames, pixels and quality")
    frame_index, time_s = tracks.frame, tracks.t_s
    _log_video(recording, inputs.video, frame_index, time_s)
    _log_tracks(recording, tracks, frame_index, time_s)
    for colour, (order, model) in zip(_cycle(MODEL_COLOURS), sorted(inputs.models.items()), strict=False):
        _log_model(recording, inputs.camera, inputs.anchor, order, model, tracks, colour)
    _log_errors(recording, inputs.errors, tracks)
    recording.log(
        REPORT, rr.TextDocument(inputs.report_markdown, media_type=rr.MediaType.MARKDOWN), static=True
    )
    recording.flush()
    recording.disconnect()


def _cycle(colours):
    while True:
        yield from colours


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


def _log_tracks(recording: rr.RecordingStream, tracks: StationTracks, frame_index, time_s) -> None:
    assert tracks.stations_px is not None and tracks.quality is not None  # checked by write_recording
    seen = np.all(np.isfinite(tracks.stations_px), axis=2)
    lengths = seen.sum(axis=1)
    station = np.broadcast_to(np.arange(tracks.n_stations), seen.shape)[seen]
    quality = np.broadcast_to(tracks.quality[:, None], seen.shape)[seen]
    colours = np.array([QUALITY_COLOURS.get(q, (255, 255, 255)) for q in quality], dtype=np.uint8)
    recording.send_columns(
        TRACKED_PX,
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points2D.columns(
            positions=tracks.stations_px[seen],
            colors=colours.reshape(-1, 3),
            labels=station.astype(str),
            radii=np.full(int(seen.sum()), 3.0, np.float32),
        ).partition(lengths),
    )
    strips = [pixels[row] for pixels, row in zip(tracks.stations_px, seen, strict=True)]
    recording.send_columns(
        CENTRELINE_PX,
        indexes=_indexes(frame_index, time_s),
        columns=rr.LineStrips2D.columns(strips=strips).partition(np.ones(len(strips), int)),
    )
    world = tracks.observed_m
    valid = np.all(np.isfinite(world), axis=2)
    recording.send_columns(
        WORLD_OBSERVED,
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points3D.columns(
            positions=np.c_[world[valid], np.zeros(int(valid.sum()))],
            radii=np.full(int(valid.sum()), 0.008, np.float32),
        ).partition(valid.sum(axis=1)),
    )


def _frames_at(tracks: StationTracks, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tracked frames (indices, times) at ``t_s``: the model was simulated at those frames' times."""
    assert tracks.frame is not None  # checked by write_recording
    row = np.clip(np.searchsorted(tracks.t_s, t_s - 1e-9), 0, tracks.n_times - 1)
    return tracks.frame[row], tracks.t_s[row]


def _log_model(
    recording, camera: CameraModel, anchor: Anchor, order: int, model: StationTracks, tracks, colour
) -> None:
    world = model.stations_m
    frame_index, time_s = _frames_at(tracks, model.t_s)
    pixels = world_to_pixel(camera, anchor, world.reshape(-1, 2)).reshape(world.shape)
    n_t, count = world.shape[:2]
    recording.send_columns(
        f"{MODEL_PX}/N{order}",
        indexes=_indexes(frame_index, time_s),
        columns=rr.LineStrips2D.columns(strips=list(pixels), colors=np.tile(colour, (n_t, 1))).partition(
            np.ones(n_t, int)
        ),
    )
    recording.send_columns(
        f"{MODEL_PX}/N{order}/stations",
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points2D.columns(
            positions=pixels.reshape(-1, 2),
            colors=np.tile(colour, (n_t * count, 1)),
            radii=np.full(n_t * count, 2.0, np.float32),
        ).partition(np.full(n_t, count)),
    )
    recording.send_columns(
        f"{WORLD_MODEL}/N{order}",
        indexes=_indexes(frame_index, time_s),
        columns=rr.LineStrips3D.columns(
            strips=[np.c_[w, np.zeros(count)] for w in world], colors=np.tile(colour, (n_t, 1))
        ).partition(np.ones(n_t, int)),
    )


def _log_errors(recording, errors: pd.DataFrame, tracks: StationTracks) -> None:
    if errors.empty:
        return
    for order in sorted(errors.order.unique()):
        subset = errors[errors.order == order]
        per_time = subset.groupby("t_s").error_percent
        t_s = per_time.mean().index.to_numpy()
        indexes = _indexes(_frames_at(tracks, t_s)[0], t_s)
        for name, values in (("average", per_time.mean()), ("maximum", per_time.max())):
            recording.send_columns(
                f"{ERRORS}/N{order}/{name}",
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=values.to_numpy()),
            )
