"""Calibration board views rendered through a known camera (ground truth for calibration's tests).

Every pattern of the board registry (chessboard, asymmetric circles, ChArUco)
is rendered by mapping every output (sub-)pixel through the inverse camera to
the board's plane (undistort, cast the ray, intersect), so lens distortion and
perspective are exact rather than drawn approximately; with optical blur,
sensor noise and uneven lighting, in poses drawn at random over wide ranges
(steep, spun, partly out of view). Deterministic from a seed; writing the
images to disk is the jobs' work. Whip scenes are :mod:`pipeline.synthetic`'s.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.boards import BoardSpec
from pipeline.camera import (
    CameraModel,
    PlanePose,
    pixel_rays,
    rays_to_board,
)
from pipeline.errors import PipelineError


class SceneError(PipelineError):
    """The scene cannot be rendered as asked."""


BACKGROUND_GREY = 0.45
BOARD_MARGIN_SQUARES = 1.0  # white border around the pattern, in squares


def _board_intensity(
    board: BoardSpec, xy_m: np.ndarray, background: np.ndarray | float = BACKGROUND_GREY
) -> np.ndarray:
    """Reflectance (0 black .. 1 white) at board points (M, 2) (NaN: off the plane).

    ``background`` (a value, or one per point) is what lies off the board.
    """
    x, y = xy_m[:, 0] / board.square_m, xy_m[:, 1] / board.square_m
    (x0, x1), (y0, y1) = board.kind.extent_squares(board.columns, board.rows)
    margin = BOARD_MARGIN_SQUARES
    on_board = (x > x0 - margin) & (x < x1 + margin) & (y > y0 - margin) & (y < y1 + margin)
    value = np.where(on_board, 0.92, background)
    value = np.where(board.kind.dark(board, x, y), 0.08, value)
    return np.where(np.isnan(x), background, value)


def render_boards(
    camera: CameraModel,
    board: BoardSpec,
    poses: list[tuple[np.ndarray, np.ndarray]],
    *,
    supersample: int = 3,
    noise_sigma: float = 1.0,
    blur_sigma_px: float = 0.0,
    shading: float = 0.0,
    jitter: bool = False,
    background: np.ndarray | None = None,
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
    blur_sigma_px : float
        Standard deviation of a Gaussian optical blur (the lens's point
        spread), pixels; 0 for none.
    shading : float
        Peak relative change of a linear illumination gradient across the
        image, in a random direction per photo (0: even lighting).
    jitter : bool
        Place each sample at random within its cell of the pixel (stratified
        sampling) instead of at the cell's centre. A regular grid of samples
        sees an edge parallel to the pixel rows move in steps of
        1/``supersample`` px, which biases sub-pixel corners by up to a
        tenth of a pixel on a frontal board; jittered samples make that an
        unbiased noise.
    background : (H, W) float, optional
        Reflectance (0..1) of what is behind the board, e.g. a photograph
        (scikit-image's ``brick()``) for a wall that is not smooth noise;
        a uniform grey by default.
    rng : numpy.random.Generator

    Returns
    -------
    list of (H, W) uint8
    """
    width, height = camera.image_size
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    rows, columns = np.mgrid[0:height, 0:width]

    def cell_jitter() -> np.ndarray:
        if not jitter:
            return np.zeros(rows.size)
        return rng.uniform(-0.5, 0.5, rows.size) / supersample

    # The rays depend on the camera only: undistort once, intersect per pose.
    rays = [
        pixel_rays(camera, np.c_[columns.ravel() + dx + cell_jitter(), rows.ravel() + dy + cell_jitter()])
        for dy in offsets
        for dx in offsets
    ]
    images = []
    for rotation, translation in poses:
        pose = PlanePose(rotation=rotation, translation_m=translation, plane_rms_px=0.0)
        behind = BACKGROUND_GREY if background is None else np.asarray(background, float).reshape(-1)
        total = sum(_board_intensity(board, rays_to_board(pose, sample), behind) for sample in rays)
        image = 255.0 * np.asarray(total).reshape(height, width) / len(rays)
        if shading > 0:
            angle = rng.uniform(0.0, 2.0 * np.pi)
            ramp = (np.cos(angle) * (columns / width - 0.5) + np.sin(angle) * (rows / height - 0.5)) * 2.0
            image = image * (1.0 + shading * ramp * rng.uniform(0.5, 1.0))
        if blur_sigma_px > 0:
            image = np.asarray(cv2.GaussianBlur(image, (0, 0), blur_sigma_px), np.float64)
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
    (The bundled sample's views come from this; :func:`random_board_poses`
    draws harder ones.)
    """
    width, height = camera.image_size
    fx, fy = camera.camera_matrix[0, 0], camera.camera_matrix[1, 1]
    cx, cy = camera.camera_matrix[0, 2], camera.camera_matrix[1, 2]
    low, high = _board_outline_m(board)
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


def _board_outline_m(board: BoardSpec) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners of the printed board with its white margin, board frame, metres."""
    (x0, x1), (y0, y1) = board.kind.extent_squares(board.columns, board.rows)
    margin = BOARD_MARGIN_SQUARES
    low = np.array([x0 - margin, y0 - margin]) * board.square_m
    high = np.array([x1 + margin, y1 + margin]) * board.square_m
    return low, high


def _axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    rotation, _ = cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) * angle_rad)
    return rotation


def random_board_poses(
    camera: CameraModel,
    board: BoardSpec,
    count: int,
    *,
    rng: np.random.Generator,
    tilt_max_rad: float = 1.0,
    spin_max_rad: float = np.pi,
    fill: tuple[float, float] = (0.45, 0.8),
    visible_share: float = 1.0,
    margin_px: float = 4.0,
    max_tries: int = 100_000,
):
    """Board poses drawn at random over wide ranges, as a hand-held board is photographed.

    Each pose: the board spun in its own plane by up to ``spin_max_rad``
    (upside down included), tilted by an angle drawn uniformly in [0,
    ``tilt_max_rad``] about a random in-plane axis, scaled to span a
    ``fill`` share of the image width (pinhole, at its centre), and centred
    anywhere in the image. Poses that do not show enough of the board are
    drawn again.

    Parameters
    ----------
    tilt_max_rad : float
        Steepest view (0: facing the camera).
    fill : (low, high)
        Range of the board's width over the image width.
    visible_share : float
        Share of the board's points that must be in the image, ``margin_px``
        inside its border (1: the whole board with its white margin).
    max_tries : int
        Draws before giving up (a :class:`SceneError` says the ranges are impossible).

    Yields
    ------
    (rotation (3, 3), translation_m (3,))
    """
    width, height = camera.image_size
    matrix = camera.camera_matrix
    low, high = _board_outline_m(board)
    outline = np.array([[low[0], low[1]], [high[0], low[1]], [high[0], high[1]], [low[0], high[1]]])
    # Dense outline and points: with distortion the border bends, so check along it.
    steps = np.linspace(0.0, 1.0, 12, endpoint=False)
    edges = np.vstack(
        [a + steps[:, None] * (b - a) for a, b in zip(outline, np.roll(outline, -1, 0), strict=True)]
    )
    points = board.object_points_m()[:, :2].astype(float)
    centre_board = np.r_[(low + high) / 2, 0.0]
    size_m = float(np.max(high - low))
    # Rays beyond the image's corners may fold back into it through the distortion polynomial: keep
    # only points whose pinhole position is within the image's own undistorted extent.
    corners_px = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], float)
    limit = 1.05 * float(np.max(np.abs(pixel_rays(camera, corners_px)[:, :2])))
    produced = tries = 0
    while produced < count:
        tries += 1
        if tries > max_tries:
            raise SceneError(
                f"no board pose found that shows {visible_share:.0%} of the board; widen the ranges"
            )
        spin = rng.uniform(-spin_max_rad, spin_max_rad)
        tilt = rng.uniform(0.0, tilt_max_rad)
        heading = rng.uniform(0.0, 2.0 * np.pi)
        rotation = _axis_angle(np.array([np.cos(heading), np.sin(heading), 0.0]), tilt) @ _axis_angle(
            np.array([0.0, 0.0, 1.0]), spin
        )
        depth = matrix[0, 0] * size_m / (rng.uniform(*fill) * width)
        u, v = rng.uniform(0.0, width), rng.uniform(0.0, height)
        centre_cam = (
            np.array([(u - matrix[0, 2]) / matrix[0, 0], (v - matrix[1, 2]) / matrix[1, 1], 1.0]) * depth
        )
        translation = centre_cam - rotation @ centre_board
        check = edges if visible_share >= 1.0 else points
        if _shown_share(camera, rotation, translation, check, limit, margin_px) < min(visible_share, 1.0):
            continue
        produced += 1
        yield rotation, translation


def _shown_share(
    camera: CameraModel,
    rotation: np.ndarray,
    translation: np.ndarray,
    board_m: np.ndarray,
    limit: float,
    margin_px: float,
) -> float:
    """Share of board points (M, 2) that the camera images inside its frame, ``margin_px`` from the border."""
    points_cam = np.c_[board_m, np.zeros(len(board_m))] @ rotation.T + translation
    if np.any(points_cam[:, 2] <= 0):
        return 0.0
    normalised = points_cam[:, :2] / points_cam[:, 2:]
    rvec, _ = cv2.Rodrigues(rotation)
    pixels, _ = cv2.projectPoints(
        np.c_[board_m, np.zeros(len(board_m))], rvec, translation, camera.camera_matrix, camera.distortion
    )
    pixels = pixels.reshape(-1, 2)
    width, height = camera.image_size
    inside = (
        (np.abs(normalised) <= limit).all(axis=1)
        & (pixels[:, 0] >= margin_px)
        & (pixels[:, 0] <= width - 1 - margin_px)
        & (pixels[:, 1] >= margin_px)
        & (pixels[:, 1] <= height - 1 - margin_px)
    )
    return float(inside.mean())
