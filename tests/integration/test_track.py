"""Tracking rendered footage against its truth, and the bundled sample through the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import storage
from pipeline.camera import board_anchor
from pipeline.camera_json import camera_to_json
from pipeline.cli import main
from pipeline.config import Config, ExecutionParams, TrackParams
from pipeline.jobs.frames import TRACKING_PIXELS, sample_frames
from pipeline.jobs.track import TrackJob, run_track
from pipeline.records import PlanarFrame
from pipeline.stations import QUALITY_OCCLUDED, QUALITY_OK, QUALITY_TRUNCATED
from pipeline.synthetic import SceneParams, render_whip_video, scene_anchor, scene_camera, truth_table
from pipeline.tables import station_table
from pipeline.track import TrackError, prepare, track_chunk
from pipeline.video import read_range, write_video

# Accuracy targets on rendered footage with truth (sharp 1 ms exposure, smooth wall).
MEAN_PX = 0.5
P95_PX = 1.5
TIP_P95_PX = 2.0
RELEASE_FRAMES = 1.0
SAME_PX = 0.05  # one process vs the worker pool: far below the tracking error
REPO = Path(__file__).resolve().parents[2]


def render(tmp_path: Path, reference, spec, *, name: str, duration_s: float = 0.5, size=(1280, 720), **scene):
    """Render a clip and its camera.json; returns (video path, camera path, truth table, params)."""
    camera = scene_camera(image_size=size, distance_m=scene.pop("distance_m", 2.1))
    params = SceneParams(**scene)
    video = tmp_path / f"{name}.mp4"
    write_video(video, render_whip_video(camera, spec, reference, params, duration_s), params.fps)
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
    whole image (so their noise level, and threshold, differ a little), nothing else differs."""
    outcome, _, _ = plain_clip
    video = outcome.tracks_path.parents[1] / "plain.mp4"
    config = Config(execution=ExecutionParams(workers=1))
    alone = track(video, video.with_suffix(".camera.json"), tmp_path / "alone", config)
    a, b = table(alone), table(outcome)
    pd.testing.assert_frame_equal(a[["frame", "station", "quality"]], b[["frame", "station", "quality"]])
    assert np.nanmax(np.abs(a[["x_px", "y_px"]].to_numpy() - b[["x_px", "y_px"]].to_numpy())) < SAME_PX
    assert alone.tracks.release.time_s == pytest.approx(outcome.tracks.release.time_s, abs=1e-4)


def test_converting_only_the_searched_window_tracks_as_converting_whole_frames(plain_clip, spec):
    """Tracking reads 4:2:0 frames as planes and converts only the window it searches."""
    outcome, _, _ = plain_clip
    video = outcome.tracks_path.parents[1] / "plain.mp4"
    params = TrackParams()
    camera = scene_camera()
    context = prepare(camera, spec, sample_frames(video, 15, None), params, anchor=board_anchor(camera))
    planar = list(read_range(video, 20, 60, pixel_format=TRACKING_PIXELS))
    assert all(isinstance(frame, PlanarFrame) for frame in planar)
    windowed = track_chunk(planar, context, params)
    whole = track_chunk([frame.bgr() for frame in planar], context, params)
    assert all(
        np.array_equal(a.stations_px, b.stations_px, equal_nan=True)
        for a, b in zip(windowed, whole, strict=True)
    )
    assert sum(np.isfinite(track.stations_px).all() for track in windowed) >= 35


def test_occluder_frames_are_flagged_and_no_station_sits_on_it(tmp_path, rod_reference, spec):
    video, camera_path, truth, _ = render(
        tmp_path, rod_reference, spec, name="occluded", size=(960, 540), occluder_s=(0.2, 0.35), seed=2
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
    assert seen.error_px.mean() <= MEAN_PX  # with the calibrated, not the true, camera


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
