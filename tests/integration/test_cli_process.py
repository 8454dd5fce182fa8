"""whip process end to end: the bundled sample, the cache, interruption, and what a results folder holds."""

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
from pipeline.camera_json import camera_to_json
from pipeline.cli import main
from pipeline.synthetic import SceneParams, render_whip_video, scene_camera
from pipeline.video import write_video
from tests.files import all_files_whole, snapshot

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "videos" / "sample.mp4"
CALIBRATION = REPO / "calibration" / "sample"
FAST = '[fit]\nwindow_s = 0.3\norders = [4]\n[simulation]\ndamping = "off"\n[execution]\nworkers = 1\n'


def process(video: Path, calibration: Path, out: Path, *options: str) -> int:
    """``whip process VIDEO --calibration ... --out RESULTS_FOLDER [options]``; the exit code."""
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


def test_a_copied_results_folder_keeps_its_cache(tmp_path, clip, fast_config):
    folder = tmp_path / "first"
    options = ("--config", str(fast_config), "--no-figures")
    assert process(clip / "clip.mp4", clip / "camera.json", folder, *options) == 0
    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(folder, moved)
    shutil.rmtree(folder)
    assert process(clip / "clip.mp4", clip / "camera.json", moved, *options) == 0
    assert all(json.loads((moved / "manifest.json").read_text())["cache_hits"].values())


def interrupt_during(tmp_path: Path, config: Path, stage_done: str, delay_s: float, orders: str):
    """Start ``whip process`` on the sample, Ctrl-C its process group once ``stage_done`` is in the cache."""
    out = tmp_path / "sample"
    command = [
        str(Path(sys.executable).parent / "whip"),
        "process",
        "--out",
        str(out),
        "--config",
        str(config),
    ]
    command += ["--orders", orders, "--no-recording", "--no-figures"]
    child = subprocess.Popen(
        command,
        cwd=REPO,
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group, so the signal goes to its workers too, as a terminal's does
        # A suite started in the background by a non-interactive shell ignores SIGINT, and so would the
        # child (Python keeps an ignored SIGINT ignored): give it the default, as in a terminal.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    cache = out / "cache.json"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (cache.is_file() and f'"{stage_done}"' in cache.read_text()):
        time.sleep(0.02)
    time.sleep(delay_s)
    os.killpg(child.pid, signal.SIGINT)
    _, err = child.communicate(timeout=120)
    return child.returncode, err, out, command


@pytest.mark.slow
@pytest.mark.parametrize("orders", ["99", "49,99"], ids=["one order in this process", "orders in workers"])
def test_ctrl_c_during_the_fit_is_one_line_and_the_rerun_resumes(tmp_path, orders):
    config = tmp_path / "whip.toml"
    config.write_text("[fit]\nwindow_s = 1.0\n")
    # Soon after tracking: a 99R fit from the compiled cache takes about a second on 2 cores, so a later
    # signal can land after it, in the report, and the test would not be about the fit any more.
    code, err, out, command = interrupt_during(tmp_path, config, "track", 0.3, orders)
    assert code == 130, err
    problems = [line for line in err.splitlines() if not line.startswith("whip: ")]
    assert problems == [], err  # no solver dump, no worker traceback, no fatal error
    assert err.count("whip: interrupted") == 1
    assert all_files_whole(out)
    assert not (out / "report.html").exists()
    again = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["cache_hits"]["track"] is True and manifest["cache_hits"]["fit"] is False


def test_ctrl_c_during_tracking_leaves_nothing_half_written(tmp_path, fast_config):
    code, err, out, _command = interrupt_during(tmp_path, fast_config, "calibrate", 0.5, "4")
    assert code == 130, err
    assert [line for line in err.splitlines() if not line.startswith("whip: ")] == [], err
    assert all_files_whole(out) and not (out / "tracks.parquet").exists()


def test_missing_video(tmp_path, capsys):
    assert main(["process", str(tmp_path / "none.mp4"), "--calibration", str(CALIBRATION)]) == 1
    assert "no such video file" in one_line_error(capsys)


def test_missing_video_without_calibration_is_said_as_a_missing_video(tmp_path, capsys):
    assert main(["process", str(tmp_path / "none.mp4")]) == 1
    assert "no such video file" in one_line_error(capsys)


def test_a_video_without_calibration_asks_for_one(clip, tmp_path, capsys):
    assert main(["process", str(clip / "clip.mp4"), "--out", str(tmp_path / "x")]) == 1
    assert "--calibration" in one_line_error(capsys)


def test_file_that_is_not_a_video(tmp_path, capsys):
    fake = tmp_path / "notes.mp4"
    fake.write_text("these are not frames\n")
    assert process(fake, CALIBRATION, tmp_path / "out") == 1
    assert "not a video" in one_line_error(capsys)


def test_an_empty_file_is_said_to_be_empty(tmp_path, capsys):
    (tmp_path / "empty.mp4").write_bytes(b"")
    assert process(tmp_path / "empty.mp4", CALIBRATION, tmp_path / "out") == 1
    assert "the file is empty (0 bytes)" in one_line_error(capsys)
    assert not (tmp_path / "out").exists()


def test_video_with_zero_frames(tmp_path, clip, capsys):
    empty = tmp_path / "empty.mp4"
    with av.open(str(empty), "w") as container:
        stream = container.add_stream("libx264", rate=240)
        stream.width, stream.height, stream.pix_fmt = 640, 360, "yuv420p"
        container.start_encoding()  # a header and no frames
    assert process(empty, clip / "camera.json", tmp_path / "out") == 1
    assert "no video frames" in one_line_error(capsys)


def test_video_without_a_whip(tmp_path, clip, capsys):
    grey = tmp_path / "grey.mp4"
    write_video(grey, [np.full((360, 640, 3), 128, np.uint8) for _ in range(30)], 240.0)
    assert process(grey, clip / "camera.json", tmp_path / "out") == 1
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
    assert all_files_whole(tmp_path)


def test_camera_for_another_image_size(tmp_path, clip, capsys):
    storage.write_json(tmp_path / "camera.json", camera_to_json(scene_camera()))  # 1280x720
    assert process(clip / "clip.mp4", tmp_path / "camera.json", tmp_path / "out") == 1
    assert "the video is 640x360 but the camera model is 1280x720" in one_line_error(capsys)


@pytest.mark.parametrize(
    ("text", "message"),
    [("[fit]\nwindow = 1.0\n", "fit.window: unknown key"), ("[fit]\nwindow_s = -1.0\n", "fit.window_s")],
)
def test_invalid_config(tmp_path, clip, text, message, capsys):
    config = tmp_path / "whip.toml"
    config.write_text(text)
    assert process(clip / "clip.mp4", clip / "camera.json", tmp_path / "out", "--config", str(config)) == 1
    assert message in one_line_error(capsys)


def test_order_out_of_range(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["process", "--orders", "200"])
    assert exit_info.value.code == 2
    assert "between 1 and 199" in capsys.readouterr().err


def test_solver_failure_is_reported_and_flagged(tmp_path, clip, capsys):
    config = tmp_path / "whip.toml"
    config.write_text(FAST.replace("[fit]\n", "[fit]\nmax_iter = 1\n"))
    out = tmp_path / "clip"
    code = process(clip / "clip.mp4", clip / "camera.json", out, "--config", str(config), "--no-recording")
    assert code == 1
    assert "did not converge" in one_line_error(capsys)
    assert "FLAGGED" in (out / "report.md").read_text()


def test_a_failed_write_keeps_the_earlier_results(tmp_path, clip, fast_config, monkeypatch, capsys):
    """An earlier complete result stays byte for byte when a later run fails while writing its tracks."""
    out = tmp_path / "clip"
    options = ("--config", str(fast_config), "--no-figures")
    assert process(clip / "clip.mp4", clip / "camera.json", out, *options) == 0
    earlier = snapshot(out)
    (out / "cache.json").unlink()  # force the next run to recompute (and so to write)

    def full_disk(path, table):
        raise storage.StorageError(f"cannot write to {Path(path).parent}: No space left on device")

    monkeypatch.setattr(storage, "write_table", full_disk)
    assert process(clip / "clip.mp4", clip / "camera.json", out, *options) == 1
    assert "No space left" in one_line_error(capsys)
    now = snapshot(out)
    assert {k: v for k, v in now.items() if k != "cache.json"} == {
        k: v for k, v in earlier.items() if k != "cache.json"
    }
    assert all_files_whole(out)


def test_an_unwritable_results_folder_is_one_line(tmp_path, clip, fast_config, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("a file where the results folder should be\n")
    code = process(clip / "clip.mp4", clip / "camera.json", blocker / "clip", "--config", str(fast_config))
    assert code == 1
    assert "choose a writable output folder" in one_line_error(capsys)
    assert blocker.read_text() == "a file where the results folder should be\n"


def test_debug_goes_before_or_after_the_command(tmp_path, capsys):
    for argv in (["--debug", "fit", str(tmp_path)], ["fit", str(tmp_path), "--debug"]):
        assert main(argv) == 1
        assert "Traceback" in capsys.readouterr().err
