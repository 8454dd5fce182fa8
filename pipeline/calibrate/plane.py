"""The swing plane: the plane view's board found and its pose solved, columns and rows checked against
the image, the board's unit checked against the whip's length, and the swing area to judge the plane over.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

from pipeline.boards import BoardSpec, Detection, detect_board
from pipeline.calibrate.fitting import CalibrationError, _solve_pose
from pipeline.camera import (
    CameraModel,
    PlanePose,
    anchor_at,
    board_to_pixel,
    pixel_size_m,
)
from pipeline.config import CalibrationParams

# A whip shorter than 1/20 of the image diagonal, or longer than twice it, is not a whip one films
# to track (the README asks for the whole swing in view): the board's unit is wrong.
WHIP_SHARE_OF_DIAGONAL = (0.05, 2.0)
ROWS_VERTICAL_DEG = 45.0  # beyond this the plane view's rows run up the image: columns and rows swapped
ROWS_TILT_WARNING_DEG = 10.0  # world x follows the board's rows: a visibly tilted board tilts the world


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
