"""Uncertainties: the intrinsics' standard deviations and correlations (Gauss-Newton normal matrix, poses
eliminated), and the standard uncertainty of a pixel mapped to the plane, propagated from them and the
plane view's corner noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from pipeline.boards import BoardSpec, Detection
from pipeline.calibrate.fitting import (
    _CALIBRATE_CRITERIA,
    CalibrationError,
    _Fit,
    _flags,
    _image_points,
    _object_points,
    _residuals,
)
from pipeline.calibrate.plane import _swing_region
from pipeline.camera import (
    CameraModel,
    IntrinsicsUncertainty,
    PlaneUncertainty,
    pixel_to_board,
)


def _normal_matrix_blocks(board: BoardSpec, detections: Sequence[Detection], fit: _Fit):
    """Gauss-Newton blocks: intrinsics (P x P), and per view the cross (P x 6) and pose (6 x 6) blocks."""
    size = 4 + len(fit.distortion)
    intrinsic = np.zeros((size, size))
    views = []
    for detection, rvec, tvec in zip(detections, fit.rvecs, fit.tvecs, strict=True):
        _, jacobian = cv2.projectPoints(
            _object_points(board, detection), rvec, tvec, fit.camera_matrix, fit.distortion
        )
        pose, intr = jacobian[:, :6], jacobian[:, 6 : 6 + size]
        intrinsic += intr.T @ intr
        views.append((intr.T @ pose, pose.T @ pose))
    return intrinsic, views


def intrinsics_covariance(
    board: BoardSpec, detections: Sequence[Detection], fit: _Fit, noise_px: float
) -> np.ndarray:
    """(P, P) covariance of (fx, fy, cx, cy, distortion...), the poses eliminated (Schur complement)."""
    intrinsic, views = _normal_matrix_blocks(board, detections, fit)
    reduced = intrinsic.copy()
    for cross, pose in views:
        reduced -= cross @ np.linalg.solve(pose, cross.T)
    return noise_px**2 * np.linalg.inv(reduced)


def _uncertainty(
    board: BoardSpec, detections: Sequence[Detection], fit: _Fit, image_size: tuple[int, int]
) -> IntrinsicsUncertainty:
    """The toolbox's standard deviations (calibrateCameraExtended) and the correlations."""
    size = 4 + len(fit.distortion)
    _, _, _, _, _, sigma_intrinsics, _, _ = cv2.calibrateCameraExtended(
        [_object_points(board, d) for d in detections],
        [_image_points(d) for d in detections],
        image_size,
        fit.camera_matrix.copy(),
        fit.distortion.copy(),
        flags=_flags(fit.model) | cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=_CALIBRATE_CRITERIA,
    )
    sigma = np.asarray(sigma_intrinsics, float).ravel()
    points = sum(len(d.ids) for d in detections)
    dof = 2 * points - size - 6 * len(detections)
    residual = sum(
        float(np.sum(_residuals(board, d, fit.camera_matrix, fit.distortion, r, t) ** 2))
        for d, r, t in zip(detections, fit.rvecs, fit.tvecs, strict=True)
    )
    noise_px = math.sqrt(residual / max(dof, 1))
    covariance = intrinsics_covariance(board, detections, fit, noise_px)
    scale = np.sqrt(np.diag(covariance))
    correlation = covariance / np.outer(scale, scale)
    return IntrinsicsUncertainty(
        sigma_matrix_px=sigma[:4], sigma_distortion=sigma[4:size], noise_px=noise_px, correlation=correlation
    )


def _mapping_jacobian(
    camera: CameraModel, pixels: np.ndarray, parameters: np.ndarray, steps: np.ndarray, unpack
) -> np.ndarray:
    """(M, 2, P) d(board point)/d(parameter) by central differences."""
    columns = []
    for index, step in enumerate(steps):
        shift = np.zeros_like(parameters)
        shift[index] = step
        ahead = pixel_to_board(unpack(camera, parameters + shift), pixels)
        behind = pixel_to_board(unpack(camera, parameters - shift), pixels)
        columns.append((ahead - behind) / (2.0 * step))
    return np.stack(columns, axis=-1)


def _with_intrinsics(camera: CameraModel, values: np.ndarray) -> CameraModel:
    fx, fy, cx, cy = values[:4]
    matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return replace(camera, camera_matrix=matrix, distortion=values[4:])


def _with_pose(camera: CameraModel, values: np.ndarray) -> CameraModel:
    rotation, _ = cv2.Rodrigues(values[:3].reshape(3, 1))
    plane = camera.require_plane()
    return replace(
        camera, plane=replace(plane, rotation=rotation, translation_m=values[3:], uncertainty=None)
    )


def mapping_sigma_mm(
    camera: CameraModel, board: BoardSpec, detection: Detection, pixels: np.ndarray, *, noise_px: float
) -> np.ndarray:
    """Radial standard uncertainty of pixels (M, 2) mapped to the plane, millimetres, (M,).

    Linear propagation: a board point x(u) mapped from pixel u depends on the
    intrinsics theta and the plane pose p, and p was solved from the plane
    view (``detection``) with theta, so dp = G dtheta + dp_noise with G =
    -(J_p^T J_p)^-1 J_p^T J_theta (the pose's normal equations) and
    cov(dp_noise) = s^2 (J_p^T J_p)^-1 (s = ``noise_px``, the corner noise).
    Then cov x = M cov(theta) M^T + D_p cov(dp_noise) D_p^T with M = D_theta
    + D_p G; D_theta and D_p by central differences of the mapping, steps of
    a hundredth of a standard deviation. "Radial" is sqrt(trace cov x).
    """
    plane = camera.require_plane()
    if camera.uncertainty is None:
        raise CalibrationError("the camera has no intrinsics uncertainty to propagate; recalibrate")
    covariance_theta = camera.uncertainty.covariance()
    rvec, _ = cv2.Rodrigues(plane.rotation)
    _, jacobian = cv2.projectPoints(
        _object_points(board, detection), rvec, plane.translation_m, camera.camera_matrix, camera.distortion
    )
    size = 4 + len(camera.distortion)
    j_pose, j_theta = jacobian[:, :6], jacobian[:, 6 : 6 + size]
    normal_pose = j_pose.T @ j_pose
    gain = -np.linalg.solve(normal_pose, j_pose.T @ j_theta)
    covariance_noise = noise_px**2 * np.linalg.inv(normal_pose)
    pixels = np.asarray(pixels, float).reshape(-1, 2)
    if len(pixels) == 0:
        return np.empty(0)
    k = camera.camera_matrix
    theta = np.r_[k[0, 0], k[1, 1], k[0, 2], k[1, 2], camera.distortion]
    pose = np.r_[rvec.ravel(), plane.translation_m]
    d_theta = _mapping_jacobian(
        camera, pixels, theta, 0.01 * np.sqrt(np.diag(covariance_theta)) + 1e-12, _with_intrinsics
    )
    d_pose = _mapping_jacobian(
        camera, pixels, pose, 0.01 * np.sqrt(np.diag(covariance_noise)) + 1e-12, _with_pose
    )
    through_theta = d_theta + d_pose @ gain
    covariance = through_theta @ covariance_theta @ np.swapaxes(through_theta, 1, 2)
    covariance += d_pose @ covariance_noise @ np.swapaxes(d_pose, 1, 2)
    return 1000.0 * np.sqrt(np.trace(covariance, axis1=1, axis2=2))


def plane_uncertainty(
    camera: CameraModel,
    board: BoardSpec,
    detection: Detection,
    *,
    noise_px: float,
    radius_m: float | None,
) -> PlaneUncertainty:
    """The pixel -> plane mapping's standard uncertainty over the swing area (or the plane board).

    See :func:`mapping_sigma_mm`; the swing area is the half-disc of radius
    ``radius_m`` below the pivot, within the image, and the tip's path its arc.
    """
    region, pixels, tip, outline = _swing_region(camera, board, radius_m)
    area = mapping_sigma_mm(camera, board, detection, pixels, noise_px=noise_px)
    tip_sigma = mapping_sigma_mm(camera, board, detection, tip, noise_px=noise_px)
    return PlaneUncertainty(
        region=region,
        radius_m=0.0 if region != "swing area" else float(radius_m or 0.0),
        max_mm=float(np.max(area)) if area.size else math.nan,
        median_mm=float(np.median(area)) if area.size else math.nan,
        tip_mm=float(np.max(tip_sigma)) if tip_sigma.size else math.nan,
        region_px=outline,
    )
