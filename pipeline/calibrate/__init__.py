"""Camera calibration from board photographs (pure stage: arrays in, record out).

Recipe
------
1. **Detection** (:mod:`pipeline.boards`): chessboards by the sector-based
   ``findChessboardCornersSB`` (exhaustive, accurate) and the classic detector
   as the fallback, then ``cornerSubPix`` with a half-window of 20 % of the
   view's square side (capped inside one square); circle grids by
   ``findCirclesGrid``; ChArUco boards by ``cv2.aruco.CharucoDetector`` (part
   of the board may be out of view). Every view is labelled the same way.
2. **Outlier views**: with OpenCV's five-coefficient model, a view whose RMS
   is more than ``outlier_factor`` times the median view's is dropped (the
   worst first, then the rest refitted), with the reason.
3. **Distortion model** chosen by held-out error: each candidate is fitted
   to all views but one fold (views dealt round-robin into
   ``holdout_folds``), each held-out view's pose is solved with those
   intrinsics, and the held-out residuals are compared. The simplest model
   whose mean held-out square error is within one standard error (of the
   per-view differences) of the best is kept: extra coefficients must earn
   their place on views they did not see.
4. **Uncertainty**: ``calibrateCameraExtended``'s standard deviations of
   the intrinsics (the Matlab toolbox's, from the Gauss-Newton normal
   matrix and the residual variance); the correlations from the same
   normal matrix built here from ``projectPoints``' Jacobians.
5. **Coverage**: corners and residuals binned in square cells; a cell is
   covered when it lies inside the hull of some view's corners.
6. **Plane**: the plane view's pose (IPPE, refined by Levenberg-Marquardt),
   and the standard uncertainty of a pixel mapped to the plane, propagated
   from the intrinsics' covariance (through the pose solved with them) and
   the plane view's corner noise, over the whip's swing area.

Modules
-------
``fitting`` the fit record and poses; ``views`` detection over the views;
``selection`` outlier views and the model; ``uncertainty`` the intrinsics'
and the plane mapping's; ``coverage``; ``plane`` the plane's pose and checks.
This module is the stage's entry, :func:`calibrate_camera`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np

from pipeline.boards import BoardSpec, Detection
from pipeline.calibrate.coverage import _coverage_warnings, coverage_map
from pipeline.calibrate.fitting import CalibrationError, _fit, _residuals
from pipeline.calibrate.plane import (
    ROWS_TILT_WARNING_DEG,
    ROWS_VERTICAL_DEG,
    WHIP_SHARE_OF_DIAGONAL,
    _check_rows,
    _check_scale,
    _plane_detection,
    _plane_pose,
    plane_pose,
)
from pipeline.calibrate.selection import OUTLIER_MODEL, _drop_outlier_views, select_model
from pipeline.calibrate.uncertainty import (
    _uncertainty,
    intrinsics_covariance,
    mapping_sigma_mm,
    plane_uncertainty,
)
from pipeline.calibrate.views import (
    FALLBACK_PROBES,
    Detector,
    _check_sizes,
    _detect_views,
    _too_few_message,
    natural_key,
)
from pipeline.camera import CameraModel
from pipeline.config import DISTORTION_MODELS, CalibrationParams

__all__ = [
    "FALLBACK_PROBES",
    "OUTLIER_MODEL",
    "ROWS_TILT_WARNING_DEG",
    "ROWS_VERTICAL_DEG",
    "WHIP_SHARE_OF_DIAGONAL",
    "Calibration",
    "CalibrationError",
    "calibrate_camera",
    "coverage_map",
    "intrinsics_covariance",
    "mapping_sigma_mm",
    "natural_key",
    "plane_pose",
    "plane_uncertainty",
    "select_model",
]


@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated camera and the warnings the user should see.

    Attributes
    ----------
    camera : CameraModel
    warnings : tuple of str
    residuals_px : dict of str to (M, 2) float64
        Each used view's residual vectors (projected - detected), pixels.
    detections : dict of str to Detection
        Each used view's points.
    """

    camera: CameraModel
    warnings: tuple[str, ...]
    residuals_px: dict[str, np.ndarray]
    detections: dict[str, Detection]


def calibrate_camera(
    views: Mapping[str, np.ndarray],
    board: BoardSpec,
    *,
    plane_view: np.ndarray | None = None,
    params: CalibrationParams | None = None,
    swing_radius_m: float | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    detect: Detector | None = None,
) -> Calibration:
    """Calibrate intrinsics from board views and, optionally, the swing plane.

    Parameters
    ----------
    views : mapping of str to (H, W) uint8
        Grey photos of the board in varied poses, by file name.
    board : BoardSpec
    plane_view : (H, W) uint8, optional
        The board lying flat in the swing plane, rows horizontal.
    params : CalibrationParams, optional
    swing_radius_m : float, optional
        The whip's length: the swing area (for the plane's error and the
        coverage warning) and the check of the board's unit against the image.
    progress : callable (done, total), optional
        Called as the views are searched for the board (the stage's long part).
    detect : callable (gray, board, params, tries) -> Detection or None, optional
        Finds one view's points (default :func:`pipeline.boards.detect_board`); the job layer passes
        one that remembers each photo's points on disk.

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationError
        No views, different image sizes, a pattern size that matches no view,
        fewer than ``min_views`` usable views, a plane view without the board,
        columns and rows swapped, or a board size in the wrong unit.
    """
    params = CalibrationParams() if params is None else params
    if not views:
        raise CalibrationError(
            f"no calibration views: put {params.min_views} or more photos of the board in views/"
        )
    image_size = _check_sizes(views)
    detections, rejected = _detect_views(views, board, params, progress, detect)
    if len(detections) < params.min_views:
        raise CalibrationError(_too_few_message(views, len(detections), rejected, board, params))
    kept, dropped = _drop_outlier_views(board, detections, image_size, params)
    if len(kept) < params.min_views:
        raise CalibrationError(
            _too_few_message(views, len(detections), rejected, board, params, dropped=len(dropped))
        )
    names = list(kept)
    used = [kept[n] for n in names]
    selection = select_model(board, used, image_size, params)
    fit = _fit(board, used, image_size, DISTORTION_MODELS[selection.chosen])
    uncertainty = _uncertainty(board, used, fit, image_size)
    residuals = {
        name: _residuals(board, kept[name], fit.camera_matrix, fit.distortion, r, t)
        for name, r, t in zip(names, fit.rvecs, fit.tvecs, strict=True)
    }
    per_view = {name: math.sqrt(float(np.mean(np.sum(r**2, axis=1)))) for name, r in residuals.items()}
    camera = CameraModel(
        image_size=image_size,
        camera_matrix=fit.camera_matrix,
        distortion=fit.distortion,
        rms_px=fit.rms_px,
        board=board,
        per_view_rms_px=per_view,
        views_used=tuple(names),
        views_rejected=tuple(rejected + dropped),
        distortion_model=selection.chosen,
        uncertainty=uncertainty,
        model_selection=selection,
        coverage=coverage_map(image_size, used, [residuals[n] for n in names], params.coverage_cells),
    )
    warnings = _rms_warnings(camera, params) + [f"dropped {name}: {reason}" for name, reason in dropped]
    if board.pattern == "circles-asymmetric" and board.rows % 2 == 0:
        warnings.append(
            f"an asymmetric circle grid with an even number of rows ({board.rows}) looks the same turned "
            "half round: OpenCV numbers some views wrongly and they are refused; print one with odd rows"
        )
    if plane_view is not None:
        camera, plane_warnings = _with_plane(camera, board, plane_view, params, swing_radius_m)
        warnings += plane_warnings
    return Calibration(camera=camera, warnings=tuple(warnings), residuals_px=residuals, detections=kept)


def _rms_warnings(camera: CameraModel, params: CalibrationParams) -> list[str]:
    if camera.rms_px <= params.rms_warning_px:
        return []
    per_view = camera.per_view_rms_px
    worst = sorted(per_view, key=per_view.__getitem__, reverse=True)[:3]
    return [
        f"reprojection RMS {camera.rms_px:.2f} px is above {params.rms_warning_px:g} px; worst views: "
        + ", ".join(f"{n} ({per_view[n]:.2f} px)" for n in worst)
    ]


def _with_plane(
    camera: CameraModel,
    board: BoardSpec,
    plane_view: np.ndarray,
    params: CalibrationParams,
    swing_radius_m: float | None,
) -> tuple[CameraModel, list[str]]:
    detection = _plane_detection(plane_view, camera, board, params)
    plane, _, _ = _plane_pose(camera, board, detection)
    warnings = _check_rows(camera, plane, board)
    camera = replace(camera, plane=plane)
    if swing_radius_m is not None:
        _check_scale(camera, board, swing_radius_m)
    assert camera.uncertainty is not None
    dof = max(2 * len(detection.ids) - 6, 1)
    plane_noise = math.sqrt(plane.plane_rms_px**2 * 2 * len(detection.ids) / dof)
    # The plane view's own corners are noisier than the views' when it is far or blurred: take the larger.
    noise = max(camera.uncertainty.noise_px, plane_noise)
    uncertainty = plane_uncertainty(camera, board, detection, noise_px=noise, radius_m=swing_radius_m)
    camera = replace(camera, plane=replace(plane, uncertainty=uncertainty))
    if uncertainty.max_mm > params.plane_error_warning_mm:
        warnings.append(
            f"pixels map to the plane with up to {uncertainty.max_mm:.2f} mm standard uncertainty over the "
            f"{uncertainty.region} (above {params.plane_error_warning_mm:g} mm): add views with the board "
            "filling the image at steep angles, or use a larger plane board"
        )
    warnings += _coverage_warnings(camera, board, swing_radius_m)
    return camera, warnings
