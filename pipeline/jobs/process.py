"""``whip process``: calibrate -> track -> fit -> report -> recording, each stage cached."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline import storage
from pipeline.camera import CameraError, CameraModel
from pipeline.config import Config
from pipeline.gates import Verdict
from pipeline.jobs.cache import StageCache, content_key
from pipeline.jobs.calibrate import CalibrateJob, calibration_hashes, load_camera, run_calibrate
from pipeline.jobs.common import Progress, manifest, read_json
from pipeline.jobs.drive import encoder_input, measure_hub, require_encoder
from pipeline.jobs.fit import FitJob, StudyJob, fit_notes, fit_outputs, load_fits, run_damping_study, run_fit
from pipeline.jobs.layout import SAMPLE_CALIBRATION, SAMPLE_VIDEO, CalibrationFolder, ResultsDir, move_aside
from pipeline.jobs.lock import results_lock
from pipeline.jobs.report import ReportJob, report_outputs, run_report
from pipeline.jobs.track import TrackJob, check_footage, resolve_camera, run_track, track_outputs
from pipeline.records import FitResult
from pipeline.video import probe_video


@dataclass(frozen=True)
class ProcessJob:
    """What ``whip process`` was asked to do.

    Attributes
    ----------
    video : Path or None
        None: the bundled sample.
    calibration : Path or None
        A calibration folder or camera.json (None only with the sample).
    orders : tuple of int, optional
        Overrides ``[fit] orders`` (each order once).
    results_dir : Path or None
        The results folder (default ``results/<video stem>``).
    recording : bool
        Also write the rerun recording.
    figures : bool
        Draw the report's figures (False: the same text, tables and verdict without them).
    config_file : Path or None
        The whip.toml the config came from, hashed into the manifest (never re-read).
    studies : tuple of str
        Studies to add (:data:`pipeline.config.STUDIES`): ``"damping"`` fits ``orders`` (default
        Tab. 2's twelve) under every law of ``[fit] study_laws`` and the report shows the comparison.
    """

    video: Path | None = None
    calibration: Path | None = None
    orders: tuple[int, ...] | None = None
    results_dir: Path | None = None
    recording: bool = True
    figures: bool = True
    config_file: Path | None = None
    studies: tuple[str, ...] = ()


@dataclass(frozen=True)
class ProcessOutcome:
    """What ``whip process`` did and wrote."""

    results_dir: Path
    fits: tuple[FitResult, ...]
    report: Path
    recording: Path | None
    manifest: Path
    cache_hits: dict[str, bool]
    warnings: tuple[str, ...]
    failed_orders: tuple[int, ...]
    verdict: Verdict


StageDone = Callable[[str, bool, float], None]
"""``stage_done(stage, cached, seconds)``: called as each stage finishes."""


def _calibrate_stage(
    calibration: Path,
    results: ResultsDir,
    cache: StageCache,
    config: Config,
    progress: Progress | None = None,
) -> tuple[CameraModel, str, dict[str, str]]:
    """The camera: calibrated from a folder of views (cached), or read from a camera.json."""
    calibration = Path(calibration)
    folder = CalibrationFolder(calibration)
    if calibration.is_dir() and folder.views_dir.is_dir():
        files = calibration_hashes(calibration)
        key = content_key("calibrate", files, config.results_key_parts()["calibrate"], config.whip.length_m)
        cache.stage(
            "calibrate",
            key,
            [results.calibration],
            lambda: run_calibrate(
                CalibrateJob(calibration, out=results.calibration), config, progress=progress
            ),
        )
        inputs = {str(calibration / name): digest for name, digest in files.items()}
        return load_camera(results.calibration), key, inputs
    camera, source = resolve_camera(calibration, results, config)
    cache.hits["calibrate"] = True  # nothing to compute: a camera model was given
    digest = storage.file_sha256(Path(source))
    key = content_key("camera", digest)
    cache.keys["calibrate"] = key
    return camera, key, {source: digest}


def run_process(
    job: ProcessJob,
    config: Config,
    *,
    progress_for: Callable[[str], Progress | None] | None = None,
    stage_done: StageDone | None = None,
    executor_for: Callable[[int], Executor] | None = None,
) -> ProcessOutcome:
    """Calibrate -> track -> fit -> report -> recording, each stage cached by its inputs' hashes.

    The results folder is locked for the run; the verdict (result gates) is in
    the outcome, the manifest and the report. ``executor_for(workers)`` gives
    the executor of the tracking ranges and of the orders of a sweep (default
    :func:`pipeline.jobs.common.process_pool`; ``whip batch`` gives a Dask one).
    """
    video = Path(job.video) if job.video is not None else SAMPLE_VIDEO
    probe_video(video)  # a missing or unreadable video is said before anything about its calibration
    if job.calibration is None and job.video is not None:
        raise CameraError("--calibration: give the calibration folder (or camera.json) for this video")
    calibration = Path(job.calibration) if job.calibration is not None else SAMPLE_CALIBRATION
    if job.orders is not None:
        config = replace(config, fit=replace(config.fit, orders=tuple(dict.fromkeys(job.orders))))
    check_footage(video, config)  # footage too slow to track is refused before anything is written
    require_encoder(config)  # and a missing encoder file, before tracking
    results = ResultsDir(job.results_dir) if job.results_dir is not None else ResultsDir.for_video(video)
    with results_lock(results) as took_over:
        return _process(
            job, config, video, calibration, results, took_over, progress_for, stage_done, executor_for
        )


def _process(
    job: ProcessJob,
    config: Config,
    video: Path,
    calibration: Path,
    results: ResultsDir,
    took_over: str | None,
    progress_for: Callable[[str], Progress | None] | None,
    stage_done: StageDone | None,
    executor_for: Callable[[int], Executor] | None = None,
) -> ProcessOutcome:
    started = time.perf_counter()
    cache = StageCache(results)
    warnings: list[str] = [f"{results.root}: {took_over}"] if took_over else []
    progress_for = progress_for or (lambda stage: None)
    inputs = {str(video): storage.file_sha256(video)}
    if job.config_file is not None:
        inputs[str(job.config_file)] = storage.file_sha256(job.config_file)
    parts = config.results_key_parts()

    def done(stage: str) -> None:
        if stage_done is not None:
            stage_done(stage, cache.hits[stage], cache.timings_s.get(f"{stage}_s", 0.0))

    camera, camera_key, camera_inputs = _calibrate_stage(
        calibration, results, cache, config, progress_for("calibrate")
    )
    inputs.update(camera_inputs)
    done("calibrate")

    track_key = content_key(
        "track", inputs[str(video)], camera_key, parts["track"], parts["whip"], parts["video"]
    )

    def track() -> None:
        outcome = run_track(
            TrackJob(video, calibration, results.root, camera),
            config,
            progress=progress_for("track"),
            executor_for=executor_for,
        )
        warnings.extend(outcome.warnings)

    if cache.stage("track", track_key, track_outputs(results), track):
        warnings.extend(read_json(results.track_info, "re-run whip process").get("warnings", []))
    done("track")

    # A driven base's angle is an input of the fit: the encoder's content (not only its path), or the
    # hub's measure over the tracked frames (its own stage, cached by the tracks and the hub's geometry).
    encoder = encoder_input(config)
    inputs.update(encoder)
    drive_keys = list(encoder.values())
    if config.drive_source() == "hub":
        measure_hub(results, config, cache=cache, progress=progress_for("hub"))
        drive_keys.append(cache.keys["hub"])
        done("hub")
    fit_key = content_key(
        "fit", track_key, parts["fit"], parts["simulation"], parts["whip"], parts["gates"], *drive_keys
    )
    cache.stage(
        "fit",
        fit_key,
        fit_outputs(results, config.fit.orders),
        lambda: run_fit(
            FitJob(results.root), config, executor_for=executor_for, progress=progress_for("fit")
        ),
    )
    done("fit")

    study_key = ""
    if "damping" in job.studies:
        study_key = content_key(
            "study", track_key, parts["fit"], parts["simulation"], parts["whip"], job.orders, *drive_keys
        )
        cache.stage(
            "study",
            study_key,
            [results.damping_study],
            lambda: run_damping_study(
                StudyJob(results.root, job.orders), config, progress=progress_for("study")
            ),
        )
        done("study")
    elif results.damping_study.exists():
        move_aside(results, results.damping_study)  # a study of an earlier run's settings

    studied = [study_key] if study_key else []
    report_key = content_key("report", fit_key, *studied, job.recording and parts["recording"], job.figures)
    cache.stage(
        "report",
        report_key,
        report_outputs(results, job.recording),
        lambda: run_report(
            ReportJob(results.root, recording=job.recording, figures=job.figures),
            config,
            progress=progress_for("report"),
        ),
    )
    if not job.recording and results.recording.exists():
        move_aside(results, results.recording)  # a recording of an earlier run would not match this one
    done("report")

    fits, _ = load_fits(results, config.whip.length_m)
    warnings.extend(fit_notes(fits))
    judged = Verdict.from_json(read_json(results.verdict, "re-run whip report"))
    timings = {**cache.timings_s, "total_s": time.perf_counter() - started}
    extra = {
        "job": "process",
        "video": str(video),
        "calibration": str(calibration),
        "cache_hits": cache.hits,
        "stage_keys": cache.keys,
        "warnings": warnings,
        "drive": read_json(results.fits_index, "re-run whip fit").get("drive", {}),
        "verdict": judged.to_json(),
    }
    storage.write_json(results.manifest, manifest(config, inputs=inputs, timings_s=timings, extra=extra))
    return ProcessOutcome(
        results_dir=results.root,
        fits=tuple(fits),
        report=results.report_html,
        recording=results.recording if job.recording else None,
        manifest=results.manifest,
        cache_hits=dict(cache.hits),
        warnings=tuple(warnings),
        failed_orders=tuple(f.order for f in fits if not f.success),
        verdict=judged,
    )
