"""Calibration against OpenCV's published result on its own photos, and against rendered truth.

The renders reproduce what makes Bouguet's real set hard (strong barrel
distortion, small squares far from the centre, steep views) with camera
parameters and board poses drawn at random over wide ranges, optical blur,
sensor noise and uneven lighting.
"""

import re
from dataclasses import fields, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data

import pipeline.boards
from pipeline.board_scenes import board_view_poses, random_board_poses, render_boards, rotation_from_euler
from pipeline.board_toml import board_from_toml, board_to_toml
from pipeline.boards import DETECTION_SETTINGS, BoardError, BoardSpec, Detection, detect_board
from pipeline.calibrate import (
    CalibrationError,
    calibrate_camera,
    intrinsics_covariance,
    mapping_sigma_mm,
    plane_uncertainty,
)
from pipeline.calibrate.fitting import _fit
from pipeline.camera import (
    CameraModel,
    IntrinsicsUncertainty,
    PlanePose,
    board_anchor,
    board_to_pixel,
    pixel_to_board,
    pixel_to_world,
    world_to_pixel,
)
from pipeline.config import DISTORTION_MODELS, CalibrationParams, ConfigError, config_from_toml

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-left"
# OpenCV's published result for these 13 views (REFERENCE.md).
OPENCV_RMS_PX = 0.196334638034
OPENCV_MATRIX = (532.80992189, 532.93346422, 342.4952186, 233.8879292)
OPENCV_RMS_TOL_PX = 0.01  # OpenCV's own tolerance
MATRIX_L1_TOL_PX = 1.0  # OpenCV's own test allows 10
DEFAULT_RECIPE_RMS_PX = 0.25  # the project's window rule must not be worse than this on OpenCV's views
FOCAL_REL_TOL = 0.001  # rendered truth: fx, fy within 0.1 %
PRINCIPAL_TOL_PX = 1.0  # rendered truth: cx, cy within 1 px
SIGMA_REL_TOL = 0.02  # our normal-matrix standard deviations against calibrateCameraExtended's
PLANE_ERROR_M = 0.5e-3  # pixel -> plane within 0.5 mm over the whip's region
MONTE_CARLO_REL_TOL = (
    0.15  # linear propagation vs 400 Monte Carlo draws (sampling error ~ 1/sqrt(2*400) = 3.5 %)
)
ORDER_TOL_PX = 0.5  # a correctly labelled corner lies within half a pixel of its true projection

OPENCV_BOARD = BoardSpec("chessboard", 9, 6, 1.0)
# Tests of what happens around the fit need no choice of model: one candidate keeps them quick.
ONE_MODEL = CalibrationParams(distortion_models=("k1k2p1p2k3",))


@pytest.fixture(scope="module")
def opencv_views():
    return {p.name: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(DATA.glob("left*.jpg"))}


def matrix_l1(camera: CameraModel) -> float:
    k = camera.camera_matrix
    return float(
        sum(abs(a - b) for a, b in zip((k[0, 0], k[1, 1], k[0, 2], k[1, 2]), OPENCV_MATRIX, strict=True))
    )


@pytest.fixture(scope="module")
def opencv_default(opencv_views):
    return calibrate_camera(opencv_views, OPENCV_BOARD)


def test_opencv_recipe_reproduces_opencv_result(opencv_views):
    assert len(opencv_views) == 13
    calibration = calibrate_camera(opencv_views, OPENCV_BOARD, params=CalibrationParams(subpix_window_px=5))
    camera = calibration.camera
    assert len(camera.views_used) == 13 and not camera.views_rejected
    assert abs(camera.rms_px - OPENCV_RMS_PX) < OPENCV_RMS_TOL_PX
    assert matrix_l1(camera) < MATRIX_L1_TOL_PX


def test_default_recipe_is_at_least_as_good(opencv_default, opencv_views):
    camera = opencv_default.camera
    assert camera.rms_px <= DEFAULT_RECIPE_RMS_PX
    assert matrix_l1(camera) < 3 * MATRIX_L1_TOL_PX
    assert set(camera.per_view_rms_px) == set(opencv_views)


def test_tutorial_window_is_worse(opencv_default, opencv_views):
    # The reason the window is sized from the squares: 11 (half-size) pulls one view's corners so far
    # off that it is dropped, raises the RMS of the rest and moves the camera matrix.
    wide = calibrate_camera(opencv_views, OPENCV_BOARD, params=CalibrationParams(subpix_window_px=11)).camera
    default = opencv_default.camera
    assert any("reprojection error" in reason for _, reason in wide.views_rejected)
    assert wide.rms_px > 1.2 * default.rms_px
    assert matrix_l1(wide) > 2 * matrix_l1(default)


def test_held_out_errors_choose_the_model(opencv_default):
    selection = opencv_default.camera.model_selection
    assert set(selection.held_out_rms_px) == {"k1k2p1p2", "k1k2p1p2k3", "rational"}
    for name, held in selection.held_out_rms_px.items():
        # Views a model was not fitted to are reprojected worse than those it was.
        assert held > selection.training_rms_px[name]
    # The rational model fits its own views best but does not earn its coefficients on the others.
    assert min(selection.training_rms_px, key=selection.training_rms_px.get) == "rational"
    assert selection.chosen != "rational"
    assert opencv_default.camera.distortion_model == selection.chosen
    assert len(opencv_default.camera.distortion) == len(DISTORTION_MODELS[selection.chosen].coefficients)


def test_standard_deviations_match_calibrate_camera_extended(opencv_default):
    """Our normal matrix (projectPoints' Jacobians, poses eliminated) against OpenCV's own estimate."""
    calibration = opencv_default
    camera = calibration.camera
    detections = [calibration.detections[n] for n in camera.views_used]
    fit = _fit(OPENCV_BOARD, detections, camera.image_size, DISTORTION_MODELS[camera.distortion_model])
    ours = np.sqrt(np.diag(intrinsics_covariance(OPENCV_BOARD, detections, fit, camera.uncertainty.noise_px)))
    theirs = np.r_[camera.uncertainty.sigma_matrix_px, camera.uncertainty.sigma_distortion]
    np.testing.assert_allclose(ours, theirs, rtol=SIGMA_REL_TOL)
    correlation = camera.uncertainty.correlation
    np.testing.assert_allclose(np.diag(correlation), 1.0, atol=1e-9)
    np.testing.assert_allclose(correlation, correlation.T, atol=1e-12)


def test_coverage_counts_every_corner(opencv_default):
    camera = opencv_default.camera
    assert camera.coverage.counts.sum() == 13 * 54
    residuals = np.concatenate(list(opencv_default.residuals_px.values()))
    rms = np.sqrt(np.mean(np.sum(residuals**2, axis=1)))
    assert rms == pytest.approx(camera.rms_px, rel=1e-6)
    # A corner more than half a cell's diagonal inside its view's hull has its cell's centre inside it too.
    half_diagonal = camera.coverage.cell_px / np.sqrt(2.0)
    for detection in opencv_default.detections.values():
        hull = cv2.convexHull(detection.image_px.astype(np.float32))
        depth = np.array([cv2.pointPolygonTest(hull, tuple(map(float, p)), True) for p in detection.image_px])
        assert camera.coverage.covered(detection.image_px[depth > half_diagonal]).all()
    assert not camera.coverage.covered(np.array([[0.0, 0.0], [639.0, 479.0]])).any()  # image corners: not


def test_high_rms_warns_naming_worst_views(opencv_views):
    params = replace(ONE_MODEL, rms_warning_px=0.1)
    calibration = calibrate_camera(opencv_views, OPENCV_BOARD, params=params)
    (warning,) = calibration.warnings
    worst = max(calibration.camera.per_view_rms_px, key=calibration.camera.per_view_rms_px.get)
    assert "worst views" in warning and worst in warning


def _warped(image: np.ndarray, amplitude_px: float) -> np.ndarray:
    """The photo with a wavy non-projective warp: no camera could have taken it."""
    rows, columns = np.mgrid[0 : image.shape[0], 0 : image.shape[1]].astype(np.float32)
    map_x = columns + amplitude_px * np.sin(rows / 23.0)
    map_y = rows + amplitude_px * np.cos(columns / 31.0)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)


def test_a_view_far_worse_than_the_rest_is_dropped_with_its_reason(opencv_views):
    views = dict(opencv_views)
    views["warped.png"] = _warped(opencv_views["left03.jpg"], 2.5)
    calibration = calibrate_camera(views, OPENCV_BOARD, params=ONE_MODEL)
    reasons = dict(calibration.camera.views_rejected)
    assert "warped.png" in reasons and "median view" in reasons["warped.png"]
    assert "warped.png" not in calibration.camera.views_used
    assert any(w.startswith("dropped warped.png") for w in calibration.warnings)


def test_too_few_good_views_after_dropping(opencv_views):
    names = sorted(opencv_views)[:7]
    views = {n: opencv_views[n] for n in names} | {"warped.png": _warped(opencv_views["left03.jpg"], 2.5)}
    with pytest.raises(CalibrationError, match=r"only 7 of 8 views are usable \(need 8\): 1 had errors"):
        calibrate_camera(views, OPENCV_BOARD, params=ONE_MODEL)


def test_wrong_pattern_size_suggests_the_right_one(opencv_views):
    subset = dict(list(opencv_views.items())[:8])
    with pytest.raises(CalibrationError, match=r"columns=9, rows=6"):
        calibrate_camera(subset, BoardSpec("chessboard", 10, 6, 1.0))


def test_too_few_views(opencv_views):
    subset = dict(list(opencv_views.items())[:4])
    with pytest.raises(CalibrationError, match=r"only 4 of 4 views show the board \(need 8\)"):
        calibrate_camera(subset, OPENCV_BOARD)


def test_views_of_different_sizes(opencv_views):
    views = dict(opencv_views)
    views["small.png"] = cv2.resize(views["left01.jpg"], (320, 240))
    with pytest.raises(CalibrationError, match="different image sizes"):
        calibrate_camera(views, OPENCV_BOARD)


def test_plane_view_without_board(opencv_views):
    blank = np.full((480, 640), 128, np.uint8)
    with pytest.raises(CalibrationError, match=r"plane\.png does not show"):
        calibrate_camera(opencv_views, OPENCV_BOARD, plane_view=blank, params=ONE_MODEL)


def test_swapped_columns_and_rows_are_caught_at_the_plane(opencv_views):
    # left01 shows the board with its 9-corner rows horizontal; described as 6 x 9, its "rows" run up.
    swapped = BoardSpec("chessboard", 6, 9, 0.025)
    with pytest.raises(CalibrationError, match=r"swapped in board\.toml \(columns = 9, rows = 6\)"):
        calibrate_camera(opencv_views, swapped, plane_view=opencv_views["left01.jpg"], params=ONE_MODEL)


@pytest.mark.parametrize(
    ("square_m", "fragment"), [(2.5, r"square_mm = 2500 "), (0.00025, r"square_mm = 0\.25 ")]
)
def test_a_square_in_the_wrong_unit_is_caught_by_the_whip_against_the_image(opencv_views, square_m, fragment):
    # 25 mm squares given 100 times too large or too small: the plane lands 35 m or 3.5 mm away.
    board = BoardSpec("chessboard", 9, 6, square_m)
    with pytest.raises(CalibrationError, match=fragment + r".*give square_mm in millimetres"):
        calibrate_camera(
            opencv_views, board, plane_view=opencv_views["left01.jpg"], swing_radius_m=0.3, params=ONE_MODEL
        )


# ------------------------------------------------------------- rendered truth

CALIBRATION_SEED = 16


def random_lens_camera(rng: np.random.Generator, board: BoardSpec, size=(640, 480)) -> CameraModel:
    """A truth camera drawn at random: focal length, principal point off-centre, strong barrel distortion."""
    width, height = size
    fx = rng.uniform(0.85, 1.2) * width
    matrix = np.array(
        [
            [fx, 0.0, width / 2 + rng.uniform(-15, 15)],
            [0.0, fx * rng.uniform(0.995, 1.005), height / 2 + rng.uniform(-15, 15)],
            [0.0, 0.0, 1.0],
        ]
    )
    distortion = np.array(
        [
            rng.uniform(-0.4, -0.25),  # k1: barrel, at least as strong as Bouguet's lens (-0.254)
            rng.uniform(0.05, 0.2),
            rng.uniform(-1e-3, 1e-3),
            rng.uniform(-1e-3, 1e-3),
            rng.uniform(-0.05, 0.05),
        ]
    )
    return CameraModel(image_size=size, camera_matrix=matrix, distortion=distortion, rms_px=0.0, board=board)


def wall(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A real photograph behind the board (a brick wall or gravel), dimmed to 0.2-0.7 reflectance."""
    photo = [skimage.data.brick, skimage.data.gravel][int(rng.integers(0, 2))]()
    photo = cv2.resize(photo.astype(np.float64) / 255.0, size, interpolation=cv2.INTER_AREA)
    return 0.2 + 0.5 * photo


def render_views(truth: CameraModel, board: BoardSpec, count: int, rng, **pose_options):
    poses = list(random_board_poses(truth, board, count, rng=rng, tilt_max_rad=1.0, **pose_options))
    images = render_boards(
        truth,
        board,
        poses,
        supersample=3,
        noise_sigma=2.0,
        blur_sigma_px=0.7,
        shading=0.2,
        jitter=True,
        background=wall(truth.image_size, rng),
        rng=rng,
    )
    return poses, {f"view{i:02d}.png": image for i, image in enumerate(images)}


def assert_recovers(truth: CameraModel, camera: CameraModel) -> None:
    """fx, fy within 0.1 %, cx, cy within 1 px, and each within the reported 3 sigma of the truth."""
    k, t = camera.camera_matrix, truth.camera_matrix
    estimate = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    expected = np.array([t[0, 0], t[1, 1], t[0, 2], t[1, 2]])
    assert np.abs(estimate[:2] / expected[:2] - 1.0).max() < FOCAL_REL_TOL, (estimate, expected)
    assert np.abs(estimate[2:] - expected[2:]).max() < PRINCIPAL_TOL_PX, (estimate, expected)
    three_sigma = 3.0 * camera.uncertainty.sigma_matrix_px
    assert (np.abs(estimate - expected) <= three_sigma).all(), (estimate - expected, three_sigma)


@pytest.fixture(scope="module")
def bouguet_like():
    """Random Bouguet-like chessboard views through a random strongly distorting camera."""
    rng = np.random.default_rng(CALIBRATION_SEED)
    board = BoardSpec(
        "chessboard", int(rng.integers(10, 15)), int(rng.integers(8, 14)), rng.uniform(0.02, 0.04)
    )
    truth = random_lens_camera(rng, board)
    poses, views = render_views(truth, board, 16, rng)
    return truth, poses, views, calibrate_camera(views, board)


@pytest.mark.slow
def test_rendered_chessboard_recovers_the_camera(bouguet_like):
    truth, _, views, calibration = bouguet_like
    assert truth.distortion[0] <= -0.25
    assert len(calibration.camera.views_used) >= len(views) - 1
    assert_recovers(truth, calibration.camera)


def _true_pixels(truth: CameraModel, pose, board: BoardSpec, ids: np.ndarray) -> np.ndarray:
    camera = replace(truth, plane=PlanePose(rotation=pose[0], translation_m=pose[1], plane_rms_px=0.0))
    return board_to_pixel(camera, board.object_points_m()[ids, :2].astype(float))


@pytest.mark.slow
def test_corner_order_is_the_same_in_every_view():
    """A board whose colouring tells its orientation is labelled as printed however it is turned."""
    rng = np.random.default_rng(CALIBRATION_SEED + 1)
    columns = int(rng.integers(8, 13))
    board = BoardSpec(
        "chessboard", columns, columns - 1 - 2 * int(rng.integers(0, 2)), 0.03
    )  # columns+rows odd
    truth = random_lens_camera(rng, board)
    poses, views = render_views(truth, board, 8, rng)
    labelled = 0
    for pose, image in zip(poses, views.values(), strict=True):
        detection = detect_board(image, board)
        if detection is None:
            continue
        labelled += 1
        error = np.linalg.norm(detection.image_px - _true_pixels(truth, pose, board, detection.ids), axis=1)
        assert error.max() < ORDER_TOL_PX
    assert labelled >= 6


@pytest.mark.slow
def test_a_symmetric_board_is_labelled_by_the_image():
    """A board that looks the same turned half round: its rows run to the image's right, never mirrored."""
    rng = np.random.default_rng(CALIBRATION_SEED + 2)
    board = BoardSpec("chessboard", 9, 7, 0.03)  # 9 + 7 even: colour-symmetric under a half turn
    truth = random_lens_camera(rng, board)
    poses, views = render_views(truth, board, 6, rng, spin_max_rad=np.pi / 3)
    turned = np.arange(board.point_count)[::-1]  # the half turn's relabelling
    for pose, image in zip(poses, views.values(), strict=True):
        detection = detect_board(image, board, orientation="image")
        if detection is None:
            continue
        grid = detection.image_px.reshape(board.rows, board.columns, 2)
        assert (grid[:, -1, 0] > grid[:, 0, 0]).all()  # rows run rightwards
        straight = _true_pixels(truth, pose, board, detection.ids)
        flipped = _true_pixels(truth, pose, board, turned)
        error = min(np.abs(detection.image_px - straight).max(), np.abs(detection.image_px - flipped).max())
        assert error < ORDER_TOL_PX


@pytest.mark.slow
def test_rendered_circle_grid_recovers_the_camera():
    rng = np.random.default_rng(CALIBRATION_SEED + 3)
    columns = int(rng.integers(4, 7))
    # Odd rows from 2 columns + 1: a grid as tall as it is wide can be numbered along two lattice
    # directions, and one with even rows looks the same turned half round (OpenCV misnumbers some views).
    rows = 2 * columns + 1 + 2 * int(rng.integers(0, 2))
    board = BoardSpec("circles-asymmetric", columns, rows, rng.uniform(0.015, 0.03))
    truth = random_lens_camera(rng, board)
    _, views = render_views(truth, board, 16, rng)
    camera = calibrate_camera(views, board).camera
    assert len(camera.views_used) >= 10  # blobs of the steepest views merge: those are not found
    assert_recovers(truth, camera)


@pytest.mark.slow
def test_rendered_charuco_partly_out_of_view_recovers_the_camera():
    rng = np.random.default_rng(CALIBRATION_SEED + 4)
    board = BoardSpec(
        "charuco",
        int(rng.integers(10, 13)),
        int(rng.integers(7, 10)),
        0.03,
        dictionary="DICT_5X5_100",
        marker_m=0.022,
    )
    truth = random_lens_camera(rng, board)
    poses, views = render_views(truth, board, 16, rng, visible_share=0.7, fill=(0.6, 1.0))
    calibration = calibrate_camera(views, board)
    partial = [d for d in calibration.detections.values() if len(d.ids) < board.point_count]
    assert len(partial) >= 4, "the test must show boards partly out of view"
    for name, detection in calibration.detections.items():
        pose = poses[int(name[4:6])]
        error = np.linalg.norm(detection.image_px - _true_pixels(truth, pose, board, detection.ids), axis=1)
        assert error.max() < ORDER_TOL_PX  # the markers number the corners correctly
    assert_recovers(truth, calibration.camera)


# ------------------------------------------------------------- the plane and its uncertainty

TRUTH_MATRIX = np.array([[1000.0, 0.0, 645.0], [0.0, 1003.0, 362.0], [0.0, 0.0, 1.0]])
TRUTH_DISTORTION = np.array([-0.18, 0.07, 0.0008, -0.0004, 0.0])
SYNTH_BOARD = BoardSpec("chessboard", 11, 7, 0.1, pivot_board_m=(0.5, -0.1))
PLANE_ROTATION = rotation_from_euler(0.05, -0.08, 0.0)
PLANE_TRANSLATION = np.array([-0.5, -0.45, 2.6])


@pytest.fixture(scope="module")
def synthetic_setup():
    """The bundled sample's scene: a 1280x720 camera, 14 views and the plane board 2.6 m away."""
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
    images = render_boards(
        truth,
        SYNTH_BOARD,
        [*poses, (PLANE_ROTATION, PLANE_TRANSLATION)],
        supersample=2,
        noise_sigma=1.0,
        rng=rng,
    )
    views = {f"view{i:02d}.png": image for i, image in enumerate(images[:-1])}
    calibration = calibrate_camera(views, SYNTH_BOARD, plane_view=images[-1], swing_radius_m=1.0)
    truth_plane = PlanePose(rotation=PLANE_ROTATION, translation_m=PLANE_TRANSLATION, plane_rms_px=0.0)
    return replace(truth, plane=truth_plane), calibration


@pytest.mark.slow
def test_synthetic_views_recover_the_focal_lengths(synthetic_setup):
    truth, calibration = synthetic_setup
    camera = calibration.camera
    assert len(camera.views_used) == 14
    three_sigma = 3.0 * camera.uncertainty.sigma_matrix_px
    assert abs(camera.camera_matrix[0, 0] - truth.camera_matrix[0, 0]) <= three_sigma[0]
    assert abs(camera.camera_matrix[1, 1] - truth.camera_matrix[1, 1]) <= three_sigma[1]


@pytest.mark.slow
def test_synthetic_pixel_to_plane_over_the_whip_region(synthetic_setup):
    truth, calibration = synthetic_setup
    camera = calibration.camera
    x, y = np.meshgrid(np.linspace(-1.0, 1.0, 21), np.linspace(-1.0, 0.0, 11))
    world = np.c_[x.ravel(), y.ravel()]
    world = world[np.hypot(world[:, 0], world[:, 1]) <= 1.0]  # the swing area: the whip's reach
    pixels = world_to_pixel(truth, board_anchor(truth), world)
    inside = (pixels[:, 0] > 0) & (pixels[:, 0] < 1279) & (pixels[:, 1] > 0) & (pixels[:, 1] < 719)
    assert inside.all(), "the whip region must be in view for this test to mean anything"
    error = np.linalg.norm(pixel_to_world(camera, board_anchor(camera), pixels) - world, axis=1)
    assert error.max() < PLANE_ERROR_M
    uncertainty = camera.plane.uncertainty
    assert uncertainty.region == "swing area" and uncertainty.radius_m == 1.0
    # The reported standard uncertainty is honest: the true error stays within its 3 sigma.
    assert 1000 * error.max() <= 3 * uncertainty.max_mm
    assert uncertainty.median_mm <= uncertainty.max_mm and uncertainty.tip_mm <= uncertainty.max_mm


def _monte_carlo_sigma_mm(camera, board, detection, pixels, noise_px, covariance, draws, rng) -> np.ndarray:
    """Radial standard deviation of mapped pixels when the plane corners and the intrinsics are redrawn."""
    mapped = []
    chol = np.linalg.cholesky(covariance)
    truth_theta = np.r_[camera.camera_matrix[[0, 1, 0, 1], [0, 1, 2, 2]], camera.distortion]
    object_points = board.object_points_m()[detection.ids]
    for _ in range(draws):
        theta = truth_theta + chol @ rng.standard_normal(len(truth_theta))
        matrix = np.array([[theta[0], 0, theta[2]], [0, theta[1], theta[3]], [0, 0, 1.0]])
        noisy = detection.image_px + noise_px * rng.standard_normal(detection.image_px.shape)
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            object_points, noisy, matrix, theta[4:], flags=cv2.SOLVEPNP_IPPE
        )
        best = min(
            (
                cv2.solvePnPRefineLM(object_points, noisy, matrix, theta[4:], r, t)
                for r, t in zip(rvecs, tvecs, strict=True)
            ),
            key=lambda pose: np.sum(
                (cv2.projectPoints(object_points, *pose, matrix, theta[4:])[0].reshape(-1, 2) - noisy) ** 2
            ),
        )
        rotation, _ = cv2.Rodrigues(best[0])
        drawn = replace(
            camera,
            camera_matrix=matrix,
            distortion=theta[4:],
            plane=PlanePose(rotation=rotation, translation_m=best[1].ravel(), plane_rms_px=0.0),
        )
        mapped.append(pixel_to_board(drawn, pixels))
    mapped = np.array(mapped)
    return 1000.0 * np.sqrt(np.sum(np.var(mapped, axis=0), axis=1))


def test_plane_uncertainty_agrees_with_monte_carlo(rng):
    """Linear propagation (intrinsics through the pose, plus corner noise) against redrawing both."""
    board = SYNTH_BOARD
    plane = PlanePose(rotation=PLANE_ROTATION, translation_m=PLANE_TRANSLATION, plane_rms_px=0.0)
    sigma = np.array([0.8, 0.8, 1.0, 1.0, 0.004, 0.01, 1e-4, 1e-4, 0.01])
    correlation = np.eye(9)
    correlation[0, 1] = correlation[1, 0] = 0.95  # fx and fy move together, as they do in a calibration
    correlation[4, 5] = correlation[5, 4] = -0.9  # and so do k1 and k2, against each other
    uncertainty = IntrinsicsUncertainty(
        sigma_matrix_px=sigma[:4], sigma_distortion=sigma[4:], noise_px=0.1, correlation=correlation
    )
    camera = CameraModel(
        image_size=(1280, 720),
        camera_matrix=TRUTH_MATRIX,
        distortion=TRUTH_DISTORTION,
        rms_px=0.0,
        board=board,
        plane=plane,
        uncertainty=uncertainty,
    )
    detection = Detection(board_to_pixel(camera, board.object_points_m()[:, :2].astype(float)), np.arange(77))
    noise_px = 0.15
    probe_world = np.array([[0.0, -1.0], [0.9, -0.3], [-0.7, -0.6], [0.3, -0.2]])
    probe_px = world_to_pixel(camera, board_anchor(camera), probe_world)
    predicted = mapping_sigma_mm(camera, board, detection, probe_px, noise_px=noise_px)
    simulated = _monte_carlo_sigma_mm(
        camera, board, detection, probe_px, noise_px, uncertainty.covariance(), 400, rng
    )
    np.testing.assert_allclose(predicted, simulated, rtol=MONTE_CARLO_REL_TOL)
    region = plane_uncertainty(camera, board, detection, noise_px=noise_px, radius_m=1.0)
    assert region.max_mm >= predicted.max() * (1 - MONTE_CARLO_REL_TOL)  # the maximum is over the area


# ------------------------------------------------------------- board.toml, options, the report's figure


def test_charuco_board_toml_round_trips():
    board = BoardSpec(
        "charuco", 11, 8, 0.03, pivot_board_m=(0.15, -0.05), dictionary="DICT_5X5_100", marker_m=0.022
    )
    assert board_from_toml(board_to_toml(board)) == board


CHARUCO_TOML = 'pattern = "charuco"\nrows = 6\nsquare_mm = 30\n'


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (CHARUCO_TOML + "columns = 9\nmarker_mm = 22\n", "missing key 'dictionary'"),
        (CHARUCO_TOML + 'columns = 9\nmarker_mm = 31\ndictionary = "DICT_5X5_100"\n', "marker size"),
        (CHARUCO_TOML + 'columns = 15\nmarker_mm = 22\ndictionary = "DICT_4X4_50"\n', "has 50 markers"),
        (
            CHARUCO_TOML + 'columns = 9\nmarker_mm = 22\ndictionary = "DICT_9X9"\n',
            "dictionary: expected one of",
        ),
        (
            CHARUCO_TOML.replace("charuco", "chessboard") + "columns = 9\nmarker_mm = 22\n",
            "for ChArUco boards",
        ),
    ],
)
def test_bad_charuco_descriptions_are_named(text, fragment):
    with pytest.raises(BoardError, match=fragment):
        board_from_toml(text)


def test_unknown_distortion_model_is_named():
    with pytest.raises(ConfigError, match=r"calibrate\.distortion_models: expected each one of"):
        config_from_toml('[calibrate]\ndistortion_models = ["k1k2p1p2", "fisheye"]\n')


def test_calibration_figure_draws_a_calibrated_and_a_given_camera(opencv_default):
    from pipeline.report import figure_calibration

    given = CameraModel(
        image_size=(640, 480),
        camera_matrix=TRUTH_MATRIX,
        distortion=TRUTH_DISTORTION,
        rms_px=0.0,
        board=OPENCV_BOARD,
    )
    calibrated = figure_calibration(opencv_default.camera)
    assert calibrated.drawn == {"per-view RMS": len(opencv_default.camera.views_used)}
    image = cv2.imdecode(np.frombuffer(calibrated.png, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert image is not None and image.shape[1] > 1000 and image.std() > 10
    assert "views covering" not in calibrated.caption and "coverage panel" in calibrated.caption
    assert figure_calibration(given).empty  # a camera given, not calibrated here: nothing to draw


def test_board_detection_reads_only_the_settings_its_cache_key_holds():
    """The job layer remembers each photo's points under DETECTION_SETTINGS: a detector reading any other
    calibration setting would have it reuse points that setting would change."""
    sources = "\n".join(path.read_text() for path in Path(pipeline.boards.__file__).parent.glob("*.py"))
    read = {field.name for field in fields(CalibrationParams) if re.search(rf"\.{field.name}\b", sources)}
    assert read == set(DETECTION_SETTINGS)
