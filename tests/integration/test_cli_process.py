"""whip process end to end: the bundled sample, the cache, interruption, and every bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import av
import numpy as np
import pytest

from pipeline import storage
from pipeline.camera import camera_to_json
from pipeline.cli import main
from pipeline.synthetic import SceneParams, render_whip_video, scene_camera
from pipeline.video import write_video

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "videos" / "sample.mp4"
CALIBRATION = REPO / "calibration" / "sample"
FAST = '[fit]\nwindow_s = 0.3\norders = [4]\n[simulation]\ndamping = "off"\n[execution]\nworkers = 1\n'


def no_partial_files(folder: Path) -> bool:
    return not any(".part" in p.name for p in folder.rglob("*"))


def process(video: Path, calibration: Path, out: Path, *options: str) -> int:
    """``whip process VIDEO --calibration ... --out ... [options]``; the exit code."""
    return main(["process", str(video), "--calibration", str(calibration), "--out", str(out), *options])


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("whip: error")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def fast_config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "whip.toml"
    path.write_text(FAST)
    return path


@pytest.fixture(scope="module")
def clip(tmp_path_factory, rod_reference):
    """A 640x360 clip of the rod (0.5 s after release) with its true camera.json."""
    from pipeline.config import WhipSpec

    folder = tmp_path_factory.mktemp("clip")
    camera = scene_camera(image_size=(640, 360))
    params = SceneParams(seed=4)
    write_video(
        folder / "clip.mp4", render_whip_video(camera, WhipSpec(), rod_reference, params, 0.5), params.fps
    )
    storage.write_json(folder / "camera.json", camera_to_json(camera))
    return folder


def test_sample_end_to_end_then_cached_then_refit_only(tmp_path, fast_config, capsys, monkeypatch):
    monkeypatch.chdir(REPO)  # the sample is found relative to the working directory, as in the README
    out = tmp_path / "results"
    assert main(["process", "--out", str(out), "--config", str(fast_config)]) == 0
    printed = capsys.readouterr().out
    assert "report.html" in printed and (
        "Solve_Succeeded" in printed or "Solved_To_Acceptable_Level" in printed
    )
    folder = out / "sample"
    for name in (
        "report.html",
        "report.md",
        "recording.rrd",
        "tracks.parquet",
        "fits/N4.json",
        "manifest.json",
    ):
        assert (folder / name).is_file(), name
    first = json.loads((folder / "manifest.json").read_text())
    assert not any(first["cache_hits"].values())
    assert str(SAMPLE.relative_to(REPO)) in first["inputs_sha256"]
    report_bytes = (folder / "report.md").read_bytes()

    assert main(["process", "--out", str(out), "--config", str(fast_config)]) == 0
    second = json.loads((folder / "manifest.json").read_text())
    assert all(second["cache_hits"].values())
    assert second["timings_s"]["total_s"] < first["timings_s"]["total_s"] / 3
    assert (folder / "report.md").read_bytes() == report_bytes

    refit = tmp_path / "refit.toml"
    refit.write_text(FAST.replace("window_s = 0.3", "window_s = 0.25"))
    assert main(["process", "--out", str(out), "--config", str(refit)]) == 0
    third = json.loads((folder / "manifest.json").read_text())
    assert third["cache_hits"] == {"calibrate": True, "track": True, "fit": False, "report": False}
    assert no_partial_files(folder)


def test_interrupted_run_leaves_no_partial_files_and_resumes(tmp_path, fast_config):
    out = tmp_path / "results"
    command = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "process",
        "--out",
        str(out),
        "--config",
        str(fast_config),
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        command,
        cwd=REPO,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        # A suite started in the background by a non-interactive shell ignores SIGINT, and so would the
        # child (Python keeps an ignored SIGINT ignored): give it the default, as in a terminal.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    cache = out / "sample" / "cache.json"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (cache.is_file() and "calibrate" in cache.read_text()):
        time.sleep(0.05)
    time.sleep(1.0)  # into the tracking stage
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert no_partial_files(out)
    assert not (out / "sample" / "report.html").exists()
    again = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    manifest = json.loads((out / "sample" / "manifest.json").read_text())
    assert manifest["cache_hits"]["calibrate"] is True and manifest["cache_hits"]["track"] is False


def test_missing_video(tmp_path, capsys):
    assert main(["process", str(tmp_path / "none.mp4"), "--calibration", str(CALIBRATION)]) == 1
    assert "no such video file" in one_line_error(capsys)


def test_file_that_is_not_a_video(tmp_path, capsys):
    fake = tmp_path / "notes.mp4"
    fake.write_text("these are not frames\n")
    assert process(fake, CALIBRATION, tmp_path) == 1
    assert "not a video" in one_line_error(capsys)


def test_video_with_zero_frames(tmp_path, clip, capsys):
    empty = tmp_path / "empty.mp4"
    with av.open(str(empty), "w") as container:
        stream = container.add_stream("libx264", rate=240)
        stream.width, stream.height, stream.pix_fmt = 640, 360, "yuv420p"
        container.start_encoding()  # a header and no frames
    code = process(empty, clip / "camera.json", tmp_path)
    assert code == 1
    assert "no video frames" in one_line_error(capsys)


def test_truncated_video_uses_the_frames_that_decode(tmp_path, clip, fast_config, capsys):
    data = (clip / "clip.mp4").read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    code = process(cut, clip / "camera.json", tmp_path, "--config", str(fast_config), "--no-recording")
    assert code == 0
    err = capsys.readouterr().err
    assert "decoding stopped after" in err and "frames that decode" in err
    track = json.loads((tmp_path / "cut" / "track.json").read_text())
    assert 0 < track["decoded_frames"] < 132


def test_video_without_a_whip(tmp_path, clip, capsys):
    grey = tmp_path / "grey.mp4"
    write_video(grey, [np.full((360, 640, 3), 128, np.uint8) for _ in range(30)], 240.0)
    assert process(grey, clip / "camera.json", tmp_path) == 1
    assert "whip was found in only 0 of 30 frames" in one_line_error(capsys)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("no_views", "no board photos found"),
        ("no_plane", "add plane.png"),
        ("wrong_board", "matches columns=11, rows=7"),
    ],
)
def test_bad_calibration_folders(tmp_path, damage, message, capsys):
    folder = tmp_path / "calibration"
    shutil.copytree(CALIBRATION, folder)
    if damage == "no_views":
        shutil.rmtree(folder / "views")
        (folder / "views").mkdir()
    elif damage == "no_plane":
        (folder / "plane.png").unlink()
    else:
        toml = (folder / "board.toml").read_text().replace("columns = 11", "columns = 10")
        (folder / "board.toml").write_text(toml)
    assert process(SAMPLE, folder, tmp_path / "out") == 1
    assert message in one_line_error(capsys)
    assert no_partial_files(tmp_path)


def test_camera_for_another_image_size(tmp_path, clip, capsys):
    storage.write_json(tmp_path / "camera.json", camera_to_json(scene_camera()))  # 1280x720
    assert process(clip / "clip.mp4", tmp_path / "camera.json", tmp_path) == 1
    assert "the video is 640x360 but the camera model is 1280x720" in one_line_error(capsys)


@pytest.mark.parametrize(
    ("text", "message"),
    [("[fit]\nwindow = 1.0\n", "fit.window: unknown key"), ("[fit]\nwindow_s = -1.0\n", "fit.window_s")],
)
def test_invalid_config(tmp_path, clip, text, message, capsys):
    config = tmp_path / "whip.toml"
    config.write_text(text)
    assert process(clip / "clip.mp4", clip / "camera.json", tmp_path, "--config", str(config)) == 1
    assert message in one_line_error(capsys)


def test_order_out_of_range(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["process", "--orders", "200"])
    assert exit_info.value.code == 2
    assert "between 1 and 199" in capsys.readouterr().err


def test_solver_failure_is_reported_and_flagged(tmp_path, clip, capsys):
    config = tmp_path / "whip.toml"
    config.write_text(FAST.replace("[fit]\n", "[fit]\nmax_iter = 1\n"))
    code = process(
        clip / "clip.mp4", clip / "camera.json", tmp_path, "--config", str(config), "--no-recording"
    )
    assert code == 1
    assert "did not converge" in one_line_error(capsys)
    assert "FLAGGED" in (tmp_path / "clip" / "report.md").read_text()


def test_unwritable_results_folder_keeps_earlier_results(tmp_path, clip, fast_config, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("a file where the results folder should be\n")
    code = process(clip / "clip.mp4", clip / "camera.json", blocker, "--config", str(fast_config))
    assert code == 1
    assert "choose a writable output folder" in one_line_error(capsys)
    assert blocker.read_text() == "a file where the results folder should be\n"
