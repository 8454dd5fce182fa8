"""``whip calibrate``: a calibration folder's photos -> camera.json."""

from __future__ import annotations

import contextlib
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline import storage
from pipeline.board_toml import board_from_toml
from pipeline.boards import BoardError, BoardSpec, Detection, Tries, detect_board, detection_settings
from pipeline.calibrate import CalibrationError, calibrate_camera
from pipeline.calibrate.views import Detector
from pipeline.camera import CameraError, CameraModel, anchor_at, pivot_pixel, pixel_size_m
from pipeline.camera_json import camera_from_json, camera_to_json
from pipeline.config import CalibrationParams, Config
from pipeline.jobs.cache import content_key
from pipeline.jobs.common import Progress, log, read_json
from pipeline.jobs.layout import CalibrationFolder


@dataclass(frozen=True)
class CalibrateJob:
    """What ``whip calibrate`` was asked to do.

    Attributes
    ----------
    folder : Path
        The calibration folder (board.toml, views/, optional plane.png).
    out : Path or None
        Where to write the camera model (default: camera.json in the folder).
    """

    folder: Path
    out: Path | None = None


@dataclass(frozen=True)
class CalibrateOutcome:
    """What ``whip calibrate`` wrote and found."""

    camera_path: Path
    camera: CameraModel
    warnings: tuple[str, ...]
    pixel_size_at_pivot_m: float | None


def load_board(path: Path) -> BoardSpec:
    """Read ``board.toml`` (pattern, columns, rows, square_mm or spacing_mm, optional pivot_mm)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(
            f"{path}: board.toml not found; describe the board (pattern, columns, rows, "
            "square_mm) in the calibration folder"
        )
    try:
        return board_from_toml(path.read_text(encoding="utf-8"), source=str(path))
    except UnicodeDecodeError as error:
        raise CalibrationError(f"{path}: not a text file ({error})") from None
    except BoardError as error:
        raise CalibrationError(str(error)) from None


def read_gray(path: Path) -> np.ndarray:
    """Read an image as 8-bit grey, or say clearly that it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None or image.size == 0:
        raise CalibrationError(f"{path}: cannot read this image; replace or remove the file")
    return image


def detection_cache_dir() -> Path:
    """Where each photo's board points are kept between runs (the user's cache, ``detections/``)."""
    return storage.user_cache_dir("detections")


def remembering_detector(directory: Path) -> Detector:
    """A board detector that keeps each photo's result (points, or not found) in ``directory``.

    Finding the board is most of a calibration's time (``findChessboardCornersSB`` takes a quarter of
    a second or more a photo, the fallbacks seconds on a miss), and a calibration is run again on the
    same photos whenever a setting changes. The key is the image's pixels, the board, the settings
    detection reads (:data:`pipeline.boards.DETECTION_SETTINGS`) and the package's code
    (:func:`pipeline.jobs.cache.content_key`), so a result is reused only where detecting again would
    give the same. A cache that cannot be read or written costs a detection, never an error.
    """

    def detect(gray: np.ndarray, board: BoardSpec, params: CalibrationParams, tries: Tries):
        pixels = hashlib.sha256(np.ascontiguousarray(gray).tobytes()).hexdigest()
        settings = detection_settings(params)
        key = content_key("detection", pixels, gray.shape, asdict(board), settings, tries)
        path = directory / f"{key}.json"
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, BoardError):
            return _detection_from_json(json.loads(path.read_text(encoding="utf-8")))
        detection = detect_board(gray, board, params, tries=tries)
        try:
            directory.mkdir(parents=True, exist_ok=True)
            storage.write_json(path, _detection_to_json(detection))
        except (OSError, storage.StorageError) as error:
            log.debug("board detections not cached: %s", error)
        return detection

    return detect


def _detection_to_json(detection: Detection | None) -> dict:
    if detection is None:
        return {"found": False}
    points = {"image_px": detection.image_px.tolist(), "ids": detection.ids.tolist()}
    return {"found": True, **points, "window_px": detection.window_px}


def _detection_from_json(saved: dict) -> Detection | None:
    if saved["found"] is False:
        return None
    return Detection(np.asarray(saved["image_px"], float), np.asarray(saved["ids"]), int(saved["window_px"]))


def run_calibrate(job: CalibrateJob, config: Config, *, progress: Progress | None = None) -> CalibrateOutcome:
    """Calibrate from the folder's photos with ``config.calibrate``; write camera.json.

    ``progress(done, total)`` is called as the views are searched for the board.
    """
    folder = CalibrationFolder(job.folder)
    if not folder.root.is_dir():
        raise CalibrationError(f"{folder.root}: calibration folder not found")
    board = load_board(folder.board)
    files = folder.view_files()
    if not files:
        raise CalibrationError(
            f"{folder.views_dir}: no board photos found; add {config.calibrate.min_views + 2} or more "
            "photos of the board in varied poses (png or jpg)"
        )
    views = {p.name: read_gray(p) for p in files}
    plane = read_gray(folder.plane) if folder.plane.is_file() else None
    calibration = calibrate_camera(
        views,
        board,
        plane_view=plane,
        params=config.calibrate,
        swing_radius_m=config.whip.length_m,
        progress=progress,
        detect=remembering_detector(detection_cache_dir()),
    )
    camera_path = Path(job.out) if job.out is not None else folder.camera
    storage.write_json(camera_path, camera_to_json(calibration.camera))
    pixel_size = None
    if calibration.camera.plane is not None and board.pivot_board_m is not None:
        anchor = anchor_at(calibration.camera, np.asarray(board.pivot_board_m), "board")
        pixel_size = pixel_size_m(calibration.camera, pivot_pixel(calibration.camera, anchor))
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
        path = CalibrationFolder(path).camera
    if not path.is_file():
        raise CameraError(
            f"{path}: camera model not found; run whip calibrate on the calibration folder first"
        )
    return camera_from_json(read_json(path, "recalibrate to rewrite it"))


def calibration_hashes(folder: Path) -> dict[str, str]:
    """SHA-256 of every input file of a calibration folder, by path relative to it."""
    root = CalibrationFolder(folder)
    return {str(p.relative_to(root.root)): storage.file_sha256(p) for p in root.input_files()}
