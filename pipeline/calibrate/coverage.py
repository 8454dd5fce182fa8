"""Coverage: corners and residuals binned in square cells over the image, and the warning when part of the
swing area lies outside the image region the board views covered (the distortion there is extrapolated).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.boards import BoardSpec, Detection
from pipeline.calibrate.plane import _swing_region
from pipeline.camera import (
    CameraModel,
    Coverage,
)


def coverage_map(
    image_size: tuple[int, int],
    detections: Sequence[Detection],
    residuals_px: Sequence[np.ndarray],
    cells_across: int,
) -> Coverage:
    """Corners, residuals and hull coverage in square cells (see :class:`pipeline.camera.Coverage`)."""
    width, height = image_size
    cell = width / cells_across
    rows, columns = math.ceil(height / cell), cells_across
    counts = np.zeros((rows, columns), np.int64)
    sums = np.zeros((rows, columns, 2))
    squares = np.zeros((rows, columns))
    hull_views = np.zeros((rows, columns), np.int64)
    row_index, column_index = np.mgrid[0:rows, 0:columns]
    centres = (np.stack([column_index, row_index], axis=-1) + 0.5) * cell - 0.5
    for detection, residual in zip(detections, residuals_px, strict=True):
        column = np.clip(np.floor((detection.image_px[:, 0] + 0.5) / cell).astype(int), 0, columns - 1)
        row = np.clip(np.floor((detection.image_px[:, 1] + 0.5) / cell).astype(int), 0, rows - 1)
        np.add.at(counts, (row, column), 1)
        np.add.at(sums, (row, column), residual)
        np.add.at(squares, (row, column), np.sum(residual**2, axis=1))
        hull = cv2.convexHull(detection.image_px.astype(np.float32))
        inside = [
            cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in centres.reshape(-1, 2)
        ]
        hull_views += np.array(inside).reshape(rows, columns)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts[..., None] > 0, sums / counts[..., None], np.nan)
        rms = np.where(counts > 0, np.sqrt(squares / np.maximum(counts, 1)), np.nan)
    return Coverage(cell_px=cell, counts=counts, mean_residual_px=mean, rms_residual_px=rms, views=hull_views)


def _coverage_warnings(camera: CameraModel, board: BoardSpec, radius_m: float | None) -> list[str]:
    if camera.plane is None or camera.coverage is None:
        return []
    region, pixels, _, _ = _swing_region(camera, board, radius_m)
    if region != "swing area" or len(pixels) == 0:
        return []
    outside = ~camera.coverage.covered(pixels)
    if not outside.any():
        return []
    return [
        f"{100 * outside.mean():.0f} % of the swing area lies outside the image region the board views "
        f"covered (in the {_image_regions(pixels[outside], camera.image_size)}): the distortion there is "
        "extrapolated; add views with the board in those parts of the image"
    ]


def _image_regions(pixels: np.ndarray, image_size: tuple[int, int]) -> str:
    """Names of the image's thirds (e.g. "bottom left") holding at least a fifth of ``pixels``."""
    width, height = image_size
    column = np.clip((3 * pixels[:, 0] / width).astype(int), 0, 2)
    row = np.clip((3 * pixels[:, 1] / height).astype(int), 0, 2)
    names = [
        ["top left", "top", "top right"],
        ["left", "centre", "right"],
        ["bottom left", "bottom", "bottom right"],
    ]
    counts = np.zeros((3, 3))
    np.add.at(counts, (row, column), 1)
    order = np.argsort(counts.ravel())[::-1]
    chosen = [names[i // 3][i % 3] for i in order if counts.ravel()[i] >= 0.2 * len(pixels)]
    return ", ".join(chosen or [names[order[0] // 3][order[0] % 3]])
