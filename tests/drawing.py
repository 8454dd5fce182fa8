"""Images made in the tests: anti-aliased rods on a flat background, with known centrelines."""

from __future__ import annotations

import numpy as np


def distance_to_polyline(points: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Distance (P,) from points (P, 2) to the polyline through nodes (M, 2), ends cut flat."""
    start, end = nodes[:-1], nodes[1:]
    direction = end - start
    length2 = np.sum(direction**2, axis=1)
    relative = points[:, None, :] - start[None]
    along = np.sum(relative * direction[None], axis=2) / length2[None]
    squared = np.sum((relative - np.clip(along, 0, 1)[..., None] * direction[None]) ** 2, axis=2)
    squared[:, 0] = np.where(along[:, 0] < 0, np.inf, squared[:, 0])
    squared[:, -1] = np.where(along[:, -1] > 1, np.inf, squared[:, -1])
    return np.sqrt(squared.min(axis=1))


def rod_image(
    nodes_px: np.ndarray,
    *,
    size: tuple[int, int] = (200, 120),
    width_px: float = 5.0,
    background: float = 180.0,
    rod: float = 60.0,
    noise_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A BGR image (H, W, 3) uint8 of a rod along ``nodes_px`` and the rod-free background.

    Coverage is the box-filtered edge, to first order: clip(r - d + 0.5, 0, 1).
    """
    width, height = size
    rows, columns = np.mgrid[0:height, 0:width]
    pixels = np.c_[columns.ravel(), rows.ravel()].astype(float)
    distance = distance_to_polyline(pixels, np.asarray(nodes_px, float)).reshape(height, width)
    coverage = np.clip(width_px / 2 - distance + 0.5, 0.0, 1.0)
    image = background * (1 - coverage) + rod * coverage
    if noise_sigma > 0:
        image = image + (rng or np.random.default_rng(0)).normal(0, noise_sigma, image.shape)
    to_bgr = lambda grey: np.repeat(np.clip(np.round(grey), 0, 255).astype(np.uint8)[..., None], 3, axis=2)  # noqa: E731
    return to_bgr(image), to_bgr(np.full((height, width), background))


def arc_nodes(
    centre: np.ndarray, radius: float, start_rad: float, stop_rad: float, count: int = 200
) -> np.ndarray:
    """Nodes (count, 2) along a circular arc."""
    angle = np.linspace(start_rad, stop_rad, count)
    return np.asarray(centre, float) + radius * np.c_[np.cos(angle), np.sin(angle)]
