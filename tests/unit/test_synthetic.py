"""The scene renderer: truth is where the pixels are, and renders are reproducible."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from pipeline.camera import world_to_pixel
from pipeline.config import Config
from pipeline.jobs.calibrate import CalibrateJob, run_calibrate
from pipeline.jobs.synth import write_synthetic_calibration
from pipeline.synthetic import (
    SceneError,
    SceneParams,
    frame_times_s,
    release_frame,
    render_whip_video,
    scene_anchor,
    scene_camera,
    truth_table,
)
from pipeline.video import FrameReader, probe_video, read_range, write_video

RIDGE_TOL_PX = 0.3  # the whip's intensity ridge within 0.3 px of the truth stations
FOCAL_REL_TOL = 0.005  # calibrating the rendered views recovers fx, fy within 0.5 %
CLEAN = SceneParams(noise_sigma=0.0, flicker=0.0)


def _ridge_offsets_px(image: np.ndarray, background: np.ndarray, stations_px: np.ndarray) -> np.ndarray:
    """Signed offset of the whip's contrast centroid across the whip at each interior station, pixels.

    Independent of the tracker: sample the colour difference to the whip-free
    background along the normal through each station and take its centroid.
    """
    contrast = np.linalg.norm(image.astype(np.float32) - background.astype(np.float32), axis=2)
    offsets = []
    steps = np.linspace(-6.0, 6.0, 49)
    for k in range(1, len(stations_px) - 1):
        tangent = stations_px[k + 1] - stations_px[k - 1]
        normal = np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)
        samples = stations_px[k] + steps[:, None] * normal
        profile = cv2.remap(
            contrast, samples[:, 0:1].astype(np.float32), samples[:, 1:2].astype(np.float32), cv2.INTER_LINEAR
        ).ravel()
        offsets.append(np.sum(steps * profile) / np.sum(profile))
    return np.array(offsets)


@pytest.fixture(scope="module")
def clean_clip(rod_reference):
    from pipeline.config import WhipSpec

    spec = WhipSpec()
    camera = scene_camera()
    frames = list(render_whip_video(camera, spec, rod_reference, CLEAN, 0.3))
    truth = truth_table(camera, spec, rod_reference, CLEAN, 0.3)
    return camera, frames, truth


def test_frame_times_put_release_between_frames():
    params = SceneParams(fps=200.0, still_frames=5, release_phase=0.4)
    t_s = frame_times_s(params, 0.1)
    assert t_s.size == 5 + 20
    first = release_frame(params)
    assert t_s[first] >= 0 > t_s[first - 1]
    np.testing.assert_allclose(np.diff(t_s), 1 / 200.0)


def test_whip_ridge_lies_on_the_truth_stations(clean_clip):
    _camera, frames, truth = clean_clip
    # The background is the frame after the whip has left: compare where it was at rest...
    background = frames[-1]
    for frame in (2, 40, 70):
        stations = truth[truth.frame == frame][["x_px", "y_px"]].to_numpy()
        if frame >= 40:
            background = frames[0]  # the whip has swung away from where it rested
        offsets = _ridge_offsets_px(frames[frame], background, stations)
        assert np.abs(offsets).max() < RIDGE_TOL_PX, (frame, offsets)


def test_support_is_removed_at_release(clean_clip):
    camera, frames, truth = clean_clip
    post = world_to_pixel(camera, scene_anchor(camera), np.array([[0.97, -0.15]]))[0].round().astype(int)
    first = int(truth.frame[truth.t_s >= 0].min())
    before = frames[first - 1][post[1], post[0]].astype(int)
    after = frames[first][post[1], post[0]].astype(int)
    assert np.abs(before - after).sum() > 30


def test_same_seed_same_frames_other_seed_other_noise(rod_reference, spec):
    camera = scene_camera(image_size=(320, 180))
    params = SceneParams(seed=3, still_frames=2)
    first = list(render_whip_video(camera, spec, rod_reference, params, 0.01))
    again = list(render_whip_video(camera, spec, rod_reference, params, 0.01))
    other = list(render_whip_video(camera, spec, rod_reference, replace(params, seed=4), 0.01))
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other[0])


def test_occluder_and_tip_out_are_in_the_truth(rod_reference, spec):
    occluded = truth_table(scene_camera(), spec, rod_reference, SceneParams(occluder_s=(0.1, 0.3)), 0.3)
    during = occluded[(occluded.t_s > 0.1) & (occluded.t_s < 0.3)]
    assert not during.valid.all()
    assert occluded[occluded.t_s < 0.1].valid.all()
    near = truth_table(scene_camera(distance_m=1.2), spec, rod_reference, SceneParams(), 0.3)
    last = near[near.frame == near.frame.max()].sort_values("station")
    assert last.valid.iloc[0] and not last.valid.iloc[-1]


def test_reference_too_short_is_an_error(rod_reference, spec):
    with pytest.raises(SceneError, match="reference covers"):
        next(render_whip_video(scene_camera(), spec, rod_reference, SceneParams(), 2.0))


def test_video_is_h264_without_b_frames_and_decodes_every_frame(tmp_path, rod_reference, spec):
    camera = scene_camera(image_size=(320, 180))
    frames = list(render_whip_video(camera, spec, rod_reference, SceneParams(still_frames=3), 0.05))
    path = tmp_path / "clip.mp4"
    assert write_video(path, frames, 240.0) == len(frames)
    info = probe_video(path)
    assert (info.width, info.height, info.codec, info.fps) == (320, 180, "h264", 240.0)
    with av.open(str(path)) as container:
        kinds = {str(frame.pict_type) for frame in container.decode(video=0)}
    assert "B" not in kinds and "3" not in kinds  # PictureType.B == 3
    decoded = list(FrameReader(path))
    assert len(decoded) == len(frames)
    assert np.abs(decoded[5].astype(int) - frames[5]).mean() < 4.0
    # A range read by seeking gives exactly the same frames as reading from the start.
    middle = list(read_range(path, 7, 11))
    assert len(middle) == 4 and all(np.array_equal(a, b) for a, b in zip(middle, decoded[7:11], strict=True))
    assert len(list(read_range(path, len(frames) - 2, len(frames) + 5))) == 2


def test_rendered_calibration_recovers_the_camera(tmp_path):
    camera = scene_camera()
    write_synthetic_calibration(camera, tmp_path / "cal", 12, seed=5)
    outcome = run_calibrate(CalibrateJob(tmp_path / "cal"), Config())
    fitted = outcome.camera.camera_matrix
    assert fitted[0, 0] == pytest.approx(camera.camera_matrix[0, 0], rel=FOCAL_REL_TOL)
    assert fitted[1, 1] == pytest.approx(camera.camera_matrix[1, 1], rel=FOCAL_REL_TOL)
    assert Path(tmp_path / "cal" / "plane.png").is_file()


def _frame_at(camera, spec, reference, params, frame: int) -> np.ndarray:
    frames = render_whip_video(camera, spec, reference, params, 0.05)
    for index, image in enumerate(frames):
        if index == frame:
            return image.astype(np.float32)
    raise AssertionError("no such frame")


SMALL = scene_camera(image_size=(640, 360))
QUIET = SceneParams(noise_sigma=0.0, flicker=0.0, still_frames=2)


def test_a_hub_hides_the_base_and_nothing_else(rod_reference, spec):
    """Every pixel within the hub's radius of the pivot is the hub's colour; a whip width beyond it the
    whip shows again."""
    hub = replace(QUIET, hub_radius_m=0.02, hub_bgr=(10, 200, 30))
    image = _frame_at(SMALL, spec, rod_reference, hub, 0)
    anchor = scene_anchor(SMALL)
    inside = world_to_pixel(SMALL, anchor, np.array([[0.005, 0.0], [0.015, 0.0], [0.0, 0.012]]))
    for x, y in inside.round().astype(int):
        np.testing.assert_allclose(image[y, x], (10, 200, 30), atol=1.0)
    beyond = world_to_pixel(SMALL, anchor, np.array([[0.045, 0.0]]))[0].round().astype(int)
    np.testing.assert_allclose(image[beyond[1], beyond[0]], QUIET.whip_bgr, atol=25.0)


@pytest.mark.parametrize("shape", ["flat", "rounded"])
def test_the_tip_ends_at_l_or_a_cap_beyond_it(rod_reference, shape):
    """At rest the whip lies along +x to x = L: a flat tip ends there, a rounded one r further on."""
    from pipeline.config import WhipSpec

    spec = WhipSpec(tip_shape=shape)
    camera = scene_camera()
    image = _frame_at(camera, spec, rod_reference, QUIET, 0)
    background = _frame_at(camera, spec, rod_reference, replace(QUIET, whip_bgr=(0, 0, 0)), 0)
    anchor = scene_anchor(camera)
    probes = np.array([[1.0 - 0.5 * spec.radius_m, 0.0], [1.0 + 0.5 * spec.radius_m, 0.0]])
    inside, past = world_to_pixel(camera, anchor, probes).round().astype(int)
    whip = np.array(QUIET.whip_bgr, np.float32)
    assert np.abs(image[inside[1], inside[0]] - whip).max() < 20
    at_cap = np.abs(image[past[1], past[0]] - whip).max() < 40
    assert at_cap == (shape == "rounded")
    assert np.abs(background[past[1], past[0]] - image[past[1], past[0]]).max() > 20 or shape == "flat"


def test_a_photo_wall_is_textured_and_a_smooth_one_is_not(rod_reference, spec):
    def local_texture(image):
        """Share of the pixels on an edge (over 10 grey levels a pixel): the mortar of a brick wall is
        everywhere, the smooth wall's clutter edges are few."""
        grey = image.mean(axis=2)
        gradient = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)) / 8
        return float(np.mean(gradient > 10))

    smooth = _frame_at(SMALL, spec, rod_reference, QUIET, 0)
    brick = _frame_at(SMALL, spec, rod_reference, replace(QUIET, wall="brick"), 0)
    assert local_texture(brick) > 4 * local_texture(smooth)
    low, high = QUIET.wall_range
    assert np.percentile(brick, 1) >= 0.6 * low and np.percentile(brick, 99) <= 1.1 * high


def test_a_long_exposure_smears_the_tip_continuously(rod_reference, spec):
    """At 1/120 s the tip, at its fastest, moves several whip widths: across its path the smear has no gaps
    between sub-samples (its coverage rises and falls once, a plateau between, without dips)."""
    from pipeline.synthetic import _Scene, whip_positions

    camera = scene_camera()
    params = SceneParams(fps=120.0, exposure_s=1 / 120)
    scene = _Scene(camera, scene_anchor(camera), spec, params, np.random.default_rng(0))
    t_s = 0.41  # the tip at its fastest in the reference
    rows, columns, coverage = scene.whip_coverage(
        whip_positions(rod_reference, t_s + scene.blur_offsets_s(rod_reference, t_s))
    )
    image = np.zeros(camera.image_size[::-1], np.float32)
    image[rows, columns] = coverage
    truth = truth_table(camera, spec, rod_reference, replace(params, still_frames=1, release_phase=0.0), 0.45)
    frame = int(np.argmin(np.abs(truth.drop_duplicates("frame").t_s.to_numpy() - t_s)))
    before, tip = truth[(truth.frame == frame) & truth.station.isin([9, 10])][["x_px", "y_px"]].to_numpy()
    along = (tip - before) / np.linalg.norm(tip - before)
    normal = np.array([-along[1], along[0]])
    centre = tip - 6.0 * along  # across the whip a little before its end
    offsets = np.arange(-40.0, 40.5, 0.5)
    points = (centre + offsets[:, None] * normal).astype(np.float32)
    profile = cv2.remap(image, points[:, 0:1], points[:, 1:2], cv2.INTER_LINEAR).ravel()
    above = profile > 0.5 * profile.max()
    assert above.sum() * 0.5 > 3 * 2 * spec.radius_m / scene.pixel_m  # several whip widths
    run = np.flatnonzero(above)
    assert run[-1] - run[0] + 1 == run.size  # one piece
    inner = profile[run[0] + 4 : run[-1] - 3]
    assert inner.min() > 0.8 * inner.max()  # a plateau without the ripple of separate sub-samples


def test_more_sub_samples_where_the_whip_moves_faster(rod_reference, spec):
    from pipeline.synthetic import _Scene

    params = SceneParams(exposure_s=1 / 240)
    scene = _Scene(SMALL, scene_anchor(SMALL), spec, params, np.random.default_rng(0))
    at_rest = scene.blur_offsets_s(rod_reference, -0.01)
    fast = scene.blur_offsets_s(rod_reference, 0.41)
    assert at_rest.size == params.blur_samples < fast.size
    assert np.ptp(fast) < params.exposure_s and np.mean(fast) == pytest.approx(0.0, abs=1e-12)


# The arm's direction from its rings, on compressed footage: the profile's centroid moves with the arm's
# edges, which compression shifts by a tenth of a pixel, 0.3 deg at the innermost ring (7 px round at
# 2.2 mm a pixel); the half degree is what a driven fit needs of its base angle.
HUB_ANGLE_DEG = 0.5


def test_the_hubs_arm_gives_the_drive_angle_on_rendered_footage(tmp_path, rod_reference, spec, rng):
    """A driven scene's hub (5 cm, its arm 1.5 cm wide, turned to a random angle every frame), rendered on
    a photograph, compressed at a random CRF and decoded: every frame's drive angle within 0.5 deg."""
    from pipeline.hub import HubError, arm_angle_rad, hub_rings
    from pipeline.jobs.synth import driven_scene

    camera = scene_camera()
    anchor = scene_anchor(camera)
    params = driven_scene(SceneParams(still_frames=2, wall=str(rng.choice(["brick", "gravel", "coffee"]))))
    times = frame_times_s(params, 0.03)
    truth = dict(zip(times, rng.uniform(-np.pi, np.pi, times.size), strict=True))
    frames = render_whip_video(camera, spec, rod_reference, params, 0.03, hub_angle=truth.__getitem__)
    path = tmp_path / "hub.mp4"
    write_video(path, frames, params.fps, crf=int(rng.integers(18, 29)))
    rings = hub_rings(camera, anchor, radius_m=params.hub_radius_m)
    hub = {"radius_m": params.hub_radius_m, "arm_m": params.hub_arm_m}
    found = [arm_angle_rad(f, camera, anchor, **hub, rings=rings) for f in FrameReader(path)]
    error_deg = np.degrees(np.angle(np.exp(1j * (np.array(found) - np.array(list(truth.values()))))))
    assert np.abs(error_deg).max() < HUB_ANGLE_DEG
    bare = _frame_at(camera, spec, rod_reference, replace(params, hub_arm_m=0.0), 0).astype(np.uint8)
    with pytest.raises(HubError, match="no arm on the hub"):
        arm_angle_rad(bare, camera, anchor, **hub)


def test_whip_synth_passes_the_references_start_drive_and_damping(tmp_path, capsys):
    """The options reach the job's reference (a driven base drawn with its hub and arm), and a bad one is
    said in one line by the CLI."""
    from pipeline.cli import build_parser, main
    from pipeline.cli.synth import synth_motion
    from pipeline.jobs.synth import synth_job

    argv = ["synth", "--video", str(tmp_path / "d.mp4"), "--release-angle", "-5", "--sag", "0.01"]
    argv += [
        "--base",
        "driven",
        "--drive-amplitude",
        "-20",
        "--drive-frequency",
        "2",
        "--kelvin-voigt",
        "5e5",
    ]
    args = build_parser().parse_args(argv)
    job = synth_job(
        args.video,
        None,
        duration_s=0.1,
        fps=240.0,
        seed=0,
        occluder=False,
        tip_out=False,
        image_size=(320, 180),
        reference_backend="prbm",
        motion=synth_motion(args),
    )
    reference = job.reference
    assert (reference.release_angle_deg, reference.sag_m, reference.base) == (-5.0, 0.01, "driven")
    assert (reference.drive_amplitude_deg, reference.drive_frequency_hz, reference.kelvin_voigt_pa_s) == (
        -20.0,
        2.0,
        5e5,
    )
    assert job.scene.hub_radius_m > 0 and job.scene.hub_arm_m > 0
    free = build_parser().parse_args(["synth", "--drive-amplitude", "-20"])
    assert "drive_amplitude_deg" not in synth_motion(free)  # a free base has no drive
    assert main(["synth", "--video", str(tmp_path / "bad.mp4"), "--release-angle", "95"]) == 1
    error = capsys.readouterr().err.strip()
    assert error.startswith("whip: error:") and "release_angle_deg" in error and "\n" not in error


# The band is painted band_mix of the way to the whip's colour: within (1 - mix) of the wall's difference
# from it, plus a grey level of rounding.
def test_a_band_of_the_whips_colour_is_painted_where_asked(rod_reference, spec):
    band = replace(QUIET, wall="coffee", band_m=(-0.2, -0.15), band_mix=0.9)
    plain = _frame_at(SMALL, spec, rod_reference, replace(band, band_m=None), 0)
    image = _frame_at(SMALL, spec, rod_reference, band, 0)
    anchor = scene_anchor(SMALL)
    inside, outside = (
        world_to_pixel(SMALL, anchor, np.array([[0.3, -0.175], [0.3, -0.25]])).round().astype(int)
    )
    whip = np.array(band.whip_bgr, np.float32)
    wall_difference = np.abs(plain[inside[1], inside[0]] - whip).max()
    assert wall_difference > 30  # the wall there differs from the whip: the band is what makes it alike
    assert np.abs(image[inside[1], inside[0]] - whip).max() <= (1 - band.band_mix) * wall_difference + 1.0
    np.testing.assert_array_equal(image[outside[1], outside[0]], plain[outside[1], outside[0]])
    with pytest.raises(SceneError, match="band_m"):
        SceneParams(band_m=(-0.1, -0.2))
