"""``whip track``: a video -> the stations of every frame (tracks.parquet), the anchor and track.json."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline import __version__, storage
from pipeline.camera import CameraError, CameraModel, board_anchor
from pipeline.camera_json import anchor_to_json, camera_to_json
from pipeline.config import Config
from pipeline.gates import Check, FootageError, footage_checks, tracking_checks
from pipeline.jobs.cache import StageCache
from pipeline.jobs.calibrate import CalibrateJob, load_camera, run_calibrate
from pipeline.jobs.common import Progress, log
from pipeline.jobs.frames import splits, track_video, tracking_pool
from pipeline.jobs.layout import CalibrationFolder, ResultsDir
from pipeline.jobs.lock import results_lock
from pipeline.tables import station_table
from pipeline.track import Tracks, finish, quality_counts, summary
from pipeline.video import VideoInfo, probe_video

# Packets whose timestamps give the frame rate to compare with the container's (demuxed, not decoded).
TIMESTAMP_PACKETS = 600


@dataclass(frozen=True)
class TrackJob:
    """What ``whip track`` was asked to do.

    Attributes
    ----------
    video : Path
    calibration : Path
        A calibration folder (with camera.json, or board.toml + views/) or a camera.json.
    results_dir : Path or None
        Where to write (default ``results/<video stem>``).
    camera : CameraModel or None
        An already calibrated camera, which takes precedence over ``calibration``.
    """

    video: Path
    calibration: Path
    results_dir: Path | None = None
    camera: CameraModel | None = None


@dataclass(frozen=True)
class TrackOutcome:
    """What ``whip track`` wrote and found."""

    tracks_path: Path
    summary: dict
    tracks: Tracks
    warnings: tuple[str, ...]
    checks: tuple[Check, ...]

    @property
    def failed(self) -> tuple[Check, ...]:
        """The tracking gates that failed (the footage checks only warn)."""
        return tuple(c for c in self.checks if not c.passed and c.stage == "track")


def resolve_camera(calibration: Path, results: ResultsDir, config: Config) -> tuple[CameraModel, str]:
    """The camera from camera.json, or by calibrating a folder that has none.

    Returns the model and where it came from (a path, for the manifest).
    """
    calibration = Path(calibration)
    folder = CalibrationFolder(calibration)
    if calibration.is_file():
        return load_camera(calibration), str(calibration)
    if calibration.is_dir() and folder.camera.is_file():
        return load_camera(folder.camera), str(folder.camera)
    if calibration.is_dir():
        outcome = run_calibrate(CalibrateJob(calibration, out=results.calibration), config)
        return outcome.camera, str(calibration)
    raise CameraError(
        f"{calibration}: no such calibration; give a calibration folder (board.toml, views/, plane.png) "
        "or a camera.json"
    )


def check_footage(video: Path, config: Config) -> tuple[VideoInfo, float, list[Check]]:
    """The video's header, the frame rate to use and the footage checks; refuses footage too slow to track.

    Raises
    ------
    FootageError
        When the frame rate is below what the whip's motion needs (the message says what rate is).
    """
    info = probe_video(video, timestamp_packets=TIMESTAMP_PACKETS)
    fps = config.video.fps or info.fps
    footage = footage_checks(info, config.whip, config.gates, fps=fps)
    refused = [c for c in footage if c.name == "frame_rate" and not c.passed]
    if refused:
        raise FootageError(f"{video}: {refused[0].message}")
    return info, fps, footage


def run_track(
    job: TrackJob,
    config: Config,
    *,
    progress: Progress | None = None,
    executor_for: Callable[[int], Executor] | None = None,
) -> TrackOutcome:
    """Track the whip in the video; write tracks.parquet/.csv, camera.json, anchor.json and track.json.

    ``executor_for(workers)`` gives the executor that tracks ranges of a video
    long enough to split (default :func:`pipeline.jobs.frames.tracking_pool`).
    """
    video = Path(job.video)
    info, fps, footage = check_footage(video, config)
    results = ResultsDir(job.results_dir) if job.results_dir is not None else ResultsDir.for_video(video)
    with results_lock(results):
        return _track(job, config, results, info, fps, footage, progress, executor_for)


def _track(
    job: TrackJob,
    config: Config,
    results: ResultsDir,
    info: VideoInfo,
    fps: float,
    footage: list[Check],
    progress: Progress | None,
    executor_for: Callable[[int], Executor] | None = None,
) -> TrackOutcome:
    started = time.perf_counter()
    video = Path(job.video)
    StageCache(results).invalidate_from("track")
    if job.camera is None:
        camera, camera_source = resolve_camera(job.calibration, results, config)
    else:
        camera, camera_source = job.camera, str(job.calibration)
    camera.require_plane()
    execution = config.execution
    split = splits(execution, info.frame_count)
    log.debug("tracking %s: %s", video, f"{execution.workers} workers" if split else "one process")
    arguments = (video, camera, board_anchor(camera), config.whip, config.track, execution)
    # The run across the tip's end is used only with a known exposure (finish's _smear_unseen).
    tip_run = config.video.exposure_s > 0
    if split:
        with (executor_for or tracking_pool)(execution.workers) as pool:
            tracked = track_video(
                *arguments, total=info.frame_count, executor=pool, progress=progress, tip_run=tip_run
            )
    else:
        tracked = track_video(*arguments, total=info.frame_count, progress=progress, tip_run=tip_run)
    warnings = [f"{video}: {c.message}" for c in footage if not c.passed]
    declared = info.frame_count
    if tracked.stopped_by is not None or (declared and tracked.decoded < declared):
        why = tracked.stopped_by or f"the file declares {declared}; it may be truncated"
        warnings.append(
            f"{video}: decoding stopped after {tracked.decoded} frames ({why}); "
            f"tracked the {tracked.decoded} frames that decode"
        )
    exposure_s = config.video.exposure_s
    if exposure_s > 1.0 / fps:
        warnings.append(
            f"[video] exposure_s = {exposure_s:g} s is longer than one frame at {fps:g} fps; "
            "check it (phone slow motion exposes at most 1/fps)"
        )
    tracks = finish(tracked.frames, tracked.context, fps, exposure_s=exposure_s)
    for note in (tracks.pivot.warning, tracks.blur.note()):
        if note is not None:
            warnings.append(note)
    numbers = summary(tracks, config.whip)
    gates = tracking_checks(
        tracks.stations, config.whip, config.gates, release_time_s=tracks.release.time_s, fps=fps
    )
    table = station_table(tracks.stations)
    storage.write_table(results.tracks, table)
    storage.write_table(results.tracks_csv, table)
    storage.write_json(results.camera, camera_to_json(camera))
    storage.write_json(results.anchor, anchor_to_json(tracks.anchor, camera))
    document = {
        "video": {"path": str(video), "sha256": storage.file_sha256(video), **asdict(info)},
        "camera_source": camera_source,
        "summary": numbers,
        "release": asdict(tracks.release),
        "pivot": tracks.pivot.to_json(),
        "blur": tracks.blur.to_json(),
        "quality_counts": quality_counts(tracks),
        "decoded_frames": tracked.decoded,
        "fps_used": fps,
        "warnings": warnings,
        "checks": [c.to_json() for c in (*footage, *gates)],
        "params": asdict(config.track),
        "execution": asdict(execution),
        "wall_s": time.perf_counter() - started,
        "version": __version__,
    }
    storage.write_json(results.track_info, document)
    return TrackOutcome(results.tracks, numbers, tracks, tuple(warnings), (*footage, *gates))


def track_outputs(results: ResultsDir) -> list[Path]:
    """The files :func:`run_track` writes."""
    return [results.tracks, results.tracks_csv, results.camera, results.anchor, results.track_info]
