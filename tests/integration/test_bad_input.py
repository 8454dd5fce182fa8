"""Never a confident wrong answer: each footage or folder that once gave garbage with exit 0.

Every bad input either exits non-zero with one line, or exits 1 with the result
marked unreliable; where a result is accepted as reliable, it is checked
against the rendered truth.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from pipeline import storage
from pipeline.camera_json import camera_to_json
from pipeline.cli import main
from pipeline.config import WhipSpec
from pipeline.synthetic import SceneParams, render_whip_video, scene_camera, truth_table
from pipeline.video import FrameReader, write_video

FAST = '[fit]\nwindow_s = 0.3\norders = [4]\n[simulation]\ndamping = "off"\n[execution]\nworkers = 1\n'
# A result accepted as reliable must be right: the fitted model within this of the rendered truth over the
# window (the tracker's own error is about 1 mm, the undamped 4R's model error on the rod a few mm).
RELIABLE_MODEL_ERROR_M = 0.01


@pytest.fixture(scope="module")
def scene(tmp_path_factory, rod_reference):
    """A 640x360 clip at 240 fps (0.5 s after release), its frames, camera.json, truth and a fast config."""
    folder = tmp_path_factory.mktemp("scene")
    camera = scene_camera(image_size=(640, 360))
    params = SceneParams(seed=6)
    frames = list(render_whip_video(camera, WhipSpec(), rod_reference, params, 0.5))
    write_video(folder / "clip.mp4", frames, params.fps)
    storage.write_json(folder / "camera.json", camera_to_json(camera))
    (folder / "fast.toml").write_text(FAST)
    truth = truth_table(camera, WhipSpec(), rod_reference, params, 0.5)
    return {"folder": folder, "frames": frames, "truth": truth}


def run(scene, video: Path, out: Path, *options: str, config: Path | None = None) -> int:
    config = config or scene["folder"] / "fast.toml"
    argv = ["process", str(video), "--calibration", str(scene["folder"] / "camera.json"), "--out", str(out)]
    return main([*argv, "--config", str(config), *options])


def stderr_lines(capsys) -> list[str]:
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err, err
    return err.splitlines()


def model_error_against_truth_m(out: Path, truth: pd.DataFrame) -> float:
    """RMS distance of the fitted 4R's stations from the rendered truth, metres."""
    model = pd.read_parquet(out / "fits" / "N4.model.parquet")
    tracks = pd.read_parquet(out / "tracks.parquet").drop_duplicates("frame")[["frame", "t_s"]]
    frame_at = dict(zip(np.round(tracks.t_s, 9), tracks.frame, strict=True))
    model = model.assign(frame=[frame_at[t] for t in np.round(model.t_s, 9)])
    both = model.merge(truth, on=["frame", "station"], suffixes=("", "_true"))
    return float(np.sqrt(np.mean((both.x_m - both.x_m_true) ** 2 + (both.y_m - both.y_m_true) ** 2)))


def unreliable_or_right(code: int, lines: list[str], out: Path, truth: pd.DataFrame) -> None:
    """Exit 1 with the result marked unreliable, or exit 0 with a model that matches the truth."""
    if code == 0:
        assert model_error_against_truth_m(out, truth) < RELIABLE_MODEL_ERROR_M
        return
    assert code == 1
    assert any(line.startswith("whip: unreliable:") for line in lines), lines
    verdict = json.loads((out / "verdict.json").read_text())
    assert verdict["reliable"] is False and verdict["failed"]
    assert "RESULT UNRELIABLE" in (out / "report.md").read_text().split("\n## ")[0]


def test_the_clean_clip_is_reliable_and_right(scene, tmp_path, capsys):
    assert run(scene, scene["folder"] / "clip.mp4", tmp_path / "clip") == 0
    assert model_error_against_truth_m(tmp_path / "clip", scene["truth"]) < RELIABLE_MODEL_ERROR_M
    assert "verdict         reliable" in capsys.readouterr().out


def test_a_frame_rate_too_low_for_the_motion_is_refused_before_anything_is_written(scene, tmp_path, capsys):
    video = tmp_path / "fps15.mp4"
    write_video(video, scene["frames"][::16], 15.0)
    assert run(scene, video, tmp_path / "out") == 1
    (line,) = [line for line in stderr_lines(capsys) if line.startswith("whip: error")]
    assert "15 fps is too slow" in line and "at least 63" in line and "[video] fps" in line
    assert not (tmp_path / "out").exists()


def test_high_speed_footage_declared_at_its_playback_rate_is_refused_with_the_fix(scene, tmp_path, capsys):
    video = tmp_path / "declared15.mp4"
    write_video(video, scene["frames"], 15.0)  # 240 fps footage whose container says 15
    assert run(scene, video, tmp_path / "out") == 1
    assert any("set [video] fps" in line for line in stderr_lines(capsys))
    fixed = tmp_path / "fixed.toml"
    fixed.write_text(FAST + "[video]\nfps = 240.0\n")
    assert run(scene, video, tmp_path / "fixed", "--no-figures", config=fixed) == 0
    assert model_error_against_truth_m(tmp_path / "fixed", scene["truth"]) < RELIABLE_MODEL_ERROR_M


def test_a_clock_off_by_a_factor_above_the_floor_is_caught_by_gravity(scene, tmp_path, capsys):
    video = tmp_path / "declared100.mp4"
    write_video(video, scene["frames"], 100.0)  # 240 fps footage declared at 100 fps: times 2.4x too long
    out = tmp_path / "out"
    code = run(scene, video, out)
    lines = stderr_lines(capsys)
    assert code == 1
    clock = [line for line in lines if "the clock is wrong" in line]
    assert clock and "about 240 fps" in clock[0], lines
    unreliable_or_right(code, lines, out, scene["truth"])


def grey_frames(frames):
    return [cv2.cvtColor(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR) for f in frames]


def test_luminance_only_footage_is_unreliable_or_right(scene, tmp_path, capsys):
    video = tmp_path / "grey.mp4"
    write_video(video, grey_frames(scene["frames"]), 240.0)
    code = run(scene, video, tmp_path / "out")
    unreliable_or_right(code, stderr_lines(capsys), tmp_path / "out", scene["truth"])


def test_a_true_greyscale_pixel_format_is_said_and_unreliable_or_right(scene, tmp_path, capsys):
    video = tmp_path / "gray.mkv"
    with av.open(str(video), "w") as container:
        stream = container.add_stream("ffv1", rate=240)
        stream.width, stream.height, stream.pix_fmt = 640, 360, "gray"
        for frame in scene["frames"]:
            grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            container.mux(stream.encode(av.VideoFrame.from_ndarray(grey, format="gray")))
        container.mux(stream.encode(None))
    code = run(scene, video, tmp_path / "out")
    lines = stderr_lines(capsys)
    assert any("greyscale footage" in line for line in lines if line.startswith("whip: warning"))
    unreliable_or_right(code, lines, tmp_path / "out", scene["truth"])


@pytest.mark.parametrize("pixel_format", ["yuv444p", "yuvj420p", "yuv420p10le"])
def test_other_pixel_formats_are_tracked_like_4_2_0(scene, tmp_path, pixel_format):
    video = tmp_path / f"{pixel_format}.mkv"
    with av.open(str(video), "w") as container:
        stream = container.add_stream("libx264", rate=240)
        stream.width, stream.height, stream.pix_fmt = 640, 360, pixel_format
        stream.options = {"crf": "18"}
        for frame in scene["frames"]:
            converted = av.VideoFrame.from_ndarray(frame, format="bgr24").reformat(format=pixel_format)
            container.mux(stream.encode(converted))
        container.mux(stream.encode(None))
    assert run(scene, video, tmp_path / "out", "--no-recording", "--no-figures") == 0
    assert model_error_against_truth_m(tmp_path / "out", scene["truth"]) < RELIABLE_MODEL_ERROR_M


def test_a_truncated_file_is_processed_to_its_last_frame_recording_included(scene, tmp_path, capsys):
    data = (scene["folder"] / "clip.mp4").read_bytes()
    cut = tmp_path / "cut.mp4"
    # Cut past the first half of the swing: with less, the whip has hardly left where it rests, the
    # background's median holds it, and there is no whip to track (nor release to find).
    cut.write_bytes(data[: int(0.7 * len(data))])
    out = tmp_path / "cut"
    code = run(scene, cut, out, config=scene["folder"] / "fast.toml")
    lines = stderr_lines(capsys)
    assert any("decoding stopped after" in line and "frames that decode" in line for line in lines)
    decoded = json.loads((out / "track.json").read_text())["decoded_frames"]
    assert 0 < decoded < len(scene["frames"])
    referenced = sum(
        c.num_rows
        for c in RrdReader(out / "recording.rrd").stream()
        if c.entity_path == "/video" and not c.is_static
    )
    assert referenced == decoded  # every decodable frame is in the recording, and nothing past the cut
    assert len(list(FrameReader(out / "video.mp4"))) == decoded
    unreliable_or_right(code, lines, out, scene["truth"])


def lock(out: Path, pid: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "whip.lock").write_text(
        json.dumps(
            {
                "pid": pid,
                "host": os.uname().nodename,
                "started": "2026-12-15 10:00:00",
                "command": "whip process",
            }
        )
    )


def test_a_second_run_on_a_folder_in_use_says_who_holds_it(scene, tmp_path, capsys):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "busy"
        lock(out, holder.pid)
        assert run(scene, scene["folder"] / "clip.mp4", out) == 1
        (line,) = [line for line in stderr_lines(capsys) if line.startswith("whip: error")]
        assert f"pid {holder.pid}" in line and "being written by another run" in line
        assert sorted(p.name for p in out.iterdir()) == ["whip.lock"]  # nothing of its own written
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_is_taken_over_with_a_message(scene, tmp_path, capsys):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    out = tmp_path / "stale"
    lock(out, gone.pid)
    assert run(scene, scene["folder"] / "clip.mp4", out, "--no-recording", "--no-figures") == 0
    assert any("took over the lock" in line for line in stderr_lines(capsys))
    assert not (out / "whip.lock").exists()


def test_repeated_orders_are_fitted_once(scene, tmp_path, capsys):
    out = tmp_path / "twice"
    assert (
        run(scene, scene["folder"] / "clip.mp4", out, "--orders", "4,4", "--no-recording", "--no-figures")
        == 0
    )
    assert capsys.readouterr().out.count("\n    4  ") == 1
    assert list(pd.read_csv(out / "sweep.csv").order) == [4]


def test_fit_then_process_never_mixes_two_runs(scene, tmp_path, capsys):
    out = tmp_path / "mixed"
    lean = ("--no-recording", "--no-figures")  # what is checked is in the tables and the manifest
    assert run(scene, scene["folder"] / "clip.mp4", out, "--orders", "1,4", *lean) == 0
    assert main(["fit", str(out), "--orders", "1,4,9", "--config", str(scene["folder"] / "fast.toml")]) == 0
    capsys.readouterr()
    assert run(scene, scene["folder"] / "clip.mp4", out, "--orders", "1,4", *lean) == 0
    printed = capsys.readouterr().out
    assert "\n    9  " not in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["cache_hits"]["fit"] is False  # the standalone fit made the cached fit stale
    assert list(pd.read_csv(out / "sweep.csv").order) == [1, 4]
    assert "| 9 |" not in (out / "report.md").read_text()


def test_outputs_of_an_earlier_run_that_do_not_match_go_to_stale(scene, tmp_path):
    out = tmp_path / "fewer"
    assert run(scene, scene["folder"] / "clip.mp4", out, "--orders", "1,4") == 0
    assert run(scene, scene["folder"] / "clip.mp4", out, "--orders", "4", "--no-recording") == 0
    assert not (out / "fits" / "N1.json").exists() and (out / "stale" / "fits" / "N1.json").is_file()
    assert not (out / "figures" / "fig6_7_grid_N1.png").exists()
    assert (out / "stale" / "figures" / "fig6_7_grid_N1.png").is_file()
    assert not (out / "recording.rrd").exists() and (out / "stale" / "recording.rrd").is_file()
