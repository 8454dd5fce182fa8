"""Synthetic scenes rendered through a known camera (ground truth for the tests).

Rendering maps every output (sub-)pixel through the inverse camera to the
plane of the object (undistort, cast the ray, intersect), so lens distortion
and perspective are exact rather than drawn approximately in the image.

This module so far renders calibration boards; the whip videos of the
synthetic-footage issue build on the same inverse mapping.
"""

from __future__ import annotations

import numpy as np

from pipeline.camera import BoardSpec, CameraModel, PlanePose, pixel_rays, rays_to_board

BACKGROUND_GREY = 0.45
BOARD_MARGIN_SQUARES = 1.0  # white border around the pattern, in squares


def _board_intensity(board: BoardSpec, xy_m: np.ndarray) -> np.ndarray:
    """Reflectance (0 black .. 1 white) of the board at board points (M, 2); NaN off the plane."""
    square = board.square_m
    x, y = xy_m[:, 0] / square, xy_m[:, 1] / square
    if board.pattern == "chessboard":
        extent_x, extent_y = (-1.0, board.columns), (-1.0, board.rows)
    else:
        extent_x, extent_y = (-1.0, 2.0 * (board.columns - 1) + 2.0), (-1.0, float(board.rows))
    margin = BOARD_MARGIN_SQUARES
    on_board = (
        (x > extent_x[0] - margin)
        & (x < extent_x[1] + margin)
        & (y > extent_y[0] - margin)
        & (y < extent_y[1] + margin)
    )
    value = np.where(on_board, 0.92, BACKGROUND_GREY)
    if board.pattern == "chessboard":
        in_pattern = (x > extent_x[0]) & (x < extent_x[1]) & (y > extent_y[0]) & (y < extent_y[1])
        dark = ((np.floor(x) + np.floor(y)) % 2 == 0) & in_pattern
    else:
        row = np.round(y)
        column = np.round((x - row % 2) / 2.0)
        centre_x, centre_y = 2.0 * column + row % 2, row
        valid = (row >= 0) & (row < board.rows) & (column >= 0) & (column < board.columns)
        dark = valid & ((x - centre_x) ** 2 + (y - centre_y) ** 2 < 0.4**2)
    value = np.where(dark, 0.08, value)
    return np.where(np.isnan(x), BACKGROUND_GREY, value)


def render_boards(
    camera: CameraModel,
    board: BoardSpec,
    poses: list[tuple[np.ndarray, np.ndarray]],
    *,
    supersample: int = 3,
    noise_sigma: float = 1.0,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Render grey photos of ``board`` at each pose (R, t) through ``camera``.

    Parameters
    ----------
    camera : CameraModel
        Intrinsics and distortion (its plane is ignored).
    board : BoardSpec
    poses : list of ((3, 3), (3,)) float64
        Board-to-camera rotation and translation (metres) of each photo.
    supersample : int
        Samples per pixel side, averaged (anti-aliasing over a box pixel).
    noise_sigma : float
        Gaussian sensor noise, grey levels.
    rng : numpy.random.Generator

    Returns
    -------
    list of (H, W) uint8
    """
    width, height = camera.image_size
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    rows, columns = np.mgrid[0:height, 0:width]
    # The rays depend on the camera only: undistort once, intersect per pose.
    rays = [
        pixel_rays(camera, np.c_[columns.ravel() + dx, rows.ravel() + dy]) for dy in offsets for dx in offsets
    ]
    images = []
    for rotation, translation in poses:
        pose = PlanePose(
            rotation=rotation,
            translation_m=translation,
            world_axes_board=np.eye(2),
            pivot_board_m=None,
            pivot_source="track",
            plane_rms_px=0.0,
        )
        total = sum(_board_intensity(board, rays_to_board(pose, sample)) for sample in rays)
        image = 255.0 * np.asarray(total).reshape(height, width) / len(rays)
        image += rng.normal(0.0, noise_sigma, image.shape)
        images.append(np.clip(np.round(image), 0, 255).astype(np.uint8))
    return images


def rotation_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation R = Rz(yaw) Ry(pitch) Rx(roll), (3, 3)."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll_rad, pitch_rad, yaw_rad) for f in (np.cos, np.sin))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def board_view_poses(camera: CameraModel, board: BoardSpec, count: int, *, rng: np.random.Generator):
    """Varied board poses that keep the whole board in view, for intrinsics.

    Yields (rotation (3, 3), translation_m (3,)) pairs: tilts up to about 35
    degrees about both board axes, the board filling 30-60 % of the width.
    """
    width, height = camera.image_size
    fx, fy = camera.camera_matrix[0, 0], camera.camera_matrix[1, 1]
    cx, cy = camera.camera_matrix[0, 2], camera.camera_matrix[1, 2]
    corners = board.object_points_m()[:, :2]
    low = corners.min(axis=0) - board.square_m * (1 + BOARD_MARGIN_SQUARES)
    high = corners.max(axis=0) + board.square_m * (1 + BOARD_MARGIN_SQUARES)
    outline = np.array([[low[0], low[1]], [high[0], low[1]], [low[0], high[1]], [high[0], high[1]]])
    size_m = high - low
    centre_board = np.r_[(low + high) / 2, 0.0]
    produced = 0
    while produced < count:
        rotation = rotation_from_euler(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3))
        fill = rng.uniform(0.25, 0.5)
        depth = fx * size_m[0] / (fill * width)
        u, v = rng.uniform(0.2, 0.8) * width, rng.uniform(0.2, 0.8) * height
        centre_cam = np.array([(u - cx) / fx * depth, (v - cy) / fy * depth, depth])
        translation = centre_cam - rotation @ centre_board
        points_cam = (rotation @ np.c_[outline, np.zeros(4)].T).T + translation
        if np.any(points_cam[:, 2] <= 0):
            continue
        image_x = fx * points_cam[:, 0] / points_cam[:, 2] + cx
        image_y = fy * points_cam[:, 1] / points_cam[:, 2] + cy
        if (
            image_x.min() < 10
            or image_x.max() > width - 10
            or image_y.min() < 10
            or image_y.max() > height - 10
        ):
            continue
        produced += 1
        yield rotation, translation
