"""``whip report`` and ``whip view``: tables, figures, report and recording from a results folder."""

from __future__ import annotations

import os
import platform
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from pipeline import report, storage
from pipeline.camera import anchor_from_json
from pipeline.config import Config
from pipeline.gates import Check, Verdict, verdict
from pipeline.jobs.cache import StageCache
from pipeline.jobs.calibrate import load_camera
from pipeline.jobs.common import read_json
from pipeline.jobs.fit import FitJob, load_fits, read_tracks, run_fit
from pipeline.jobs.layout import ResultsDir, move_aside, truth_files
from pipeline.jobs.lock import results_lock
from pipeline.records import StationTracks
from pipeline.tables import station_tracks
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
    """

    results_dir: Path
    refit: bool = False
    recording: bool = False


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
    video_path = track_info.get("video", {}).get("path")
    fit_checks = read_json(results.fits_index, "re-run whip fit").get("checks", []) if fits else []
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
    )


def run_report(job: ReportJob, config: Config) -> ReportOutcome:
    """Rebuild errors.csv, sweep.csv, figures/, report.md and report.html from the saved results."""
    results = ResultsDir(job.results_dir)
    with results_lock(results):
        return _report(job, config, results)


def _report(job: ReportJob, config: Config, results: ResultsDir) -> ReportOutcome:
    if job.refit:
        run_fit(FitJob(results.root), config)
    StageCache(results).invalidate_from("report")
    inputs = report_inputs(results, config)
    built = report.build_report(inputs)
    figures = []
    for name, data in built.figures.items():
        storage.write_bytes(results.figure(name), data)
        figures.append(results.figure(name))
    for path in sorted(results.figures_dir.glob("*")):
        if path.name not in built.figures:
            move_aside(results, path)  # a figure of an order or a truth this run does not have
    storage.write_json(results.verdict, inputs.verdict.to_json())
    storage.write_table(results.errors, built.errors)
    storage.write_table(results.sweep, built.sweep)
    storage.write_bytes(results.report_markdown, built.markdown.encode())
    storage.write_bytes(results.report_html, built.html.encode())
    recording_path = None
    if job.recording:
        recording_path = run_recording(results, inputs=inputs, errors=built.errors, markdown=built.markdown)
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
    results: ResultsDir, *, inputs: report.ReportInputs, errors: pd.DataFrame, markdown: str
) -> Path:
    """Write recording.rrd: video, tracked stations, fitted models, errors and the report."""
    from pipeline.rerun_log import RecordingInputs, write_recording

    video_info = inputs.track_info.get("video", {})
    video = Path(str(video_info.get("path", "")))
    if not video.is_file():
        raise storage.StorageError(
            f"{video}: the tracked video is not there any more; the recording needs it"
        )
    declared = video_info.get("frame_count") or 0
    complete = inputs.track_info.get("decoded_frames", declared) >= declared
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
            ),
            temporary,
        )
    return results.recording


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
