"""Calibration on real photographs against the reference toolboxes, before and after this recipe.

Run from the repository root: ``python benchmarks/bench_calibrate.py``.

* Bouguet's first calibration example (20 views, 640x480, 13x12 inner
  corners of 30 mm, strong barrel distortion), read in place from
  ``../shared/data/calibration/bouguet`` (its licence is not stated, so it is
  not in this repository; ``--bouguet PATH`` or ``WHIP_BOUGUET`` point
  elsewhere, and the set is skipped with a message when absent). Compared
  with the Matlab toolbox's published result (``expected.json``): fc, cc and
  kc with their 3-sigma uncertainties.
* OpenCV's 13 sample views (``tests/data/opencv-left``) against OpenCV's
  published result.

Each set is calibrated three ways in the same run: the project's previous
recipe (the baseline: classic detector, a sub-pixel half-window of 15 % of
the square clipped to 2..15 px, OpenCV's five-coefficient model), plain
OpenCV with the sector-based detector (``findChessboardCornersSB``, default
``calibrateCamera``), and :func:`pipeline.calibrate.calibrate_camera`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.boards import BoardSpec  # noqa: E402
from pipeline.calibrate import calibrate_camera, natural_key  # noqa: E402
from pipeline.config import CalibrationParams  # noqa: E402

BOUGUET = REPO.parent / "shared" / "data" / "calibration" / "bouguet"
OPENCV_VIEWS = REPO / "tests" / "data" / "opencv-left"
OPENCV_RESULT = {"rms": 0.196334638034, "fc": (532.80992189, 532.93346422), "cc": (342.4952186, 233.8879292)}
CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def read_views(folder: Path, pattern: str) -> dict[str, np.ndarray]:
    return {p.name: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(folder.glob(pattern))}


def _object_points(board: BoardSpec) -> np.ndarray:
    return board.object_points_m().reshape(-1, 1, 3)


def previous_recipe(views: dict[str, np.ndarray], board: BoardSpec) -> dict:
    """The project's recipe before this change: classic detector, 15 % window clipped to 2..15 px."""
    image_points = []
    for gray in views.values():
        found, corners = cv2.findChessboardCorners(
            gray, board.pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not found:
            continue
        grid = corners.reshape(board.rows, board.columns, 2)
        half = int(np.clip(round(0.15 * np.median(np.linalg.norm(np.diff(grid, axis=1), axis=-1))), 2, 15))
        refined = cv2.cornerSubPix(
            gray, corners, (half, half), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
        )
        image_points.append(refined)
    return _plain_calibration(views, board, image_points)


def plain_opencv_sb(views: dict[str, np.ndarray], board: BoardSpec) -> dict:
    """findChessboardCornersSB (exhaustive, accurate) and calibrateCamera's defaults, nothing else."""
    image_points = []
    for gray in views.values():
        found, corners = cv2.findChessboardCornersSB(
            gray, board.pattern_size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        )
        if found:
            image_points.append(corners)
    return _plain_calibration(views, board, image_points)


def _plain_calibration(views, board, image_points) -> dict:
    size = next(iter(views.values())).shape[::-1]
    objects = [_object_points(board)] * len(image_points)
    rms, matrix, _, _, _, sigma, _, _ = cv2.calibrateCameraExtended(
        objects, image_points, size, None, None, flags=0, criteria=CRITERIA
    )
    return {
        "found": len(image_points),
        "rms": float(rms),
        "fc": (matrix[0, 0], matrix[1, 1]),
        "cc": (matrix[0, 2], matrix[1, 2]),
        "sigma3": 3 * np.asarray(sigma).ravel()[:4],
        "model": "k1k2p1p2k3",
    }


def this_recipe(
    views: dict[str, np.ndarray], board: BoardSpec, params: CalibrationParams | None = None
) -> dict:
    calibration = calibrate_camera(views, board, params=params)
    camera = calibration.camera
    k = camera.camera_matrix
    return {
        "found": len(camera.views_used),
        "rms": camera.rms_px,
        "fc": (k[0, 0], k[1, 1]),
        "cc": (k[0, 2], k[1, 2]),
        "sigma3": 3 * camera.uncertainty.sigma_matrix_px,
        "model": camera.distortion_model,
        "camera": camera,
    }


def timed(function, *args) -> dict:
    """``function(*args)``'s result with its wall time (``wall_s``)."""
    start = time.perf_counter()
    result = function(*args)
    result["wall_s"] = time.perf_counter() - start
    return result


def print_table(
    title: str, total: int, rows: dict[str, dict], reference: dict, reference_sigma3=None
) -> None:
    print(f"\n{title}")
    header = f"{'recipe':<34}{'views':>7}{'RMS px':>8}{'fx':>9}{'fy':>9}{'cx':>8}{'cy':>8}"
    header += f"{'dfx/3s':>8}{'dfy/3s':>8}{'dcx/3s':>8}{'dcy/3s':>8}{'model':>12}{'s':>6}"
    print(header)
    print("-" * len(header))
    for name, r in rows.items():
        delta = np.r_[np.subtract(r["fc"], reference["fc"]), np.subtract(r["cc"], reference["cc"])]
        scale = reference_sigma3 if reference_sigma3 is not None else r["sigma3"]
        ratios = "".join(f"{d / s:>8.2f}" for d, s in zip(delta, scale, strict=True))
        print(
            f"{name:<34}{r['found']:>4}/{total:<2}{r['rms']:>8.3f}{r['fc'][0]:>9.2f}{r['fc'][1]:>9.2f}"
            f"{r['cc'][0]:>8.2f}{r['cc'][1]:>8.2f}{ratios}{r['model']:>12}{r['wall_s']:>6.1f}"
        )
    fc, cc = reference["fc"], reference["cc"]
    print(
        f"{'reference':<34}{'':>7}{reference['rms']:>8.3f}{fc[0]:>9.2f}{fc[1]:>9.2f}{cc[0]:>8.2f}{cc[1]:>8.2f}"
    )


def print_selection(camera) -> None:
    selection = camera.model_selection
    print(f"  distortion model chosen: {selection.chosen} ({selection.reason})")
    for name, held in selection.held_out_rms_px.items():
        print(
            f"    {name:<12} held-out RMS {held:.4f} px, "
            f"training RMS {selection.training_rms_px[name]:.4f} px, "
            f"standard error of the difference {selection.standard_error_px2[name]:.2e} px^2"
        )
    names = ", ".join(camera.distortion_names)
    sigma = 3 * camera.uncertainty.sigma_distortion
    values = ", ".join(f"{v:.5f} +- {s:.5f}" for v, s in zip(camera.distortion, sigma, strict=True))
    print(f"  {names} = {values} (3 sigma)")


def bouguet(folder: Path) -> None:
    expected_path = folder / "expected.json"
    if not expected_path.is_file():
        print(f"\nBouguet's set: skipped, {folder} not found (give --bouguet PATH or WHIP_BOUGUET)")
        return
    expected = json.loads(expected_path.read_text())
    columns, rows = expected["pattern_inner_corners_opencv"]
    board = BoardSpec("chessboard", columns, rows, expected["square_size_mm"] / 1000.0)
    views = read_views(folder / "images", "*.tif")
    views = {name: views[name] for name in sorted(views, key=natural_key)}
    reference = {
        "fc": expected["fc"],
        "cc": expected["cc"],
        "rms": float(np.mean(expected["pixel_error_std"])),
    }
    sigma3 = np.r_[expected["fc_error_3sigma"], expected["cc_error_3sigma"]]
    results = {
        "previous recipe (baseline)": timed(previous_recipe, views, board),
        "plain OpenCV, SB detector": timed(plain_opencv_sb, views, board),
        "this recipe": timed(this_recipe, views, board),
    }
    print_table(
        f"Bouguet's first example, {len(views)} views ({folder}); d/3s: difference to the toolbox in units "
        "of the toolbox's 3 sigma (within: |d/3s| <= 1); reference RMS: the toolbox's pixel error (std)",
        len(views),
        results,
        reference,
        sigma3,
    )
    camera = results["this recipe"]["camera"]
    print_selection(camera)
    kc = np.asarray(expected["kc"])[: len(camera.distortion)]
    kc_sigma = np.asarray(expected["kc_error_3sigma"])[: len(camera.distortion)]
    if camera.distortion_model == "k1k2p1p2":
        within = np.abs(camera.distortion - kc) <= kc_sigma
        print(f"  kc within the toolbox's 3 sigma: {within.tolist()}")


def opencv_views() -> None:
    views = read_views(OPENCV_VIEWS, "left*.jpg")
    board = BoardSpec("chessboard", 9, 6, 1.0)
    results = {
        "previous recipe (baseline)": timed(previous_recipe, views, board),
        "plain OpenCV, SB detector": timed(plain_opencv_sb, views, board),
        "this recipe": timed(this_recipe, views, board),
        "this recipe, OpenCV's 5 px window": timed(
            this_recipe, views, board, CalibrationParams(subpix_window_px=5)
        ),
    }
    print_table(
        f"OpenCV's {len(views)} sample views; d/3s in units of each recipe's own 3 sigma",
        len(views),
        results,
        OPENCV_RESULT,
    )
    for name, r in results.items():
        l1 = sum(
            abs(a - b)
            for a, b in zip((*r["fc"], *r["cc"]), (*OPENCV_RESULT["fc"], *OPENCV_RESULT["cc"]), strict=True)
        )
        print(
            f"  {name}: camera matrix L1 to OpenCV's {l1:.3f} px, "
            f"RMS - OpenCV's {r['rms'] - OPENCV_RESULT['rms']:+.4f} px"
        )
    print_selection(results["this recipe"]["camera"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bouguet", type=Path, default=Path(os.environ.get("WHIP_BOUGUET", BOUGUET)))
    args = parser.parse_args()
    bouguet(args.bouguet)
    opencv_views()


if __name__ == "__main__":
    main()
