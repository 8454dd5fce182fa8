"""Tracking rendered footage against its truth, and the bundled sample through the CLI."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline import storage
from pipeline.camera import board_anchor, pivot_pixel
from pipeline.camera_json import camera_to_json
from pipeline.cli import main
from pipeline.config import Config, ExecutionParams, TrackParams, VideoParams, WhipSpec
from pipeline.jobs.frames import TRACKING_PIXELS, ranges, sample_frames
from pipeline.jobs.track import TrackJob, run_track
from pipeline.records import PlanarFrame
from pipeline.skeleton import end_strays
from pipeline.stations import QUALITY_OCCLUDED, QUALITY_OK, QUALITY_TRUNCATED
from pipeline.synthetic import (
    WALL_PHOTOS,
    SceneParams,
    release_frame,
    render_whip_video,
    scene_anchor,
    scene_camera,
    truth_table,
)
from pipeline.tables import station_table
from pipeline.track import (
    MAX_TIP_GAP_WIDTHS,
    TIP_OFF_CENTRE_WIDTHS,
    FrameTrack,
    TrackError,
    _smear_unseen,
    _tip_unseen,
    finish,
    prepare,
    search_window,
    track_chunk,
    track_frame,
)
from pipeline.video import keyframe_indices, read_range, write_video

# Accuracy targets on rendered footage with truth (sharp 1 ms exposure, smooth wall).
MEAN_PX = 0.5
P95_PX = 1.5
TIP_P95_PX = 2.0
RELEASE_FRAMES = 1.0
# The bundled sample, tracked as it was before this tracker placed its stations at known arc lengths.
SAMPLE_MEAN_PX = 0.25
SAMPLE_P95_PX = 0.74
SAMPLE_TIP_P95_PX = 1.18
SAME_PX = 0.25  # a range's first frame, one process vs the worker pool: below the tracking error
REPO = Path(__file__).resolve().parents[2]


def render(
    tmp_path: Path,
    reference,
    spec,
    *,
    name: str,
    duration_s: float = 0.5,
    size=(1280, 720),
    crf: int = 20,
    **scene,
):
    """Render a clip and its camera.json; returns (video path, camera path, truth table, params)."""
    camera = scene_camera(image_size=size, distance_m=scene.pop("distance_m", 2.1))
    params = SceneParams(**scene)
    video = tmp_path / f"{name}.mp4"
    write_video(video, render_whip_video(camera, spec, reference, params, duration_s), params.fps, crf=crf)
    camera_path = tmp_path / f"{name}.camera.json"
    storage.write_json(camera_path, camera_to_json(camera))
    return video, camera_path, truth_table(camera, spec, reference, params, duration_s), params


def track(video: Path, calibration: Path, out: Path, config: Config | None = None):
    """``run_track`` on a video; the outcome."""
    return run_track(TrackJob(video, calibration, results_dir=out), config or Config())


def table(outcome) -> pd.DataFrame:
    """The tracked stations of an outcome as the station table."""
    return station_table(outcome.tracks.stations)


def joined(tracks: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Tracks beside the truth by frame and station; truth columns end in _true (valid_true: visible)."""
    both = tracks.merge(truth, on=["frame", "station"], suffixes=("", "_true"))
    return both.assign(error_px=np.hypot(both.x_px - both.x_px_true, both.y_px - both.y_px_true))


@pytest.fixture(scope="module")
def plain_clip(tmp_path_factory, rod_reference, spec):
    tmp_path = tmp_path_factory.mktemp("plain")
    video, camera_path, truth, params = render(tmp_path, rod_reference, spec, name="plain", seed=1)
    # Workers even for this short clip, so the pool's path is the one measured against the truth.
    pool = Config(execution=ExecutionParams(min_frames_per_worker=0))
    outcome = track(video, camera_path, tmp_path / "out", pool)
    return outcome, truth, params


def test_stations_meet_the_targets(plain_clip):
    outcome, truth, _ = plain_clip
    both = joined(table(outcome), truth)
    seen = both[both.valid]
    assert len(seen) > 0.9 * len(both)
    assert seen.error_px.mean() <= MEAN_PX
    assert np.percentile(seen.error_px, 95) <= P95_PX
    assert np.percentile(seen[seen.station == 10].error_px, 95) <= TIP_P95_PX


def test_release_time_within_a_frame(plain_clip):
    outcome, truth, params = plain_clip
    per_frame = table(outcome).drop_duplicates("frame").set_index("frame").t_s
    truth_t = truth.drop_duplicates("frame").set_index("frame").t_s
    offset_frames = np.median(per_frame - truth_t) * params.fps
    assert abs(offset_frames) <= RELEASE_FRAMES


def test_metres_and_outputs(plain_clip, spec):
    outcome, truth, _ = plain_clip
    both = joined(table(outcome), truth)
    ok = both[both.quality == QUALITY_OK]
    error_m = np.hypot(ok.x_m - ok.x_m_true, ok.y_m - ok.y_m_true)
    assert error_m.mean() < 0.002  # about 0.5 px at 2.2 mm/px
    assert outcome.summary["median_length_ratio"] == pytest.approx(1.0, abs=0.01)
    out = outcome.tracks_path.parent
    written = {p.name for p in out.iterdir()}
    assert {"tracks.parquet", "tracks.csv", "camera.json", "anchor.json", "track.json"} <= written
    assert list(pd.read_csv(out / "tracks.csv").columns[:9]) == [
        "frame",
        "t_s",
        "station",
        "s_m",
        "x_px",
        "y_px",
        "x_m",
        "y_m",
        "valid",
    ]


def test_one_process_tracks_as_the_worker_pool(plain_clip, tmp_path):
    """The pool samples the same frames for the background; its ranges' first frames search the
    whole image (so their gain and noise level, and with them the whip's coverage, differ a little),
    nothing else differs."""
    outcome, _, _ = plain_clip
    video = outcome.tracks_path.parents[1] / "plain.mp4"
    config = Config(execution=ExecutionParams(workers=1))
    alone = track(video, video.with_suffix(".camera.json"), tmp_path / "alone", config)
    a, b = table(alone), table(outcome)
    pd.testing.assert_frame_equal(a[["frame", "station", "quality"]], b[["frame", "station", "quality"]])
    execution = ExecutionParams(min_frames_per_worker=0)
    pieces = ranges(
        int(a.frame.max()) + 1, 8 * execution.workers, execution.chunk_frames, keyframe_indices(video)
    )
    first = a.frame.isin([start for start, _ in pieces])
    difference = np.abs(a[["x_px", "y_px"]].to_numpy() - b[["x_px", "y_px"]].to_numpy())
    assert np.nanmax(difference[~first.to_numpy()]) == 0.0
    assert np.nanmax(difference[first.to_numpy()]) < SAME_PX
    assert alone.tracks.release.time_s == pytest.approx(outcome.tracks.release.time_s, abs=1e-4)


def plain_context(plain_clip, spec):
    """The plain clip's video, default tracking settings and a tracking context from 15 of its frames."""
    outcome, _, _ = plain_clip
    video = outcome.tracks_path.parents[1] / "plain.mp4"
    params = TrackParams()
    camera = scene_camera()
    context = prepare(camera, spec, sample_frames(video, 15, None), params, anchor=board_anchor(camera))
    return video, params, context


def test_converting_only_the_searched_window_tracks_as_converting_whole_frames(plain_clip, spec):
    """Tracking reads 4:2:0 frames as planes and converts only the window it searches."""
    video, params, context = plain_context(plain_clip, spec)
    planar = list(read_range(video, 20, 60, pixel_format=TRACKING_PIXELS))
    assert all(isinstance(frame, PlanarFrame) for frame in planar)
    windowed = track_chunk(planar, context, params)
    whole = track_chunk([frame.bgr() for frame in planar], context, params)
    assert all(
        np.array_equal(a.stations_px, b.stations_px, equal_nan=True)
        for a, b in zip(windowed, whole, strict=True)
    )
    assert sum(np.isfinite(track.stations_px).all() for track in windowed) >= 35


def test_the_tips_end_run_is_measured_only_when_asked_and_changes_no_station(plain_clip, spec):
    """Without ``tip_run`` (no exposure given) the run across the tip's end is not measured and the
    stations are the same to the bit; finishing with an exposure then refuses, rather than letting
    every tip pass the smear check unmeasured."""
    video, params, context = plain_context(plain_clip, spec)
    frames = list(read_range(video, 40, 50, pixel_format=TRACKING_PIXELS))
    measured = track_chunk(frames, context, params)
    unmeasured = track_chunk(frames, context, params, tip_run=False)
    whole = [track for track in measured if track.quality == QUALITY_OK]
    assert whole, "the clip's swinging frames show the whole whip"
    assert all(np.isfinite(track.tip_span_px) and np.isfinite(track.tip_offset_px) for track in whole)
    assert all(np.isnan(track.tip_span_px) and np.isnan(track.tip_offset_px) for track in unmeasured)
    for a, b in zip(measured, unmeasured, strict=True):
        np.testing.assert_array_equal(a.stations_px, b.stations_px)
        assert (a.quality, a.tip_ambiguous) == (b.quality, b.tip_ambiguous)
    with pytest.raises(ValueError, match="tip_run"):
        finish(unmeasured, context, 240.0, exposure_s=1 / 240)


# A wall patch in the search window that is noisier in one frame than in the background's samples: a
# contrast of half the smallest low threshold (SegmentParams.min_contrast) is no foreground over the whole
# frame, yet it is the window's median contrast, several times the samples' noise, and the window's
# thresholds rise with it.
WINDOW_PATTERN_SHARE = 0.5
# The faded tip's peak contrast, in smallest low thresholds: above the whole frame's thresholds, below the
# raised ones of the window.
FADED_TIP_LOWS = 2.5
WINDOW_FRAME = 60  # after release: the whip swings free, wholly in view


def test_a_whip_found_short_in_the_search_window_is_searched_for_in_the_whole_frame(plain_clip, spec, rng):
    """The window near the previous frame's whip only saves time: a whip it finds short (here its faint
    tip lost to the thresholds of a window noisier than the frame) is looked for over the whole frame,
    which shows it whole, rather than accepted because the piece left touches no edge of the window
    (before, this frame was occluded at 0.88 L)."""
    outcome, truth, _ = plain_clip
    video = outcome.tracks_path.parents[1] / "plain.mp4"
    params = TrackParams()
    camera = scene_camera()
    context = prepare(camera, spec, sample_frames(video, 15, None), params, anchor=board_anchor(camera))
    frames = read_range(video, WINDOW_FRAME - 1, WINDOW_FRAME + 1, pixel_format=TRACKING_PIXELS)
    before, frame = (f.bgr() for f in frames)
    previous = track_frame(before, context, params)
    assert previous.quality == QUALITY_OK
    x0, y0, x1, y1 = search_window(previous, context)
    wall = context.background.astype(np.float64)
    image = frame.astype(np.float64)
    # The tip's last tenth faded towards the wall, to a peak contrast of FADED_TIP_LOWS low thresholds.
    true_px = truth[truth.frame == WINDOW_FRAME].sort_values("station")[["x_px", "y_px"]].to_numpy()
    near_tip = np.zeros(frame.shape[:2], np.uint8)
    thickness = round(4 * context.whip_width_px)
    cv2.polylines(near_tip, [np.round(true_px[9:]).astype(np.int32)], False, 1, thickness)
    tip = near_tip.astype(bool)
    floor = params.segment.min_contrast
    share = FADED_TIP_LOWS * floor / np.abs(image - wall)[tip].max()
    image[tip] = wall[tip] + share * (image[tip] - wall[tip])
    # Noise of +-WINDOW_PATTERN_SHARE low thresholds, its signs at random, over the window: the frame's
    # gain (a median ratio) is unchanged, the window's median contrast rises to it.
    sign = rng.choice([-1.0, 1.0], size=(y1 - y0, x1 - x0))[..., None]
    image[y0:y1, x0:x1] += sign * WINDOW_PATTERN_SHARE * floor
    edited = np.clip(np.round(image), 0, 255).astype(np.uint8)
    whole = track_frame(edited, context, params)
    assert whole.quality == QUALITY_OK, "the whole frame must show the faded whip whole for this test"
    windowed = track_frame(edited, context, params, previous)
    assert windowed.quality == QUALITY_OK
    np.testing.assert_array_equal(windowed.stations_px, whole.stations_px)


def test_occluder_frames_are_flagged_and_no_station_sits_on_it(tmp_path, rod_reference, spec):
    video, camera_path, truth, _ = render(
        tmp_path,
        rod_reference,
        spec,
        name="occluded",
        duration_s=0.4,  # the pole has passed by 0.35 s
        size=(960, 540),
        occluder_s=(0.2, 0.35),
        seed=2,
    )
    both = joined(table(track(video, camera_path, tmp_path / "out")), truth)
    hidden_frames = set(both[~both.valid_true].frame)
    assert hidden_frames, "the pole must hide part of the whip for this test to mean anything"
    flagged = both[both.frame.isin(hidden_frames)].drop_duplicates("frame")
    assert (flagged.quality == QUALITY_OCCLUDED).mean() > 0.8
    placed = both[both.frame.isin(hidden_frames) & both.valid]
    assert (placed.error_px < 3.0).all()  # every station placed is on the whip, not on the pole


def test_tip_leaving_the_frame_is_truncated(tmp_path, rod_reference, spec):
    video, camera_path, truth, _ = render(
        tmp_path, rod_reference, spec, name="near", size=(960, 540), distance_m=1.2, seed=3
    )
    both = joined(table(track(video, camera_path, tmp_path / "out")), truth)
    out_frames = set(both[(both.station == 10) & ~both.valid_true].frame)
    assert out_frames, "the tip must leave the view for this test to mean anything"
    flagged = both[both.frame.isin(out_frames)].drop_duplicates("frame")
    assert (flagged.quality == QUALITY_TRUNCATED).mean() > 0.8
    seen = both[both.frame.isin(out_frames) & both.valid & both.valid_true]
    assert seen.error_px.mean() < 1.0
    hidden = both[both.frame.isin(out_frames) & ~both.valid_true & both.valid]
    beyond_px = np.maximum.reduce(
        [-hidden.x_px_true, hidden.x_px_true - 959, -hidden.y_px_true, hidden.y_px_true - 539]
    )
    assert (beyond_px < 3.0).all()  # nothing extrapolated past the border, beyond the tracker's own error


def test_video_without_a_whip_is_a_clear_error(tmp_path, rng):
    camera = scene_camera(image_size=(320, 180))
    frames = [rng.integers(100, 110, (180, 320, 3), dtype=np.uint8) for _ in range(20)]
    write_video(tmp_path / "empty.mp4", frames, 240.0)
    storage.write_json(tmp_path / "camera.json", camera_to_json(camera))
    with pytest.raises(TrackError, match="whip was found in only 0 of 20 frames"):
        track(tmp_path / "empty.mp4", tmp_path / "camera.json", tmp_path / "out")
    assert not (tmp_path / "out" / "tracks.parquet").exists()


def test_cli_tracks_the_bundled_sample(tmp_path, capsys):
    code = main(
        [
            "track",
            str(REPO / "videos" / "sample.mp4"),
            "--calibration",
            str(REPO / "calibration" / "sample"),
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    assert "release" in capsys.readouterr().out
    both = joined(
        pd.read_parquet(tmp_path / "tracks.parquet"),
        pd.read_parquet(REPO / "videos" / "sample.truth.parquet"),
    )
    seen = both[both.valid]
    # At least as well as before stations were placed at their arc length (0.254, 0.737 and 1.178 px),
    # with the calibrated, not the true, camera.
    assert seen.error_px.mean() <= SAMPLE_MEAN_PX
    assert np.percentile(seen.error_px, 95) <= SAMPLE_P95_PX
    assert np.percentile(seen[seen.station == 10].error_px, 95) <= SAMPLE_TIP_P95_PX


def _children_of(pid: int) -> list[tuple[int, bytes]]:
    """The (pid, command line) of every child of process ``pid``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            if parent == pid:
                found.append((int(stat.parent.name), (stat.parent / "cmdline").read_bytes()))
    return found


def _fork_server_below(pid: int) -> int | None:
    """The pid of multiprocessing's fork server among the children of process ``pid``, or None."""
    servers = [child for child, line in _children_of(pid) if b"multiprocessing.forkserver" in line]
    return servers[0] if servers else None


def test_ctrl_c_while_the_worker_pool_starts_is_one_line(tmp_path):
    """Interrupted while the fork server imports the tracker (no worker forked yet: the wait in the
    pool's submit), ``whip track`` on the sample split over workers stops with one line."""
    config = tmp_path / "whip.toml"
    config.write_text("[execution]\nmin_frames_per_worker = 0\n")
    command = [sys.executable, "-m", "pipeline.cli", "track", str(REPO / "videos" / "sample.mp4")]
    command += ["--calibration", str(REPO / "calibration" / "sample"), "--out", str(tmp_path / "out")]
    child = subprocess.Popen(
        [*command, "--config", str(config)],
        cwd=REPO,
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group, so the signal reaches the server too, as a terminal's does
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as in a terminal
    )
    # Sent as soon as the server exists: the pool holds Ctrl-C while it spawns the server, then defers it
    # while the server imports; either way it must stop the run with one line.
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and child.poll() is None and not _fork_server_below(child.pid):
        time.sleep(0.005)
    os.killpg(child.pid, signal.SIGINT)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130, err
    assert [line for line in err.splitlines() if not line.startswith("whip: ")] == [], err
    assert not (tmp_path / "out" / "tracks.parquet").exists()


def test_whip_starting_on_the_left_is_mirrored_to_positive_x(tmp_path, rod_reference, spec):
    """World x points to the side the whip starts on, whichever side of the image that is."""
    camera = scene_camera(image_size=(640, 360))
    mirrored = scene_anchor(camera).mirrored()  # renders world +x to the image's left
    params = SceneParams(seed=5)
    video = tmp_path / "left.mp4"
    write_video(
        video, render_whip_video(camera, spec, rod_reference, params, 0.5, anchor=mirrored), params.fps
    )
    storage.write_json(tmp_path / "camera.json", camera_to_json(camera))  # the board's x to the right
    truth = truth_table(camera, spec, rod_reference, params, 0.5, anchor=mirrored)
    outcome = track(video, tmp_path / "camera.json", tmp_path / "out")
    both = joined(table(outcome), truth)
    ok = both[both.quality == QUALITY_OK]
    assert len(ok) > 0.5 * len(both)
    assert np.hypot(ok.x_m - ok.x_m_true, ok.y_m - ok.y_m_true).mean() < 0.003
    assert ok[ok.station == 10].x_m.iloc[0] > 0.9  # the tip starts at +L


# ---------------------------------------------------------------- footage the sample is not

# The two kinds of scene the tracker is held to, each drawn at random (this seed) from wide ranges:
# a 1 ms exposure with a hub twice the whip's width hiding its base and a rounded tip, over a smooth or
# a photographed wall; and phone slow motion (1/240 s at 240 fps) over a photographed wall at CRF 28.
SCENE_SEED = 20_150
HUB_TARGETS = {"mean": 0.5, "p95": 1.5, "tip_p95": 2.0, "ok": 0.95}
BLUR_TARGETS = {"mean": 0.8, "p95": 2.0, "tip_p95": 3.0, "ok": 0.90}
PIVOT_PX = 0.5  # the centre of rotation from the motion, with a hub twice the whip's width


def draw_scene(rng: np.random.Generator, *, photo_only: bool) -> dict:
    """Wall, whip colour (lighter or darker than the wall), wall texture scale and seed, at random."""
    dark = rng.random() < 0.5
    whip = rng.uniform(20, 80, 3) if dark else rng.uniform(200, 245, 3)
    if dark and rng.random() < 0.5:
        whip[2] = rng.uniform(150, 220)  # a coloured whip
    walls = list(WALL_PHOTOS) if photo_only else ["smooth", *WALL_PHOTOS]
    return {
        "wall": str(rng.choice(walls)),
        "whip_bgr": tuple(int(v) for v in whip),
        # The wall's levels contrast with the whip, as the README asks of a filming set-up.
        "wall_range": (rng.uniform(95, 120), rng.uniform(210, 240))
        if dark
        else (rng.uniform(15, 40), rng.uniform(130, 160)),
        "wall_scale": float(rng.uniform(1.0, 2.5)),
        "seed": int(rng.integers(0, 1_000_000)),
    }


def scene_accuracy(both: pd.DataFrame) -> dict[str, float]:
    """The targets' numbers: post-release frames flagged ok, their valid stations 0-10 (a tip that
    cannot be told is kept out of the fit, so out of these too); and the share of those frames whose
    tip station is valid."""
    post = both[both.t_s_true >= 0]
    ok_frames = post[post.quality == QUALITY_OK]
    ok = ok_frames[ok_frames.valid]
    return {
        "mean": float(ok.error_px.mean()),
        "p95": float(np.percentile(ok.error_px, 95)),
        "tip_p95": float(np.percentile(ok[ok.station == 10].error_px, 95)),
        "ok": float((post.drop_duplicates("frame").quality == QUALITY_OK).mean()),
        "tip_valid": float(ok_frames[ok_frames.station == 10].valid.mean()),
    }


def meets(accuracy: dict[str, float], targets: dict[str, float]) -> None:
    for key, bound in targets.items():
        if key == "ok":
            assert accuracy[key] >= bound, (key, accuracy)
        else:
            assert accuracy[key] <= bound, (key, accuracy)


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def without_pivot(camera_path: Path) -> None:
    """Rewrite a camera.json as if board.toml gave no pivot_mm."""
    document = read_json(camera_path)
    document["board"]["pivot_board_m"] = None
    storage.write_json(camera_path, document)


@pytest.fixture(scope="module")
def hub_clip(tmp_path_factory, rod_reference):
    rng = np.random.default_rng([SCENE_SEED, 1])
    spec = WhipSpec(tip_shape="rounded")
    scene = draw_scene(rng, photo_only=False)
    crf = int(rng.integers(18, 24))
    tmp_path = tmp_path_factory.mktemp("hub")
    hub = {"hub_radius_m": 2 * spec.radius_m, "hub_bgr": tuple(int(v) for v in rng.uniform(60, 200, 3))}
    video, camera_path, truth, params = render(
        tmp_path, rod_reference, spec, name="hub", duration_s=0.45, crf=crf, **hub, **scene
    )
    without_pivot(camera_path)
    config = Config(whip=spec)
    outcome = track(video, camera_path, tmp_path / "out", config)
    return outcome, truth, params, scene, (video, camera_path, spec)


def test_hub_rounded_tip_any_wall_meets_the_targets_with_the_pivot_from_the_motion(hub_clip):
    outcome, truth, _, scene, _ = hub_clip
    accuracy = scene_accuracy(joined(table(outcome), truth))
    meets(accuracy, HUB_TARGETS)
    assert outcome.tracks.anchor.source == "motion", scene


def test_pivot_from_the_motion_is_within_half_a_pixel_and_says_how_well(hub_clip):
    outcome, _, _, scene, _ = hub_clip
    camera = scene_camera()
    pivot = outcome.tracks.pivot
    assert pivot.motion is not None
    assert np.hypot(*(pivot.motion.pivot_px - pivot_pixel(camera, scene_anchor(camera)))) <= PIVOT_PX, scene
    info = read_json(outcome.tracks_path.parent / "track.json")["pivot"]
    anchor = read_json(outcome.tracks_path.parent / "anchor.json")
    assert info["source"] == anchor["source"] == "motion"
    assert 0 < info["sigma_px"] == anchor["pivot_sigma_px"] < PIVOT_PX
    assert info["sigma_mm"] == pytest.approx(anchor["pivot_sigma_mm"])
    assert info["from_motion"]["swing_deg"] > 45


def test_release_within_a_frame_with_a_hub(hub_clip):
    outcome, truth, params, _, _ = hub_clip
    per_frame = table(outcome).drop_duplicates("frame").set_index("frame").t_s
    truth_t = truth.drop_duplicates("frame").set_index("frame").t_s
    assert abs(np.median(per_frame - truth_t) * params.fps) <= RELEASE_FRAMES


def test_pivot_mm_far_from_the_centre_of_rotation_is_warned(hub_clip, tmp_path):
    """board.toml's pivot 15 mm off the axis: tracked from it (it overrides), with a warning that says
    how far apart the two are."""
    _, _, _, _, (video, camera_path, spec) = hub_clip
    document = read_json(camera_path)
    document["board"]["pivot_board_m"] = [0.515, -0.1]  # 15 mm along the board's rows
    moved = tmp_path / "camera.json"
    storage.write_json(moved, document)
    outcome = track(video, moved, tmp_path / "out", Config(whip=spec))
    assert outcome.tracks.anchor.source == "board"
    assert any("pivot_mm" in warning and "centre of rotation" in warning for warning in outcome.warnings)
    info = read_json(tmp_path / "out" / "track.json")
    assert info["pivot"]["board_vs_motion_mm"] == pytest.approx(15.0, abs=1.0)
    assert info["pivot"]["warning"] in info["warnings"]


@pytest.fixture(scope="module")
def blur_clip(tmp_path_factory, rod_reference):
    rng = np.random.default_rng([SCENE_SEED, 2])
    spec = WhipSpec(tip_shape=str(rng.choice(["flat", "rounded"])))
    scene = draw_scene(rng, photo_only=True)
    tmp_path = tmp_path_factory.mktemp("blur")
    video, camera_path, truth, params = render(
        tmp_path, rod_reference, spec, name="blur", duration_s=0.5, crf=28, exposure_s=1 / 240, **scene
    )
    config = Config(whip=spec, video=VideoParams(exposure_s=1 / 240))
    return track(video, camera_path, tmp_path / "out", config), truth, params, scene


def test_phone_slow_motion_over_a_photo_wall_meets_the_targets(blur_clip):
    outcome, truth, _, scene = blur_clip
    accuracy = scene_accuracy(joined(table(outcome), truth))
    meets(accuracy, BLUR_TARGETS)
    assert scene["wall"] in WALL_PHOTOS


def test_the_tip_blur_is_said_when_it_exceeds_the_whips_width(blur_clip):
    """The tip moves several whip widths in one exposure: track.json says so, and its blur per exposure
    is the tip's speed times the exposure (from the truth: its 95th percentile, within 15 %)."""
    outcome, truth, params, _ = blur_clip
    blur = read_json(outcome.tracks_path.parent / "track.json")["blur"]
    assert blur["exposure_s"] == pytest.approx(1 / 240)
    assert blur["exceeds_whip_width"] and blur["note"] in outcome.warnings
    tip = truth[truth.station == 10].sort_values("frame")[["x_px", "y_px"]].to_numpy()
    speed = np.percentile(np.hypot(*np.diff(tip, axis=0).T), 95) * params.fps
    assert blur["tip_blur_px"] == pytest.approx(speed * params.exposure_s, rel=0.15)
    assert blur["tip_smear_px"] > 2 * blur["whip_width_px"]


# ---------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def short_clip(tmp_path_factory, rod_reference, spec):
    """0.2 s of a small video: the whip has only begun to fall (its base turns through about 35 degrees)."""
    tmp_path = tmp_path_factory.mktemp("short")
    return render(tmp_path, rod_reference, spec, name="short", duration_s=0.2, size=(640, 360), seed=7)


def test_a_whip_that_never_swings_far_enough_is_a_one_line_error_suggesting_pivot_mm(short_clip, tmp_path):
    video, camera_path, _, _ = short_clip
    bare = tmp_path / "camera.json"
    bare.write_bytes(camera_path.read_bytes())
    without_pivot(bare)
    with pytest.raises(
        TrackError, match=r"turns through (only|less than) \d+ degrees.*give pivot_mm in board.toml"
    ) as caught:
        track(video, bare, tmp_path / "out")
    assert "\n" not in str(caught.value)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_whip_that_never_swings_far_enough_is_tracked_from_pivot_mm(short_clip, tmp_path):
    video, camera_path, _, _ = short_clip
    outcome = track(video, camera_path, tmp_path / "out")
    assert outcome.tracks.anchor.source == "board"
    assert "turns through only" in read_json(tmp_path / "out" / "track.json")["pivot"]["from_motion_note"]


def test_a_pivot_outside_the_image_is_said(short_clip, tmp_path):
    video, camera_path, _, _ = short_clip
    document = read_json(camera_path)
    document["board"]["pivot_board_m"] = [-2.0, -3.0]  # metres off the board: far outside the view
    storage.write_json(tmp_path / "camera.json", document)
    with pytest.raises(TrackError, match="outside the 640x360 image"):
        track(video, tmp_path / "camera.json", tmp_path / "out")
    assert not (tmp_path / "out" / "tracks.parquet").exists()


# ---------------------------------------------------------------- a tip that is not seen


def test_a_visible_end_over_a_whip_width_short_of_the_tip_is_not_a_whole_whip(rng):
    """The tip station is placed along the last segment past the visible end: beyond a whip width it is
    extrapolated, so the frame is not ok. A rounded tip's cap counts as seen length; whatever the whip."""
    for _ in range(20):
        spec = WhipSpec(
            length_m=float(rng.uniform(0.3, 2.0)),
            radius_m=float(rng.uniform(0.001, 0.01)),
            tip_shape=str(rng.choice(["flat", "rounded"])),
        )
        end_m = spec.length_m + spec.tip_cap_m
        gap_m = MAX_TIP_GAP_WIDTHS * 2.0 * spec.radius_m
        assert not _tip_unseen(end_m, spec)
        assert not _tip_unseen(end_m - 0.9 * gap_m, spec)
        assert _tip_unseen(end_m - 1.1 * gap_m, spec)


def _smearing(
    blur_px: np.ndarray, span_px: np.ndarray, offset_px: float = 0.0, *, along_whip: bool = False
) -> tuple[list[FrameTrack], np.ndarray]:
    """Whole frames whose tip moves ``blur_px`` (F,) pixels a frame, across the whip (or along it), the run
    across its end measured ``span_px`` (F,) wide with the tip ``offset_px`` off its centre, and the
    ridge's spread that of a sharp whip (it saw no smear); and their stations (F, 11, 2) pixels."""
    frames = len(blur_px)
    stations_px = np.full((frames, 11, 2), np.nan)
    travel = np.cumsum(blur_px)
    if along_whip:  # the whip lies along x, and so does the motion
        stations_px[:, -1] = np.column_stack([200.0 + travel, np.full(frames, 100.0)])
        stations_px[:, -2] = stations_px[:, -1] - (50.0, 0.0)
    else:  # the whip hangs along y, the tip moves along x
        stations_px[:, -1] = np.column_stack([travel, np.full(frames, 100.0)])
        stations_px[:, -2] = stations_px[:, -1] - (0.0, 50.0)
    missing = np.full((11, 2), np.nan)
    tracked = [
        FrameTrack(missing, missing, 1.0, QUALITY_OK, tip_span_px=float(span), tip_offset_px=offset_px)
        for span in span_px
    ]
    return tracked, stations_px


def test_a_tip_is_not_valid_where_its_smear_is_mostly_unseen_or_it_lies_off_the_smears_centre(rng):
    """A tip moving b px across the whip in one exposure smears b + w / 2 across. Measured that wide, with
    the tip at its centre, the tip is the whip at mid-exposure and valid, whether or not the ridge search
    saw a smear (before, a tip whose ridge saw none was rejected for a smear mostly unseen); measured as
    narrow as the sharp whip, the whip was anywhere within half the unseen part; off the centre of the
    run seen, the tip followed one side of the smear: either beyond TIP_OFF_CENTRE_WIDTHS whip widths
    is not told. Motion along the whip
    widens nothing across it. Whatever the whip and the speed."""
    for _ in range(20):
        width_px = float(rng.uniform(3.0, 12.0))
        fps = float(rng.uniform(120.0, 960.0))
        limit_px = 2.0 * TIP_OFF_CENTRE_WIDTHS * width_px  # the unseen part of the smear that is a guess
        # Blur per frame, exposure a full frame: half the frames well within, half well beyond the limit.
        blur_px = 0.5 * width_px + limit_px * np.repeat([0.5, 1.5], 5)
        sharp_px = np.full(blur_px.size, width_px)
        whole = _smearing(blur_px, blur_px + 0.5 * width_px)
        assert not _smear_unseen(*whole, width_px, fps, 1.0 / fps).any()
        unseen = _smear_unseen(*_smearing(blur_px, sharp_px), width_px, fps, 1.0 / fps)
        # The end frames' speeds are one-sided; the middle ones mix both halves' steps.
        assert not unseen[:3].any() and unseen[-3:].all()
        assert not _smear_unseen(*_smearing(blur_px, sharp_px), width_px, fps, 0.0).any()  # exposure unknown
        along = _smearing(blur_px, sharp_px, along_whip=True)
        assert not _smear_unseen(*along, width_px, fps, 1.0 / fps).any()
        for side in (-1.0, 1.0):
            near = _smearing(blur_px, blur_px + 0.5 * width_px, side * 0.8 * TIP_OFF_CENTRE_WIDTHS * width_px)
            off = _smearing(blur_px, blur_px + 0.5 * width_px, side * 1.2 * TIP_OFF_CENTRE_WIDTHS * width_px)
            assert not _smear_unseen(*near, width_px, fps, 1.0 / fps).any()
            assert _smear_unseen(*off, width_px, fps, 1.0 / fps).all()


# ---------------------------------------------------------------- a smeared tip at the bottom of the swing

# Phone slow motion at the tip's fastest: the rod's motion from a random instant near the bottom of the
# swing, a full-frame exposure of 1/240 to 1/120 s, a photographed wall, either tip and CRF 24-30.
SMEAR_SEED = 20_151
SMEAR_FRAMES = 10  # enough for the targets' percentiles to mean something, few enough to render fast
SMEAR_START_S = (0.34, 0.44)  # the rod released from horizontal sweeps past the bottom then
BACKGROUND_FPS = 12.0  # samples of the whole swing for the background, as a video's are spread over it


def test_a_smeared_tip_at_the_bottom_of_the_swing_meets_the_targets_where_valid(tmp_path, rod_reference):
    """On the frames flagged ok, the valid stations meet the phone-slow-motion targets: a tip whose
    position cannot be told (its centreline's end strays from the whip's continuation) is not valid,
    rather than a confident wrong number."""
    rng = np.random.default_rng(SMEAR_SEED)
    fps = float(rng.uniform(120.0, 240.0))
    spec = WhipSpec(tip_shape=str(rng.choice(["flat", "rounded"])))
    scene = draw_scene(rng, photo_only=True)
    crf = int(rng.integers(24, 31))
    start = int(np.searchsorted(rod_reference.t_s, rng.uniform(*SMEAR_START_S)))
    motion = replace(
        rod_reference,
        t_s=rod_reference.t_s[start:] - rod_reference.t_s[start],
        nodes_m=rod_reference.nodes_m[start:],
        energy_j=rod_reference.energy_j[start:],
    )
    params = SceneParams(fps=fps, still_frames=1, exposure_s=1.0 / fps, **scene)
    camera = scene_camera()
    duration_s = SMEAR_FRAMES / fps
    video, spread = tmp_path / "smear.mp4", tmp_path / "spread.mp4"
    write_video(video, render_whip_video(camera, spec, motion, params, duration_s), fps, crf=crf)
    write_video(
        spread,
        render_whip_video(camera, spec, rod_reference, replace(params, fps=BACKGROUND_FPS), 0.5),
        BACKGROUND_FPS,
        crf=crf,
    )
    track_params = TrackParams()
    context = prepare(
        camera, spec, list(read_range(spread, 0, 100)), track_params, anchor=board_anchor(camera)
    )
    tracked = track_chunk(read_range(video, 0, 100), context, track_params)
    truth = truth_table(camera, spec, motion, params, duration_s)
    moving = [frame for frame in range(len(tracked)) if frame >= release_frame(params)]
    ok = [frame for frame in moving if tracked[frame].quality == QUALITY_OK]
    errors, tips = [], []
    for frame in ok:
        true_px = truth[truth.frame == frame].sort_values("station")[["x_px", "y_px"]].to_numpy()
        error_px = np.hypot(*(tracked[frame].stations_px - true_px).T)
        if tracked[frame].tip_ambiguous:
            error_px = error_px[:-1]
        else:
            tips.append(error_px[-1])
        errors.append(error_px)
    every = np.concatenate(errors)
    accuracy = {
        "mean": float(every.mean()),
        "p95": float(np.percentile(every, 95)),
        "tip_p95": float(np.percentile(tips, 95)),
        "ok": len(ok) / len(moving),
    }
    meets(accuracy, BLUR_TARGETS)
    assert len(tips) >= 0.5 * len(ok), "most tips must still be placed for this test to mean anything"


def test_a_centreline_end_that_strays_from_the_whips_continuation_is_told(rng):
    """A free end bent as a whip bends (its curvature falling to zero at the tip) does not stray;
    one hooked across by more than half a width over its last width does; whatever the whip."""
    for _ in range(20):
        width_px = float(rng.uniform(3.0, 12.0))
        length_px = float(rng.uniform(15.0, 40.0)) * width_px
        # The turning rate at the base of the end's stretch, at most one whip width of radius in 15.
        curvature = float(rng.uniform(-1.0, 1.0)) / (15.0 * width_px)
        s = np.arange(0.0, length_px, 2.0)
        angle = float(rng.uniform(0, 2 * np.pi)) + curvature * (s - 0.5 * s**2 / length_px)
        steps = np.column_stack([np.cos(angle), np.sin(angle)]) * 2.0
        points = np.cumsum(steps, axis=0) + rng.normal(0.0, 0.1, steps.shape)  # ridge noise
        assert not end_strays(points, width_px)
        hooked = points.copy()
        last = s > length_px - width_px
        normal = np.array([-np.sin(angle[-1]), np.cos(angle[-1])])
        across = rng.choice([-1.0, 1.0]) * rng.uniform(0.7, 1.5) * width_px
        hooked[last] += np.linspace(0.0, 1.0, int(last.sum()))[:, None] * across * normal
        assert end_strays(hooked, width_px)
