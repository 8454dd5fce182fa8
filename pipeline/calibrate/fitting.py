"""One ``calibrateCamera`` solution and what is computed from it: the private fit record shared by the
stage's parts, residuals, a board's pose with known intrinsics, per-view errors, and the stage's error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.boards import BoardSpec, Detection
from pipeline.config import DistortionModel
from pipeline.errors import PipelineError

_CALIBRATE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class CalibrationError(PipelineError):
    """The board photographs cannot give a camera model; the message says why and what to do."""


@dataclass(frozen=True, eq=False)
class _Fit:
    """One calibrateCamera solution over a list of views."""

    model: DistortionModel
    rms_px: float
    camera_matrix: np.ndarray
    distortion: np.ndarray
    rvecs: tuple[np.ndarray, ...]
    tvecs: tuple[np.ndarray, ...]


def _flags(model: DistortionModel) -> int:
    flags = 0
    for name in model.opencv_flags:
        flags |= int(getattr(cv2, name))
    return flags


def _object_points(board: BoardSpec, detection: Detection) -> np.ndarray:
    return board.object_points_m()[detection.ids].reshape(-1, 1, 3)


def _image_points(detection: Detection) -> np.ndarray:
    return detection.image_px.astype(np.float32).reshape(-1, 1, 2)


def _fit(
    board: BoardSpec, detections: Sequence[Detection], image_size: tuple[int, int], model: DistortionModel
) -> _Fit:
    try:
        rms, matrix, distortion, rvecs, tvecs = cv2.calibrateCamera(
            [_object_points(board, d) for d in detections],
            [_image_points(d) for d in detections],
            image_size,
            None,
            None,
            flags=_flags(model),
            criteria=_CALIBRATE_CRITERIA,
        )
    except cv2.error as error:
        raise CalibrationError(
            f"OpenCV could not fit the {model.name} model to {len(detections)} views "
            f"({str(error).strip().splitlines()[-1]}); add views of the board in varied, tilted poses"
        ) from None
    if not np.all(np.isfinite(matrix)) or not np.all(np.isfinite(distortion)):
        raise CalibrationError(
            f"the {model.name} model diverged on {len(detections)} views; add views of the board in varied, "
            "tilted poses"
        )
    coefficients = np.asarray(distortion, float).ravel()[: len(model.coefficients)]
    return _Fit(model, float(rms), matrix, coefficients, tuple(rvecs), tuple(tvecs))


def _residuals(
    board: BoardSpec, detection: Detection, matrix: np.ndarray, distortion: np.ndarray, rvec, tvec
) -> np.ndarray:
    """(M, 2) projected - detected, pixels."""
    projected, _ = cv2.projectPoints(_object_points(board, detection), rvec, tvec, matrix, distortion)
    return projected.reshape(-1, 2) - detection.image_px


def _solve_pose(
    board: BoardSpec, detection: Detection, matrix: np.ndarray, distortion: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board pose in one view with known intrinsics: (rvec, tvec, residuals (M, 2)).

    IPPE gives both poses a planar target allows; each is refined by
    Levenberg-Marquardt and the one that fits better is kept.
    """
    obj, img = _object_points(board, detection), _image_points(detection)
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, matrix, distortion, flags=cv2.SOLVEPNP_IPPE)
    best: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    for rvec, tvec in zip(rvecs, tvecs, strict=True):
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, matrix, distortion, rvec, tvec)
        residual = _residuals(board, detection, matrix, distortion, rvec, tvec)
        if best is None or np.sum(residual**2) < np.sum(best[2] ** 2):
            best = (rvec, tvec, residual)
    if best is None:
        raise CalibrationError("a board pose could not be solved; retake the view")
    return best


def _per_view_rms(board: BoardSpec, detections: Sequence[Detection], fit: _Fit) -> np.ndarray:
    return np.array(
        [
            math.sqrt(
                float(np.mean(np.sum(_residuals(board, d, fit.camera_matrix, fit.distortion, r, t) ** 2, 1)))
            )
            for d, r, t in zip(detections, fit.rvecs, fit.tvecs, strict=True)
        ]
    )
