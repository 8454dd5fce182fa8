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
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.boards import BoardSpec, Detection, detect_board
from pipeline.camera import (
    CameraModel,
    Coverage,
    IntrinsicsUncertainty,
    ModelSelection,
    PlanePose,
    PlaneUncertainty,
    anchor_at,
    board_to_pixel,
    pixel_size_m,
    pixel_to_board,
)
from pipeline.config import DISTORTION_MODELS, CalibrationParams, DistortionModel
from pipeline.errors import PipelineError

_CALIBRATE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
OUTLIER_MODEL = "k1k2p1p2k3"  # OpenCV's default model judges the views before a model is chosen
# A whip shorter than 1/20 of the image diagonal, or longer than twice it, is not a whip one films
# to track (the README asks for the whole swing in view): the board's unit is wrong.
WHIP_SHARE_OF_DIAGONAL = (0.05, 2.0)
ROWS_VERTICAL_DEG = 45.0  # beyond this the plane view's rows run up the image: columns and rows swapped
ROWS_TILT_WARNING_DEG = 10.0  # world x follows the board's rows: a visibly tilted board tilts the world


class CalibrationError(PipelineError):
    """The board photographs cannot give a camera model; the message says why and what to do."""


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


@dataclass(frozen=True, eq=False)
class _Fit:
    """One calibrateCamera solution over a list of views."""

    model: DistortionModel
    rms_px: float
    camera_matrix: np.ndarray
    distortion: np.ndarray
    rvecs: tuple[np.ndarray, ...]
    tvecs: tuple[np.ndarray, ...]


# ---------------------------------------------------------------- detection and messages


def _suggest_sizes(gray: np.ndarray, board: BoardSpec) -> list[tuple[int, int]]:
    """Nearby pattern sizes that do match one image (cheap: a few fast checks)."""
    candidates = {(board.columns + dc, board.rows + dr) for dc in (-1, 0, 1) for dr in (-1, 0, 1)}
    candidates |= {(board.rows, board.columns), (board.columns - 1, board.rows - 1)}
    candidates.discard((board.columns, board.rows))
    matches = []
    for columns, rows in sorted(candidates):
        if min(columns, rows) < 2:
            continue
        if board.kind.quick_check(gray, board.resized(columns, rows)):
            matches.append((columns, rows))
    return matches


def _too_few_message(
    views: Mapping[str, np.ndarray],
    found: int,
    rejected: list[tuple[str, str]],
    board: BoardSpec,
    params: CalibrationParams,
    *,
    dropped: int = 0,
) -> str:
    """Why calibration cannot go on, with the pattern sizes that would match if the board is misdescribed."""
    missing = [name for name, reason in rejected if "not found" in reason]
    name = missing[0] if missing else sorted(views, key=natural_key)[0]
    suggestions = _suggest_sizes(views[name], board) if missing else []
    hint = (
        f"; {name} matches {', '.join(f'columns={c}, rows={r}' for c, r in suggestions)} in board.toml"
        if suggestions
        else ""
    )
    if not found:
        hint = hint or "; check columns and rows (inner corners, not squares) in board.toml"
        return f"the {board.describe()} was found in none of the {len(views)} views{hint}"
    if dropped:
        return (
            f"only {found - dropped} of {len(views)} views are usable (need {params.min_views}): "
            f"{dropped} had errors far above the rest{hint}; retake sharp photos of the whole board"
        )
    return (
        f"only {found} of {len(views)} views show the board (need {params.min_views}){hint}; "
        "add photos of the whole board in varied poses"
    )


def natural_key(name: str) -> list:
    """Sort key that puts Image2 before Image10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _check_sizes(views: Mapping[str, np.ndarray]) -> tuple[int, int]:
    sizes = {name: (image.shape[1], image.shape[0]) for name, image in views.items()}
    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        first = next(iter(sizes.items()))
        odd = next(name for name, size in sizes.items() if size != first[1])
        raise CalibrationError(
            f"views have different image sizes ({first[0]} is {first[1][0]}x{first[1][1]}, {odd} is "
            f"{sizes[odd][0]}x{sizes[odd][1]}); use photos from one camera at one resolution"
        )
    return distinct[0]


# ---------------------------------------------------------------- fitting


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


def _drop_outlier_views(
    board: BoardSpec,
    detections: dict[str, Detection],
    image_size: tuple[int, int],
    params: CalibrationParams,
) -> tuple[dict[str, Detection], list[tuple[str, str]]]:
    """Drop, one at a time, views whose RMS is far above the median of the others."""
    kept = dict(detections)
    dropped: list[tuple[str, str]] = []
    model = DISTORTION_MODELS[OUTLIER_MODEL]
    while len(kept) > 3:
        names = list(kept)
        rms = _per_view_rms(
            board, [kept[n] for n in names], _fit(board, list(kept.values()), image_size, model)
        )
        worst = int(np.argmax(rms))
        others = float(np.median(np.delete(rms, worst)))
        if rms[worst] <= params.outlier_factor * others:
            break
        dropped.append(
            (
                names[worst],
                f"reprojection error {rms[worst]:.2f} px, {rms[worst] / others:.1f}x the median view's "
                f"({others:.2f} px): blurred, misdetected or a moved board",
            )
        )
        del kept[names[worst]]
    return kept, dropped


def _folds(count: int, folds: int) -> list[np.ndarray]:
    folds = min(folds, count)
    return [np.arange(start, count, folds) for start in range(folds)]


def _held_out_square_errors(
    board: BoardSpec,
    detections: Sequence[Detection],
    image_size: tuple[int, int],
    model: DistortionModel,
    folds: list[np.ndarray],
) -> np.ndarray:
    """(V,) mean square residual of each view with the intrinsics fitted without its fold, px^2."""
    errors = np.zeros(len(detections))
    for held in folds:
        training = [d for i, d in enumerate(detections) if i not in set(held.tolist())]
        fit = _fit(board, training, image_size, model)
        for index in held:
            _, _, residual = _solve_pose(board, detections[index], fit.camera_matrix, fit.distortion)
            errors[index] = float(np.mean(np.sum(residual**2, axis=1)))
    return errors


def select_model(
    board: BoardSpec,
    detections: Sequence[Detection],
    image_size: tuple[int, int],
    params: CalibrationParams,
) -> ModelSelection:
    """Choose the distortion model by held-out reprojection error (see the module's docstring)."""
    folds = _folds(len(detections), params.holdout_folds)
    weights = np.array([len(d.ids) for d in detections], float)
    held: dict[str, np.ndarray] = {}
    training: dict[str, float] = {}
    failed: list[str] = []
    for name in params.distortion_models:
        model = DISTORTION_MODELS[name]
        try:
            held[name] = _held_out_square_errors(board, detections, image_size, model, folds)
            training[name] = _fit(board, detections, image_size, model).rms_px
        except CalibrationError:
            failed.append(name)  # a model too rich for these views: it cannot be chosen
            held.pop(name, None)
    if not held:
        raise CalibrationError(
            f"no distortion model ({', '.join(params.distortion_models)}) could be fitted to "
            f"{len(detections)} views; add views of the board in varied, tilted poses"
        )
    means = {name: float(np.mean(errors)) for name, errors in held.items()}
    best = min(means, key=means.__getitem__)
    standard_error = {}
    for name, errors in held.items():
        difference = errors - held[best]
        standard_error[name] = (
            float(np.std(difference, ddof=1) / math.sqrt(len(difference))) if len(difference) > 1 else 0.0
        )
    chosen = next(name for name in held if means[name] - means[best] <= standard_error[name])
    held_rms = {name: math.sqrt(float(np.sum(e * weights) / np.sum(weights))) for name, e in held.items()}
    folds_text = "leave-one-view-out" if len(folds) == len(detections) else f"{len(folds)}-fold over views"
    if chosen == best:
        reason = f"lowest held-out error ({folds_text}) of {', '.join(held)}"
    else:
        reason = (
            f"within one standard error of {best}'s held-out error ({folds_text}) with fewer coefficients"
        )
    if failed:
        reason += f"; {', '.join(failed)} could not be fitted"
    return ModelSelection(
        chosen=chosen,
        held_out_rms_px=held_rms,
        training_rms_px=training,
        standard_error_px2=standard_error,
        folds=len(folds),
        reason=reason,
    )


# ---------------------------------------------------------------- uncertainty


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


# ---------------------------------------------------------------- coverage


def coverage_map(
    image_size: tuple[int, int],
    detections: Sequence[Detection],
    residuals_px: Sequence[np.ndarray],
    cells_across: int,
) -> Coverage:
    """Corners, residuals and hull coverage in square cells (see :class:`pipeline.camera.Coverage`)."""
    width, height = image_size
    cell = width / cells_across
    rows, columns = math.ceil(height / cell), cells_across
    counts = np.zeros((rows, columns), np.int64)
    sums = np.zeros((rows, columns, 2))
    squares = np.zeros((rows, columns))
    hull_views = np.zeros((rows, columns), np.int64)
    row_index, column_index = np.mgrid[0:rows, 0:columns]
    centres = (np.stack([column_index, row_index], axis=-1) + 0.5) * cell - 0.5
    for detection, residual in zip(detections, residuals_px, strict=True):
        column = np.clip(np.floor((detection.image_px[:, 0] + 0.5) / cell).astype(int), 0, columns - 1)
        row = np.clip(np.floor((detection.image_px[:, 1] + 0.5) / cell).astype(int), 0, rows - 1)
        np.add.at(counts, (row, column), 1)
        np.add.at(sums, (row, column), residual)
        np.add.at(squares, (row, column), np.sum(residual**2, axis=1))
        hull = cv2.convexHull(detection.image_px.astype(np.float32))
        inside = [
            cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in centres.reshape(-1, 2)
        ]
        hull_views += np.array(inside).reshape(rows, columns)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts[..., None] > 0, sums / counts[..., None], np.nan)
        rms = np.where(counts > 0, np.sqrt(squares / np.maximum(counts, 1)), np.nan)
    return Coverage(cell_px=cell, counts=counts, mean_residual_px=mean, rms_residual_px=rms, views=hull_views)


# ---------------------------------------------------------------- the plane


def _plane_detection(
    gray: np.ndarray, camera: CameraModel, board: BoardSpec, params: CalibrationParams
) -> Detection:
    size = (gray.shape[1], gray.shape[0])
    if size != camera.image_size:
        raise CalibrationError(
            f"plane.png is {size[0]}x{size[1]} but the views are "
            f"{camera.image_size[0]}x{camera.image_size[1]}; "
            "take it with the same camera and resolution"
        )
    detection = detect_board(gray, board, params, orientation="image")
    if detection is None:
        raise CalibrationError(
            f"plane.png does not show the {board.describe()}; "
            "retake it with the whole board flat in the swing plane and in focus"
        )
    return detection


def _rows_angle_deg(camera: CameraModel, plane: PlanePose, board: BoardSpec) -> float:
    """Angle of the board's rows (board x) from the image's horizontal at the board's centre, degrees."""
    centre = board.object_points_m()[:, :2].mean(axis=0)
    ends = board_to_pixel(camera, np.array([centre, centre + np.array([board.square_m, 0.0])]))
    step = ends[1] - ends[0]
    return math.degrees(math.atan2(abs(step[1]), abs(step[0])))


def _check_rows(camera: CameraModel, plane: PlanePose, board: BoardSpec) -> list[str]:
    """Swapped columns and rows make the rows run up the plane view: say so; warn on a tilted board."""
    if board.columns == board.rows:
        return []
    angle = _rows_angle_deg(replace(camera, plane=plane), plane, board)
    if angle > ROWS_VERTICAL_DEG:
        raise CalibrationError(
            f"in plane.png the board's rows of {board.columns} points run {angle:.0f} degrees from "
            "horizontal: "
            f"columns and rows look swapped in board.toml (columns = {board.rows}, rows = {board.columns}), "
            "or hang the board with its rows horizontal"
        )
    if angle > ROWS_TILT_WARNING_DEG:
        return [
            f"the board's rows are {angle:.0f} degrees from the image's horizontal in plane.png: world x "
            "follows them, so level the board (or the camera) if gravity is to point along -y"
        ]
    return []


def _plane_pose(
    camera: CameraModel, board: BoardSpec, detection: Detection
) -> tuple[PlanePose, np.ndarray, np.ndarray]:
    rvec, tvec, residual = _solve_pose(board, detection, camera.camera_matrix, camera.distortion)
    rms = math.sqrt(float(np.mean(np.sum(residual**2, axis=1))))
    rotation, _ = cv2.Rodrigues(rvec)
    return PlanePose(rotation=rotation, translation_m=tvec.ravel(), plane_rms_px=rms), rvec, tvec


def _swing_region(
    camera: CameraModel, board: BoardSpec, radius_m: float | None
) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """Sample pixels of the region to judge, its tip-path pixels and outline: the swing area, or the board.

    The swing area is the half-disc of the whip's length below the pivot
    (the whip is released horizontal and falls), kept where it is in the image.
    """
    width, height = camera.image_size

    def in_image(pixels: np.ndarray) -> np.ndarray:
        ok = np.all(np.isfinite(pixels), axis=1)
        ok &= (
            (pixels[:, 0] >= 0)
            & (pixels[:, 0] <= width - 1)
            & (pixels[:, 1] >= 0)
            & (pixels[:, 1] <= height - 1)
        )
        return pixels[ok]

    if board.pivot_board_m is None or radius_m is None:
        grid = board.object_points_m()[:, :2].astype(float)
        pixels = in_image(board_to_pixel(camera, grid))
        hull = cv2.convexHull(pixels.astype(np.float32)).reshape(-1, 2).astype(float)
        return "plane board", pixels, np.empty((0, 2)), hull
    anchor = anchor_at(camera, np.asarray(board.pivot_board_m), "board")
    radius, angle = np.meshgrid(np.linspace(0.0, radius_m, 13)[1:], np.linspace(-math.pi, 0.0, 25))
    world = np.c_[(radius * np.cos(angle)).ravel(), (radius * np.sin(angle)).ravel()]
    arc = np.linspace(-math.pi, 0.0, 49)
    outline_world = np.r_[np.c_[radius_m * np.cos(arc), radius_m * np.sin(arc)], [[0.0, 0.0]]]
    to_board = lambda w: w @ anchor.world_axes_board + anchor.pivot_board_m  # noqa: E731
    pixels = in_image(board_to_pixel(camera, to_board(world)))
    tip = in_image(board_to_pixel(camera, to_board(outline_world[:-1])))
    outline = board_to_pixel(camera, to_board(outline_world))
    return "swing area", pixels, tip, outline[np.all(np.isfinite(outline), axis=1)]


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


def _check_scale(camera: CameraModel, board: BoardSpec, radius_m: float) -> None:
    """A board size in the wrong unit puts the plane at the wrong distance: the whip would not fit."""
    plane = camera.require_plane()
    if board.pivot_board_m is not None:
        where = board_to_pixel(camera, np.asarray(board.pivot_board_m, float).reshape(1, 2))[0]
    else:
        where = board_to_pixel(camera, board.object_points_m()[:, :2].mean(axis=0, keepdims=True))[0]
    width, height = camera.image_size
    if not np.all(np.isfinite(where)):
        where = np.array([width / 2.0, height / 2.0])
    whip_px = radius_m / pixel_size_m(camera, where)
    diagonal = math.hypot(width, height)
    low, high = WHIP_SHARE_OF_DIAGONAL
    if low * diagonal <= whip_px <= high * diagonal:
        return
    distance_m = float(np.linalg.norm(plane.translation_m))
    size_key = board.kind.size_key
    raise CalibrationError(
        f"board.toml: {size_key} = {1000 * board.square_m:g} puts the swing plane {distance_m:.3g} m from "
        f"the camera, where the {radius_m:g} m whip would be {whip_px:.0f} px long in the "
        f"{width}x{height} image (expected {low * diagonal:.0f} to {high * diagonal:.0f} px); "
        f"give {size_key} in millimetres"
    )


# ---------------------------------------------------------------- the stage


FALLBACK_PROBES = 3  # views the slower detectors try when the fast one found the board in none


def _detect_views(
    views: Mapping[str, np.ndarray],
    board: BoardSpec,
    params: CalibrationParams,
    progress: Callable[[int, int | None], None] | None = None,
) -> tuple[dict[str, Detection], list[tuple[str, str]]]:
    """Every view's points: the fast detector on all, then the slower fallbacks on those it missed.

    When the fast detector finds the board in no view at all, the fallbacks
    try a few views first: a board described with the wrong size is found by
    none of them, and trying every detector on every view would take seconds
    per view before saying so.
    """
    names = sorted(views, key=natural_key)
    found: dict[str, Detection] = {}
    for index, name in enumerate(names):
        detection = detect_board(views[name], board, params, tries="first")
        if detection is not None:
            found[name] = detection
        if progress is not None:
            progress(index + 1, len(names))
    missed = [name for name in names if name not in found]
    for index, name in enumerate(missed):
        if not found and index >= FALLBACK_PROBES:
            break
        if progress is not None:  # the slower detectors on the views the fast one missed
            progress(len(names) + index, len(names) + len(missed))
        detection = detect_board(views[name], board, params, tries="fallback")
        if detection is not None:
            found[name] = detection
    if progress is not None and missed:
        progress(len(names) + len(missed), len(names) + len(missed))
    detections = {name: found[name] for name in names if name in found}
    rejected = [(name, f"{board.describe()} not found") for name in names if name not in found]
    return detections, rejected


def _coverage_warnings(camera: CameraModel, board: BoardSpec, radius_m: float | None) -> list[str]:
    if camera.plane is None or camera.coverage is None:
        return []
    region, pixels, _, _ = _swing_region(camera, board, radius_m)
    if region != "swing area" or len(pixels) == 0:
        return []
    outside = ~camera.coverage.covered(pixels)
    if not outside.any():
        return []
    return [
        f"{100 * outside.mean():.0f} % of the swing area lies outside the image region the board views "
        f"covered (in the {_image_regions(pixels[outside], camera.image_size)}): the distortion there is "
        "extrapolated; add views with the board in those parts of the image"
    ]


def _image_regions(pixels: np.ndarray, image_size: tuple[int, int]) -> str:
    """Names of the image's thirds (e.g. "bottom left") holding at least a fifth of ``pixels``."""
    width, height = image_size
    column = np.clip((3 * pixels[:, 0] / width).astype(int), 0, 2)
    row = np.clip((3 * pixels[:, 1] / height).astype(int), 0, 2)
    names = [
        ["top left", "top", "top right"],
        ["left", "centre", "right"],
        ["bottom left", "bottom", "bottom right"],
    ]
    counts = np.zeros((3, 3))
    np.add.at(counts, (row, column), 1)
    order = np.argsort(counts.ravel())[::-1]
    chosen = [names[i // 3][i % 3] for i in order if counts.ravel()[i] >= 0.2 * len(pixels)]
    return ", ".join(chosen or [names[order[0] // 3][order[0] % 3]])


def calibrate_camera(
    views: Mapping[str, np.ndarray],
    board: BoardSpec,
    *,
    plane_view: np.ndarray | None = None,
    params: CalibrationParams | None = None,
    swing_radius_m: float | None = None,
    progress: Callable[[int, int | None], None] | None = None,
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
    detections, rejected = _detect_views(views, board, params, progress)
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


def plane_pose(
    gray: np.ndarray, camera: CameraModel, board: BoardSpec, params: CalibrationParams | None = None
) -> PlanePose:
    """Pose of the board lying in the swing plane (no uncertainty; see :func:`calibrate_camera`).

    Raises
    ------
    CalibrationError
        If the plane view has another image size or does not show the board.
    """
    params = CalibrationParams() if params is None else params
    plane, _, _ = _plane_pose(camera, board, _plane_detection(gray, camera, board, params))
    return plane
