import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.board_scenes import rotation_from_euler
from pipeline.boards import BoardError, BoardSpec
from pipeline.camera import (
    Anchor,
    CameraError,
    CameraModel,
    Coverage,
    IntrinsicsUncertainty,
    ModelSelection,
    PlanePose,
    anchor_at,
    board_anchor,
    board_to_pixel,
    pixel_to_board,
    pixel_to_world,
    world_to_pixel,
)
from pipeline.camera_json import anchor_from_json, anchor_to_json, camera_from_json, camera_to_json

ROUND_TRIP_M = 1e-9  # plane -> pixel -> plane: far below any camera's resolution


def make_camera(pivot=(0.3, 0.1)) -> CameraModel:
    """A 1280x720 camera with strong barrel distortion looking at a tilted plane 2.5 m away."""
    matrix = np.array([[1000.0, 0, 650], [0, 1002.0, 355], [0, 0, 1]])
    rotation = rotation_from_euler(0.15, -0.2, 0.05)
    translation = np.array([-0.2, -0.3, 2.5])
    plane = PlanePose(rotation=rotation, translation_m=translation, plane_rms_px=0.05)
    return CameraModel(
        image_size=(1280, 720),
        camera_matrix=matrix,
        distortion=np.array([-0.25, 0.08, 0.001, -0.0007, -0.01]),
        rms_px=0.1,
        board=BoardSpec("chessboard", 9, 6, 0.05, pivot),
        plane=plane,
    )


CAMERA = make_camera()
ANCHOR = board_anchor(CAMERA)


@given(st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.1, 0.1)), min_size=1, max_size=50))
@settings(max_examples=60, deadline=None)
def test_world_pixel_world_round_trip(points):
    world = np.array(points)
    back = pixel_to_world(CAMERA, ANCHOR, world_to_pixel(CAMERA, ANCHOR, world))
    assert np.abs(back - world).max() < ROUND_TRIP_M


def test_pixel_world_pixel_round_trip_over_the_image():
    columns, rows = np.meshgrid(np.linspace(0, 1279, 17), np.linspace(0, 719, 9))
    pixels = np.c_[columns.ravel(), rows.ravel()]
    back = world_to_pixel(CAMERA, ANCHOR, pixel_to_world(CAMERA, ANCHOR, pixels))
    assert np.abs(back - pixels).max() < 1e-6


def test_world_axes_are_right_and_up_in_the_image():
    origin = world_to_pixel(CAMERA, ANCHOR, np.zeros((1, 2)))[0]
    right = world_to_pixel(CAMERA, ANCHOR, np.array([[0.1, 0.0]]))[0]
    up = world_to_pixel(CAMERA, ANCHOR, np.array([[0.0, 0.1]]))[0]
    assert right[0] > origin[0] + 30 and abs(right[1] - origin[1]) < abs(right[0] - origin[0])
    assert up[1] < origin[1] - 30


def test_pivot_maps_to_world_origin_and_nan_stays_nan():
    pivot_px = board_to_pixel(CAMERA, np.array([[0.3, 0.1]]))
    np.testing.assert_allclose(pixel_to_world(CAMERA, ANCHOR, pivot_px), [[0.0, 0.0]], atol=1e-12)
    out = pixel_to_board(CAMERA, np.array([[np.nan, 1.0], [640.0, 360.0]]))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


def test_mirrored_x_flips_only_x():
    mirrored = ANCHOR.mirrored()
    pixels = world_to_pixel(CAMERA, ANCHOR, np.array([[0.4, -0.3]]))
    np.testing.assert_allclose(pixel_to_world(CAMERA, mirrored, pixels), [[-0.4, -0.3]], atol=1e-9)


def test_camera_and_anchor_json_round_trip():
    back = camera_from_json(camera_to_json(CAMERA))
    np.testing.assert_array_equal(back.camera_matrix, CAMERA.camera_matrix)
    np.testing.assert_array_equal(back.distortion, CAMERA.distortion)
    document = anchor_to_json(ANCHOR, back)
    assert document["source"] == "board"
    assert 1e-3 < document["pixel_size_at_pivot_m"] < 5e-3  # 2.5 m away at f = 1000 px
    anchor = anchor_from_json(document)
    pixels = world_to_pixel(CAMERA, ANCHOR, np.array([[0.5, -0.5]]))
    np.testing.assert_allclose(pixel_to_world(back, anchor, pixels), [[0.5, -0.5]], atol=1e-9)


def test_the_anchor_is_the_whips_not_the_cameras():
    """Two whips hung from two pivots in one plane share one camera: each maps to its own world."""
    second = anchor_at(CAMERA, ANCHOR.pivot_board_m + 0.2 * ANCHOR.world_axes_board[0], "motion")
    pixel = world_to_pixel(CAMERA, ANCHOR, np.array([[0.2, 0.0]]))  # where the second pivot is
    np.testing.assert_allclose(pixel_to_world(CAMERA, second, pixel), [[0.0, 0.0]], atol=1e-9)
    with pytest.raises(CameraError, match="anchor source"):
        Anchor(np.zeros(2), np.eye(2), "guess")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda d: d.pop("pivot_board_m"), "missing key pivot_board_m"),
        (lambda d: d.update(version=9), "schema version"),
        (lambda d: d.update(source="hunch"), "anchor source"),
    ],
)
def test_bad_anchor_json_names_the_problem(mutate, fragment):
    document = anchor_to_json(ANCHOR, CAMERA)
    mutate(document)
    with pytest.raises(CameraError, match=fragment):
        anchor_from_json(document)


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda d: d.pop("camera_matrix"), "missing key camera_matrix"),
        (lambda d: d.update(version=99), "schema version"),
        (lambda d: d.update(schema="other"), "not a whip-pipeline document"),
        (lambda d: d["distortion"].pop("k3"), "distortion.k3"),
        (lambda d: d.update(camera_matrix=[[1, 2], [3, 4]]), "camera_matrix"),
        (lambda d: d["plane"].update(rotation="identity"), "plane.rotation"),
    ],
)
def test_bad_camera_json_names_the_problem(mutate, fragment):
    document = camera_to_json(CAMERA)
    mutate(document)
    with pytest.raises(CameraError, match=fragment):
        camera_from_json(document)


def test_intrinsics_only_model_refuses_plane_mapping():
    intrinsics = CameraModel(
        image_size=(640, 480),
        camera_matrix=np.eye(3),
        distortion=np.zeros(5),
        rms_px=0.2,
        board=BoardSpec("chessboard", 9, 6, 0.025),
    )
    assert camera_to_json(intrinsics)["plane"] is None
    with pytest.raises(CameraError, match=r"plane\.png"):
        pixel_to_board(intrinsics, np.zeros((1, 2)))


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [({"pattern": "dots"}, "pattern"), ({"columns": 1}, "columns"), ({"square_m": 0.0}, "square")],
)
def test_bad_board_spec(kwargs, fragment):
    with pytest.raises(BoardError, match=fragment):
        BoardSpec(**({"pattern": "chessboard", "columns": 9, "rows": 6, "square_m": 0.02} | kwargs))


@pytest.mark.parametrize("pivot", [(0.3, 0.1), (-0.4, 0.6)])
def test_world_axes_point_right_and_up_in_the_image(pivot):
    camera = make_camera(pivot)
    origin, right, up = world_to_pixel(
        camera, board_anchor(camera), np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]])
    )
    assert right[0] - origin[0] > 0.9 * abs(right[1] - origin[1])
    assert origin[1] - up[1] > 0.9 * abs(up[0] - origin[0])


# ---------------------------------------------------------------- distortion models and calibration records


def _rational_camera() -> CameraModel:
    base = make_camera()
    distortion = np.array([0.8, -0.3, 0.001, -0.0007, 0.02, 1.1, -0.2, 0.05])  # k1 k2 p1 p2 k3 k4 k5 k6
    rows, columns = 3, 4
    return replace(
        base,
        distortion=distortion,
        distortion_model="",
        uncertainty=IntrinsicsUncertainty(
            sigma_matrix_px=np.array([0.3, 0.31, 0.5, 0.45]),
            sigma_distortion=np.linspace(1e-3, 8e-3, 8),
            noise_px=0.12,
            correlation=np.eye(12),
        ),
        coverage=Coverage(
            cell_px=80.0,
            counts=np.arange(rows * columns).reshape(rows, columns),
            mean_residual_px=np.where(
                np.arange(rows * columns * 2).reshape(rows, columns, 2) < 2, np.nan, 0.01
            ),
            rms_residual_px=np.full((rows, columns), 0.2),
            views=np.ones((rows, columns), np.int64),
        ),
        model_selection=ModelSelection(
            chosen="rational",
            held_out_rms_px={"k1k2p1p2": 0.4, "rational": 0.2},
            training_rms_px={"k1k2p1p2": 0.39, "rational": 0.18},
            standard_error_px2={"k1k2p1p2": 0.01, "rational": 0.0},
            folds=5,
            reason="lowest held-out error",
        ),
    )


def test_a_rational_lens_maps_pixels_both_ways_and_round_trips():
    camera = _rational_camera()
    assert camera.distortion_model == "rational" and len(camera.distortion_names) == 8
    anchor = board_anchor(camera)
    world = np.array([[0.5, -0.5], [-0.8, -0.2], [0.0, -1.0]])
    back = pixel_to_world(camera, anchor, world_to_pixel(camera, anchor, world))
    assert np.abs(back - world).max() < ROUND_TRIP_M
    document = camera_to_json(camera)
    assert document["version"] == 3 and list(document["distortion"]) == list(camera.distortion_names)
    again = camera_from_json(json.loads(json.dumps(document)))  # through real JSON: NaN must become null
    np.testing.assert_array_equal(again.distortion, camera.distortion)
    np.testing.assert_array_equal(again.uncertainty.sigma_distortion, camera.uncertainty.sigma_distortion)
    np.testing.assert_array_equal(again.coverage.counts, camera.coverage.counts)
    assert np.isnan(again.coverage.mean_residual_px[0, 0]).all()
    assert again.model_selection.held_out_rms_px == camera.model_selection.held_out_rms_px


def test_a_version_2_camera_json_still_reads():
    document = camera_to_json(CAMERA)
    document["version"] = 2
    for key in ("distortion_model", "uncertainty", "model_selection", "coverage"):
        document.pop(key)
    camera = camera_from_json(document)
    assert camera.distortion_model == "k1k2p1p2k3" and camera.uncertainty is None
    np.testing.assert_array_equal(camera.distortion, CAMERA.distortion)


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"distortion": np.zeros(6), "distortion_model": ""}, "6 coefficients"),
        ({"distortion": np.zeros(6)}, "k1k2p1p2k3 has 5 coefficients, got 6"),
        ({"distortion": np.zeros(5), "distortion_model": "rational"}, "rational has 8 coefficients"),
        ({"distortion_model": "fisheye"}, "model 'fisheye'"),
    ],
)
def test_distortion_of_the_wrong_length_is_refused(change, fragment):
    with pytest.raises(CameraError, match=fragment):
        replace(CAMERA, **change)


def test_unknown_distortion_model_in_json_is_named():
    document = camera_to_json(_rational_camera())
    document["distortion_model"] = "fisheye"
    with pytest.raises(CameraError, match="distortion_model"):
        camera_from_json(document)


def test_coverage_says_where_corners_were_seen():
    coverage = _rational_camera().coverage
    covered = coverage.covered(np.array([[10.0, 10.0], [-5.0, 10.0], [10.0, 1000.0]]))
    assert covered.tolist() == [True, False, False]
