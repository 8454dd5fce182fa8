import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.board_toml import board_from_toml
from pipeline.cli import EXIT_ERROR, EXIT_OK, main
from pipeline.config import CalibrationParams
from pipeline.jobs import calibrate as calibrate_job
from pipeline.jobs.calibrate import load_camera, remembering_detector

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-left"
BOARD_TOML = 'pattern = "chessboard"\ncolumns = 9\nrows = 6\nsquare_mm = 25.0\n'
CHARUCO_TOML = BOARD_TOML.replace('"chessboard"', '"charuco"')


def make_folder(
    tmp_path: Path, *, views: int = 13, board: str = BOARD_TOML, plane: str | None = None
) -> Path:
    folder = tmp_path / "setup"
    (folder / "views").mkdir(parents=True)
    (folder / "board.toml").write_text(board)
    for path in sorted(DATA.glob("left*.jpg"))[:views]:
        shutil.copy(path, folder / "views" / path.name)
    if plane is not None:
        image = cv2.imread(str(DATA / plane), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(folder / "plane.png"), image)
    return folder


SHORT_WHIP = (
    "[whip]\nlength_m = 0.3\n"  # OpenCV's board is 23 cm wide, 0.35 m away: a 30 cm whip fits its frame
)


def test_calibrate_writes_camera_json_and_prints_table(tmp_path, capsys):
    folder = make_folder(tmp_path, plane="left01.jpg", board=BOARD_TOML + "pivot_mm = [100.0, 50.0]\n")
    (tmp_path / "whip.toml").write_text(SHORT_WHIP)
    assert main(["calibrate", str(folder), "--config", str(tmp_path / "whip.toml")]) == EXIT_OK
    out = capsys.readouterr().out
    for label in (
        "views used      13 of 13",
        "views rejected",
        "RMS",
        "fx, fy",
        "cx, cy",
        "(3 sigma)",
        "held-out RMS",
        "per-view RMS",
        "left14.jpg",
        "plane error",
        "mm max over the swing area",
        "pixel at pivot",
    ):
        assert label in out, label
    assert out.count(" +- ") >= 4 + 4  # fx, fy, cx, cy and every distortion coefficient
    document = json.loads((folder / "camera.json").read_text())
    assert document["schema"] == "whip-pipeline/camera" and document["version"] == 3
    assert document["board"]["pivot_board_m"] == [0.1, 0.05]
    assert set(document["plane"]) == {"rotation", "translation_m", "plane_rms_px", "uncertainty"}
    assert document["distortion_model"] == document["model_selection"]["chosen"]
    assert set(document["distortion"]) == set(document["uncertainty"]["sigma_distortion"])
    assert document["plane"]["uncertainty"]["max_mm"] > 0
    camera = load_camera(folder)
    assert camera.rms_px < 0.25 and len(camera.views_used) == 13
    assert camera.coverage is not None and camera.coverage.counts.sum() == 13 * 54


def test_large_plane_error_and_uncovered_swing_area_warn(tmp_path, capsys):
    folder = make_folder(tmp_path, plane="left01.jpg", board=BOARD_TOML + "pivot_mm = [100.0, 50.0]\n")
    (tmp_path / "whip.toml").write_text(SHORT_WHIP + "[calibrate]\nplane_error_warning_mm = 0.001\n")
    assert main(["calibrate", str(folder), "--config", str(tmp_path / "whip.toml")]) == EXIT_OK
    err = capsys.readouterr().err
    assert "standard uncertainty over the swing area (above 0.001 mm)" in err
    assert "of the swing area lies outside the image region the board views covered" in err


def test_intrinsics_only_without_plane_view(tmp_path, capsys):
    folder = make_folder(tmp_path)
    assert main(["calibrate", str(folder)]) == EXIT_OK
    assert "intrinsics only" in capsys.readouterr().out
    document = json.loads((folder / "camera.json").read_text())
    assert document["plane"] is None and "plane.png" in document["plane_note"]


def _corrupt(folder: Path) -> None:
    (folder / "views" / "broken.png").write_bytes(b"not an image at all")


def _different_size(folder: Path) -> None:
    image = cv2.imread(str(DATA / "left01.jpg"))
    cv2.imwrite(str(folder / "views" / "small.png"), cv2.resize(image, (320, 240)))


def _blank_plane(folder: Path) -> None:
    cv2.imwrite(str(folder / "plane.png"), np.full((480, 640), 127, np.uint8))


def _level_plane(folder: Path) -> None:
    # left01 shows the board with its 9-corner rows horizontal, as plane.png should.
    cv2.imwrite(str(folder / "plane.png"), cv2.imread(str(DATA / "left01.jpg"), cv2.IMREAD_GRAYSCALE))


def _no_views(folder: Path) -> None:
    shutil.rmtree(folder / "views")


def _no_board(folder: Path) -> None:
    (folder / "board.toml").unlink()


@pytest.mark.parametrize(
    ("views", "board", "mutate", "fragment"),
    [
        (13, BOARD_TOML, _no_views, "no board photos"),
        (13, BOARD_TOML, _no_board, "board.toml not found"),
        (4, BOARD_TOML, None, "only 4 of 4 views"),
        (13, BOARD_TOML, _corrupt, "cannot read this image"),
        (13, BOARD_TOML, _different_size, "different image sizes"),
        (13, BOARD_TOML.replace("columns = 9", "columns = 10"), None, "columns=9, rows=6"),
        (13, BOARD_TOML, _blank_plane, "plane.png does not show"),
        (13, BOARD_TOML + "colour = 'red'\n", None, "colour: unknown key"),
        (13, BOARD_TOML.replace("columns = 9\nrows = 6", "columns = 6\nrows = 9"), _level_plane, "swapped"),
        (13, BOARD_TOML.replace("25.0", "2500.0"), _level_plane, "give square_mm in millimetres"),
        (13, BOARD_TOML.replace('"chessboard"', '"charuco"'), None, "missing key 'dictionary'"),
        (13, CHARUCO_TOML + 'marker_mm = 30\ndictionary = "DICT_4X4_50"\n', None, "marker size"),
    ],
)
def test_bad_calibration_folders(tmp_path, capsys, views, board, mutate, fragment):
    folder = make_folder(tmp_path, views=views, board=board)
    if mutate is not None:
        mutate(folder)
    assert main(["calibrate", str(folder)]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert err.startswith("whip: error:") and err.count("\n") == 1 and fragment in err
    assert "Traceback" not in err
    assert not (folder / "camera.json").exists()


def test_missing_folder(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path / "nowhere")]) == EXIT_ERROR
    assert "calibration folder not found" in capsys.readouterr().err


def test_calibration_says_its_progress_view_by_view_to_the_end(tmp_path):
    from pipeline.config import Config
    from pipeline.jobs.calibrate import CalibrateJob, run_calibrate

    folder = make_folder(tmp_path, views=13)
    first = sorted((folder / "views").glob("*.jpg"))[0]
    cv2.imwrite(str(folder / "views" / "zz-no-board.png"), np.full_like(cv2.imread(str(first)), 128))
    calls: list[tuple[int, int | None]] = []
    run_calibrate(CalibrateJob(folder), Config(), progress=lambda done, total: calls.append((done, total)))
    # The fast detector on all 14 views, one by one; then the slower ones on the views it missed (the
    # blank one at least), one by one, to the end.
    assert calls[:14] == [(done, 14) for done in range(1, 15)]
    missed = calls[-1][0] - 14
    assert missed >= 1 and calls[14:] == [(done, 14 + missed) for done in range(14, 15 + missed)]


def test_each_photos_board_points_are_remembered_and_found_again_only_when_the_photo_changes(
    tmp_path, monkeypatch
):
    calls, detect_board = [], calibrate_job.detect_board

    def counting(gray, board, params, *, tries):
        calls.append(tries)
        return detect_board(gray, board, params, tries=tries)

    monkeypatch.setattr(calibrate_job, "detect_board", counting)
    detect = remembering_detector(tmp_path / "cache")
    board, params = board_from_toml(BOARD_TOML), CalibrationParams()
    photo = cv2.imread(str(DATA / "left02.jpg"), cv2.IMREAD_GRAYSCALE)  # found by the fast detector
    first = detect(photo, board, params, "first")
    again = detect(photo, board, params, "first")
    assert len(calls) == 1 and first is not None and again is not None
    assert np.array_equal(again.image_px, first.image_px) and np.array_equal(again.ids, first.ids)
    assert again.window_px == first.window_px  # the very points, to the last bit
    changed = photo.copy()
    changed[0, 0] ^= 1  # one pixel's lowest bit: another photo
    detect(changed, board, params, "first")
    detect(photo, board_from_toml(BOARD_TOML.replace("25.0", "24.0")), params, "first")  # another board
    assert len(calls) == 3
    detect(photo, board, replace(params, plane_error_warning_mm=0.001), "first")  # not a detection's setting
    assert len(calls) == 3
    detect(photo, board, replace(params, subpix_window_px=params.subpix_window_px + 2), "first")
    assert len(calls) == 4
    blank = np.full_like(photo, 128)
    assert detect(blank, board, params, "first") is None and detect(blank, board, params, "first") is None
    assert len(calls) == 5  # not found is remembered too
    for saved in (tmp_path / "cache").glob("*.json"):
        saved.write_text("{damaged")
    assert detect(photo, board, params, "first") is not None and len(calls) == 6  # found again, no error
