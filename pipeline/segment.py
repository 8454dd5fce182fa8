"""Segment the whip: background model, gain-normalised difference, hysteresis, pivot component.

A thin rod covers under 1 % of the pixels, so global thresholds (Otsu) fail;
instead each frame is compared with a temporal median background, after
dividing out the frame's overall brightness (lighting flickers). Thresholds
scale with the frame's own noise level. Regions much wider than the whip
(a hand, a pole passing in front, the tip support) are cut away, and the
connected component that reaches the pivot is the whip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from pipeline.config import SegmentParams
from pipeline.errors import PipelineError
from pipeline.numerics import quantile
from pipeline.records import PlanarFrame, Segmentation, bgr_pixels


class SegmentError(PipelineError):
    """The frames cannot be segmented (e.g. no frames, mismatched sizes)."""


def background_model(frames: Sequence[np.ndarray]) -> np.ndarray:
    """Per-pixel temporal median of ``frames`` (each (H, W, 3) uint8), (H, W, 3) uint8.

    The median is the middle value (the upper of the two middle ones for an
    even count), found bit by bit from the top: for each bit, count the frames
    below the value with that bit set. Eight passes of comparisons over
    uint8 images are about five times faster than sorting every pixel's
    values (``np.median``: 2 s for 31 frames of 1280x720).
    """
    if len(frames) == 0:
        raise SegmentError("no frames to build a background from")
    shapes = {frame.shape for frame in frames}
    if len(shapes) != 1:
        raise SegmentError(f"frames of different sizes: {sorted(shapes)}")
    if len(frames) > 255:
        raise SegmentError(f"at most 255 frames for the background, got {len(frames)}")
    middle = len(frames) // 2
    median = np.zeros(frames[0].shape, np.uint8)
    for bit in range(7, -1, -1):
        candidate = median | np.uint8(1 << bit)
        below = np.zeros(frames[0].shape, np.uint8)
        for frame in frames:
            below += frame < candidate
        # Fewer than middle + 1 values below the candidate: the median is at least the candidate.
        median = np.where(below <= middle, candidate, median)
    return median


def contrast_image(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Largest per-channel difference to the gain-matched background, (H, W) uint8.

    The frame's gain relative to the background (median ratio over a sparse
    grid) is divided out first, so a global brightness flicker is not motion.
    """
    sample_frame = frame[::8, ::8].astype(np.float32)
    sample_back = background[::8, ::8].astype(np.float32)
    bright = sample_back > 20
    gain = quantile(sample_frame[bright] / sample_back[bright], 0.5) if bright.any() else 1.0
    difference = cv2.absdiff(frame, cv2.convertScaleAbs(background, alpha=gain))
    if difference.ndim == 2:
        return difference
    blue, green, red = cv2.split(difference)
    return cv2.max(cv2.max(blue, green), red)


def segment_frame(
    frame: np.ndarray | PlanarFrame,
    background: np.ndarray,
    pivot_px: np.ndarray,
    whip_width_px: float,
    params: SegmentParams,
    *,
    roi: tuple[int, int, int, int] | None = None,
) -> Segmentation | None:
    """Find the whip in ``frame``: the foreground component that reaches the pivot.

    Parameters
    ----------
    frame : (H, W, 3) uint8 or PlanarFrame
        Only the searched window is converted from a PlanarFrame.
    background : (H, W, 3) uint8
    pivot_px : (2,) float64
        The pivot O in the image, pixels (x, y).
    whip_width_px : float
        Expected apparent diameter of the whip near the pivot, pixels.
    params : SegmentParams
    roi : (x0, y0, x1, y1), optional
        Search only this window (e.g. around the whip of the previous frame);
        if the whip reaches the window's edge, the whole frame is searched.

    Returns
    -------
    Segmentation, or None when no foreground reaches the pivot.
    """
    if frame.shape != background.shape:
        raise SegmentError(f"frame is {frame.shape}, background {background.shape}; sizes must match")
    height, width = frame.shape[:2]
    if roi is not None:
        x0, y0, x1, y1 = roi
        found = _segment(
            bgr_pixels(frame, roi),
            background[y0:y1, x0:x1],
            np.subtract(pivot_px, (x0, y0)),
            whip_width_px,
            params,
        )
        if found is not None:
            edges = _touched_edges(found, (x1 - x0, y1 - y0))
            inner = [x0 > 0, y0 > 0, x1 < width, y1 < height]
            if not any(touched and is_inner for touched, is_inner in zip(edges, inner, strict=True)):
                return replace(found, offset_px=np.add(found.offset_px, (x0, y0)), image_size=(width, height))
    return _segment(bgr_pixels(frame), background, pivot_px, whip_width_px, params)


def _touched_edges(found: Segmentation, size: tuple[int, int]) -> list[bool]:
    """Whether the mask reaches the left, top, right and bottom edges of the searched window."""
    rows = np.flatnonzero(found.mask.any(axis=1))
    columns = np.flatnonzero(found.mask.any(axis=0))
    left, top = found.offset_px
    return [
        left + columns[0] <= 1,
        top + rows[0] <= 1,
        left + columns[-1] >= size[0] - 2,
        top + rows[-1] >= size[1] - 2,
    ]


def _segment(
    frame: np.ndarray,
    background: np.ndarray,
    pivot_px: np.ndarray,
    whip_width_px: float,
    params: SegmentParams,
) -> Segmentation | None:
    contrast = contrast_image(frame, background)
    noise = quantile(contrast[::4, ::4], 0.5)
    low = max(params.min_contrast, params.low_factor * noise)
    high = max(2.0 * params.min_contrast, params.high_factor * noise)
    _, foreground = cv2.threshold(contrast, low, 1, cv2.THRESH_BINARY)
    wide = _wide_regions(foreground, pivot_px, whip_width_px, params)
    candidates = cv2.subtract(foreground, wide)
    chosen = _pivot_component(candidates, contrast, pivot_px, params.pivot_radius_px, high)
    if chosen is None:
        return None
    mask, (x0, y0, x1, y1) = chosen
    crop = contrast[y0:y1, x0:x1].astype(np.float32)
    core = quantile(crop[mask], 0.9)
    if params.relative_low * core > low:
        low = params.relative_low * core
        strong = (mask & (crop > low)).astype(np.uint8)
        refined = _pivot_component(
            strong, crop, pivot_px - np.array([x0, y0]), params.pivot_radius_px, low, crop_to_box=False
        )
        if refined is None:
            return None
        mask = refined[0]
    wide_crop = wide[y0:y1, x0:x1].astype(bool)
    near = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    crop[wide_crop] = 0.0
    height, width = contrast.shape
    return Segmentation(
        mask=mask,
        contrast=crop,
        offset_px=np.array([x0, y0]),
        touches_wide=bool((near & wide_crop).any()),
        threshold=low,
        image_size=(width, height),
    )


def uncut_radius_px(whip_width_px: float, params: SegmentParams) -> int:
    """Radius around the pivot inside which wide foreground is never cut away, pixels.

    Near the pivot the median background holds part of the whip (it is there
    in most frames), so the difference is fat there with nothing in front.
    """
    return int(np.ceil(3 * params.wide_factor * whip_width_px))


def _wide_regions(
    foreground: np.ndarray, pivot_px: np.ndarray, whip_width_px: float, params: SegmentParams
) -> np.ndarray:
    """Foreground wider than the whip, grown by 2 px, outside the uncut disc at the pivot, (H, W) uint8 0/1.

    A cheap erosion first rules out (as usual) that anything wide is in view;
    only then does the exact opening run.
    """
    diameter = _wide_diameter_px(whip_width_px, params.wide_factor)
    exempt_px = uncut_radius_px(whip_width_px, params)
    centre = (round(float(pivot_px[0])), round(float(pivot_px[1])))
    if not _could_be_wide(foreground, centre, diameter, exempt_px):
        return np.zeros_like(foreground)
    wide = _opened(foreground, diameter)
    cv2.circle(wide, centre, exempt_px, 0, -1)
    return wide


def _wide_diameter_px(whip_width_px: float, wide_factor: float) -> int:
    """Odd diameter of the disc that a wide region holds and the whip does not, pixels."""
    # Plus 4 px: anti-aliased edges, blur and compression widen a thin whip's foreground by about
    # 2 px a side whatever its width, which matters when the whip is only 2-3 px wide.
    return (int(np.ceil(wide_factor * whip_width_px)) + 4) | 1


def _could_be_wide(foreground: np.ndarray, centre: tuple[int, int], diameter: int, exempt_px: int) -> bool:
    """False only if :func:`_opened` would find nothing wide outside the uncut disc.

    A pixel farther than the disc's radius r from the background has the
    whole disc in the foreground, so also the largest square inside it
    (half-side r / sqrt 2, less 3 % for the distance transform's chamfer
    approximation): the square's erosion, several times cheaper than the
    distance transform, keeps every such pixel (and parts of a whip blurred
    to that width, where the exact opening then runs). Those closer to the pivot
    than the uncut radius less what they are grown by (r + 3 px, and 2 px for
    the circles' rasterisation) only grow inside the disc, which is cleared.
    """
    radius = diameter / 2.0
    half = max(1, int(radius / np.sqrt(2) / 1.03))
    survivors = cv2.erode(foreground, np.ones((2 * half + 1, 2 * half + 1), np.uint8))
    inner = int(exempt_px - radius - 5)
    if inner > 0:
        cv2.circle(survivors, centre, inner, 0, -1)
    return bool(survivors.any())


def _opened(foreground: np.ndarray, diameter: int) -> np.ndarray:
    """Foreground that survives an opening by a disc of ``diameter``, grown by 2 px, (H, W) uint8 0/1."""
    # Erosion by the disc is "farther than its radius from the background": a distance transform
    # costs the same whatever the disc's size, where erode grows with it.
    distance = cv2.distanceTransform(foreground, cv2.DIST_L2, cv2.DIST_MASK_5)
    eroded = (distance > diameter / 2.0).astype(np.uint8)
    if not eroded.any():
        return eroded
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))
    opened = cv2.dilate(eroded, kernel)
    return (cv2.dilate(opened, np.ones((5, 5), np.uint8)) > 0).astype(np.uint8)


def _pivot_component(
    candidates: np.ndarray,
    contrast: np.ndarray,
    pivot_px: np.ndarray,
    radius_px: float,
    high: float,
    margin_px: int = 8,
    *,
    crop_to_box: bool = True,
) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """The largest 8-connected component near the pivot (within ``radius_px``) with a pixel above ``high``.

    Flood fills from the foreground pixels near the pivot only, so the cost
    grows with the whip's size, not the frame's.

    Returns
    -------
    (mask, bounding box (x0, y0, x1, y1) grown by ``margin_px``), or None. The
    mask (bool) covers the box, or with ``crop_to_box`` False the whole (H, W).
    """
    height, width = candidates.shape
    x, y = float(pivot_px[0]), float(pivot_px[1])
    r = int(np.ceil(radius_px))
    x0, x1 = max(0, int(x) - r), min(width, int(x) + r + 1)
    y0, y1 = max(0, int(y) - r), min(height, int(y) + r + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    rows, columns = np.mgrid[y0:y1, x0:x1]
    inside = ((columns - x) ** 2 + (rows - y) ** 2 <= radius_px**2) & (candidates[y0:y1, x0:x1] > 0)
    seeds = np.column_stack([columns[inside], rows[inside]])
    fill = np.zeros((height + 2, width + 2), np.uint8)
    best = None
    label = 1  # each component filled gets its own label, 2..255, in the mask
    while seeds.size and label < 255:
        label += 1
        flags = 8 | (label << 8) | cv2.FLOODFILL_MASK_ONLY
        area, _, _, (left, top, w, h) = cv2.floodFill(
            candidates, fill, (int(seeds[0, 0]), int(seeds[0, 1])), 0, 0, 0, flags
        )
        seeds = seeds[fill[seeds[:, 1] + 1, seeds[:, 0] + 1] == 0]  # the seeds no component holds yet
        box = (fill[top + 1 : top + h + 1, left + 1 : left + w + 1] == label).astype(np.uint8)
        if cv2.minMaxLoc(contrast[top : top + h, left : left + w], mask=box)[1] <= high:
            continue
        if best is None or area > best[0]:
            best = (area, label, (left, top, w, h))
    if best is None:
        return None
    _, value, (left, top, w, h) = best
    bounds = (
        max(0, left - margin_px),
        max(0, top - margin_px),
        min(width, left + w + margin_px),
        min(height, top + h + margin_px),
    )
    if not crop_to_box:
        return fill[1:-1, 1:-1] == value, bounds
    x0, y0, x1, y1 = bounds
    return fill[y0 + 1 : y1 + 1, x0 + 1 : x1 + 1] == value, bounds
