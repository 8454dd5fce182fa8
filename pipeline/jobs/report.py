"""``whip report`` and ``whip view``: tables, figures, report and recording from a results folder."""

from __future__ import annotations

import os
import platform
import shlex
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import __version__, report, storage
from pipeline.camera import Anchor, CameraModel
from pipeline.camera_json import anchor_from_json
from pipeline.config import Config, config_to_mapping
from pipeline.gates import Check, Verdict, verdict
from pipeline.jobs.cache import StageCache
from pipeline.jobs.calibrate import load_camera
from pipeline.jobs.common import Progress, git_revision, read_json
from pipeline.jobs.fit import FitJob, load_damping_study, load_fits, read_tracks, run_fit
from pipeline.jobs.frames import TRACKING_PIXELS, sample_frames
from pipeline.jobs.layout import ResultsDir, move_aside, truth_files
from pipeline.jobs.lock import results_lock
from pipeline.records import StationTracks
from pipeline.segment import segment_frame
from pipeline.tables import station_tracks
from pipeline.track import FrameTrack, prepare, search_window
from pipeline.video import FrameReader, probe_video, write_video


@dataclass(frozen=True)
class ReportJob:
    """What ``whip report`` was asked to do.

    Attributes
    ----------
    results_dir : Path
    refit : bool
        Re-run the fits first.
    recording : bool
        Also rebuild recording.rrd (needs the video).
    figures : bool
        Draw the figures (False: the report's text, tables and verdict without them, much faster).
    """

    results_dir: Path
    refit: bool = False
    recording: bool = False
    figures: bool = True


@dataclass(frozen=True)
class ReportOutcome:
    """What ``whip report`` wrote."""

    markdown: Path
    html: Path
    figures: tuple[Path, ...]
    errors: Path
    recording: Path | None
    verdict: Verdict


def truth_beside(video_path: str | None, length_m: float) -> StationTracks | None:
    """The synthetic truth next to the video, if there is one."""
    if not video_path:
        return None
    table, _ = truth_files(Path(video_path))
    if not table.is_file():
        return None
    return station_tracks(storage.read_table(table), length_m=length_m, source=str(table))


def report_inputs(results: ResultsDir, config: Config) -> report.ReportInputs:
    """Everything the report needs, read from the results folder (no video decoding)."""
    length_m = config.whip.length_m
    tracks = read_tracks(results, length_m)
    track_info = read_json(results.track_info, "re-run whip track")
    camera = load_camera(results.camera)
    anchor = anchor_from_json(read_json(results.anchor, "re-run whip track"))
    fits, models = load_fits(results, length_m)
    video = track_info.get("video", {})
    video_path = video.get("path")
    index = read_json(results.fits_index, "re-run whip fit") if fits else {}
    fit_checks = index.get("checks", [])
    judged = verdict(
        [Check.from_json(c) for c in track_info.get("checks", [])],
        [Check.from_json(c) for c in fit_checks],
        report.best_order(fits),
    )
    return report.ReportInputs(
        name=Path(video_path).stem if video_path else results.root.name,
        tracks=tracks,
        track_info=track_info,
        camera=camera,
        anchor=anchor,
        fits=fits,
        models=models,
        truth=truth_beside(video_path, length_m),
        length_m=length_m,
        verdict=judged,
        provenance=provenance(results, config, video, [fit.order for fit in fits]),
        damping_study=load_damping_study(results),
        drive=index.get("drive", {}),
    )


def provenance(results: ResultsDir, config: Config, video: dict, orders: list[int]) -> report.Provenance:
    """The configuration, version, git revision and the hashes of the files the report is made from.

    The manifest records the same, but it is written after the report; the
    video's hash is the one tracking recorded in track.json.
    """
    hashes = {str(video.get("path", "video")): str(video.get("sha256", "?"))}
    files = [results.camera, results.anchor, results.tracks, *[results.fit(order) for order in orders]]
    for path in files:
        if path.is_file():
            hashes[path.relative_to(results.root).as_posix()] = storage.file_sha256(path)
    return report.Provenance(
        version=__version__,
        git_revision=git_revision(),
        config=config_to_mapping(config),
        inputs_sha256=hashes,
    )


def run_report(job: ReportJob, config: Config, *, progress: Progress | None = None) -> ReportOutcome:
    """Rebuild errors.csv, sweep.csv, figures/, report.md and report.html from the saved results.

    ``progress(done, total)`` counts the report's steps: the results read, the
    figures and text built, the files written, and the recording (when asked).
    """
    results = ResultsDir(job.results_dir)
    with results_lock(results):
        return _report(job, config, results, progress or (lambda done, total: None))


def _report(job: ReportJob, config: Config, results: ResultsDir, progress: Progress) -> ReportOutcome:
    steps = 4 if job.recording else 3
    if job.refit:
        run_fit(FitJob(results.root), config)
    StageCache(results).invalidate_from("report")
    progress(0, steps)
    inputs = report_inputs(results, config)
    progress(1, steps)
    built = report.build_report(inputs, figures=job.figures)
    progress(2, steps)
    figures = []
    for name, figure in built.figures.items():
        storage.write_bytes(results.figure(name), figure.png)
        figures.append(results.figure(name))
    for path in sorted(results.figures_dir.glob("*")):
        if path.name not in built.figures:
            move_aside(results, path)  # a figure of an order or a truth this run does not have
    storage.write_json(results.verdict, inputs.verdict.to_json())
    storage.write_table(results.errors, built.errors)
    storage.write_table(results.sweep, built.sweep)
    storage.write_bytes(results.report_markdown, built.markdown.encode())
    storage.write_bytes(results.report_html, built.html.encode())
    progress(3, steps)
    recording_path = None
    if job.recording:
        recording_path = run_recording(
            results, config, inputs=inputs, errors=built.errors, markdown=built.markdown
        )
        progress(4, steps)
    return ReportOutcome(
        markdown=results.report_markdown,
        html=results.report_html,
        figures=tuple(figures),
        errors=results.errors,
        recording=recording_path,
        verdict=inputs.verdict,
    )


def report_outputs(results: ResultsDir, recording: bool) -> list[Path]:
    """The files :func:`run_report` writes (those the cache checks)."""
    outputs = [results.report_markdown, results.report_html, results.errors, results.verdict]
    return [*outputs, results.recording] if recording else outputs


def playable_video(video: Path, results: ResultsDir, *, complete: bool) -> Path:
    """The video itself if rerun can play it, else an H.264 copy of the frames that decode.

    rerun plays H.264 in MP4 and reads the whole file's index: a cut-short
    file (``complete`` False) or another codec or container is re-encoded
    into the results folder.
    """
    info = probe_video(video)
    if complete and info.codec == "h264" and video.suffix.lower() == ".mp4":
        return video
    with storage.atomic_path(results.playable_video) as temporary:
        write_video(temporary, FrameReader(video), info.fps)
    return results.playable_video


def run_recording(
    results: ResultsDir, config: Config, *, inputs: report.ReportInputs, errors: pd.DataFrame, markdown: str
) -> Path:
    """Write recording.rrd: video, tracked stations, fitted models, truth, errors and the report.

    With ``[recording] mask``, the tracker's segmentation of every frame is
    recomputed from the video (tracking does not store it) and overlaid.
    """
    from pipeline.rerun_log import RecordingInputs, write_recording

    video_info = inputs.track_info.get("video", {})
    video = Path(str(video_info.get("path", "")))
    if not video.is_file():
        raise storage.StorageError(
            f"{video}: the tracked video is not there any more; the recording needs it"
        )
    declared = video_info.get("frame_count") or 0
    complete = inputs.track_info.get("decoded_frames", declared) >= declared
    colours = report.order_colours(inputs.models or [1])
    masks = (
        tracker_masks(
            video, inputs.camera, inputs.anchor, inputs.tracks, config, frame_count=declared or None
        )
        if config.recording.mask
        else None
    )
    with storage.atomic_path(results.recording) as temporary:
        write_recording(
            RecordingInputs(
                video=playable_video(video, results, complete=complete),
                tracks=inputs.tracks,
                camera=inputs.camera,
                anchor=inputs.anchor,
                models=inputs.models,
                errors=errors,
                report_markdown=markdown,
                truth=inputs.truth,
                order_colours={order: report.rgb(colour) for order, colour in colours.items()},
                preferred_order=inputs.verdict.preferred_order,
                masks=masks,
            ),
            temporary,
        )
    return results.recording


def tracker_masks(
    video: Path,
    camera: CameraModel,
    anchor: Anchor,
    tracks: StationTracks,
    config: Config,
    *,
    frame_count: int | None,
) -> Iterator[tuple[int, np.ndarray]]:
    """The tracker's segmentation of each tracked frame, recomputed: (frame index, (H, W) bool mask).

    The background is sampled and each frame searched as tracking does (near
    the previous frame's tracked stations), so the mask is the one the
    stations were placed on, up to the background's sampling (tracking with
    several workers samples it in halves). Frames are decoded one at a time.
    """
    params = config.track
    samples = sample_frames(video, params.segment.background_frames, frame_count)
    context = prepare(camera, config.whip, samples, params, anchor=anchor)
    del samples
    height, width = context.background.shape[:2]
    assert tracks.frame is not None and tracks.stations_px is not None and tracks.quality is not None
    rows = {int(frame): row for row, frame in enumerate(tracks.frame)}
    previous: FrameTrack | None = None
    for index, frame in enumerate(FrameReader(video, pixel_format=TRACKING_PIXELS)):
        row = rows.get(index)
        if row is None:
            break  # past the tracked frames (a file that decodes further now than when tracked)
        found = segment_frame(
            frame,
            context.background,
            context.pivot_px,
            context.whip_width_px,
            params.segment,
            roi=search_window(previous, context),
        )
        mask = np.zeros((height, width), bool)
        if found is not None:
            x0, y0 = (int(v) for v in found.offset_px)
            mask[y0 : y0 + found.mask.shape[0], x0 : x0 + found.mask.shape[1]] = found.mask
        previous = FrameTrack(
            stations_px=tracks.stations_px[row],
            stations_m=tracks.stations_m[row],
            length_m=float("nan"),
            quality=str(tracks.quality[row]),
        )
        yield index, mask


def view_command(path: Path) -> tuple[list[str] | None, str]:
    """How to open a recording: a command to run, or (None, instructions) when there is no display."""
    path = Path(path)
    path = path if path.suffix == ".rrd" else ResultsDir(path).recording
    if not path.is_file():
        raise storage.StorageError(
            f"{path}: no recording; make one with whip process or whip report --recording"
        )
    has_display = (
        bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or platform.system() != "Linux"
    )
    quoted = shlex.quote(str(path))
    if not has_display:
        return None, (
            f"no display here. To view {path}: run  rerun --web-viewer {quoted}  and open the URL it prints, "
            f"or copy the file to a machine with a display and run  rerun {shlex.quote(path.name)}"
        )
    return [sys.executable, "-m", "rerun", str(path)], f"opening {path} in the rerun viewer"
