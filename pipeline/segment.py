"""Segment the whip: background model, gain-normalised difference, hysteresis, pivot component.

A thin rod covers under 1 % of the pixels, so global thresholds (Otsu) fail;
instead each frame is compared with a temporal median background, after
dividing out the frame's overall brightness (lighting flickers). Thresholds
scale with the noise: where a :class:`NoiseMap` is given, with each pixel's
own (a textured wall, compressed, is noisier than a smooth one, and its
compression noise would otherwise pass for foreground), else with the
frame's. Regions much wider than the whip (a hand, a pole passing in front,
the tip support) are cut away, and the connected component that reaches the
pivot is the whip.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from pipeline.config import SegmentParams
from pipeline.errors import PipelineError
from pipeline.numerics import quantile
from pipeline.records import PlanarFrame, Segmentation, bgr_pixels
from pipeline.track_kernels import coverage_shares, end_and_axis, nothing_ahead, pivot_components, shares_at


class SegmentError(PipelineError):
    """The frames cannot be segmented (e.g. no frames, mismatched sizes)."""


def background_model(frames: Sequence[np.ndarray]) -> np.ndarray:
    """Per-pixel temporal median of ``frames`` (each (H, W, 3) uint8, or all (H, W)), same shape, uint8.

    The median is the middle value (the upper of the two middle ones for an
    even count), found bit by bit from the top: for each bit, count the frames
    below the value with that bit set. Eight passes of comparisons over
    uint8 images are about five times faster than sorting every pixel's
    values (``np.median``: 2 s for 31 frames of 1280x720).
    """
    if len(frames) == 0:
        raise SegmentError("no frames to build a background from")
    # Any shape: (H, W, 3) frames, or (H, W) contrast images for the noise map.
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


@dataclass(frozen=True, eq=False)
class NoiseMap:
    """How much each pixel's contrast to the background varies when the whip is not there.

    Attributes
    ----------
    level : (H, W) float32
        Per-pixel temporal median of the contrast (:func:`contrast_image`) over
        frames sampled through the video, smoothed over a few pixels, grey levels.
    median : float
        Its median over the image: the noise level of a typical pixel.
    low_px, high_px : (H, W) uint8
        The hysteresis thresholds for that noise (``SegmentParams``' factors
        and floors), grey levels, rounded: used as they are in a frame no
        noisier than the samples.
    """

    level: np.ndarray
    median: float
    low_px: np.ndarray
    high_px: np.ndarray


# The noise map is smoothed over this many pixels: the compression noise of a textured wall varies over
# the size of a macroblock (16 px), and one noisy sample must not make a pixel look quiet or noisy.
NOISE_SMOOTHING_PX = 9


def noise_map(frames: Sequence[np.ndarray], background: np.ndarray, params: SegmentParams) -> NoiseMap:
    """The per-pixel noise level of the video from frames sampled through it (as for the background).

    The whip covers any one pixel in few of the samples, so the temporal
    median of the contrast is that pixel's noise: sensor noise, and the
    compression noise that a textured wall adds.
    """
    contrasts = [contrast_image(frame, background) for frame in frames]
    median = background_model(contrasts).astype(np.float32)
    level = np.asarray(cv2.blur(median, (NOISE_SMOOTHING_PX, NOISE_SMOOTHING_PX)), np.float32)
    low_px, high_px = _scaled_thresholds(level, params, 1.0)
    return NoiseMap(
        level=level, median=quantile(level[::_LEVEL_STEP, ::_LEVEL_STEP], 0.5), low_px=low_px, high_px=high_px
    )


def _scaled_thresholds(
    level: np.ndarray, params: SegmentParams, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Low and high thresholds (H, W) uint8 for noise ``level`` (H, W) times ``scale``, in whole grey
    levels (the contrast is one): comparisons of uint8 images are the cheapest."""
    low = cv2.max(cv2.convertScaleAbs(level, alpha=params.low_factor * scale), params.min_contrast)
    high = cv2.max(cv2.convertScaleAbs(level, alpha=params.high_factor * scale), 2.0 * params.min_contrast)
    return low, high


def contrast_image(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Largest per-channel difference to the gain-matched background, (H, W) uint8.

    The frame's gain relative to the background (median ratio over a sparse
    grid) is divided out first, so a global brightness flicker is not motion.
    """
    return _contrast(frame, cv2.convertScaleAbs(background, alpha=_gain(frame, background)))


def _gain(frame: np.ndarray, background: np.ndarray) -> float:
    """The frame's brightness relative to the background: median ratio over a sparse grid."""
    return _sampled_gain(_every(frame, 8), _every(background, 8))


def _sampled_gain(frame_px: np.ndarray, background_px: np.ndarray) -> float:
    """Median ratio of the pixels ``frame_px`` to ``background_px`` (same shape), where the background is
    bright enough for a ratio to mean something."""
    sample_frame = frame_px.astype(np.float32)
    sample_back = background_px.astype(np.float32)
    bright = sample_back > 20
    return quantile(sample_frame[bright] / sample_back[bright], 0.5) if bright.any() else 1.0


# The sparse grid the whole frame's gain (every 8th pixel) and typical contrast (every 4th) are taken on.
_LEVEL_STEP = 4


@dataclass(frozen=True)
class FrameLevels:
    """A whole frame's brightness and noise scale, for searching a window of it as the whole frame would.

    Attributes
    ----------
    gain : float
        The frame's brightness relative to the background (:func:`_gain` over the whole frame).
    observed : float
        The median contrast to the gain-matched background over the whole frame's sparse grid, grey
        levels (the thresholds scale with it, :func:`_thresholds`).
    """

    gain: float
    observed: float


def frame_levels(frame: np.ndarray | PlanarFrame, background: np.ndarray) -> FrameLevels:
    """The gain and median contrast of the whole ``frame`` as a whole-frame search measures them, from
    its sparse grid only (a sixteenth of the pixels: a window searched with them is thresholded as the
    whole frame would be, for a fraction of a whole-frame search's cost)."""
    grid = _grid_pixels(frame, _LEVEL_STEP)
    back = _every(background, _LEVEL_STEP)
    gain = _sampled_gain(_every(grid, 2), _every(back, 2))  # every 8th pixel, as _gain takes them
    contrast = _contrast(grid, cv2.convertScaleAbs(back, alpha=gain))
    return FrameLevels(gain=gain, observed=_median_uint8(contrast))


def _every(image: np.ndarray, step: int) -> np.ndarray:
    """``image[::step, ::step]`` as a contiguous array (cv2 copies a strided one slowly, pixel by pixel)."""
    height, width = image.shape[:2]
    if height % step or width % step:
        return np.ascontiguousarray(image[::step, ::step])
    # Nearest-neighbour resizing by a whole factor takes every step-th pixel, from the first.
    return cv2.resize(image, (width // step, height // step), interpolation=cv2.INTER_NEAREST)


def _grid_pixels(frame: np.ndarray | PlanarFrame, step: int) -> np.ndarray:
    """The pixels ``frame[::step, ::step]`` (even ``step``), converted from a PlanarFrame as its whole
    conversion would give them: each pixel is its own luma and its 2 x 2 block's chroma, so the grid's
    luma, each repeated over a 2 x 2 block, with the chroma of its blocks converts to the same pixels."""
    if not isinstance(frame, PlanarFrame):
        return _every(frame, step)
    luma = _every(frame.luma, step)
    doubled = cv2.resize(luma, (2 * luma.shape[1], 2 * luma.shape[0]), interpolation=cv2.INTER_NEAREST)
    rows, columns = doubled.shape
    packed = np.empty((rows * 3 // 2, columns), np.uint8)
    packed[:rows] = doubled
    chroma = packed[rows:].reshape(2, -1)
    chroma[0] = _every(frame.chroma_blue, step // 2).ravel()
    chroma[1] = _every(frame.chroma_red, step // 2).ravel()
    return _every(cv2.cvtColor(packed, cv2.COLOR_YUV2BGR_I420), 2)


def _median_uint8(values: np.ndarray) -> float:
    """:func:`pipeline.numerics.quantile` (0.5) of uint8 ``values``, from their histogram: the same
    number, without sorting."""
    cumulative = np.cumsum(np.bincount(values.ravel(), minlength=256))
    position = 0.5 * (values.size - 1)
    below = int(position)
    above = min(below + 1, values.size - 1)
    # The k-th smallest value (from 0) is the first whose cumulative count exceeds k.
    low, high = np.searchsorted(cumulative, [below, above], side="right")
    return float(low) + (position - below) * (float(high) - float(low))


def _contrast(frame: np.ndarray, matched: np.ndarray) -> np.ndarray:
    difference = cv2.absdiff(frame, matched)
    if difference.ndim == 2:
        return difference
    blue, green, red = cv2.split(difference)
    return cv2.max(cv2.max(blue, green), red)


def _pixels(image: np.ndarray, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """``image[rows, columns]`` of an (H, W) or (H, W, C) image (or a window of a contiguous one) at
    (N,) int indices inside it, (N,) or (N, C): by flat index, several times faster than numpy's
    indexing by two arrays."""
    if image.flags.c_contiguous:
        return np.take(image.reshape(-1, *image.shape[2:]), rows * image.shape[1] + columns, axis=0)
    row_step, extra = divmod(image.strides[0], image.strides[1])
    pixel_bytes = image.itemsize * (image.shape[2] if image.ndim == 3 else 1)
    if extra or image.strides[1] != pixel_bytes or (image.ndim == 3 and image.strides[2] != image.itemsize):
        return image[rows, columns]
    # The image's rows as one run of pixels, row_step apart (the whole image's width, for a window).
    count = (image.shape[0] - 1) * row_step + image.shape[1] if image.shape[0] else 0
    run = np.lib.stride_tricks.as_strided(
        image, shape=(count, *image.shape[2:]), strides=image.strides[1:], writeable=False
    )
    return np.take(run, rows * row_step + columns, axis=0)


def _not_whip(
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    low: np.ndarray | float,
    candidates: np.ndarray,
) -> np.ndarray:
    """Of the ``candidates`` (H, W) bool, the pixels that are neither the wall nor the whip over it, by
    their colour, (H, W) bool.

    A pixel the whip covers for a share a of the exposure (its edge, or its
    smear in motion blur) is the wall's colour B mixed with the whip's C:
    B + a (C - B). What lies off that segment by more than ``low`` (the
    foreground threshold, in the same grey levels), or along it beyond half
    the whip (a solid thing of the whip's colour), is something else in front.
    """
    share, towards, difference, rows, columns = _shares(frame, matched, whip_bgr, candidates, 1.0)
    off = difference - np.clip(share, 0.0, 1.0)[:, None] * towards
    low_there = _pixels(low, rows, columns) if isinstance(low, np.ndarray) else low
    height, width = frame.shape[:2]
    out = np.zeros((height, width), bool)
    out.reshape(-1)[rows * width + columns] = (share > 0.5) | (np.abs(off).max(axis=1) > low_there)
    return out


def _shares(
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    where: np.ndarray,
    least: np.ndarray | float,
    origin: tuple[int, int] = (0, 0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The whip's share a = (F - B).(C - B) / max(|C - B|^2, ``least``^2) of the pixels ``where``.

    ``frame``, ``matched`` (H, W, 3) and ``least`` (H, W, or a number) are
    whole (contiguous) images and ``where`` (h, w) bool a box of them whose
    top-left pixel is ``origin`` (x, y). Returns (N,) shares, (N, 3) C - B,
    (N, 3) F - B, and the pixels' rows and columns in the box (N,).
    """
    found = cv2.findNonZero(where.view(np.uint8))  # several times faster than np.nonzero
    points = np.zeros((0, 2), np.intp) if found is None else np.asarray(found.reshape(-1, 2), np.intp)
    columns, rows = points[:, 0], points[:, 1]
    image_rows, image_columns = rows + origin[1], columns + origin[0]
    wall = _pixels(matched, image_rows, image_columns).astype(np.float32)
    towards = np.asarray(whip_bgr, np.float32) - wall
    difference = _pixels(frame, image_rows, image_columns).astype(np.float32) - wall
    norm2 = np.einsum("ij,ij->i", towards, towards)
    floor = (
        np.square(_pixels(least, image_rows, image_columns).astype(np.float32))
        if isinstance(least, np.ndarray)
        else least**2
    )
    share = np.einsum("ij,ij->i", difference, towards) / np.maximum(norm2, floor)
    return share, towards, difference, rows, columns


def segment_frame(
    frame: np.ndarray | PlanarFrame,
    background: np.ndarray,
    pivot_px: np.ndarray,
    whip_width_px: float,
    params: SegmentParams,
    *,
    roi: tuple[int, int, int, int] | None = None,
    noise: NoiseMap | None = None,
    seed_radius_px: float | None = None,
    whip_bgr: np.ndarray | None = None,
    within_roi: bool = False,
    faint_end: bool = False,
    frame_thresholds: bool = False,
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
        if the whip reaches the window's edge, the window is widened to the
        frame's edges on the sides it reaches and searched again with the whole
        frame's levels (:func:`frame_levels`): the whole frame's result.
    noise : NoiseMap, optional
        Per-pixel noise levels; without them the thresholds follow the
        searched window's median contrast.
    seed_radius_px : float, optional
        How close to the pivot the whip's component must come (default
        ``params.pivot_radius_px``): farther where a hub hides its base.
    whip_bgr : (3,) float, optional
        The whip's colour. With it, only what is not the whip by its colour
        (see :func:`_not_whip`) can be cut away as wide: a whip smeared by
        motion over several widths is a faint mix of its colour and the
        wall's, and no occluder. Without it, anything wide is cut.
    within_roi : bool
        Keep to ``roi`` even where the whip leaves it (only the part of the
        whip inside is wanted, e.g. its base near the pivot).
    faint_end : bool
        Follow the whip's faint end down to the wall's own noise (see
        TAIL_NOISE_FACTOR): for a frame whose visible end stopped short.
    frame_thresholds : bool
        Threshold ``roi`` as the whole frame is (its gain and noise scale,
        :func:`frame_levels`), not by the window's own median contrast: the
        result is then the whole frame's wherever the whip stays inside the
        window (and ``within_roi`` is False).

    Returns
    -------
    Segmentation, or None when no foreground reaches the pivot.
    """
    if frame.shape != background.shape:
        raise SegmentError(f"frame is {frame.shape}, background {background.shape}; sizes must match")
    height, width = frame.shape[:2]
    if seed_radius_px is not None:
        params = _seeded(params, float(seed_radius_px))
    levels = None
    if roi is not None:
        # A window kept to (within_roi) is its own frame.
        levels = frame_levels(frame, background) if frame_thresholds and not within_roi else None
        while True:
            x0, y0, x1, y1 = roi
            found = _segment(
                bgr_pixels(frame, roi),
                background[y0:y1, x0:x1],
                np.subtract(pivot_px, (x0, y0)),
                whip_width_px,
                params,
                _noise_window(noise, roi),
                whip_bgr,
                faint_end,
                levels,
            )
            if found is None:
                if within_roi:
                    return None
                break
            edges = _touched_edges(found, (x1 - x0, y1 - y0))
            inner = [x0 > 0, y0 > 0, x1 < width, y1 < height]
            reached = [touched and is_inner for touched, is_inner in zip(edges, inner, strict=True)]
            if within_roi or not any(reached):
                return replace(found, offset_px=np.add(found.offset_px, (x0, y0)), image_size=(width, height))
            # The whip leaves the window: searched again out to the frame's edges on the sides it reaches,
            # with the whole frame's levels (which a whole-frame search would measure), so the result is
            # the whole frame's wherever the whip stays inside the wider window, for its cost only.
            if levels is None:
                levels = frame_levels(frame, background)
            left, top, right, bottom = reached
            roi = (0 if left else x0, 0 if top else y0, width if right else x1, height if bottom else y1)
    return _segment(
        bgr_pixels(frame), background, pivot_px, whip_width_px, params, noise, whip_bgr, faint_end, levels
    )


@lru_cache(maxsize=16)
def _seeded(params: SegmentParams, seed_radius_px: float) -> SegmentParams:
    """``params`` with the pivot radius at least ``seed_radius_px``, pixels.

    Cached: every frame of a video asks for the same one, and building a
    SegmentParams checks every option again (about 0.08 ms, 1-2 % of a frame).
    """
    return replace(params, pivot_radius_px=max(params.pivot_radius_px, seed_radius_px))


def _noise_window(noise: NoiseMap | None, roi: tuple[int, int, int, int]) -> NoiseMap | None:
    if noise is None:
        return None
    x0, y0, x1, y1 = roi
    window = (slice(y0, y1), slice(x0, x1))
    return NoiseMap(
        level=noise.level[window],
        median=noise.median,
        low_px=noise.low_px[window],
        high_px=noise.high_px[window],
    )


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
    noise: NoiseMap | None = None,
    whip_bgr: np.ndarray | None = None,
    faint_end: bool = False,
    levels: FrameLevels | None = None,
) -> Segmentation | None:
    """The whip in ``frame`` (a window of a frame, or all of it): see :func:`segment_frame`. ``levels``
    are the whole frame's (else the searched pixels' own)."""
    gain = _gain(frame, background) if levels is None else levels.gain
    matched = cv2.convertScaleAbs(background, alpha=gain)
    contrast = _contrast(frame, matched)
    observed = None if levels is None else levels.observed
    low_image, low, high_image, high = _thresholds(contrast, noise, params, observed)
    foreground = _above(contrast, low_image)

    def solid() -> np.ndarray:
        if whip_bgr is None or frame.ndim != 3:
            return foreground
        return _not_whip(frame, matched, whip_bgr, low_image, foreground.astype(bool)).astype(np.uint8)

    wide = _wide_regions(foreground, pivot_px, whip_width_px, params, solid)
    bridged = _bridged(_above(contrast, high_image), whip_width_px)
    candidates = cv2.subtract(cv2.max(foreground, bridged), wide)
    chosen = _pivot_component(candidates, contrast, pivot_px, params.pivot_radius_px, high)
    if chosen is None:
        return None
    drawn, colours = None, None
    if whip_bgr is not None and frame.ndim == 3:
        colours = _Colours(
            frame, matched, np.asarray(whip_bgr, np.float32), low_image, params.low_factor, faint_end
        )
        chosen, drawn = _across_gaps(
            candidates, contrast, chosen, pivot_px, whip_width_px, params.pivot_radius_px, high, colours
        )
    mask, (x0, y0, x1, y1) = chosen
    crop = contrast[y0:y1, x0:x1].astype(np.float32)
    low_crop = low_image[y0:y1, x0:x1] if isinstance(low_image, np.ndarray) else low_image
    bridge = mask & (foreground[y0:y1, x0:x1] == 0)
    if drawn is not None:  # a bridge across a gap is kept whole, however faint its pixels
        bridge |= mask & (drawn[y0:y1, x0:x1] > 0)
    # The uint8 contrast itself (the float crop holds the same whole values): dilating bytes is cheaper.
    cored = _without_halo(
        mask, contrast[y0:y1, x0:x1], low_crop, whip_width_px, params.relative_low, keep=bridge
    )
    if cored is not None:
        refined = _pivot_component(
            cored, crop, pivot_px - np.array([x0, y0]), params.pivot_radius_px, low, crop_to_box=False
        )
        if refined is None:
            return None
        mask = refined[0]
        # Dropping the halo can split the whip where its faint pieces met (over a band of its own colour):
        # it is joined again across such gaps, now on the cored mask. Where the pivot's component holds
        # every cored pixel there is no other piece to join, and the search would find none.
        if colours is not None and np.count_nonzero(cored) > np.count_nonzero(mask):
            mask = _rejoined(
                cored,
                crop,
                mask,
                pivot_px - np.array([x0, y0]),
                whip_width_px,
                params,
                low,
                colours,
                (x0, y0, x1, y1),
            )
    if whip_bgr is not None and frame.ndim == 3:
        crop = _coverage_contrast(frame, matched, whip_bgr, low_image, mask, (x0, y0))
    # 0/1 uint8 and bool images share their bytes: views, not copies.
    wide_crop = wide[y0:y1, x0:x1].view(bool)
    touches_wide = False
    if cv2.hasNonZero(wide_crop.view(np.uint8)):  # most frames have nothing wide: nothing to clear
        near = cv2.dilate(mask.view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
        crop[wide_crop] = 0.0
        touches_wide = bool((near & wide_crop).any())
    height, width = contrast.shape
    return Segmentation(
        mask=mask,
        contrast=crop,
        offset_px=np.array([x0, y0]),
        touches_wide=touches_wide,
        threshold=low,
        image_size=(width, height),
    )


def _bridged(strong: np.ndarray, whip_width_px: float) -> np.ndarray:
    """The strong foreground (above the high threshold) closed by a disc a pixel wider than the whip,
    (H, W) uint8 0/1.

    Where the whip crosses something of its own colour (a cable, a mortar
    line, a poster's edge) its contrast vanishes over that thing's width, and
    a gap splits it in two; closing bridges gaps up to the whip's width,
    which leaves it whole without joining it to what lies farther off. Only
    strong pixels are closed: the whip is strong on either side of such a
    gap, while the specks that compression leaves on a textured wall are
    faint, and closing them would knit them into a carpet around the whip.
    """
    side = (int(np.ceil(whip_width_px)) + 1) | 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))
    return cv2.morphologyEx(strong, cv2.MORPH_CLOSE, kernel)


# The whip crossing a band of the wall of nearly its own colour (a photograph's face, a board's grain,
# a mount's edge) keeps little contrast there: its foreground breaks, and where the band is wider than
# the whip, closing the strong pixels (:func:`_bridged`) leaves a gap. Its colour still tells it: each
# pixel it covers is the wall's colour moved towards the whip's (:func:`_shares`), which no wall does by
# itself. So from the far end of the pivot's component the gap is followed along the whip's direction:
# - a step is the whip where three pixels across have a mean share above GAP_SHARE, a third: compression
#   (chroma at half resolution, coarsely quantised) keeps as little as half of a thin whip's colour
#   difference on rendered CRF 28 footage, while the noise of that mean is at most a tenth (the share's
#   noise is the noise over the low threshold, a fifth or less, over sqrt 3): noise passes at 3 sigma;
# - a pixel whose colour is off the wall-to-whip mix by more than the low threshold is something else
#   (a pole, a hand), whatever its share: the whip is seen absent there, and a run of such steps longer
#   than a whip width (what :func:`_bridged` closes anyway) ends the search, so what hides the whip keeps
#   the whip beyond it apart;
# - where the wall is the whip's colour to within the low threshold, neither presence nor absence shows:
#   such a blind stretch is crossed straight on, if the piece beyond is at least GAP_BLIND_FACTOR times
#   as long (a long run of whip on the line the whip leaves along is the whip);
# until it meets a piece of more whip: one holding a pixel as strong as the whip's component must (above
# the high threshold) and at least GAP_RUN_WIDTHS whip widths long (its area over its width), so
# compression specks (a few pixels) are crossed, never joined for themselves.
GAP_SHARE = 1.0 / 3.0
GAP_RUN_WIDTHS = 2.0
GAP_BLIND_FACTOR = 2.0
# A gap is followed at most this many whip widths (a fifth of a whip 100 widths long): farther, the
# whip's direction at the gap's start says too little of where it is.
GAP_MAX_WIDTHS = 20.0
# The end's direction is the principal axis of the component's pixels within this many widths of it.
GAP_AXIS_WIDTHS = 3.0
# A whip crosses few such bands between its pivot and its tip.
MAX_GAPS = 8
# Where no piece follows, the steps from the far end that are the whip, before the first that is not,
# are its faint end: a fast tip's smear over a wall of nearly its colour, or one whose faint edge
# compression wiped out of the foreground. They are kept (at least TAIL_STEPS of them, so a pixel of a
# sharp tip's soft edge is not a tail) and the search ends there.
TAIL_STEPS = 2
# Asked for (``faint_end``), a faint end's step is the whip where its share is above GAP_SHARE, or,
# below it, above what the wall's own noise gives there: TAIL_NOISE_FACTOR times the share of the noise
# level (the low threshold over its factor: the frame's noise, never below the threshold's floor) over
# |C - B|. That level is the median over channels' largest deviation, above one sigma of the share
# (which projects on one direction of three), and the mean over three pixels across has a sigma of
# 1 / sqrt 3 of it, so the wall's noise passes at over 5 sigma: measured, not one share for every clip.
# The faint steps count as misses for the gap's search, which is unchanged. It is asked for only where
# the visible end stops short of the whip's length (the tracker searches such a frame again): the noise
# is measured where the whip is absent, and misses the ringing compression puts beside the whip, so over
# a plain wall far from the whip's colour (a noise share of 0.01) it follows that ringing past a sharp
# tip's end (rendered CRF 28: the visible end 1.5 widths past L, tips 0.2 -> 4.7 px off).
TAIL_NOISE_FACTOR = 3.0


@dataclass(frozen=True)
class _Colours:
    """What the gap-following needs of a searched frame: the frame, the gain-matched background, the
    whip's colour (3,), the low threshold (a (H, W) uint8 image or a number), its factor over the
    noise level (``SegmentParams.low_factor``), and whether a faint end's steps below GAP_SHARE are
    followed (see TAIL_NOISE_FACTOR)."""

    frame: np.ndarray
    matched: np.ndarray
    whip_bgr: np.ndarray
    low: np.ndarray | float
    low_factor: float
    faint_end: bool = False


def _across_gaps(
    candidates: np.ndarray,
    contrast: np.ndarray,
    chosen: tuple[np.ndarray, tuple[int, int, int, int]],
    pivot_px: np.ndarray,
    whip_width_px: float,
    radius_px: float,
    high: float,
    colours: _Colours,
) -> tuple[tuple[np.ndarray, tuple[int, int, int, int]], np.ndarray | None]:
    """The pivot component ``chosen`` (as :func:`_pivot_component` gives it) joined across gaps to the
    whip pieces that continue it (see GAP_SHARE), and the bridges drawn, (H, W) uint8 0/1 (None if none).

    Where a piece is joined, a bridge a whip wide is drawn into a copy of ``candidates`` (H, W) uint8
    0/1 and the component is found again, so the result is one component of the candidates and bridges.
    """
    joined, drawn = candidates, None
    for _ in range(MAX_GAPS):
        found_path = _gap_path(joined, contrast, chosen, pivot_px, whip_width_px, high, colours)
        if found_path is None:
            break
        path, gap = found_path
        if drawn is None:
            joined, drawn = candidates.copy(), np.zeros_like(candidates)
        for image in (joined, drawn):
            cv2.polylines(image, [path], False, 1, max(1, round(whip_width_px)))
        found = _pivot_component(joined, contrast, pivot_px, radius_px, high)
        if found is None:  # cannot happen: the bridge only adds to the component
            break
        chosen = found
        if not gap:
            break  # the whip's faint tail: nothing follows it
    return chosen, drawn


def _rejoined(
    cored: np.ndarray,
    crop: np.ndarray,
    mask: np.ndarray,
    pivot_px: np.ndarray,
    whip_width_px: float,
    params: SegmentParams,
    low: float,
    colours: _Colours,
    box: tuple[int, int, int, int],
) -> np.ndarray:
    """The cored component ``mask`` (h, w) bool of the crop ``box`` (x0, y0, x1, y1) joined across gaps
    again (:func:`_across_gaps` on the crop; its pieces need only a pixel above ``low``), (h, w) bool."""
    x0, y0, x1, y1 = box
    left, top, box_width, box_height = cv2.boundingRect(mask.view(np.uint8))  # of the nonzero pixels
    if box_width == 0:
        return mask
    chosen = (mask[top : top + box_height, left : left + box_width], (left, top, 0, 0))
    window = (slice(y0, y1), slice(x0, x1))
    cropped = _Colours(
        colours.frame[window],
        colours.matched[window],
        colours.whip_bgr,
        colours.low[window] if isinstance(colours.low, np.ndarray) else colours.low,
        colours.low_factor,
        colours.faint_end,
    )
    (joined, (left, top, _, _)), _ = _across_gaps(
        cored, crop, chosen, pivot_px, whip_width_px, params.pivot_radius_px, low, cropped
    )
    out = np.zeros_like(mask)
    out[top : top + joined.shape[0], left : left + joined.shape[1]] = joined
    return out


def _end_and_axis(
    chosen: tuple[np.ndarray, tuple[int, int, int, int]], pivot_px: np.ndarray, whip_width_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """The component's pixel farthest from the pivot (x, y) and the unit direction (2,) it leaves in."""
    mask, (x0, y0, _, _) = chosen
    # One compiled pass over the crop: the first farthest pixel in row-major order, then the scatter of
    # those near it in whole numbers.
    end_x, end_y, axis_x, axis_y = end_and_axis(
        mask, x0, y0, float(pivot_px[0]), float(pivot_px[1]), GAP_AXIS_WIDTHS * whip_width_px
    )
    return np.array([end_x, end_y]), np.array([axis_x, axis_y])


def _share_at(colours: _Colours, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The whip's share (N,) of the pixels (xs, ys) (N,) int, as :func:`_shares` defines it (0 where the
    colour is off the wall-to-whip mix by more than the low threshold: something else, such as a dark
    pole in front of a wall the whip is darker than too), whether the wall there is within the low
    threshold of the whip's colour (N,) bool: no sign of the whip there either way, and the share the
    wall's noise amounts to there (N,) (the noise level over |C - B|, see TAIL_NOISE_FACTOR)."""
    return shares_at(
        *_colour_arguments(colours),
        np.float32(colours.low_factor),
        np.asarray(xs, np.int64),
        np.asarray(ys, np.int64),
    )


# The stand-in image of a low threshold that is one number (the kernels read the image only per pixel).
_NO_IMAGE = np.zeros((1, 1), np.uint8)


_KernelColours = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.float32, bool]


def _colour_arguments(colours: _Colours) -> _KernelColours:
    """The colours as the share kernels take them (``track_kernels._COLOURS``): frame, matched wall,
    whip BGR, and the low threshold as :func:`_low_arguments` gives it."""
    return (colours.frame, colours.matched, colours.whip_bgr, *_low_arguments(colours.low))


def _low_arguments(low: np.ndarray | float) -> tuple[np.ndarray, np.float32, bool]:
    """A low threshold (an (H, W) uint8 image or a number) as the kernels take it: the image, the number
    (float32), and whether the image is to be read."""
    if isinstance(low, np.ndarray):
        return low, np.float32(0.0), True
    return _NO_IMAGE, np.float32(low), False


def _gap_path(
    candidates: np.ndarray,
    contrast: np.ndarray,
    chosen: tuple[np.ndarray, tuple[int, int, int, int]],
    pivot_px: np.ndarray,
    whip_width_px: float,
    high: float,
    colours: _Colours,
) -> tuple[np.ndarray, bool] | None:
    """The path (K, 1, 2) int32 (x, y) pixels from the far end of the pivot component ``chosen`` across
    a gap to a piece of more whip (see GAP_SHARE), and True; else the whip's faint tail beyond that end
    (see TAIL_STEPS), and False; None if there is neither."""
    mask, (x0, y0, _, _) = chosen
    end, axis = _end_and_axis(chosen, pivot_px, whip_width_px)
    normal = np.array([-axis[1], axis[0]])
    height, width = candidates.shape
    across = np.arange(-np.ceil(whip_width_px), np.ceil(whip_width_px) + 1)
    centre = across.size // 2
    if _nothing_ahead(candidates, chosen, colours, end, axis, across, whip_width_px):
        return None
    fill: np.ndarray | None = None  # made at the first piece met (most searches meet none)
    path, lateral, missed, blind_px = [end], 0.0, 0, 0
    tail = 0  # steps of the path that are the whip, from the end, before any miss or blind step
    for step in np.arange(1.0, GAP_MAX_WIDTHS * whip_width_px + 1.0):
        points = end + step * axis + (lateral + across)[:, None] * normal
        xs, ys = np.round(points).astype(int).T
        if not np.all((xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)):
            break
        share, blind, noise_share = _share_at(colours, xs, ys)
        # Three pixels across (the whip is wider): their mean's noise is the share's over sqrt 3.
        share = np.convolve(share, np.full(3, 1.0 / 3.0), mode="same")
        best = int(np.argmax(share))
        if share[best] >= GAP_SHARE:
            if tail == len(path) - 1:
                tail += 1
            missed = 0
            # Follow the whip across: a bend moves its centre by under a pixel a step.
            lateral += float(np.clip(across[best], -1.0, 1.0))
        elif colours.faint_end and tail == len(path) - 1 and share[best] >= _faint_level(noise_share)[best]:
            # Still the faint end (a miss for the gap's search): followed across as the whip is.
            tail += 1
            missed += 1
            lateral += float(np.clip(across[best], -1.0, 1.0))
        elif blind[centre]:
            blind_px += 1
            best = centre
        else:
            missed += 1
            if missed > whip_width_px:
                break
            best = centre
        path.append(end + step * axis + lateral * normal)
        x, y = int(xs[best]), int(ys[best])
        if not candidates[y, x] or (fill is not None and fill[y + 1, x + 1]):
            continue
        if x0 <= x < x0 + mask.shape[1] and y0 <= y < y0 + mask.shape[0] and mask[y - y0, x - x0]:
            continue  # the component itself (the march set off along its edge)
        least_px = max(GAP_RUN_WIDTHS * whip_width_px, GAP_BLIND_FACTOR * blind_px) * whip_width_px
        if fill is None:
            fill = np.zeros((height + 2, width + 2), np.uint8)
        if _more_whip(candidates, contrast, fill, (x, y), high, least_px):
            return np.round(np.array(path)).astype(np.int32).reshape(-1, 1, 2), True
    if tail < TAIL_STEPS:
        return None
    return np.round(np.array(path[: tail + 1])).astype(np.int32).reshape(-1, 1, 2), False


# The quick look ahead (:func:`_nothing_ahead`) counts a step as a miss only if its share is below GAP_SHARE
# by more than the rounding its mean may carry (a sum of three in another order than np.convolve's), so it
# never calls a step a miss that the step-by-step search would follow.
_SHARE_ROUNDING = 1e-9


def _faint_level(noise_share: np.ndarray) -> np.ndarray:
    """The share (..., A) a faint end's step needs at each of A pixels across, from the noise's share
    there (..., A): TAIL_NOISE_FACTOR times its mean over the same three pixels as the step's share."""
    mean = noise_share.copy()  # three pixels across, the end ones over the two (or one) they have
    mean[..., 1:] += noise_share[..., :-1]
    mean[..., :-1] += noise_share[..., 1:]
    count = np.full(noise_share.shape[-1], 3.0)
    count[0] = count[-1] = 2.0
    return TAIL_NOISE_FACTOR * mean / count


def _nothing_ahead(
    candidates: np.ndarray,
    chosen: tuple[np.ndarray, tuple[int, int, int, int]],
    colours: _Colours,
    end: np.ndarray,
    axis: np.ndarray,
    across: np.ndarray,
    whip_width_px: float,
) -> bool:
    """Whether :func:`_gap_path` would end at its first steps with no gap: the whip is absent over more
    than a whip width straight ahead of ``end`` (x, y) along ``axis`` (2,), no blind stretch and no
    candidate pixel met there.

    At most frames the component's far end is the tip, with the wall beyond it: the step-by-step search
    then returns None after ``whip_width_px`` + 1 steps without moving sideways. Those steps are
    evaluated here in one compiled pass (the same pixels, the same shares), so a frame without a gap costs
    one call; anything else (a share near GAP_SHARE, a blind pixel, a candidate pixel, the frame's
    edge) is left to the search itself.
    """
    mask, (x0, y0, _, _) = chosen
    return nothing_ahead(
        candidates,
        mask,
        x0,
        y0,
        *_colour_arguments(colours),
        np.float32(colours.low_factor),
        colours.faint_end,
        float(end[0]),
        float(end[1]),
        float(axis[0]),
        float(axis[1]),
        np.asarray(across, np.float64),
        int(np.floor(whip_width_px)) + 1,  # the search ends once its misses exceed a width
        # The mean share is float32, compared (as numpy compares it with a Python number) in float32.
        np.float32(GAP_SHARE - _SHARE_ROUNDING),
        TAIL_NOISE_FACTOR,
        _SHARE_ROUNDING,
    )


def _more_whip(
    candidates: np.ndarray,
    contrast: np.ndarray,
    fill: np.ndarray,
    seed: tuple[int, int],
    high: float,
    least_px: float,
) -> bool:
    """Whether the piece of ``candidates`` at ``seed`` (x, y) has at least ``least_px`` pixels and one
    above ``high``; it is marked in ``fill`` ((H + 2, W + 2) uint8) as looked at."""
    flags = 8 | (1 << 8) | cv2.FLOODFILL_MASK_ONLY
    area, _, _, (left, top, w, h) = cv2.floodFill(candidates, fill, seed, 0, 0, 0, flags)
    box = fill[top + 1 : top + h + 1, left + 1 : left + w + 1]
    piece = box == 1
    box[piece] = 2  # looked at: not filled again
    if area < least_px:
        return False
    return cv2.minMaxLoc(contrast[top : top + h, left : left + w], mask=piece.view(np.uint8))[1] > high


def _coverage_contrast(
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    low: np.ndarray | float,
    mask: np.ndarray,
    origin: tuple[int, int],
) -> np.ndarray:
    """How much of each pixel of the crop ``mask`` (h, w) bool, at ``origin`` (x, y) in the searched
    ``frame``, the whip covers, scaled to its typical contrast, (h, w) float32 grey levels.

    A pixel the whip covers for a share a (of its area, or of the exposure)
    is B + a (C - B) for the wall's colour B and the whip's C, so
    a = (F - B).(C - B) / |C - B|^2. Its profile across the whip centres on
    the whip whatever the wall does under it (the colour difference itself
    weighs the whip's two edges by the wall behind each, which a textured
    wall makes unequal), and a smear's is the time the whip spent there.
    Where the whip's colour is within the foreground threshold ``low`` of
    the wall's, the share is divided by that threshold instead, so noise is
    not magnified. Scaled by the median colour difference under the mask,
    the result reads like the contrast it replaces. It is computed on the
    mask and a pixel round it only: farther out the whip covers less than
    the foreground threshold, alike on both of its sides, and it is zero.
    """
    near = cv2.dilate(mask.view(np.uint8), np.ones((3, 3), np.uint8))
    low_image, low_scalar, per_pixel = _low_arguments(low)
    # One compiled pass over the crop: the shares of ``near``, and every fourth of the mask's pixels'
    # largest |C - B| (the unit only: a sparse sample gives the median to well under a grey level).
    shares, sample = coverage_shares(
        frame,
        matched,
        np.asarray(whip_bgr, np.float32),
        low_image,
        low_scalar,
        per_pixel,
        near,
        mask,
        origin[0],
        origin[1],
    )
    scale = quantile(sample, 0.5) if sample.size else 1.0
    shares *= np.float32(scale)
    return shares


def _above(contrast: np.ndarray, level: np.ndarray | float) -> np.ndarray:
    """(H, W) uint8 0/1: where ``contrast`` (uint8) exceeds ``level`` (a uint8 image or a number)."""
    if isinstance(level, np.ndarray):
        return cv2.compare(contrast, level, cv2.CMP_GT) // 255
    return (contrast > level).astype(np.uint8)


def _thresholds(
    contrast: np.ndarray, noise: NoiseMap | None, params: SegmentParams, observed: float | None = None
) -> tuple[np.ndarray | float, float, np.ndarray | float, float]:
    """The low and high thresholds, each per pixel with a noise map (else one value) and its typical value.

    With a map, a frame noisier than the samples the map came from (a
    keyframe coded otherwise, a darker spell) scales it up, never down.
    ``observed`` is the whole frame's median contrast (:class:`FrameLevels`)
    when ``contrast`` is a window of it; else it is ``contrast``'s own.
    """
    whole_frame = observed is not None
    if observed is None:
        observed = _median_uint8(contrast[::_LEVEL_STEP, ::_LEVEL_STEP])
    if noise is None:
        low = max(params.min_contrast, params.low_factor * observed)
        high = max(2.0 * params.min_contrast, params.high_factor * observed)
        return low, low, high, high
    # The frame's contrast against the frame's typical noise (the map's median over the same grid), a
    # window's against the window's.
    typical = noise.median if whole_frame else quantile(noise.level[::_LEVEL_STEP, ::_LEVEL_STEP], 0.5)
    expected = max(typical, 0.5)
    scale = max(1.0, observed / expected)
    if scale > 1.0:
        low_image, high_image = _scaled_thresholds(noise.level, params, scale)
    else:
        low_image, high_image = noise.low_px, noise.high_px
    low = max(params.min_contrast, params.low_factor * scale * noise.median)
    high = max(2.0 * params.min_contrast, params.high_factor * scale * noise.median)
    return low_image, low, high_image, high


def _without_halo(
    mask: np.ndarray,
    crop: np.ndarray,
    low: np.ndarray | float,
    whip_width_px: float,
    relative_low: float,
    *,
    keep: np.ndarray,
) -> np.ndarray | None:
    """The mask without its faint edge: pixels on its boundary below ``relative_low`` of the whip's
    contrast nearby, except those in ``keep`` (bridges over gaps), (h, w) uint8; None if that drops
    nothing. ``crop`` (h, w) is the contrast under ``mask`` (h, w) bool, uint8 or float32.

    The whip's contrast is its core's within a whip width: halos and
    compression ringing at its edges are faint beside it. Only boundary
    pixels go, so where the whip's own contrast drops many times along it (a
    textured wall of nearly its colour) it thins there but stays whole.
    """
    side = 2 * int(np.ceil(whip_width_px)) + 1
    # crop * mask: crop where the mask is, else 0 (as np.where, many times faster).
    core = cv2.dilate(crop * mask, np.ones((side, side), np.uint8))
    level = np.maximum(core.astype(np.float32, copy=False) * np.float32(relative_low), low)
    inner = cv2.erode(mask.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    strong = mask & (inner | keep | (crop > level))
    if np.array_equal(strong, mask):
        return None
    return strong.view(np.uint8)


def uncut_radius_px(whip_width_px: float, params: SegmentParams) -> int:
    """Radius around the pivot inside which wide foreground is never cut away, pixels.

    Near the pivot the median background holds part of the whip (it is there
    in most frames), so the difference is fat there with nothing in front.
    """
    return int(np.ceil(3 * params.wide_factor * whip_width_px))


def _wide_regions(
    foreground: np.ndarray,
    pivot_px: np.ndarray,
    whip_width_px: float,
    params: SegmentParams,
    solid: Callable[[], np.ndarray] | None = None,
) -> np.ndarray:
    """Foreground wider than the whip, grown by 2 px, outside the uncut disc at the pivot, (H, W) uint8 0/1.

    A cheap erosion first rules out (as usual) that anything wide is in view;
    only then does the exact opening run, on the ``solid()`` part of the
    foreground (what is not a smear of the whip) if given.
    """
    diameter = _wide_diameter_px(whip_width_px, params.wide_factor)
    exempt_px = uncut_radius_px(whip_width_px, params)
    centre = (round(float(pivot_px[0])), round(float(pivot_px[1])))
    if not _could_be_wide(foreground, centre, diameter, exempt_px):
        return np.zeros_like(foreground)
    wide = _opened(foreground if solid is None else solid(), diameter)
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
    return bool(cv2.hasNonZero(survivors))  # stops at the first pixel, unlike numpy's any


def _opened(foreground: np.ndarray, diameter: int) -> np.ndarray:
    """Foreground that survives an opening by a disc of ``diameter``, grown by 2 px, (H, W) uint8 0/1."""
    # Erosion by the disc is "farther than its radius from the background": a distance transform
    # costs the same whatever the disc's size, where erode grows with it.
    distance = cv2.distanceTransform(foreground, cv2.DIST_L2, cv2.DIST_MASK_5)
    eroded = (distance > diameter / 2.0).astype(np.uint8)
    if not cv2.hasNonZero(eroded):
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
    # One compiled pass: the same fills from the same seeds, in the same order, as cv2.floodFill's.
    labels, value, (left, top, w, h) = pivot_components(
        candidates, contrast, x, y, float(radius_px), (x0, y0, x1, y1), float(high)
    )
    if value == 0:
        return None
    bounds = (
        max(0, left - margin_px),
        max(0, top - margin_px),
        min(width, left + w + margin_px),
        min(height, top + h + margin_px),
    )
    if not crop_to_box:
        return labels == value, bounds
    x0, y0, x1, y1 = bounds
    return labels[y0:y1, x0:x1] == value, bounds
