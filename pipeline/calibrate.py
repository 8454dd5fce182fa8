"""Camera calibration from board photographs (pure stage: arrays in, record out).

Recipe
------
* Chessboard: ``findChessboardCorners`` (adaptive threshold, normalised
  image), then ``cornerSubPix`` with a half-window of 15 % of the board's
  square size in pixels (at least 2, at most 15): a fixed tutorial window of
  11 (half-size) doubles the RMS when squares are small.
* Asymmetric circle grid: ``findCirclesGrid`` (its blob centres need no
  refinement).
* ``calibrateCamera`` with OpenCV's five-parameter distortion model, then the
  plane view's pose by ``solvePnP`` (iterative, refined by Levenberg-Marquardt).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.boards import BoardSpec, detect_board
from pipeline.camera import CameraModel, PlanePose
from pipeline.config import CalibrationParams
from pipeline.errors import PipelineError

_CALIBRATE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class CalibrationError(PipelineError):
    """The board photographs cannot give a camera model; the message says why and what to do."""


@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated camera and the warnings the user should see."""

    camera: CameraModel
    warnings: tuple[str, ...]


def _suggest_sizes(gray: np.ndarray, board: BoardSpec) -> list[tuple[int, int]]:
    """Nearby pattern sizes that do match one image (cheap: a few fast checks)."""
    candidates = {(board.columns + dc, board.rows + dr) for dc in (-1, 0, 1) for dr in (-1, 0, 1)}
    candidates |= {(board.rows, board.columns), (board.columns - 1, board.rows - 1)}
    candidates.discard((board.columns, board.rows))
    matches = []
    for columns, rows in sorted(candidates):
        if min(columns, rows) < 2:
            continue
        if board.kind.quick_check(gray, (columns, rows)):
            matches.append((columns, rows))
    return matches


def _too_few_message(views, detections, rejected, board: BoardSpec, params: CalibrationParams) -> str:
    """Why calibration cannot go on, with the pattern sizes that would match if the board is misdescribed."""
    name = rejected[0][0] if rejected else sorted(views)[0]
    suggestions = _suggest_sizes(views[name], board) if rejected else []
    hint = (
        f"; {name} matches {', '.join(f'columns={c}, rows={r}' for c, r in suggestions)} in board.toml"
        if suggestions
        else ""
    )
    if not detections:
        hint = hint or "; check columns and rows (inner corners, not squares) in board.toml"
        found_in = f"was found in none of the {len(views)} views"
        return f"the {board.columns}x{board.rows} {board.pattern} {found_in}{hint}"
    return (
        f"only {len(detections)} of {len(views)} views show the board (need {params.min_views}){hint}; "
        "add photos of the whole board in varied poses"
    )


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


def calibrate_camera(
    views: Mapping[str, np.ndarray],
    board: BoardSpec,
    *,
    plane_view: np.ndarray | None = None,
    params: CalibrationParams | None = None,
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

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationError
        No views, different image sizes, a pattern size that matches no view,
        fewer than ``min_views`` usable views, or a plane view without the board.
    """
    params = CalibrationParams() if params is None else params
    if not views:
        raise CalibrationError("no calibration views: put 8 or more photos of the board in views/")
    image_size = _check_sizes(views)
    detections: dict[str, np.ndarray] = {}
    rejected: list[tuple[str, str]] = []
    for name in sorted(views):
        points = detect_board(views[name], board, params)
        if points is None:
            rejected.append((name, f"{board.columns}x{board.rows} {board.pattern} not found"))
        else:
            detections[name] = points
    if len(detections) < params.min_views:
        raise CalibrationError(_too_few_message(views, detections, rejected, board, params))
    names = list(detections)
    object_points = [board.object_points_m()] * len(names)
    image_points = [detections[n].reshape(-1, 1, 2) for n in names]
    rms, camera_matrix, distortion, rvecs, tvecs = cv2.calibrateCamera(
        object_points, image_points, image_size, None, None, flags=0, criteria=_CALIBRATE_CRITERIA
    )
    per_view = {}
    for name, obj, img, rvec, tvec in zip(names, object_points, image_points, rvecs, tvecs, strict=True):
        projected, _ = cv2.projectPoints(obj, rvec, tvec, camera_matrix, distortion)
        per_view[name] = float(np.sqrt(np.mean(np.sum((projected - img) ** 2, axis=-1))))
    warnings = []
    if rms > params.rms_warning_px:
        worst = sorted(per_view, key=lambda name: per_view[name], reverse=True)[:3]
        warnings.append(
            f"reprojection RMS {rms:.2f} px is above {params.rms_warning_px:g} px; worst views: "
            + ", ".join(f"{n} ({per_view[n]:.2f} px)" for n in worst)
        )
    distortion = np.asarray(distortion, float).ravel()[:5]
    camera = CameraModel(
        image_size=image_size,
        camera_matrix=camera_matrix,
        distortion=distortion,
        rms_px=float(rms),
        board=board,
        per_view_rms_px=per_view,
        views_used=tuple(names),
        views_rejected=tuple(rejected),
    )
    if plane_view is not None:
        camera = replace(camera, plane=plane_pose(plane_view, camera, board, params))
    return Calibration(camera=camera, warnings=tuple(warnings))


def plane_pose(
    gray: np.ndarray, camera: CameraModel, board: BoardSpec, params: CalibrationParams | None = None
) -> PlanePose:
    """Pose of the board lying in the swing plane.

    Raises
    ------
    CalibrationError
        If the plane view has another image size or does not show the board.
    """
    size = (gray.shape[1], gray.shape[0])
    if size != camera.image_size:
        raise CalibrationError(
            f"plane.png is {size[0]}x{size[1]} but the views are "
            f"{camera.image_size[0]}x{camera.image_size[1]}; "
            "take it with the same camera and resolution"
        )
    points = detect_board(gray, board, params)
    if points is None:
        raise CalibrationError(
            f"plane.png does not show the {board.columns}x{board.rows} {board.pattern}; "
            "retake it with the whole board flat in the swing plane and in focus"
        )
    obj = board.object_points_m()
    ok, rvec, tvec = cv2.solvePnP(
        obj, points, camera.camera_matrix, camera.distortion, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:
        raise CalibrationError("the pose of the board in plane.png could not be solved; retake the photo")
    rvec, tvec = cv2.solvePnPRefineLM(obj, points, camera.camera_matrix, camera.distortion, rvec, tvec)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, camera.camera_matrix, camera.distortion)
    plane_rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - points) ** 2, axis=-1))))
    rotation, _ = cv2.Rodrigues(rvec)
    return PlanePose(rotation=rotation, translation_m=tvec.ravel(), plane_rms_px=plane_rms)
