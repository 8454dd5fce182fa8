"""``whip synth``: a rendered whip video with its truth, and a calibration folder for it."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from pipeline import __version__, storage, synthetic
from pipeline.boards import board_to_toml
from pipeline.camera import CameraModel
from pipeline.camera_json import anchor_to_json, camera_to_json
from pipeline.config import Config, ConfigError, WhipSpec
from pipeline.jobs.layout import REFERENCE_CACHE, CalibrationFolder, truth_files
from pipeline.reference import (
    ReferenceMotion,
    ReferenceParams,
    compute_reference,
    motion_from_arrays,
    motion_to_arrays,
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
) -> SynthJob:
    """The job of ``whip synth``'s options: a pole crossing 0.25-0.4 s if ``occluder``, the camera
    1.5 m from the plane (the tip leaves the view) if ``tip_out``, else 2.1 m (the whole swing in view)."""
    return SynthJob(
        video=video,
        calibration=calibration,
        duration_s=duration_s,
        scene=SceneParams(fps=fps, seed=seed, occluder_s=(0.25, 0.4) if occluder else None),
        reference=ReferenceParams(backend=reference_backend),
        image_size=image_size,
        distance_m=1.5 if tip_out else 2.1,
    )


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
    frames = synthetic.render_whip_video(
        camera, config.whip, motion, job.scene, job.duration_s, anchor=anchor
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
    poses = list(synthetic.board_view_poses(camera, board, count, rng=rng))
    images = synthetic.render_boards(
        camera, board, [*poses, (plane.rotation, plane.translation_m)], supersample=2, rng=rng
    )
    for index, image in enumerate(images[:-1]):
        _, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        storage.write_bytes(layout.views_dir / f"view{index:02d}.jpg", encoded.tobytes())
    _, encoded = cv2.imencode(".png", images[-1])
    storage.write_bytes(layout.plane, encoded.tobytes())
    comment = "Synthetic board written by whip synth: the truth camera is in ../../videos/*.truth.json"
    storage.write_bytes(layout.board, board_to_toml(board, comment=comment).encode())
