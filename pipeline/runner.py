"""The runner: the only layer that reads and writes files.

Each public function here is one user-facing job. It loads inputs, maps the
pure stages over them, writes results atomically through
:mod:`pipeline.storage` and the sinks, and records a manifest.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline import __version__, report, storage, synthetic
from pipeline.calibrate import CalibrationError, CalibrationParams, calibrate_camera
from pipeline.camera import BoardSpec, CameraError, CameraModel, camera_from_json, camera_to_json
from pipeline.config import Config, ConfigError, config_from_toml, config_to_mapping
from pipeline.fit import FitResult, sweep, window
from pipeline.prbm import build_model
from pipeline.records import ObservedStations, bgr_pixels
from pipeline.reference import (
    ReferenceMotion,
    ReferenceParams,
    compute_reference,
    motion_from_arrays,
    motion_to_arrays,
    reference_key,
    resolve_backend,
)
from pipeline.simulate import simulate
from pipeline.synthetic import SceneParams
from pipeline.track import TrackContext, TrackError, Tracks, finish, prepare, summary, track_chunk
from pipeline.video import FrameReader, VideoError, keyframe_indices, probe_video, read_range, write_video


def load_config(path: Path | None) -> Config:
    """Read a ``whip.toml``; defaults when ``path`` is None."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as error:
        raise ConfigError(f"{path}: config file not found; pass an existing whip.toml") from error
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the config file ({error})") from error
    try:
        return config_from_toml(text)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from error


def git_revision() -> str | None:
    """The git commit of the package's source tree, if it is a checkout."""
    try:
        completed = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return completed.stdout.strip() or None if completed.returncode == 0 else None


def manifest(config: Config, *, inputs: dict[str, str], timings_s: dict[str, float], extra: dict) -> dict:
    """The reproducibility record written beside every result."""
    return {
        "package": "whip-pipeline",
        "version": __version__,
        "git_revision": git_revision(),
        "python": platform.python_version(),
        "config": config_to_mapping(config),
        "inputs_sha256": inputs,
        "timings_s": timings_s,
        **extra,
    }


@dataclass(frozen=True)
class SimulateJob:
    """What ``whip simulate`` was asked to do."""

    order: int
    k_theta: float
    duration_s: float
    fps: float
    out: Path
    damping_scale: float = 1.0
    damping: str | None = None
    plot: Path | None = None
    config_path: Path | None = None


@dataclass(frozen=True)
class SimulateOutcome:
    """What ``whip simulate`` wrote."""

    table: Path
    manifest: Path
    plot: Path | None
    n_samples: int
    tip_final_m: tuple[float, float]
    wall_s: float


def run_simulate(job: SimulateJob) -> SimulateOutcome:
    """Simulate one PRBM and write its station table (and Fig. 3 plot)."""
    if not (job.duration_s > 0 and np.isfinite(job.duration_s)):
        raise ConfigError(f"--duration: expected a positive number of seconds, got {job.duration_s!r}")
    if not (job.fps > 0 and np.isfinite(job.fps)):
        raise ConfigError(f"--fps: expected a positive frame rate, got {job.fps!r}")
    if Path(job.out).suffix.lower() not in storage.TABLE_SUFFIXES:
        raise storage.StorageError(f"--out {job.out}: expected a .csv or .parquet file name")
    config = load_config(job.config_path)
    if job.damping is not None:
        config = replace(config, simulation=replace(config.simulation, damping=job.damping))
    n_samples = int(np.floor(job.duration_s * job.fps + 1e-9)) + 1
    t_s = np.arange(n_samples) / job.fps

    started = time.perf_counter()
    model = build_model(config.whip, job.order, damping=config.simulation.damping)
    built = time.perf_counter()
    result = simulate(model, job.k_theta, t_s, damping_scale=job.damping_scale, params=config.simulation)
    simulated = time.perf_counter()

    storage.write_table(job.out, storage.sim_result_table(result))
    plot_path = None
    if job.plot is not None:
        plot_path = Path(job.plot)
        storage.write_bytes(plot_path, report.model_positions_png(result))
    timings = {
        "build_s": built - started,
        "simulate_s": simulated - built,
        "write_s": time.perf_counter() - simulated,
    }
    inputs = {} if job.config_path is None else {str(job.config_path): storage.file_sha256(job.config_path)}
    manifest_path = Path(job.out).with_name(Path(job.out).name + ".manifest.json")
    extra = {
        "job": "simulate",
        "order": job.order,
        "k_theta": job.k_theta,
        "damping_scale": job.damping_scale,
        "duration_s": job.duration_s,
        "fps": job.fps,
    }
    storage.write_json(manifest_path, manifest(config, inputs=inputs, timings_s=timings, extra=extra))
    tip = result.stations_m[-1, -1]
    return SimulateOutcome(
        table=Path(job.out),
        manifest=manifest_path,
        plot=plot_path,
        n_samples=n_samples,
        tip_final_m=(float(tip[0]), float(tip[1])),
        wall_s=simulated - started,
    )


# ---------------------------------------------------------------- calibrate

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
BOARD_KEYS = {"pattern", "columns", "rows", "square_mm", "spacing_mm", "pivot_mm"}


def load_board(path: Path) -> BoardSpec:
    """Read ``board.toml`` (pattern, columns, rows, square_mm or spacing_mm, optional pivot_mm)."""
    if not path.is_file():
        raise CalibrationError(
            f"{path}: board.toml not found; describe the board (pattern, columns, rows, "
            "square_mm) in the calibration folder"
        )
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise CalibrationError(f"{path}: not valid TOML ({error})") from error
    unknown = sorted(set(document) - BOARD_KEYS)
    if unknown:
        raise CalibrationError(
            f"{path}: unknown key {unknown[0]!r}; valid keys are {', '.join(sorted(BOARD_KEYS))}"
        )
    for key in ("pattern", "columns", "rows"):
        if key not in document:
            raise CalibrationError(f"{path}: missing key {key!r}")
    size_key = "square_mm" if document["pattern"] == "chessboard" else "spacing_mm"
    size_mm = document.get(size_key, document.get("square_mm"))
    if not isinstance(size_mm, int | float) or isinstance(size_mm, bool):
        raise CalibrationError(f"{path}: {size_key}: expected a number of millimetres, got {size_mm!r}")
    pivot = document.get("pivot_mm")
    if pivot is not None and (
        not isinstance(pivot, list) or len(pivot) != 2 or not all(isinstance(v, int | float) for v in pivot)
    ):
        raise CalibrationError(f"{path}: pivot_mm: expected [x, y] in millimetres, got {pivot!r}")
    try:
        return BoardSpec(
            pattern=document["pattern"],
            columns=document["columns"],
            rows=document["rows"],
            square_m=float(size_mm) / 1000.0,
            pivot_board_m=None if pivot is None else (pivot[0] / 1000.0, pivot[1] / 1000.0),
        )
    except CameraError as error:
        raise CalibrationError(f"{path}: {error}") from error


def read_gray(path: Path) -> np.ndarray:
    """Read an image as 8-bit grey, or say clearly that it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CalibrationError(f"{path}: cannot read this image; replace or remove the file")
    return image


@dataclass(frozen=True)
class CalibrateOutcome:
    """What ``whip calibrate`` wrote and found."""

    camera_path: Path
    camera: CameraModel
    warnings: tuple[str, ...]
    pixel_size_at_pivot_m: float | None


def run_calibrate(
    folder: Path, *, out: Path | None = None, params: CalibrationParams | None = None
) -> CalibrateOutcome:
    """Calibrate from ``folder`` (board.toml, views/, optional plane.png); write camera.json."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: calibration folder not found")
    board = load_board(folder / "board.toml")
    views_dir = folder / "views"
    files = (
        sorted(p for p in views_dir.glob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        if views_dir.is_dir()
        else []
    )
    if not files:
        raise CalibrationError(
            f"{views_dir}: no board photos found; add 8 or more photos of the board "
            "in varied poses (png or jpg)"
        )
    views = {p.name: read_gray(p) for p in files}
    plane_path = folder / "plane.png"
    plane = read_gray(plane_path) if plane_path.is_file() else None
    calibration = calibrate_camera(views, board, plane_view=plane, params=params)
    camera_path = Path(out) if out is not None else folder / "camera.json"
    document = camera_to_json(calibration.camera)
    storage.write_json(camera_path, document)
    pixel_size = None if document["plane"] is None else document["plane"]["pixel_size_at_pivot_m"]
    return CalibrateOutcome(
        camera_path=camera_path,
        camera=calibration.camera,
        warnings=calibration.warnings,
        pixel_size_at_pivot_m=pixel_size,
    )


def load_camera(path: Path) -> CameraModel:
    """Read ``camera.json`` (or the one inside a calibration folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "camera.json"
    if not path.is_file():
        raise CameraError(
            f"{path}: camera model not found; run whip calibrate on the calibration folder first"
        )
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CameraError(f"{path}: not valid JSON ({error}); recalibrate to rewrite it") from error
    return camera_from_json(document)


# ---------------------------------------------------------------- synth

CACHE_DIR_NAME = ".cache"


def reference_motion(spec, params: ReferenceParams, cache_dir: Path) -> tuple[ReferenceMotion, bool]:
    """The reference motion for ``spec``, from the cache when it was computed before.

    Returns the motion and whether it came from the cache.
    """
    key = reference_key(spec, params, resolve_backend(params))
    path = Path(cache_dir) / f"reference-{key}.npz"
    if path.is_file():
        with np.load(path) as arrays:
            return motion_from_arrays(arrays), True
    motion = compute_reference(spec, params)
    with storage.atomic_path(path) as temporary, open(temporary, "wb") as stream:
        np.savez_compressed(stream, **motion_to_arrays(motion))
    return motion, False


@dataclass(frozen=True)
class SynthJob:
    """What ``whip synth`` was asked to render."""

    video: Path
    calibration: Path | None
    duration_s: float = 1.0
    scene: SceneParams = field(default_factory=SceneParams)
    reference: ReferenceParams = field(default_factory=ReferenceParams)
    image_size: tuple[int, int] = (1280, 720)
    distance_m: float = 2.1
    calibration_views: int = 12
    config_path: Path | None = None
    cache_dir: Path = Path("results") / CACHE_DIR_NAME


@dataclass(frozen=True)
class SynthOutcome:
    """What ``whip synth`` wrote."""

    video: Path
    truth: Path
    calibration: Path | None
    frames: int
    release_frame: int
    reference_source: str
    reference_cached: bool
    wall_s: float


def run_synth(job: SynthJob) -> SynthOutcome:
    """Render a whip video with its truth table, and optionally a calibration folder."""
    started = time.perf_counter()
    config = load_config(job.config_path)
    if Path(job.video).suffix.lower() != ".mp4":
        raise ConfigError(f"{job.video}: the synthetic video must be an .mp4 file name")
    reference = replace(job.reference, duration_s=max(job.reference.duration_s, job.duration_s + 0.01))
    motion, cached = reference_motion(config.whip, reference, job.cache_dir)
    camera = synthetic.scene_camera(image_size=job.image_size, distance_m=job.distance_m)
    frames = synthetic.render_whip_video(camera, config.whip, motion, job.scene, job.duration_s)
    with storage.atomic_path(job.video) as temporary:
        count = write_video(temporary, frames, job.scene.fps)
    truth = synthetic.truth_table(camera, config.whip, motion, job.scene, job.duration_s)
    truth_path = Path(job.video).with_suffix(".truth.parquet")
    storage.write_table(truth_path, truth)
    metadata = {
        "video": Path(job.video).name,
        "release_frame": synthetic.release_frame(job.scene),
        "release_after_frame_start": job.scene.release_phase,
        "fps": job.scene.fps,
        "frames": count,
        "duration_s": job.duration_s,
        "scene": asdict(job.scene),
        "reference": {
            **asdict(reference),
            "source": motion.source,
            "resolved_backend": resolve_backend(reference),
        },
        "camera": camera_to_json(camera),
        "whip": asdict(config.whip),
        "version": __version__,
    }
    storage.write_json(Path(job.video).with_suffix(".truth.json"), metadata)
    if job.calibration is not None:
        write_synthetic_calibration(camera, Path(job.calibration), job.calibration_views, seed=job.scene.seed)
    return SynthOutcome(
        video=Path(job.video),
        truth=truth_path,
        calibration=None if job.calibration is None else Path(job.calibration),
        frames=count,
        release_frame=synthetic.release_frame(job.scene),
        reference_source=motion.source,
        reference_cached=cached,
        wall_s=time.perf_counter() - started,
    )


def write_synthetic_calibration(camera: CameraModel, folder: Path, count: int, *, seed: int) -> None:
    """Board views in varied poses (JPEG), the board in the swing plane (plane.png) and board.toml."""
    rng = np.random.default_rng(seed + 1)
    board = camera.board
    plane = camera.require_plane()
    poses = list(synthetic.board_view_poses(camera, board, count, rng=rng))
    images = synthetic.render_boards(
        camera, board, [*poses, (plane.rotation, plane.translation_m)], supersample=2, rng=rng
    )
    for index, image in enumerate(images[:-1]):
        _, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        storage.write_bytes(folder / "views" / f"view{index:02d}.jpg", encoded.tobytes())
    _, encoded = cv2.imencode(".png", images[-1])
    storage.write_bytes(folder / "plane.png", encoded.tobytes())
    pivot_mm = [round(1000.0 * v, 3) for v in board.pivot_board_m]
    storage.write_bytes(
        folder / "board.toml",
        (
            "# Synthetic board written by whip synth: the truth camera is in ../../videos/*.truth.json\n"
            f'pattern = "{board.pattern}"\ncolumns = {board.columns}\nrows = {board.rows}\n'
            f"square_mm = {1000.0 * board.square_m:g}\npivot_mm = [{pivot_mm[0]:g}, {pivot_mm[1]:g}]\n"
        ).encode(),
    )


# ---------------------------------------------------------------- track


def resolve_camera(calibration: Path, results_dir: Path) -> tuple[CameraModel, str]:
    """The camera from camera.json, or by calibrating a folder that has none.

    Returns the model and where it came from (a path, for the manifest).
    """
    calibration = Path(calibration)
    if calibration.is_file():
        return load_camera(calibration), str(calibration)
    if calibration.is_dir() and (calibration / "camera.json").is_file():
        return load_camera(calibration / "camera.json"), str(calibration / "camera.json")
    if calibration.is_dir():
        outcome = run_calibrate(calibration, out=Path(results_dir) / "calibration.json")
        return outcome.camera, str(calibration)
    raise CameraError(
        f"{calibration}: no such calibration; give a calibration folder (board.toml, views/, plane.png) "
        "or a camera.json"
    )


# Tracking keeps 4:2:0 frames in their planes and converts only the window it searches; the background
# samples are read the same way, so both go through the same colour conversion.
TRACKING_PIXELS = "planar"


def _read_samples(path: Path, start: int, stop: int, stride: int, *, threads: int = 0) -> list[np.ndarray]:
    """Frames start, start + stride, ... below stop as BGR arrays, each converted as it is read.

    Converted one by one, the planes of no more than one frame are held beside the arrays.
    """
    frames = read_range(path, start, stop, stride=stride, threads=threads, pixel_format=TRACKING_PIXELS)
    return [bgr_pixels(frame) for frame in frames]


def sample_frames(path: Path, count: int, frame_count: int | None) -> list[np.ndarray]:
    """About ``count`` frames (BGR arrays) spread evenly through the video, in this process.

    Every stride-th frame of one sequential pass (only those are converted),
    unless the keyframes are dense enough to seek to instead
    (:func:`_seek_samples`).
    """
    samples = _seek_samples(path, count, frame_count, _keyframes_or_none(path))
    if samples is not None:
        return samples
    if frame_count is None:
        frame_count = sum(1 for _ in FrameReader(path, pixel_format="gray"))
    stride = max(1, frame_count // count)
    try:
        samples = _read_samples(path, 0, frame_count, stride)[:count]
        if len(samples) == min(count, len(range(0, frame_count, stride))):
            return samples
    except VideoError:
        pass  # no timestamps or missing frames: count frames as they decode
    reader = FrameReader(path, pixel_format=TRACKING_PIXELS)
    return [bgr_pixels(frame) for index, frame in enumerate(reader) if index % stride == 0][:count]


def _seek_samples(
    path: Path, count: int, frame_count: int | None, keyframes: list[int] | None
) -> list[np.ndarray] | None:
    """The samples by seeking, when every evenly spaced target has a keyframe within half a stride.

    A keyframe decodes on its own, so then sampling costs ``count`` frames
    (all-intra footage, or keyframes at least every stride) with the same
    spread as a sequential pass; otherwise None.
    """
    if not frame_count or frame_count < 2 * count or not keyframes:
        return None
    keys = np.asarray(keyframes)
    targets = np.linspace(0, frame_count - 1, count)
    nearest = keys[np.abs(keys[None, :] - targets[:, None]).argmin(axis=1)]
    if np.abs(nearest - targets).max() > 0.5 * frame_count / count:
        return None
    try:
        samples = [_read_samples(path, int(index), int(index) + 1, 1) for index in np.unique(nearest)]
    except VideoError:
        return None  # no timestamps
    if not all(samples):
        return None  # a frame missing where it was expected
    return [frame for (frame,) in samples]


def _reporting(frames, every: int, total: int | None, progress):
    """The frames, calling ``progress(count, total)`` after every ``every`` of them."""
    for count, frame in enumerate(frames, start=1):
        yield frame
        if progress is not None and count % every == 0:
            progress(count, total)


def _in_worker_process() -> None:
    """The workers share the cores between them: OpenCV's own thread pool would only oversubscribe them."""
    cv2.setNumThreads(1)


def _sample_range(video: Path, start: int, stop: int, stride: int) -> tuple[int, list[np.ndarray]]:
    """In a worker: every stride-th frame (by global index) of frames start .. stop - 1, and how many."""
    _in_worker_process()
    first = -(-start // stride) * stride
    frames = _read_samples(video, first, stop, stride, threads=1) if first < stop else []
    expected = len(range(first, stop, stride))
    if len(frames) != expected:
        raise VideoError(f"{video}: frames {start}-{stop} gave {len(frames)} samples, expected {expected}")
    return start, frames


def _track_range(video: Path, start: int, stop: int, context, params) -> list:
    """In a worker: decode frames start .. stop - 1 of the video and track them, one frame at a time."""
    _in_worker_process()
    return track_chunk(
        read_range(video, start, stop, threads=1, pixel_format=TRACKING_PIXELS), context, params
    )


def _ranges(
    count: int, parts: int, minimum: int, keyframes: list[int] | None = None
) -> list[tuple[int, int]]:
    """Contiguous ranges covering frames 0 .. count - 1, about ``count / parts`` long.

    With ``keyframes``, each range starts at the keyframe nearest its even
    split point, so a worker's seek lands on its first frame instead of
    decoding up to a keyframe interval of frames that another worker tracks.
    """
    size = max(minimum, -(-count // parts))
    starts = list(range(0, count, size))
    if keyframes:
        keys = np.asarray([k for k in keyframes if 0 < k < count])
        if keys.size:
            snapped = {int(keys[np.abs(keys - start).argmin()]) for start in starts[1:]}
            starts = [0, *sorted(k for k in snapped if k >= minimum and count - k >= minimum)]
    stops = [*starts[1:], count]
    return list(zip(starts, stops, strict=True))


@dataclass(frozen=True)
class TrackedFrames:
    """What :func:`track_video` found: the context, every frame's track and how decoding went."""

    context: TrackContext
    frames: list
    decoded: int
    stopped_by: str | None


def track_video(
    video: Path, camera: CameraModel, spec, params, *, total: int | None, progress=None
) -> TrackedFrames:
    """Sample the background, prepare the context and track every frame of ``video``.

    With ``params.workers`` > 1 and a declared frame count of at least
    ``params.min_frames_per_worker`` per worker, one pool of worker processes does both
    passes: each worker decodes its own contiguous ranges (starting at
    keyframes), first keeping every stride-th frame for the background, then
    tracking; no frames cross between processes but the samples, and memory
    stays flat. Otherwise, or if the video cannot be split (no timestamps, a
    varying frame rate, a truncated file), everything runs in this process,
    frame by frame.
    """
    if params.workers > 1 and total and total >= params.workers * params.min_frames_per_worker:
        try:
            return _track_in_pool(video, camera, spec, params, total, progress)
        except VideoError:
            pass  # fall back to one process, which reads what decodes and says so
    context = prepare(camera, spec, sample_frames(video, params.segment.background_frames, total), params)
    reader = FrameReader(video, pixel_format=TRACKING_PIXELS)
    # Frames stream through one at a time: holding even a few dozen lets glibc's heap grow for good.
    done = track_chunk(_reporting(reader, params.chunk_frames, total, progress), context, params)
    return TrackedFrames(context, done, reader.decoded, reader.stopped_by)


def _track_in_pool(video: Path, camera: CameraModel, spec, params, total: int, progress) -> TrackedFrames:
    keyframes = _keyframes_or_none(video)
    count = params.segment.background_frames
    with ProcessPoolExecutor(max_workers=params.workers, mp_context=get_context("spawn")) as pool:
        samples = _seek_samples(video, count, total, keyframes)
        if samples is None:
            stride = max(1, total // count)
            halves = _ranges(total, params.workers, stride, keyframes)
            parts = [pool.submit(_sample_range, video, start, stop, stride) for start, stop in halves]
            samples = [frame for part in parts for frame in part.result()[1]][:count]
        context = prepare(camera, spec, samples, params)
        del samples
        ranges = _ranges(total, 8 * params.workers, params.chunk_frames, keyframes)
        futures = [pool.submit(_track_range, video, start, stop, context, params) for start, stop in ranges]
        done: list = []
        for future, (start, stop) in zip(futures, ranges, strict=True):
            result = future.result()
            if len(result) != stop - start:
                raise VideoError(f"{video}: range {start}-{stop} gave {len(result)} frames")
            done.extend(result)
            if progress is not None:
                progress(len(done), total)
    return TrackedFrames(context, done, len(done), None)


def _keyframes_or_none(video: Path) -> list[int] | None:
    try:
        return keyframe_indices(video)
    except VideoError:
        return None


@dataclass(frozen=True)
class TrackOutcome:
    """What ``whip track`` wrote and found."""

    tracks_path: Path
    summary: dict
    tracks: Tracks
    warnings: tuple[str, ...]


def run_track(
    video: Path,
    calibration: Path,
    *,
    out_dir: Path | None = None,
    config_path: Path | None = None,
    config: Config | None = None,
    camera: CameraModel | None = None,
    progress: Callable[[int, int | None], None] | None = None,
) -> TrackOutcome:
    """Track the whip in ``video``; write tracks.parquet/.csv, camera.json and track.json.

    ``camera`` (already calibrated) takes precedence over ``calibration``.
    """
    started = time.perf_counter()
    video = Path(video)
    config = config if config is not None else load_config(config_path)
    info = probe_video(video)
    out_dir = Path(out_dir) if out_dir is not None else Path("results") / video.stem
    if camera is None:
        camera, camera_source = resolve_camera(calibration, out_dir)
    else:
        camera_source = str(calibration)
    params = config.track
    tracked = track_video(video, camera, config.whip, params, total=info.frame_count, progress=progress)
    warnings = []
    declared = info.frame_count
    if tracked.stopped_by is not None or (declared and tracked.decoded < declared):
        why = tracked.stopped_by or f"the file declares {declared}; it may be truncated"
        warnings.append(
            f"{video}: decoding stopped after {tracked.decoded} frames ({why}); "
            f"tracked the {tracked.decoded} frames that decode"
        )
    tracks = finish(tracked.frames, tracked.context, info.fps)
    numbers = summary(tracks, config.whip)
    storage.write_table(out_dir / "tracks.parquet", tracks.table)
    storage.write_table(out_dir / "tracks.csv", tracks.table)
    storage.write_json(out_dir / "camera.json", camera_to_json(tracks.camera))
    document = {
        "video": {"path": str(video), "sha256": storage.file_sha256(video), **asdict(info)},
        "camera_source": camera_source,
        "summary": numbers,
        "release": asdict(tracks.release),
        "quality_counts": tracks.table.drop_duplicates("frame").quality.value_counts().to_dict(),
        "decoded_frames": tracked.decoded,
        "warnings": warnings,
        "params": asdict(params),
        "wall_s": time.perf_counter() - started,
        "version": __version__,
    }
    storage.write_json(out_dir / "track.json", document)
    return TrackOutcome(out_dir / "tracks.parquet", numbers, tracks, tuple(warnings))


# ---------------------------------------------------------------- fit


def observations_from_tracks(table, length_m: float) -> ObservedStations:
    """Valid stations from release on, as the record the fit and the metrics use."""
    after = table[table.t_s >= 0]
    if after.empty:
        raise TrackError("the tracks have no frames after the release; re-track the video")
    frames = np.sort(after.frame.unique())
    stations = np.sort(after.station.unique())
    positions = np.full((frames.size, stations.size, 2), np.nan)
    row = np.searchsorted(frames, after.frame.to_numpy())
    column = np.searchsorted(stations, after.station.to_numpy())
    valid = after.valid.to_numpy(bool)
    positions[row[valid], column[valid], 0] = after.x_m.to_numpy()[valid]
    positions[row[valid], column[valid], 1] = after.y_m.to_numpy()[valid]
    t_s = after.drop_duplicates("frame").sort_values("frame").t_s.to_numpy()
    s_m = after.drop_duplicates("station").sort_values("station").s_m.to_numpy()
    if not np.isclose(s_m[-1], length_m, rtol=1e-6):
        raise TrackError(f"the tracks are for a whip of {s_m[-1]:g} m but the config says {length_m:g} m")
    return ObservedStations(t_s=t_s, stations_m=positions, station_s_m=s_m)


def read_tracks(results_dir: Path):
    """The tracks table of a results folder, or a clear error naming the file."""
    path = Path(results_dir) / "tracks.parquet"
    if not path.is_file():
        raise storage.StorageError(f"{path}: no tracks here; run whip track (or whip process) first")
    return storage.read_table(path)


def model_table(problem_t_s: np.ndarray, stations_m: np.ndarray, station_s_m: np.ndarray, order: int):
    """Model stations at the observation times as a tidy table."""
    n_t, n_s = stations_m.shape[:2]
    return pd.DataFrame(
        {
            "order": order,
            "t_s": np.repeat(problem_t_s, n_s),
            "station": np.tile(np.arange(n_s), n_t),
            "s_m": np.tile(station_s_m, n_t),
            "x_m": stations_m[..., 0].ravel(),
            "y_m": stations_m[..., 1].ravel(),
        }
    )


def sweep_table(results: list[FitResult]) -> pd.DataFrame:
    """Tab. 2's equivalent: one row per order."""
    return pd.DataFrame(
        [
            {
                "order": r.order,
                "k_theta": r.k_theta,
                "log10_k_theta": r.log10_k_theta,
                "log10_k_theta_low95": r.interval_log10[0],
                "log10_k_theta_high95": r.interval_log10[1],
                "k_n_m_per_rad": r.k_n_m,
                "damping_scale": r.damping_scale,
                "release_offset_s": r.release_offset_s,
                "sum_of_squares": r.sum_of_squares,
                "average_error_percent": r.mean_average_percent,
                "maximum_error_percent": r.max_maximum_percent,
                "rms_m": r.rms_m,
                "grid_best_log10_k_theta": r.grid_best_log10,
                "status": r.status,
                "success": r.success,
                "iterations": r.iterations,
                "wall_s": r.wall_s,
            }
            for r in sorted(results, key=lambda r: r.order)
        ]
    )


@dataclass(frozen=True)
class FitOutcome:
    """What ``whip fit`` wrote."""

    results: tuple[FitResult, ...]
    sweep_path: Path
    failed: tuple[int, ...]


def run_fit(
    results_dir: Path,
    *,
    orders: tuple[int, ...] | None = None,
    config: Config | None = None,
    config_path: Path | None = None,
    progress: Callable[[int, int | None], None] | None = None,
) -> FitOutcome:
    """Fit every order to the tracks in ``results_dir``; write fits/N{N}.json, model tables and sweep.csv."""
    results_dir = Path(results_dir)
    config = config if config is not None else load_config(config_path)
    fit_params = config.fit if orders is None else replace(config.fit, orders=tuple(orders))
    observations = observations_from_tracks(read_tracks(results_dir), config.whip.length_m)
    results = sweep(config.whip, observations, config.simulation, fit_params, progress=progress)
    window_obs = window(observations, fit_params.window_s)
    for result in results:
        storage.write_json(results_dir / "fits" / f"N{result.order}.json", result.to_json())
        table = model_table(window_obs.t_s, result.model_stations_m, window_obs.station_s_m, result.order)
        storage.write_table(results_dir / "fits" / f"N{result.order}.model.parquet", table)
    sweep_path = results_dir / "sweep.csv"
    storage.write_table(sweep_path, sweep_table(results))
    # Which fits belong to this run: a report never mixes in older fits of other orders.
    storage.write_json(
        results_dir / "fits" / "index.json",
        {
            "orders": [r.order for r in results],
            "fit": asdict(fit_params),
            "simulation": asdict(config.simulation),
        },
    )
    failed = tuple(r.order for r in results if not r.success)
    return FitOutcome(tuple(results), sweep_path, failed)


# ---------------------------------------------------------------- report and recording


def read_json(path: Path, what: str) -> dict:
    """A JSON results file, or a clear error naming it and what makes it."""
    path = Path(path)
    if not path.is_file():
        raise storage.StorageError(f"{path}: missing; {what}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise storage.StorageError(f"{path}: not valid JSON ({error}); {what}") from error


def load_fits(results_dir: Path) -> tuple[list[dict], dict[int, pd.DataFrame]]:
    """The latest fit run's fits/N*.json and model tables (as listed in fits/index.json)."""
    fits_dir = Path(results_dir) / "fits"
    fits, models = [], {}
    if not (fits_dir / "index.json").is_file():
        return fits, models
    for order in read_json(fits_dir / "index.json", "re-run whip fit")["orders"]:
        fit = read_json(fits_dir / f"N{order}.json", "re-run whip fit")
        model_path = fits_dir / f"N{order}.model.parquet"
        if not model_path.is_file():
            raise storage.StorageError(f"{model_path}: missing; re-run whip fit")
        fits.append(fit)
        models[int(order)] = storage.read_table(model_path)
    return fits, models


def truth_beside(video_path: str | None) -> pd.DataFrame | None:
    """The synthetic truth table next to the video, if there is one."""
    if not video_path:
        return None
    truth = Path(video_path).with_suffix(".truth.parquet")
    return storage.read_table(truth) if truth.is_file() else None


@dataclass(frozen=True)
class ReportOutcome:
    """What ``whip report`` wrote."""

    markdown: Path
    html: Path
    figures: tuple[Path, ...]
    errors: Path
    recording: Path | None


def report_inputs(results_dir: Path, config: Config) -> report.ReportInputs:
    """Everything the report needs, read from the results folder (no video decoding)."""
    results_dir = Path(results_dir)
    tracks = read_tracks(results_dir)
    track_info = read_json(results_dir / "track.json", "re-run whip track")
    camera = read_json(results_dir / "camera.json", "re-run whip track")
    fits, models = load_fits(results_dir)
    video_path = track_info.get("video", {}).get("path")
    return report.ReportInputs(
        name=Path(video_path).stem if video_path else results_dir.name,
        tracks=tracks,
        track_info=track_info,
        camera=camera,
        fits=fits,
        models=models,
        truth=truth_beside(track_info.get("video", {}).get("path")),
        length_m=config.whip.length_m,
    )


def run_report(
    results_dir: Path,
    *,
    refit: bool = False,
    recording: bool = False,
    config_path: Path | None = None,
    config: Config | None = None,
) -> ReportOutcome:
    """Rebuild errors.csv, sweep.csv, figures/, report.md and report.html from the saved results."""
    results_dir = Path(results_dir)
    config = config if config is not None else load_config(config_path)
    if refit:
        run_fit(results_dir, config=config)
    inputs = report_inputs(results_dir, config)
    built = report.build_report(inputs)
    figures = []
    for name, data in built.figures.items():
        storage.write_bytes(results_dir / "figures" / name, data)
        figures.append(results_dir / "figures" / name)
    storage.write_table(results_dir / "errors.csv", built.errors)
    storage.write_table(results_dir / "sweep.csv", built.sweep)
    storage.write_bytes(results_dir / "report.md", built.markdown.encode())
    storage.write_bytes(results_dir / "report.html", built.html.encode())
    recording_path = None
    if recording:
        recording_path = run_recording(
            results_dir, inputs=inputs, errors=built.errors, markdown=built.markdown
        )
    return ReportOutcome(
        markdown=results_dir / "report.md",
        html=results_dir / "report.html",
        figures=tuple(figures),
        errors=results_dir / "errors.csv",
        recording=recording_path,
    )


def playable_video(video: Path, results_dir: Path) -> Path:
    """The video itself if rerun can play it (H.264 in MP4), else an H.264 copy in the results folder."""
    info = probe_video(video)
    if info.codec == "h264" and video.suffix.lower() == ".mp4":
        return video
    copy = Path(results_dir) / "video.mp4"
    with storage.atomic_path(copy) as temporary:
        write_video(temporary, FrameReader(video), info.fps)
    return copy


def run_recording(
    results_dir: Path, *, inputs: report.ReportInputs, errors: pd.DataFrame, markdown: str
) -> Path:
    """Write recording.rrd: video, tracked stations, fitted models, errors and the report."""
    from pipeline.rerun_log import RecordingInputs, write_recording

    results_dir = Path(results_dir)
    video = Path(str(inputs.track_info.get("video", {}).get("path", "")))
    if not video.is_file():
        raise storage.StorageError(
            f"{video}: the tracked video is not there any more; the recording needs it"
        )
    camera = load_camera(results_dir / "camera.json")
    path = results_dir / "recording.rrd"
    with storage.atomic_path(path) as temporary:
        write_recording(
            RecordingInputs(
                video=playable_video(video, results_dir),
                tracks=inputs.tracks,
                camera=camera,
                models=inputs.models,
                errors=errors,
                report_markdown=markdown,
            ),
            temporary,
        )
    return path


def view_command(results_dir: Path) -> tuple[list[str] | None, str]:
    """How to open the recording: a command to run, or (None, instructions) when there is no display."""
    path = Path(results_dir)
    path = path if path.suffix == ".rrd" else path / "recording.rrd"
    if not path.is_file():
        raise storage.StorageError(
            f"{path}: no recording; make one with whip process or whip report --recording"
        )
    has_display = (
        bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or platform.system() != "Linux"
    )
    if not has_display:
        return None, (
            f"no display here. To view {path}: run  rerun --web-viewer {path}  and open the URL it prints, "
            f"or copy the file to a machine with a display and run  rerun {path.name}"
        )
    return [sys.executable, "-m", "rerun", str(path)], f"opening {path} in the rerun viewer"


# ---------------------------------------------------------------- process (the whole job, cached)

SAMPLE_VIDEO = Path("videos") / "sample.mp4"
SAMPLE_CALIBRATION = Path("calibration") / "sample"
CACHE_FILE = "cache.json"


def _key(*parts: object) -> str:
    """A content key: SHA-256 of the JSON of ``parts`` and the package version, 16 hex digits."""
    text = json.dumps([__version__, *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def calibration_files(folder: Path) -> dict[str, str]:
    """Hashes of every input file of a calibration folder (board.toml, views/*, plane.png)."""
    folder = Path(folder)
    files = [folder / "board.toml", folder / "plane.png"]
    views = folder / "views"
    if views.is_dir():
        files += sorted(p for p in views.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    return {str(p.relative_to(folder)): storage.file_sha256(p) for p in files if p.is_file()}


@dataclass(frozen=True)
class ProcessJob:
    """What ``whip process`` was asked to do."""

    video: Path | None = None
    calibration: Path | None = None
    orders: tuple[int, ...] | None = None
    config_path: Path | None = None
    out: Path = Path("results")
    recording: bool = True


@dataclass(frozen=True)
class ProcessOutcome:
    """What ``whip process`` did and wrote."""

    results_dir: Path
    fits: tuple[dict, ...]
    report: Path
    recording: Path | None
    manifest: Path
    cache_hits: dict[str, bool]
    warnings: tuple[str, ...]
    failed_orders: tuple[int, ...]


class _Cache:
    """Stage keys and outputs in results/<stem>/cache.json; a stage is done if its key and files match."""

    def __init__(self, results_dir: Path) -> None:
        self.path = Path(results_dir) / CACHE_FILE
        try:
            self.entries = json.loads(self.path.read_text()) if self.path.is_file() else {}
        except (json.JSONDecodeError, UnicodeDecodeError):
            self.entries = {}  # a damaged cache only costs a recomputation

    def hit(self, stage: str, key: str) -> bool:
        entry = self.entries.get(stage)
        return bool(entry and entry["key"] == key and all(Path(p).exists() for p in entry["outputs"]))

    def store(self, stage: str, key: str, outputs: list[Path]) -> None:
        self.entries[stage] = {"key": key, "outputs": [str(p) for p in outputs]}
        storage.write_json(self.path, self.entries)


def run_process(
    job: ProcessJob, *, progress_for: Callable[[str], Callable | None] | None = None
) -> ProcessOutcome:
    """Calibrate -> track -> fit -> report -> recording, each stage cached by its inputs' hashes."""
    started = time.perf_counter()
    video = Path(job.video) if job.video is not None else SAMPLE_VIDEO
    calibration = Path(job.calibration) if job.calibration is not None else _default_calibration(job.video)
    config = load_config(job.config_path)
    if job.orders is not None:
        config = replace(config, fit=replace(config.fit, orders=tuple(job.orders)))
    probe_video(video)  # fail early on a missing or unreadable video
    results_dir = Path(job.out) / video.stem
    cache = _Cache(results_dir)
    timings, hits, warnings = {}, {}, []
    progress_for = progress_for or (lambda stage: None)
    inputs = {str(video): storage.file_sha256(video)}

    # calibrate
    tic = time.perf_counter()
    camera, camera_key, camera_inputs = _calibrate_stage(calibration, results_dir, cache, hits)
    inputs.update(camera_inputs)
    timings["calibrate_s"] = time.perf_counter() - tic

    # track
    tic = time.perf_counter()
    track_key = _key("track", inputs[str(video)], camera_key, asdict(config.track), asdict(config.whip))
    track_outputs = [results_dir / n for n in ("tracks.parquet", "tracks.csv", "camera.json", "track.json")]
    hits["track"] = cache.hit("track", track_key)
    if not hits["track"]:
        outcome = run_track(
            video,
            calibration,
            out_dir=results_dir,
            config=config,
            camera=camera,
            progress=progress_for("track"),
        )
        warnings.extend(outcome.warnings)
        cache.store("track", track_key, track_outputs)
    else:
        warnings.extend(read_json(results_dir / "track.json", "re-run whip process").get("warnings", []))
    timings["track_s"] = time.perf_counter() - tic

    # fit
    tic = time.perf_counter()
    fit_key = _key("fit", track_key, asdict(config.fit), asdict(config.simulation), asdict(config.whip))
    fit_outputs = [results_dir / "fits" / "index.json", results_dir / "sweep.csv"] + [
        results_dir / "fits" / f"N{order}.{suffix}"
        for order in config.fit.orders
        for suffix in ("json", "model.parquet")
    ]
    hits["fit"] = cache.hit("fit", fit_key)
    if not hits["fit"]:
        run_fit(results_dir, config=config, progress=progress_for("fit"))
        cache.store("fit", fit_key, fit_outputs)
    timings["fit_s"] = time.perf_counter() - tic

    # report (+ recording)
    tic = time.perf_counter()
    report_key = _key("report", fit_key, job.recording)
    report_outputs = [results_dir / "report.md", results_dir / "report.html", results_dir / "errors.csv"]
    if job.recording:
        report_outputs.append(results_dir / "recording.rrd")
    hits["report"] = cache.hit("report", report_key)
    if not hits["report"]:
        run_report(results_dir, recording=job.recording, config=config)
        cache.store("report", report_key, report_outputs)
    timings["report_s"] = time.perf_counter() - tic

    fits, _ = load_fits(results_dir)
    timings["total_s"] = time.perf_counter() - started
    manifest_path = results_dir / "manifest.json"
    storage.write_json(
        manifest_path,
        manifest(
            config,
            inputs=inputs,
            timings_s=timings,
            extra={
                "job": "process",
                "video": str(video),
                "calibration": str(calibration),
                "cache_hits": hits,
                "stage_keys": {
                    "calibrate": camera_key,
                    "track": track_key,
                    "fit": fit_key,
                    "report": report_key,
                },
                "warnings": warnings,
            },
        ),
    )
    return ProcessOutcome(
        results_dir=results_dir,
        fits=tuple(fits),
        report=results_dir / "report.html",
        recording=results_dir / "recording.rrd" if job.recording else None,
        manifest=manifest_path,
        cache_hits=hits,
        warnings=tuple(warnings),
        failed_orders=tuple(f["order"] for f in fits if not f["success"]),
    )


def _default_calibration(video: Path | None) -> Path:
    if video is None:
        return SAMPLE_CALIBRATION
    raise CameraError("--calibration: give the calibration folder (or camera.json) for this video")


def _calibrate_stage(
    calibration: Path, results_dir: Path, cache: _Cache, hits: dict
) -> tuple[CameraModel, str, dict[str, str]]:
    """The camera: calibrated from a folder of views (cached), or read from a camera.json."""
    calibration = Path(calibration)
    if calibration.is_dir() and (calibration / "views").is_dir():
        files = calibration_files(calibration)
        key = _key("calibrate", files, asdict(CalibrationParams()))
        out = results_dir / "calibration.json"
        hits["calibrate"] = cache.hit("calibrate", key)
        if not hits["calibrate"]:
            run_calibrate(calibration, out=out)
            cache.store("calibrate", key, [out])
        inputs = {str(calibration / name): digest for name, digest in files.items()}
        return load_camera(out), key, inputs
    camera, source = resolve_camera(calibration, results_dir)
    hits["calibrate"] = True  # nothing to compute: a camera model was given
    digest = storage.file_sha256(Path(source))
    return camera, _key("camera", digest), {source: digest}
