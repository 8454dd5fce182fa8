"""``whip synth``: a rendered whip video with its truth, and a calibration folder for it."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from pipeline import __version__, board_scenes, storage, synthetic
from pipeline.board_toml import board_to_toml
from pipeline.camera import CameraModel
from pipeline.camera_json import anchor_to_json, camera_to_json
from pipeline.config import Config, ConfigError, WhipSpec
from pipeline.jobs.layout import (
    REFERENCE_CACHE,
    SYNTH_STUDY,
    CalibrationFolder,
    SynthStudyFolder,
    truth_files,
)
from pipeline.reference import (
    ReferenceMotion,
    ReferenceParams,
    base_angle_rad,
    compute_reference,
    motion_from_arrays,
    motion_to_arrays,
    reference_drive,
    reference_key,
    resolve_backend,
)
from pipeline.synthetic import SceneParams
from pipeline.tables import station_table
from pipeline.video import write_video


def reference_motion(
    spec: WhipSpec, params: ReferenceParams, cache_dir: Path
) -> tuple[ReferenceMotion, bool]:
    """The reference motion for ``spec``, from the cache when it was computed before.

    Returns the motion and whether it came from the cache.
    """
    key = reference_key(spec, params, resolve_backend(params))
    path = Path(cache_dir) / f"reference-{key}.npz"
    if path.is_file():
        with np.load(path) as arrays:
            return motion_from_arrays(arrays), True
    motion = compute_reference(spec, params)
    with storage.atomic_open(path, "wb") as stream:
        np.savez_compressed(stream, **motion_to_arrays(motion))  # type: ignore[arg-type]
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
    cache_dir: Path = REFERENCE_CACHE


def synth_job(
    video: Path,
    calibration: Path | None,
    *,
    duration_s: float,
    fps: float,
    seed: int,
    occluder: bool,
    tip_out: bool,
    image_size: tuple[int, int],
    reference_backend: str,
    motion: dict[str, Any] | None = None,
) -> SynthJob:
    """The job of ``whip synth``'s options: a pole crossing 0.25-0.4 s if ``occluder``, the camera
    1.5 m from the plane (the tip leaves the view) if ``tip_out``, else 2.1 m (the whole swing in view).

    ``motion`` holds the reference's start, drive and damping options (:class:`ReferenceParams`'s
    ``release_angle_deg``, ``sag_m``, ``base``, ``drive_amplitude_deg``, ``drive_frequency_hz``,
    ``kelvin_voigt_pa_s``); a driven base is drawn with a hub that turns with it (:func:`driven_scene`).
    """
    reference = ReferenceParams(backend=reference_backend, **(motion or {}))
    scene = SceneParams(fps=fps, seed=seed, occluder_s=(0.25, 0.4) if occluder else None)
    return SynthJob(
        video=video,
        calibration=calibration,
        duration_s=duration_s,
        scene=driven_scene(scene) if reference.base == "driven" else scene,
        reference=reference,
        image_size=image_size,
        distance_m=1.5 if tip_out else 2.1,
    )


DRIVEN_HUB_RADIUS_M = 0.05
"""The hub a driven whip is clamped in, drawn 5 cm in radius (a motor's flange): 23 px at the default
2.2 mm a pixel, so its arm's rings (:mod:`pipeline.hub`) are 7 to 19 px round."""

DRIVEN_HUB_ARM_M = 0.015
"""The arm painted on the hub, 1.5 cm wide: 7 px at 2.2 mm a pixel, several samples across at every ring."""


def driven_scene(scene: SceneParams) -> SceneParams:
    """A scene for a driven whip: the motor's hub drawn, with its arm turning with the drive."""
    return replace(
        scene,
        hub_radius_m=max(scene.hub_radius_m, DRIVEN_HUB_RADIUS_M),
        hub_arm_m=scene.hub_arm_m or DRIVEN_HUB_ARM_M,
    )


def encoder_file(video: Path) -> Path:
    """The drive's angles beside a driven synthetic video: ``<video>.encoder.csv`` (t_s, angle_deg)."""
    return Path(video).with_suffix(".encoder.csv")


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


def run_synth(job: SynthJob, config: Config) -> SynthOutcome:
    """Render a whip video with its truth table, and optionally a calibration folder."""
    started = time.perf_counter()
    if Path(job.video).suffix.lower() != ".mp4":
        raise ConfigError(f"{job.video}: the synthetic video must be an .mp4 file name")
    reference = replace(job.reference, duration_s=max(job.reference.duration_s, job.duration_s + 0.01))
    motion, cached = reference_motion(config.whip, reference, job.cache_dir)
    camera = synthetic.scene_camera(image_size=job.image_size, distance_m=job.distance_m)
    anchor = synthetic.scene_anchor(camera)
    hub_angle = None
    if reference.base == "driven":

        def hub_angle(t_s: float) -> float:
            return float(base_angle_rad(config.whip, reference, np.array([t_s]))[0])

    frames = synthetic.render_whip_video(
        camera, config.whip, motion, job.scene, job.duration_s, anchor=anchor, hub_angle=hub_angle
    )
    with storage.atomic_path(job.video) as temporary:
        count = write_video(temporary, frames, job.scene.fps)
    truth = synthetic.truth_tracks(camera, config.whip, motion, job.scene, job.duration_s, anchor=anchor)
    truth_path, metadata_path = truth_files(job.video)
    storage.write_table(truth_path, station_table(truth))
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
        "anchor": anchor_to_json(anchor, camera),
        "whip": asdict(config.whip),
        "version": __version__,
    }
    storage.write_json(metadata_path, metadata)
    if reference.base == "driven":
        drive = reference_drive(config.whip, reference)
        encoder = pd.DataFrame({"t_s": drive.t_s, "angle_deg": np.degrees(drive.angle_rad)})
        storage.write_table(encoder_file(job.video), encoder)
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
    layout = CalibrationFolder(folder)
    poses = list(board_scenes.board_view_poses(camera, board, count, rng=rng))
    images = board_scenes.render_boards(
        camera, board, [*poses, (plane.rotation, plane.translation_m)], supersample=2, rng=rng
    )
    for index, image in enumerate(images[:-1]):
        _, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        storage.write_bytes(layout.views_dir / f"view{index:02d}.jpg", encoded.tobytes())
    _, encoded = cv2.imencode(".png", images[-1])
    storage.write_bytes(layout.plane, encoded.tobytes())
    comment = "Synthetic board written by whip synth: the truth camera is in ../../videos/*.truth.json"
    storage.write_bytes(layout.board, board_to_toml(board, comment=comment).encode())


# ---------------------------------------------------------------- a synthetic study


@dataclass(frozen=True)
class SynthStudyJob:
    """What ``whip batch --synth`` was asked to render: whips of several lengths, each filmed a few times.

    Attributes
    ----------
    folder : Path
        Where the study goes: videos/ (with each video's truth), calibration/, configs/, whip.toml and
        videos.csv.
    lengths_m : tuple of float
        The whips' lengths; each is the study whip ([whip] of the config) cut to that length (its mass
        scales with it), filmed from one camera position, so one calibration serves every video.
    repeats : int
        Videos per length; each repeat has its own noise, flicker and release instant (within a frame).
    duration_s : float
        Seconds filmed after release.
    orders : tuple of int
        The study's ``[fit] orders``.
    window_s : float
        The study's ``[fit] window_s`` (at most ``duration_s``).
    seed : int
        Scene parameters are drawn from a generator with this seed.
    reference : ReferenceParams
        The reference motion of every length (its duration is extended to the clip's); recorded at
        2.4 kHz, which the 1 ms exposure's blur still resolves, to keep it quick.
    """

    folder: Path = SYNTH_STUDY
    lengths_m: tuple[float, ...] = (0.6, 0.8, 1.0)
    repeats: int = 2
    duration_s: float = 0.5
    fps: float = 240.0
    image_size: tuple[int, int] = (640, 360)
    orders: tuple[int, ...] = (4, 9)
    window_s: float = 0.45
    seed: int = 0
    reference: ReferenceParams = field(
        default_factory=lambda: ReferenceParams(duration_s=0.6, output_rate_hz=2400.0)
    )
    distance_m: float = 2.1
    calibration_views: int = 12
    cache_dir: Path = REFERENCE_CACHE

    def __post_init__(self) -> None:
        if not self.lengths_m or any(not 0.05 <= length <= 5.0 for length in self.lengths_m):
            raise ConfigError(f"synthetic study: lengths must be 0.05 to 5 m, got {self.lengths_m}")
        if self.repeats < 1 or not 0 < self.window_s <= self.duration_s:
            raise ConfigError(
                "synthetic study: expected at least one repeat and 0 < window_s <= duration_s, got "
                f"{self.repeats} repeats, window {self.window_s} s, duration {self.duration_s} s"
            )


@dataclass(frozen=True)
class SynthStudyOutcome:
    """What ``whip batch --synth`` wrote."""

    folder: Path
    table: Path
    config: Path
    videos: tuple[SynthOutcome, ...]
    wall_s: float


def study_video_name(length_m: float, repeat: int) -> str:
    """``L0.60-r1``: the video of the ``repeat``-th take (from 1) of the whip of ``length_m``."""
    return f"L{length_m:.2f}-r{repeat}"


def _study_config_text(job: SynthStudyJob) -> str:
    orders = ", ".join(str(order) for order in job.orders)
    return (
        "# The synthetic study's settings (written by whip batch --synth). Its whips are undamped\n"
        "# Cosserat rods, so the PRBM is fitted undamped; configs/ holds each whip's [whip] section.\n"
        "[simulation]\n"
        'damping = "off"\n\n'
        "[fit]\n"
        f"orders = [{orders}]\n"
        f"window_s = {job.window_s:g}\n"
        "# Each take is released at a random instant within a frame, and the release found in the\n"
        "# footage is within about a frame of it: at 240 fps that shifts a fixed-release 4R K_theta by\n"
        "# a few per cent between repeats, more than its interval, so the release shift is fitted.\n"
        "fit_release_offset = true\n"
    )


def _whip_config_text(spec: WhipSpec) -> str:
    return (
        "# This whip: the study's whip cut to length, so its mass scales with the length.\n"
        "[whip]\n"
        f"length_m = {spec.length_m:g}\n"
        f"mass_kg = {spec.mass_kg:.6g}\n"
    )


def _reference_task(spec: WhipSpec, params: ReferenceParams, cache_dir: Path) -> bool:
    """Compute (or find) one whip's reference motion in the cache; whether it was cached."""
    return reference_motion(spec, params, cache_dir)[1]


def _run(executor: Executor | None, fn: Callable[..., Any], *args: Any) -> Future:
    """``fn(*args)`` on the executor, or here (as a finished future) without one."""
    if executor is not None:
        return executor.submit(fn, *args)
    future: Future = Future()
    future.set_result(fn(*args))
    return future


def run_synth_study(
    job: SynthStudyJob, config: Config, *, executor: Executor | None = None
) -> SynthStudyOutcome:
    """Render a synthetic study: each length's reference motion, then every video with its truth.

    The references (one per length) and then the videos are tasks of
    ``executor`` when one is given (``whip batch --synth`` gives its
    cluster's), else they run here in turn. The study's calibration folder,
    configs and table are written here.
    """
    started = time.perf_counter()
    folder = SynthStudyFolder(Path(job.folder).absolute())
    cache_dir = Path(job.cache_dir).absolute()  # workers may run elsewhere than here
    reference = replace(job.reference, duration_s=max(job.reference.duration_s, job.duration_s + 0.01))
    specs = {
        length: replace(
            config.whip, length_m=length, mass_kg=config.whip.mass_kg * length / config.whip.length_m
        )
        for length in job.lengths_m
    }
    for future in [_run(executor, _reference_task, spec, reference, cache_dir) for spec in specs.values()]:
        future.result()
    rng = np.random.default_rng(job.seed)
    renders, rows = [], []
    for length, spec in specs.items():
        for repeat in range(1, job.repeats + 1):
            name = study_video_name(length, repeat)
            scene = SceneParams(
                fps=job.fps, seed=int(rng.integers(2**31)), release_phase=float(rng.uniform(0.05, 0.95))
            )
            video_job = SynthJob(
                video=folder.video(name),
                calibration=None,
                duration_s=job.duration_s,
                scene=scene,
                reference=reference,
                image_size=job.image_size,
                distance_m=job.distance_m,
                cache_dir=cache_dir,
            )
            renders.append(_run(executor, run_synth, video_job, replace(config, whip=spec)))
            rows.append(
                {
                    "video": str(folder.video(name).relative_to(folder.root)),
                    "calibration": str(folder.calibration.relative_to(folder.root)),
                    "config": str(folder.whip_config(length).relative_to(folder.root)),
                    "length_m": length,
                    "repeat": repeat,
                }
            )
    camera = synthetic.scene_camera(image_size=job.image_size, distance_m=job.distance_m)
    write_synthetic_calibration(camera, folder.calibration, job.calibration_views, seed=job.seed)
    for length, spec in specs.items():
        storage.write_bytes(folder.whip_config(length), _whip_config_text(spec).encode())
    storage.write_bytes(folder.config, _study_config_text(job).encode())
    videos = tuple(future.result() for future in renders)
    storage.write_table(folder.table, pd.DataFrame(rows))  # last: a study table only names videos that exist
    return SynthStudyOutcome(
        folder=folder.root,
        table=folder.table,
        config=folder.config,
        videos=videos,
        wall_s=time.perf_counter() - started,
    )
