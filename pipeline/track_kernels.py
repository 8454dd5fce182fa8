"""Compiled kernels of the tracker's hot steps (numba): each one loop over a whip-sized window or path.

Each kernel fuses what was a run of small numpy/OpenCV calls over the same
few hundred pixels (a temporary array and a call's overhead each) into one
pass, and computes the same numbers in the same precision (float32 where the
numpy code worked in float32, the same order of operations), so that the
stations do not move. Only numpy and numba are imported: the stages that call
them (segment, skeleton) stay peers.

Every kernel is compiled for explicit signatures when this module is
imported (``cache=True``: loaded from numba's on-disk cache after the first
run), so a tracking pool's fork server, which imports the tracker before it
forks, hands the compiled code to every worker, and a call with other types
fails loudly instead of compiling again in each worker. Arrays are typed
with any layout ("A"): the tracker passes windows of larger images.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

# Array types of the signatures: any layout (windows into larger images are strided), read only (no
# kernel writes to its inputs, and a read-only array, such as a broadcast or a cached one, is accepted).
_U8_2D = types.Array(types.uint8, 2, "A", readonly=True)
_U8_3D = types.Array(types.uint8, 3, "A", readonly=True)
_BOOL_2D = types.Array(types.boolean, 2, "A", readonly=True)
_F32_1D = types.Array(types.float32, 1, "A", readonly=True)
_F32_2D = types.Array(types.float32, 2, "A", readonly=True)
_F64_1D = types.Array(types.float64, 1, "A", readonly=True)
_F64_2D = types.Array(types.float64, 2, "A", readonly=True)
_I64_1D = types.Array(types.int64, 1, "A", readonly=True)
_BOX = types.UniTuple(types.intp, 4)
# The colours a share is computed from, as the segmentation passes them (segment._colour_arguments): the
# frame and the gain-matched wall (H, W, 3), the whip's BGR, the low threshold's image, its one number, and
# whether the image is read.
_COLOURS = (_U8_3D, _U8_3D, _F32_1D, _U8_2D, types.float32, types.boolean)


@njit(cache=True, nogil=True)
def _share_terms(
    frame: np.ndarray, matched: np.ndarray, whip_bgr: np.ndarray, least: np.float32, y: int, x: int
) -> tuple[np.float32, np.float32, np.float32]:
    """The whip's share (F - B).(C - B) / max(|C - B|^2, least^2) of pixel (x, y), max(|C - B|^2,
    least^2), and max |C - B| over the channels: float32, summed in channel order (as numpy's einsum
    sums three products)."""
    dot = np.float32(0.0)
    norm2 = np.float32(0.0)
    largest = np.float32(0.0)
    for channel in range(3):
        wall = np.float32(matched[y, x, channel])
        towards = whip_bgr[channel] - wall
        difference = np.float32(frame[y, x, channel]) - wall
        dot += difference * towards
        norm2 += towards * towards
        largest = max(largest, abs(towards))
    norm2 = max(norm2, least * least)
    return dot / norm2, norm2, largest


@njit(cache=True, nogil=True)
def _share_at_pixel(
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    least: np.float32,
    low_factor: np.float32,
    y: int,
    x: int,
) -> tuple[np.float32, bool, np.float32]:
    """:func:`shares_at` of one pixel: its share (0 off the wall-to-whip mix), whether it is blind,
    and the share of the wall's noise there."""
    share, norm2, largest = _share_terms(frame, matched, whip_bgr, least, y, x)
    clipped = min(max(share, np.float32(0.0)), np.float32(1.0))
    off_by = np.float32(0.0)
    for channel in range(3):
        wall = np.float32(matched[y, x, channel])
        towards = whip_bgr[channel] - wall
        difference = np.float32(frame[y, x, channel]) - wall
        off_by = max(off_by, abs(difference - clipped * towards))
    off = bool(off_by > least)
    blind = bool(largest <= least) and not off
    noise_share = (least / low_factor) / np.sqrt(norm2)
    return (np.float32(0.0) if off else share), blind, noise_share


@njit(
    [
        (
            *_COLOURS,
            types.float32,
            _I64_1D,
            _I64_1D,
        )
    ],
    cache=True,
    nogil=True,
)
def shares_at(
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    low: np.ndarray,
    low_scalar: np.float32,
    per_pixel: bool,
    low_factor: np.float32,
    xs: np.ndarray,
    ys: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The whip's share of the pixels (xs, ys), whether each is blind, and the share of the wall's noise
    there, as ``pipeline.segment._share_at`` defines them.

    Parameters
    ----------
    frame, matched : (H, W, 3) uint8
        The searched frame and its gain-matched background.
    whip_bgr : (3,) float32
    low : (H, W) uint8
        The low threshold per pixel (used when ``per_pixel``), else ``low_scalar`` for every pixel.
    low_factor : float32
        The low threshold's factor over the noise level.
    xs, ys : (N,) int64
        Pixels inside the frame.

    Returns
    -------
    share : (N,) float32, blind : (N,) bool, noise_share : (N,) float32
    """
    count = xs.size
    share = np.empty(count, np.float32)
    blind = np.empty(count, np.bool_)
    noise_share = np.empty(count, np.float32)
    for n in range(count):
        least = np.float32(low[ys[n], xs[n]]) if per_pixel else low_scalar
        share[n], blind[n], noise_share[n] = _share_at_pixel(
            frame, matched, whip_bgr, least, low_factor, ys[n], xs[n]
        )
    return share, blind, noise_share


@njit(
    [(_BOOL_2D, types.intp, types.intp, types.float64, types.float64, types.float64)],
    cache=True,
    nogil=True,
)
def end_and_axis(
    mask: np.ndarray, x0: int, y0: int, pivot_x: float, pivot_y: float, radius_px: float
) -> tuple[float, float, float, float]:
    """The pixel of ``mask`` farthest from the pivot, and the principal axis of the mask's pixels within
    ``radius_px`` of it, pointing away from the pivot.

    Parameters
    ----------
    mask : (h, w) bool
        A crop whose top-left pixel is (``x0``, ``y0``) in the image.
    pivot_x, pivot_y : float
        The pivot, image pixels.
    radius_px : float
        Pixels within this of the end (by whole-number squared distances) give the axis.

    Returns
    -------
    end_x, end_y : the end pixel (the first farthest in row-major order), image pixels
    axis_x, axis_y : the unit axis

    The scatter of the pixels near the end is summed in whole numbers (exact),
    so its angle may differ from a floating-point sum's in the last bits.
    """
    height, width = mask.shape
    best, end_row, end_column = -1.0, -1, -1
    for row in range(height):
        dy = float(row + y0) - pivot_y
        for column in range(width):
            if mask[row, column]:
                dx = float(column + x0) - pivot_x
                squared = dx * dx + dy * dy
                if squared > best:
                    best, end_row, end_column = squared, row, column
    if end_row < 0:
        return np.nan, np.nan, np.nan, np.nan
    limit = radius_px * radius_px
    # Only the square round the end can hold pixels within the radius.
    reach = int(np.floor(radius_px)) + 1 if radius_px >= 0.0 else 0
    count, sum_x, sum_y, sum_xx, sum_xy, sum_yy = 0, 0, 0, 0, 0, 0
    for row in range(max(0, end_row - reach), min(height, end_row + reach + 1)):
        dy = row - end_row
        for column in range(max(0, end_column - reach), min(width, end_column + reach + 1)):
            if mask[row, column]:
                dx = column - end_column
                if dx * dx + dy * dy <= limit:
                    count += 1
                    sum_x += dx
                    sum_y += dy
                    sum_xx += dx * dx
                    sum_xy += dx * dy
                    sum_yy += dy * dy
    # count times the centred scatter, exactly: its principal axis is the scatter's.
    xx = float(count * sum_xx - sum_x * sum_x)
    xy = float(count * sum_xy - sum_x * sum_y)
    yy = float(count * sum_yy - sum_y * sum_y)
    angle = 0.5 * np.arctan2(2.0 * xy, xx - yy)
    axis_x, axis_y = np.cos(angle), np.sin(angle)
    end_x, end_y = float(end_column + x0), float(end_row + y0)
    if axis_x * (end_x - pivot_x) + axis_y * (end_y - pivot_y) < 0:
        axis_x, axis_y = -axis_x, -axis_y
    return end_x, end_y, axis_x, axis_y


@njit(
    [
        (
            _U8_2D,
            _BOOL_2D,
            types.intp,
            types.intp,
            *_COLOURS,
            types.float32,
            types.boolean,
            types.float64,
            types.float64,
            types.float64,
            types.float64,
            _F64_1D,
            types.intp,
            types.float32,
            types.float64,
            types.float64,
        )
    ],
    cache=True,
    nogil=True,
)
def nothing_ahead(
    candidates: np.ndarray,
    mask: np.ndarray,
    x0: int,
    y0: int,
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    low: np.ndarray,
    low_scalar: np.float32,
    per_pixel: bool,
    low_factor: np.float32,
    faint_end: bool,
    end_x: float,
    end_y: float,
    axis_x: float,
    axis_y: float,
    across: np.ndarray,
    steps: int,
    gap_level: np.float32,
    tail_factor: float,
    rounding: float,
) -> bool:
    """Whether the whip is absent over ``steps`` steps straight ahead of the end: every step's mean
    share (three pixels across) below ``gap_level``, no blind pixel on the centre line, no faint end at
    the first step, and no candidate pixel outside the component ``mask`` (at ``x0``, ``y0``) met on
    the centre line; False as well where any pixel is outside the frame (see
    ``pipeline.segment._nothing_ahead``, whose numbers these are).

    Parameters
    ----------
    candidates : (H, W) uint8
    frame, matched, whip_bgr, low, low_scalar, per_pixel, low_factor
        As for :func:`shares_at`.
    across : (A,) float64
        Offsets along the normal (-axis_y, axis_x), pixels.
    gap_level : float32
        The mean share a step needs to be the whip, less the rounding margin (compared in float32).
    tail_factor : float
        A faint end's factor over its noise share (compared in float64 less ``rounding``).
    """
    height, width = candidates.shape
    size = across.size
    normal_x, normal_y = -axis_y, axis_x
    xs = np.empty((steps, size), np.intp)
    ys = np.empty((steps, size), np.intp)
    for k in range(steps):
        step = float(k + 1)
        for a in range(size):
            x = int(np.rint(end_x + step * axis_x + across[a] * normal_x))
            y = int(np.rint(end_y + step * axis_y + across[a] * normal_y))
            if x < 0 or x >= width or y < 0 or y >= height:
                return False
            xs[k, a], ys[k, a] = x, y
    centre = size // 2
    share = np.empty(size, np.float32)
    noise = np.empty(size, np.float32)
    for k in range(steps):
        for a in range(size):
            x, y = xs[k, a], ys[k, a]
            least = np.float32(low[y, x]) if per_pixel else low_scalar
            share[a], blind, noise[a] = _share_at_pixel(frame, matched, whip_bgr, least, low_factor, y, x)
            if blind and a == centre:
                return False
        for a in range(size):
            mean = share[a]  # three pixels across, zero beyond the ends
            if a > 0:
                mean += share[a - 1]
            if a < size - 1:
                mean += share[a + 1]
            mean /= np.float32(3.0)
            if mean >= gap_level:
                return False
            if faint_end and k == 0:
                noise_sum = noise[a]
                if a > 0:
                    noise_sum += noise[a - 1]
                if a < size - 1:
                    noise_sum += noise[a + 1]
                counted = 3.0 if 0 < a < size - 1 else 2.0
                if size == 1:
                    counted = 2.0
                level = float(np.float32(tail_factor) * noise_sum) / counted
                if mean >= level - rounding:
                    return False
    mask_height, mask_width = mask.shape
    for k in range(steps):
        x, y = xs[k, centre], ys[k, centre]
        if candidates[y, x] == 0:
            continue
        inside = x0 <= x < x0 + mask_width and y0 <= y < y0 + mask_height
        if not (inside and mask[y - y0, x - x0]):
            return False
    return True


@njit(
    [
        (
            *_COLOURS,
            _U8_2D,
            _BOOL_2D,
            types.intp,
            types.intp,
        )
    ],
    cache=True,
    nogil=True,
)
def coverage_shares(
    frame: np.ndarray,
    matched: np.ndarray,
    whip_bgr: np.ndarray,
    low: np.ndarray,
    low_scalar: np.float32,
    per_pixel: bool,
    near: np.ndarray,
    mask: np.ndarray,
    origin_x: int,
    origin_y: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The whip's share, clipped to [0, 1.5], of the pixels ``near`` of a crop, and max |C - B| over
    the channels of every fourth pixel of ``mask`` in row-major order (the unit's sample).

    Parameters
    ----------
    frame, matched : (H, W, 3) uint8
        The searched frame and its gain-matched background.
    whip_bgr : (3,) float32
    low, low_scalar, per_pixel
        The share's floor, as for :func:`shares_at`.
    near, mask : (h, w) uint8 and bool
        The crop at (``origin_x``, ``origin_y``) in the frame: where shares are wanted (``mask`` and a
        pixel round it), and the mask.

    Returns
    -------
    shares : (h, w) float32, 0 off ``near``
    sample : (n,) float32
    """
    height, width = near.shape
    shares = np.zeros((height, width), np.float32)
    sample = np.empty(height * width // 4 + 1, np.float32)
    counted, taken = 0, 0
    for row in range(height):
        y = row + origin_y
        for column in range(width):
            if near[row, column] == 0:
                continue
            x = column + origin_x
            least = np.float32(low[y, x]) if per_pixel else low_scalar
            share, _, largest = _share_terms(frame, matched, whip_bgr, least, y, x)
            shares[row, column] = min(max(share, np.float32(0.0)), np.float32(1.5))
            if mask[row, column]:
                if counted % 4 == 0:
                    sample[taken] = largest
                    taken += 1
                counted += 1
    return shares, sample[:taken]


@njit(
    [
        (_U8_2D, contrast, types.float64, types.float64, types.float64, _BOX, types.float64)
        for contrast in (_U8_2D, _F32_2D)
    ],
    cache=True,
    nogil=True,
)
def pivot_components(
    candidates: np.ndarray,
    contrast: np.ndarray,
    x: float,
    y: float,
    radius_px: float,
    box: tuple[int, int, int, int],
    high: float,
) -> tuple[np.ndarray, int, tuple[int, int, int, int]]:
    """The largest 8-connected component of ``candidates`` with a pixel within ``radius_px`` of (x, y)
    and a ``contrast`` above ``high``, filled as ``cv2.floodFill`` (no difference allowed, mask only)
    fills it from those pixels.

    Components are filled from the nonzero pixels of the disc in row-major
    order (within ``box`` = (x0, y0, x1, y1)), labelled 2, 3, ... up to 255
    (as OpenCV's 8-bit fill mask holds them); of equal areas, the first filled.

    Parameters
    ----------
    candidates : (H, W) uint8
    contrast : (H, W) uint8 or float32

    Returns
    -------
    labels : (H, W) uint8, 0 where no component was filled
    label : int, the chosen component's label (0 if none)
    bounds : (left, top, width, height) of its pixels
    """
    height, width = candidates.shape
    labels = np.zeros((height, width), np.uint8)
    # Rows and columns apart: no division per pixel to split a flat index.
    stack_rows = np.empty(height * width, np.int32)
    stack_columns = np.empty(height * width, np.int32)
    x0, y0, x1, y1 = box
    label, best, best_area = 1, 0, -1
    bounds = (0, 0, 0, 0)
    radius2 = radius_px * radius_px
    for seed_row in range(y0, y1):
        for seed_column in range(x0, x1):
            if label >= 255:
                return labels, best, bounds
            if candidates[seed_row, seed_column] == 0 or labels[seed_row, seed_column] != 0:
                continue
            if (seed_column - x) ** 2 + (seed_row - y) ** 2 > radius2:
                continue
            label += 1
            value = candidates[seed_row, seed_column]
            labels[seed_row, seed_column] = label
            stack_rows[0], stack_columns[0] = seed_row, seed_column
            size, area = 1, 0
            left, top, right, bottom = width, height, -1, -1
            # The component's strongest contrast taken as it is filled (the pixels of this label are the
            # ones this fill reaches), not over its bounding box afterwards: a whip lying diagonally
            # fills a box many times its area.
            strongest = -np.inf
            while size:
                size -= 1
                row, column = stack_rows[size], stack_columns[size]
                area += 1
                left, right = min(left, column), max(right, column)
                top, bottom = min(top, row), max(bottom, row)
                strongest = max(strongest, float(contrast[row, column]))
                for near_row in range(max(row - 1, 0), min(row + 2, height)):
                    for near_column in range(max(column - 1, 0), min(column + 2, width)):
                        if labels[near_row, near_column] == 0 and candidates[near_row, near_column] == value:
                            labels[near_row, near_column] = label
                            stack_rows[size], stack_columns[size] = near_row, near_column
                            size += 1
            if strongest > high and area > best_area:
                best, best_area = label, area
                bounds = (left, top, right - left + 1, bottom - top + 1)
    return labels, best, bounds


def _fma32_typed(typingctx, a, b, c):
    """The typing and code of :data:`_fma32`: a * b + c rounded once, float32 (LLVM's fma: the
    instruction, or its exact emulation where the processor has none)."""
    signature = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, arguments):
        single = ir.FloatType()
        fma = builder.module.declare_intrinsic("llvm.fma", [single], ir.FunctionType(single, [single] * 3))
        return builder.call(fma, arguments)

    return signature, codegen


# cv2.remap's bilinear steps are fused multiply-adds (OpenCV 5's vectorised remap): the same here.
_fma32 = cast("Callable[[np.float32, np.float32, np.float32], np.float32]", intrinsic(_fma32_typed))


@njit(cache=True, nogil=True)
def _bilinear(image: np.ndarray, x: np.float32, y: np.float32) -> np.float32:
    """``image`` (h, w) float32 at (x, y), bilinear, 0 outside, as ``cv2.remap`` (OpenCV 5, float32
    maps, INTER_LINEAR, a constant 0 border) computes it: along x, then y, each step a fused
    multiply-add."""
    height, width = image.shape
    left, top = np.floor(x), np.floor(y)
    if not (left >= -1.0 and top >= -1.0 and left < width and top < height):
        return np.float32(0.0)  # also NaN
    column, row = int(left), int(top)
    along_x, along_y = x - np.float32(left), y - np.float32(top)
    zero = np.float32(0.0)
    p00 = image[row, column] if row >= 0 and column >= 0 else zero
    p01 = image[row, column + 1] if row >= 0 and column + 1 < width else zero
    p10 = image[row + 1, column] if row + 1 < height and column >= 0 else zero
    p11 = image[row + 1, column + 1] if row + 1 < height and column + 1 < width else zero
    upper = _fma32(along_x, p01 - p00, p00)
    lower = _fma32(along_x, p11 - p10, p10)
    return _fma32(along_y, lower - upper, upper)


@njit(cache=True, nogil=True)
def _block_sum(values: np.ndarray, start: int, count: int) -> float:
    """The sum of ``values[start:start + count]`` (``count`` <= 128) in numpy's order: sequential below
    eight values, else eight running sums combined pairwise, then the rest, in the values' precision."""
    if count < 8:
        total = values[start] - values[start] if count else values.dtype.type(0)
        for i in range(start, start + count):
            total += values[i]
        return total
    r0, r1, r2, r3 = values[start], values[start + 1], values[start + 2], values[start + 3]
    r4, r5, r6, r7 = values[start + 4], values[start + 5], values[start + 6], values[start + 7]
    i = 8
    while i < count - count % 8:
        at = start + i
        r0 += values[at]
        r1 += values[at + 1]
        r2 += values[at + 2]
        r3 += values[at + 3]
        r4 += values[at + 4]
        r5 += values[at + 5]
        r6 += values[at + 6]
        r7 += values[at + 7]
        i += 8
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < count:
        total += values[start + i]
        i += 1
    return total


@njit(cache=True, nogil=True)
def _pairwise_sum(values: np.ndarray) -> float:
    """The sum of ``values`` (n,) in numpy's order (its pairwise summation: blocks of up to 128 summed
    by :func:`_block_sum`, larger runs split in two at a multiple of eight below their middle), in the
    values' precision. The splits are walked with a stack (numba does not cache recursive functions)."""
    count = values.size
    if count <= 128:
        return _block_sum(values, 0, count)
    # Post-order over the tree of splits: a task is (start, count, children summed yet).
    starts = np.empty(128, np.intp)
    counts = np.empty(128, np.intp)
    combine = np.empty(128, np.bool_)
    sums = np.empty(128, values.dtype)
    tasks, results = 1, 0
    starts[0], counts[0], combine[0] = 0, count, False
    while tasks:
        tasks -= 1
        start, size = starts[tasks], counts[tasks]
        if combine[tasks]:
            results -= 1
            sums[results - 1] = sums[results - 1] + sums[results]
        elif size <= 128:
            sums[results] = _block_sum(values, start, size)
            results += 1
        else:
            half = size // 2
            half -= half % 8
            # Pushed in reverse: the left half is summed first, then the right, then the two added.
            starts[tasks], counts[tasks], combine[tasks] = start, size, True
            starts[tasks + 1], counts[tasks + 1], combine[tasks + 1] = start + half, size - half, False
            starts[tasks + 2], counts[tasks + 2], combine[tasks + 2] = start, half, False
            tasks += 3
    return sums[0]


@njit(
    [(_F64_2D, _F64_2D, _F32_2D, _F64_1D)],
    cache=True,
    nogil=True,
)
def ridge_centroids(
    centre: np.ndarray, normal: np.ndarray, contrast: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each cross profile's centroid above its lowest sample, as a signed offset along its normal, and
    whether the profile is a smear (above half its peak at both ends), as
    ``pipeline.skeleton._ridge_shift`` computes them from ``cv2.remap``'s profiles (the same samples,
    sums in numpy's order).

    Parameters
    ----------
    centre, normal : (M, 2) float64
        Points (x, y) and unit normals, pixels.
    contrast : (h, w) float32
    offsets : (K,) float64
        Where along the normal each profile is sampled, pixels.

    Returns
    -------
    shift : (M,) float64, pixels (0 where the profile is flat)
    smeared : (M,) bool
    """
    count, size = centre.shape[0], offsets.size
    shift = np.zeros(count)
    smeared = np.zeros(count, np.bool_)
    profile = np.empty(size, np.float32)
    moment = np.empty(size)
    for m in range(count):
        for k in range(size):
            x = np.float32(centre[m, 0] + offsets[k] * normal[m, 0])
            y = np.float32(centre[m, 1] + offsets[k] * normal[m, 1])
            profile[k] = _bilinear(contrast, x, y)
        if size == 0:
            continue
        peak, least = profile.max(), profile.min()
        smeared[m] = min(profile[0], profile[size - 1]) > np.float32(0.5) * peak and peak > 0
        for k in range(size):
            profile[k] = max(profile[k] - least, np.float32(0.0))
            moment[k] = np.float64(profile[k]) * offsets[k]
        weight = _pairwise_sum(profile)
        if weight > 0:
            floor = np.float32(1e-9)  # as np.maximum(weight, 1e-9) of a float32 weight
            shift[m] = _pairwise_sum(moment) / np.float64(weight if weight > floor else floor)
    return shift, smeared


@njit([(_BOOL_2D, _F64_1D)], cache=True, nogil=True)
def skeleton_graph(
    skeleton: np.ndarray, step_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of ``skeleton`` and their 8-neighbour graph in CSR form, each edge listed both ways.

    Parameters
    ----------
    skeleton : (H, W) bool
    step_px : (8,) float64
        The length of a step to each of the 8 neighbours, in the order (row, column) steps
        (-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1).

    Returns
    -------
    rows, columns : (N,) int64
        The pixels in row-major order (as ``np.nonzero``): node n is pixel (rows[n], columns[n]).
    data : (E,) float64, indices : (E,) int32, indptr : (N + 1,) int32
        Each node's neighbours in the order of ``step_px``, and the steps' lengths.
    """
    height, width = skeleton.shape
    # Pixel -> node number, padded by one so neighbour lookups need no bounds checks.
    index = np.full((height + 2, width + 2), -1, np.int32)
    count = 0
    for row in range(height):
        for column in range(width):
            if skeleton[row, column]:
                index[row + 1, column + 1] = count
                count += 1
    rows = np.empty(count, np.int64)
    columns = np.empty(count, np.int64)
    indptr = np.zeros(count + 1, np.int32)
    indices = np.empty(8 * count, np.int32)
    data = np.empty(8 * count, np.float64)
    node, edges = 0, 0
    for row in range(height):
        for column in range(width):
            if not skeleton[row, column]:
                continue
            rows[node], columns[node] = row, column
            step = 0
            for step_row in range(-1, 2):
                for step_column in range(-1, 2):
                    if step_row == 0 and step_column == 0:
                        continue
                    other = index[row + 1 + step_row, column + 1 + step_column]
                    if other >= 0:
                        indices[edges] = other
                        data[edges] = step_px[step]
                        edges += 1
                    step += 1
            node += 1
            indptr[node] = edges
    return rows, columns, data[:edges], indices[:edges], indptr


@njit([(_F64_2D, types.float64, types.float64)], cache=True, nogil=True)
def sharp_turn(path: np.ndarray, turn_px: float, least_cosine: float) -> int:
    """The first point of ``path`` (P, 2), more than ``turn_px`` of arc length from either end, where the
    chords from the point ``turn_px`` before it and to the point ``turn_px`` after it meet at a cosine
    below ``least_cosine``; -1 if none, or if the path is shorter than 3 ``turn_px``.

    The arc lengths are summed as ``pipeline.numerics.arc_length`` sums them, the points before and
    after found as ``np.searchsorted`` finds them (the first at or beyond), and the cosine computed as
    ``pipeline.skeleton._sharp_turn`` computed it with numpy: the same points.
    """
    count = path.shape[0]
    s = np.zeros(max(count, 1))
    for i in range(1, count):
        dx, dy = path[i, 0] - path[i - 1, 0], path[i, 1] - path[i - 1, 1]
        s[i] = s[i - 1] + np.sqrt(dx**2 + dy**2)
    total = s[count - 1] if count else 0.0
    if total < 3 * turn_px:
        return -1
    before, after = 0, 0
    for i in range(count):
        if not (s[i] > turn_px and s[i] < total - turn_px):
            continue
        # s is non-decreasing and so is s[i] -/+ turn_px: both searches only move forward.
        while before < count and s[before] < s[i] - turn_px:
            before += 1
        while after < count and s[after] < s[i] + turn_px:
            after += 1
        last = min(after, count - 1)
        in_x, in_y = path[i, 0] - path[before, 0], path[i, 1] - path[before, 1]
        out_x, out_y = path[last, 0] - path[i, 0], path[last, 1] - path[i, 1]
        norms = np.sqrt(in_x * in_x + in_y * in_y) * np.sqrt(out_x * out_x + out_y * out_y)
        if (in_x * out_x + in_y * out_y) / max(norms, 1e-12) < least_cosine:
            return i
    return -1


_I32_1D = types.Array(types.int32, 1, "A", readonly=True)
_BOOL_1D = types.Array(types.boolean, 1, "A", readonly=True)


@njit(cache=True, nogil=True)
def _first_out(distance: np.ndarray, node: np.ndarray, a: int, b: int) -> bool:
    """Whether heap entry ``a`` comes out before entry ``b``: the nearer, and of two as near the higher
    node number (scipy's queue of (-distance, node) pairs, the largest pair first)."""
    return distance[a] < distance[b] or (distance[a] == distance[b] and node[a] > node[b])


@njit(cache=True, nogil=True)
def _swap(distance: np.ndarray, node: np.ndarray, a: int, b: int) -> None:
    """Exchange heap entries ``a`` and ``b``."""
    distance[a], distance[b] = distance[b], distance[a]
    node[a], node[b] = node[b], node[a]


@njit([(_F64_1D, _I32_1D, _I32_1D, _BOOL_1D, types.int64)], cache=True, nogil=True)
def farthest_path(data: np.ndarray, indices: np.ndarray, indptr: np.ndarray, gone: np.ndarray, start: int):
    """The shortest path from node ``start`` to the node farthest from it along a graph: node numbers
    (P,) int64 from ``start``.

    Parameters
    ----------
    data : (E,) float64, indices : (E,) int32, indptr : (N + 1,) int32
        The graph in CSR form, each edge listed both ways (:func:`skeleton_graph`), lengths in px.
    gone : (N,) bool
        Nodes whose edges are all taken out (both ways), as if the graph were built without them.
    start : int

    Dijkstra's search as ``scipy.sparse.csgraph.dijkstra(directed=True, indices=start,
    return_predecessors=True)`` makes it (scipy 1.16 on: a binary heap of (-distance, node) pairs,
    largest first; a node's distance and predecessor set only when strictly shorter), so paths of
    equal length resolve as there; then the farthest node (the first of the farthest, as
    ``np.argmax``) and its predecessors back to ``start``. The pairs are all distinct (a node is pushed
    again only nearer), so the order in which they come out of any heap is theirs alone.
    """
    count = indptr.size - 1
    distance = np.full(count, np.inf)
    predecessor = np.full(count, -1, np.int64)
    # The heap: (distance, node) entries, at most one per edge and the start.
    heap_distance = np.empty(indices.size + 1)
    heap_node = np.empty(indices.size + 1, np.int64)
    size = 0
    distance[start] = 0.0
    heap_distance[0], heap_node[0], size = 0.0, start, 1
    while size:
        near, node = heap_distance[0], heap_node[0]
        size -= 1
        if size:  # the last entry sifted down from the root
            heap_distance[0], heap_node[0] = heap_distance[size], heap_node[size]
            at = 0
            while True:
                child = 2 * at + 1
                if child >= size:
                    break
                if child + 1 < size and _first_out(heap_distance, heap_node, child + 1, child):
                    child += 1
                if not _first_out(heap_distance, heap_node, child, at):
                    break
                _swap(heap_distance, heap_node, at, child)
                at = child
        if distance[node] < near:
            continue  # pushed before a shorter way to it was found, which was scanned already
        if gone[node]:
            continue
        for edge in range(indptr[node], indptr[node + 1]):
            other = indices[edge]
            if gone[other]:
                continue
            through = near + data[edge]
            if distance[other] > through:
                distance[other] = through
                predecessor[other] = node
                at = size
                heap_distance[at], heap_node[at] = through, other
                size += 1
                while at:  # sifted up
                    parent = (at - 1) // 2
                    if not _first_out(heap_distance, heap_node, at, parent):
                        break
                    _swap(heap_distance, heap_node, at, parent)
                    at = parent
    farthest, longest = start, -1.0
    for node in range(count):
        reached = distance[node] if np.isfinite(distance[node]) else -1.0
        if reached > longest:
            farthest, longest = node, reached
    steps = 1
    node = farthest
    while predecessor[node] >= 0:
        node = predecessor[node]
        steps += 1
    path = np.empty(steps, np.int64)
    node = farthest
    for step in range(steps - 1, -1, -1):
        path[step] = node
        node = predecessor[node]
    return path


@njit([(_F64_2D, _F64_2D, _F64_1D, types.float64)], cache=True, nogil=True)
def plane_points(normalised: np.ndarray, rotation: np.ndarray, translation_m: np.ndarray, reach: float):
    """Where the camera rays (x, y, 1) through undistorted normalised points (M, 2) meet the board's
    plane: board (x, y) metres (M, 2), NaN for a ray parallel to it or meeting it behind the camera
    (or a NaN point).

    ``rotation`` (3, 3) and ``translation_m`` (3,) are the plane's pose (X_cam = R X_board + t), and
    ``reach`` = R[:, 2] . t (computed by the caller with numpy, as ``pipeline.camera.rays_to_board``
    does: a dot product whose order of summation is BLAS's). The same operations in the same order as
    ``rays_to_board`` on the rays ``np.c_[normalised, ones]``: the same numbers, in one pass.
    """
    count = normalised.shape[0]
    board = np.empty((count, 2))
    for m in range(count):
        x, y, z = normalised[m, 0], normalised[m, 1], 1.0
        along = x * rotation[0, 2] + y * rotation[1, 2] + z * rotation[2, 2]
        scale = reach / along if abs(along) > 1e-12 else np.nan
        if not scale > 0:
            scale = np.nan
        cx = x * scale - translation_m[0]
        cy = y * scale - translation_m[1]
        cz = z * scale - translation_m[2]
        board[m, 0] = cx * rotation[0, 0] + cy * rotation[1, 0] + cz * rotation[2, 0]
        board[m, 1] = cx * rotation[0, 1] + cy * rotation[1, 1] + cz * rotation[2, 1]
    return board


@njit([(_F64_2D, types.float64)], cache=True, nogil=True)
def distinct_arc(points: np.ndarray, least_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths along a polyline (P, 2), and which of its points lie more than ``least_px`` of arc
    beyond the point before (the first always).

    The lengths summed as ``pipeline.numerics.arc_length`` sums them, and each step compared as
    ``np.diff`` of them: the same numbers in one pass.

    Returns
    -------
    length : (max(P, 1),) float64, starting at 0
    distinct : (max(P, 1),) bool
    """
    count = points.shape[0]
    length = np.zeros(max(count, 1))
    distinct = np.ones(max(count, 1), np.bool_)
    for i in range(1, count):
        dx, dy = points[i, 0] - points[i - 1, 0], points[i, 1] - points[i - 1, 1]
        length[i] = length[i - 1] + np.sqrt(dx**2 + dy**2)
        distinct[i] = length[i] - length[i - 1] > least_px
    return length, distinct


@njit(
    [(_F32_2D, _F64_1D, _F64_1D, _F64_1D, types.float64, _F64_1D, types.int64, types.int64)],
    cache=True,
    nogil=True,
)
def first_below(
    contrast: np.ndarray,
    start: np.ndarray,
    direction: np.ndarray,
    steps_px: np.ndarray,
    level: float,
    offset_px: np.ndarray,
    width: int,
    height: int,
) -> tuple[int, np.float32, np.float32, bool]:
    """Along the ray ``start + steps_px[i] * direction`` (crop pixels), the first point where the
    contrast falls below ``level``: 0 off the image (``width`` x ``height``, the crop at ``offset_px``
    in it), else ``contrast`` (h, w) float32 there, bilinear as ``cv2.remap`` samples it.

    Only as far as that point is sampled (the march's samples beyond it decide nothing).

    Returns
    -------
    first : int
        Its index (-1 if the contrast never falls below ``level``).
    before, at : float
        The values (float32: the samples' own type, which numpy's arithmetic on them keeps) at
        ``first - 1`` (NaN when ``first`` is 0 or -1) and at ``first`` (NaN when -1).
    inside : bool
        Whether the point ``first`` is on the image (False when -1).
    """
    before = np.float32(np.nan)
    for i in range(steps_px.size):
        x = start[0] + steps_px[i] * direction[0]
        y = start[1] + steps_px[i] * direction[1]
        image_x, image_y = x + offset_px[0], y + offset_px[1]
        inside = image_x >= 0 and image_x <= width - 1 and image_y >= 0 and image_y <= height - 1
        value = _bilinear(contrast, np.float32(x), np.float32(y)) if inside else np.float32(0.0)
        if value < level:
            return i, before, value, inside
        before = value
    return -1, np.float32(np.nan), np.float32(np.nan), False
