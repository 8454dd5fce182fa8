from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.boards import BoardSpec
from pipeline.calibrate import CalibrationError, calibrate_camera
from pipeline.camera import CameraModel, PlanePose, board_anchor, pixel_to_world, world_to_pixel
from pipeline.config import CalibrationParams
from pipeline.synthetic import board_view_poses, render_boards, rotation_from_euler

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-left"
# OpenCV's published result for these 13 views (REFERENCE.md).
OPENCV_RMS_PX = 0.196334638034
OPENCV_MATRIX = (532.80992189, 532.93346422, 342.4952186, 233.8879292)
OPENCV_RMS_TOL_PX = 0.01  # OpenCV's own tolerance
MATRIX_L1_TOL_PX = 1.0  # OpenCV's own test allows 10
DEFAULT_RECIPE_RMS_PX = 0.25  # the project's window rule must not be worse than this on OpenCV's views
FOCAL_REL_TOL = 0.005  # synthetic fx, fy within 0.5 %
PLANE_ERROR_M = 0.5e-3  # pixel -> plane within 0.5 mm over the whip's region

OPENCV_BOARD = BoardSpec("chessboard", 9, 6, 1.0)


@pytest.fixture(scope="module")
def opencv_views():
    return {p.name: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(DATA.glob("left*.jpg"))}


def matrix_l1(camera: CameraModel) -> float:
    k = camera.camera_matrix
    return float(
        sum(abs(a - b) for a, b in zip((k[0, 0], k[1, 1], k[0, 2], k[1, 2]), OPENCV_MATRIX, strict=True))
    )


def test_opencv_recipe_reproduces_opencv_result(opencv_views):
    assert len(opencv_views) == 13
    calibration = calibrate_camera(opencv_views, OPENCV_BOARD, params=CalibrationParams(subpix_window_px=5))
    camera = calibration.camera
    assert len(camera.views_used) == 13 and not camera.views_rejected
    assert abs(camera.rms_px - OPENCV_RMS_PX) < OPENCV_RMS_TOL_PX
    assert matrix_l1(camera) < MATRIX_L1_TOL_PX


def test_default_recipe_is_at_least_as_good(opencv_views):
    camera = calibrate_camera(opencv_views, OPENCV_BOARD).camera
    assert camera.rms_px <= DEFAULT_RECIPE_RMS_PX
    assert matrix_l1(camera) < 3 * MATRIX_L1_TOL_PX
    assert set(camera.per_view_rms_px) == set(opencv_views)


def test_tutorial_window_is_worse(opencv_views):
    # The reason the window is sized from the squares: 11 (half-size) roughly doubles the RMS here.
    wide = calibrate_camera(opencv_views, OPENCV_BOARD, params=CalibrationParams(subpix_window_px=11)).camera
    assert wide.rms_px > 1.5 * OPENCV_RMS_PX


def test_high_rms_warns_naming_worst_views(opencv_views):
    calibration = calibrate_camera(opencv_views, OPENCV_BOARD, params=CalibrationParams(rms_warning_px=0.1))
    (warning,) = calibration.warnings
    worst = max(calibration.camera.per_view_rms_px, key=calibration.camera.per_view_rms_px.get)
    assert "worst views" in warning and worst in warning


def test_wrong_pattern_size_suggests_the_right_one(opencv_views):
    subset = dict(list(opencv_views.items())[:6])
    with pytest.raises(CalibrationError, match=r"columns=9, rows=6"):
        calibrate_camera(subset, BoardSpec("chessboard", 10, 6, 1.0))


def test_too_few_views(opencv_views):
    subset = dict(list(opencv_views.items())[:4])
    with pytest.raises(CalibrationError, match="only 4 of 4 views"):
        calibrate_camera(subset, OPENCV_BOARD)


def test_views_of_different_sizes(opencv_views):
    views = dict(opencv_views)
    views["small.png"] = cv2.resize(views["left01.jpg"], (320, 240))
    with pytest.raises(CalibrationError, match="different image sizes"):
        calibrate_camera(views, OPENCV_BOARD)


def test_plane_view_without_board(opencv_views):
    blank = np.full((480, 640), 128, np.uint8)
    with pytest.raises(CalibrationError, match=r"plane\.png does not show"):
        calibrate_camera(opencv_views, OPENCV_BOARD, plane_view=blank)


# ------------------------------------------------------------- synthetic truth

TRUTH_MATRIX = np.array([[1000.0, 0.0, 645.0], [0.0, 1003.0, 362.0], [0.0, 0.0, 1.0]])
TRUTH_DISTORTION = np.array([-0.18, 0.07, 0.0008, -0.0004, 0.0])
SYNTH_BOARD = BoardSpec("chessboard", 11, 7, 0.1, pivot_board_m=(0.5, -0.1))


@pytest.fixture(scope="module")
def synthetic_setup():
    rng = np.random.default_rng(7)
    truth = CameraModel(
        image_size=(1280, 720),
        camera_matrix=TRUTH_MATRIX,
        distortion=TRUTH_DISTORTION,
        rms_px=0.0,
        board=SYNTH_BOARD,
    )
    poses = list(board_view_poses(truth, SYNTH_BOARD, 14, rng=rng))
    # The plane board: nearly frontal, 2.6 m away, rows horizontal, pivot near the top of the image.
    plane_rotation = rotation_from_euler(0.05, -0.08, 0.0)
    plane_translation = np.array([-0.5, -0.45, 2.6])
    images = render_boards(
        truth,
        SYNTH_BOARD,
        [*poses, (plane_rotation, plane_translation)],
        supersample=2,
        noise_sigma=1.0,
        rng=rng,
    )
    views = {f"view{i:02d}.png": image for i, image in enumerate(images[:-1])}
    calibration = calibrate_camera(views, SYNTH_BOARD, plane_view=images[-1])
    truth_plane = PlanePose(rotation=plane_rotation, translation_m=plane_translation, plane_rms_px=0.0)
    return replace(truth, plane=truth_plane), calibration.camera


def test_synthetic_views_recover_the_focal_lengths(synthetic_setup):
    truth, camera = synthetic_setup
    assert len(camera.views_used) == 14
    assert camera.camera_matrix[0, 0] == pytest.approx(truth.camera_matrix[0, 0], rel=FOCAL_REL_TOL)
    assert camera.camera_matrix[1, 1] == pytest.approx(truth.camera_matrix[1, 1], rel=FOCAL_REL_TOL)


def test_synthetic_pixel_to_plane_over_the_whip_region(synthetic_setup):
    truth, camera = synthetic_setup
    x, y = np.meshgrid(np.linspace(-1.0, 1.0, 21), np.linspace(-1.2, 0.0, 13))
    world = np.c_[x.ravel(), y.ravel()]
    pixels = world_to_pixel(truth, board_anchor(truth), world)
    inside = (pixels[:, 0] > 0) & (pixels[:, 0] < 1279) & (pixels[:, 1] > 0) & (pixels[:, 1] < 719)
    assert inside.all(), "the whip region must be in view for this test to mean anything"
    error = np.linalg.norm(pixel_to_world(camera, board_anchor(camera), pixels) - world, axis=1)
    assert error.max() < PLANE_ERROR_M


def test_asymmetric_circle_grid_recovers_the_camera():
    rng = np.random.default_rng(11)
    matrix = np.array([[620.0, 0.0, 322.0], [0.0, 615.0, 236.0], [0.0, 0.0, 1.0]])
    board = BoardSpec("circles-asymmetric", 4, 11, 0.02)
    truth = CameraModel(
        image_size=(640, 480),
        camera_matrix=matrix,
        distortion=np.array([-0.15, 0.06, 0, 0, 0]),
        rms_px=0.0,
        board=board,
    )
    images = render_boards(
        truth, board, list(board_view_poses(truth, board, 10, rng=rng)), supersample=2, rng=rng
    )
    camera = calibrate_camera({f"c{i}.png": im for i, im in enumerate(images)}, board).camera
    assert len(camera.views_used) == 10
    assert camera.camera_matrix[0, 0] == pytest.approx(620.0, rel=FOCAL_REL_TOL)
    assert camera.camera_matrix[1, 1] == pytest.approx(615.0, rel=FOCAL_REL_TOL)
