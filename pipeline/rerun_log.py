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

from pipeline.camera import CameraModel, world_to_pixel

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
        An MP4 with H.264 (re-encoded by the runner if needed).
    tracks : pandas.DataFrame
        tracks.parquet.
    camera : CameraModel
        The tracking camera (pivot and x direction as in the tracks).
    models : dict of int to pandas.DataFrame
        Fitted model stations (t_s, station, x_m, y_m) per order.
    errors : pandas.DataFrame
        errors.csv (order, t_s, station, error_percent).
    report_markdown : str
    """

    video: Path
    tracks: pd.DataFrame
    camera: CameraModel
    models: dict[int, pd.DataFrame]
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
    frames = inputs.tracks.drop_duplicates("frame").sort_values("frame")
    frame_index = frames.frame.to_numpy()
    time_s = frames.t_s.to_numpy()
    _log_video(recording, inputs.video, frame_index, time_s)
    _log_tracks(recording, inputs.tracks, frame_index, time_s)
    for colour, (order, model) in zip(_cycle(MODEL_COLOURS), sorted(inputs.models.items()), strict=False):
        _log_model(recording, inputs.camera, order, model, frames, colour)
    _log_errors(recording, inputs.errors, frames)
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


def _log_tracks(recording: rr.RecordingStream, tracks: pd.DataFrame, frame_index, time_s) -> None:
    ordered = tracks.sort_values(["frame", "station"])
    seen = ordered[np.isfinite(ordered.x_px) & np.isfinite(ordered.y_px)]
    lengths = seen.groupby("frame").size().reindex(frame_index, fill_value=0).to_numpy()
    colours = np.array([QUALITY_COLOURS.get(q, (255, 255, 255)) for q in seen.quality], dtype=np.uint8)
    recording.send_columns(
        TRACKED_PX,
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points2D.columns(
            positions=seen[["x_px", "y_px"]].to_numpy(),
            colors=colours.reshape(-1, 3),
            labels=seen.station.astype(str).to_numpy(),
            radii=np.full(len(seen), 3.0, np.float32),
        ).partition(lengths),
    )
    strips = [seen[seen.frame == f][["x_px", "y_px"]].to_numpy() for f in frame_index]
    recording.send_columns(
        CENTRELINE_PX,
        indexes=_indexes(frame_index, time_s),
        columns=rr.LineStrips2D.columns(strips=strips).partition(np.ones(len(strips), int)),
    )
    world = ordered.assign(x_m=ordered.x_m.where(ordered.valid), y_m=ordered.y_m.where(ordered.valid))
    world = world[np.isfinite(world.x_m)]
    world_lengths = world.groupby("frame").size().reindex(frame_index, fill_value=0).to_numpy()
    recording.send_columns(
        WORLD_OBSERVED,
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points3D.columns(
            positions=np.c_[world.x_m, world.y_m, np.zeros(len(world))],
            radii=np.full(len(world), 0.008, np.float32),
        ).partition(world_lengths),
    )


def _log_model(
    recording, camera: CameraModel, order: int, model: pd.DataFrame, frames: pd.DataFrame, colour
) -> None:
    ordered = model.sort_values(["t_s", "station"])
    t_s = ordered.t_s.unique()
    world = ordered[["x_m", "y_m"]].to_numpy().reshape(t_s.size, -1, 2)
    # The model was simulated at the tracked frames' times: find those frames.
    row = np.clip(np.searchsorted(frames.t_s.to_numpy(), t_s - 1e-9), 0, len(frames) - 1)
    frame_index, time_s = frames.frame.to_numpy()[row], frames.t_s.to_numpy()[row]
    pixels = world_to_pixel(camera, world.reshape(-1, 2)).reshape(world.shape)
    count = world.shape[1]
    recording.send_columns(
        f"{MODEL_PX}/N{order}",
        indexes=_indexes(frame_index, time_s),
        columns=rr.LineStrips2D.columns(strips=list(pixels), colors=np.tile(colour, (t_s.size, 1))).partition(
            np.ones(t_s.size, int)
        ),
    )
    recording.send_columns(
        f"{MODEL_PX}/N{order}/stations",
        indexes=_indexes(frame_index, time_s),
        columns=rr.Points2D.columns(
            positions=pixels.reshape(-1, 2),
            colors=np.tile(colour, (pixels.shape[0] * count, 1)),
            radii=np.full(pixels.shape[0] * count, 2.0, np.float32),
        ).partition(np.full(t_s.size, count)),
    )
    recording.send_columns(
        f"{WORLD_MODEL}/N{order}",
        indexes=_indexes(frame_index, time_s),
        columns=rr.LineStrips3D.columns(
            strips=[np.c_[w, np.zeros(count)] for w in world], colors=np.tile(colour, (t_s.size, 1))
        ).partition(np.ones(t_s.size, int)),
    )


def _log_errors(recording, errors: pd.DataFrame, frames: pd.DataFrame) -> None:
    if errors.empty:
        return
    for order in sorted(errors.order.unique()):
        subset = errors[errors.order == order]
        per_time = subset.groupby("t_s").error_percent
        t_s = per_time.mean().index.to_numpy()
        row = np.clip(np.searchsorted(frames.t_s.to_numpy(), t_s - 1e-9), 0, len(frames) - 1)
        indexes = _indexes(frames.frame.to_numpy()[row], t_s)
        for name, values in (("average", per_time.mean()), ("maximum", per_time.max())):
            recording.send_columns(
                f"{ERRORS}/N{order}/{name}",
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=values.to_numpy()),
            )
