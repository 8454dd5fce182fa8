"""The compiled tracking kernels against the numpy/OpenCV code they replace, kept here as the reference.

Each reference below is the code the tracker ran before (session 14's
main), on seeded random inputs over wide ranges: sizes from one pixel up,
windows into larger images (strided, as the tracker passes them), empty
masks and crops. Where the replaced code is integer or boolean (flood fills,
pixels found, decisions) the kernels must agree exactly; where it is
floating point, to the bit where the kernel keeps numpy's order of
operations, else to a named tolerance.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from skimage.morphology import skeletonize

from pipeline import segment, track
from pipeline.board_scenes import rotation_from_euler
from pipeline.boards import BoardSpec
from pipeline.camera import CameraModel, PlanePose, board_anchor, pixel_to_world, rays_to_board
from pipeline.numerics import arc_length, quantile
from pipeline.segment import (
    _SHARE_ROUNDING,
    GAP_AXIS_WIDTHS,
    GAP_SHARE,
    _Colours,
    _coverage_contrast,
    _end_and_axis,
    _faint_level,
    _nothing_ahead,
    _pivot_component,
    _pixels,
    _share_at,
    _shares,
)
from pipeline.skeleton import (
    _NEIGHBOUR_PX,
    _NEIGHBOURS,
    SPUR_TURN_RAD,
    _farthest,
    _offsets,
    _sharp_turn,
    _skeleton_graph,
    _without,
)
from pipeline.track_kernels import _pairwise_sum, distinct_arc, end_and_axis, plane_points, ridge_centroids

# The end's axis: the kernel sums the scatter of the pixels near the end exactly (in whole numbers),
# numpy in floating point (a mean, then a matrix product): the angle agrees to a few ulps of pi.
AXIS_TOL = 1e-12
# A low threshold that is one number: the kernels work in float32 throughout, numpy in float64 for
# part of the share's floor (least ** 2): shares agree to a few float32 ulps.
SCALAR_LOW_RTOL = 1e-6


def _window(rng, shape, channels=3, dtype=np.uint8, low=0, high=256):
    """A random image and a strided window of it (as the tracker's searched windows are)."""
    whole = rng.integers(low, high, (shape[0] + 7, shape[1] + 9, channels)).astype(dtype)
    window = whole[3 : 3 + shape[0], 5 : 5 + shape[1]]
    return window[:, :, 0] if channels == 1 else window


# ---------------------------------------------------------------- references (the replaced code)


def _share_at_reference(colours, xs, ys):
    wall = _pixels(colours.matched, ys, xs).astype(np.float32)
    towards = colours.whip_bgr.astype(np.float32) - wall
    difference = _pixels(colours.frame, ys, xs).astype(np.float32) - wall
    low = (
        _pixels(colours.low, ys, xs).astype(np.float32)
        if isinstance(colours.low, np.ndarray)
        else colours.low
    )
    norm2 = np.maximum(np.einsum("ij,ij->i", towards, towards), np.square(low))
    share = np.einsum("ij,ij->i", difference, towards) / norm2
    off = np.abs(difference - np.clip(share, 0.0, 1.0)[:, None] * towards).max(axis=1) > low
    blind = np.abs(towards).max(axis=1) <= low
    noise_share = (low / colours.low_factor) / np.sqrt(norm2)
    return np.where(off, 0.0, share), blind & ~off, noise_share


def _nothing_ahead_reference(candidates, chosen, colours, end, axis, across, whip_width_px):
    normal = np.array([-axis[1], axis[0]])
    steps = np.arange(1.0, np.floor(whip_width_px) + 2.0)
    points = end + steps[:, None, None] * axis + across[None, :, None] * normal
    xs, ys = np.round(points).astype(int).transpose(2, 0, 1)
    height, width = candidates.shape
    if not np.all((xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)):
        return False
    share, blind, noise_share = _share_at_reference(colours, xs.ravel(), ys.ravel())
    share = share.reshape(xs.shape)
    mean_share = share.copy()
    mean_share[:, 1:] += share[:, :-1]
    mean_share[:, :-1] += share[:, 1:]
    mean_share /= 3.0
    centre = across.size // 2
    if mean_share.max() >= GAP_SHARE - _SHARE_ROUNDING or blind.reshape(xs.shape)[:, centre].any():
        return False
    if colours.faint_end and np.any(
        mean_share[0] >= _faint_level(noise_share.reshape(xs.shape)[0]) - _SHARE_ROUNDING
    ):
        return False
    mask, (x0, y0, _, _) = chosen
    x, y = xs[:, centre], ys[:, centre]
    inside = (x >= x0) & (x < x0 + mask.shape[1]) & (y >= y0) & (y < y0 + mask.shape[0])
    in_component = np.zeros(x.shape, bool)
    in_component[inside] = mask[y[inside] - y0, x[inside] - x0]
    return not np.any(_pixels(candidates, y, x).astype(bool) & ~in_component)


def _end_and_axis_reference(chosen, pivot_px, whip_width_px):
    mask, (x0, y0, _, _) = chosen
    pixels = cv2.findNonZero(np.ascontiguousarray(mask).view(np.uint8)).reshape(-1, 2)
    columns, rows = pixels[:, 0], pixels[:, 1]
    near_x, near_y = (int(v) for v in np.round(np.asarray(pivot_px, float) - (x0, y0)))
    rough = (columns - near_x) ** 2 + (rows - near_y) ** 2
    reach = max(float(np.sqrt(rough.max())) - 2.0, 0.0)
    points = pixels[rough >= reach**2].astype(np.float64) + np.array([x0, y0], np.float64)
    from_pivot = points - pivot_px
    end = points[int(np.argmax(np.einsum("ij,ij->i", from_pivot, from_pivot)))]
    end_x, end_y = int(end[0]) - x0, int(end[1]) - y0
    close = (columns - end_x) ** 2 + (rows - end_y) ** 2 <= (GAP_AXIS_WIDTHS * whip_width_px) ** 2
    near = pixels[close].astype(np.float64) + np.array([x0, y0], np.float64)
    centred = near - near.mean(axis=0)
    (xx, xy), (_, yy) = centred.T @ centred
    angle = 0.5 * np.arctan2(2.0 * xy, xx - yy)
    axis = np.array([np.cos(angle), np.sin(angle)])
    if axis @ (end - pivot_px) < 0:
        axis = -axis
    return end, axis


def _coverage_contrast_reference(frame, matched, whip_bgr, low, mask, origin):
    near = cv2.dilate(mask.view(np.uint8), np.ones((3, 3), np.uint8))
    share, towards, _, rows, columns = _shares(frame, matched, whip_bgr, near, low, origin)
    flat = rows * mask.shape[1] + columns
    inside = np.flatnonzero(np.take(mask.reshape(-1), flat))
    sample = np.abs(towards[inside[::4]])
    largest = np.maximum(np.maximum(sample[:, 0], sample[:, 1]), sample[:, 2])
    scale = quantile(largest, 0.5) if inside.size else 1.0
    out = np.zeros(mask.shape, np.float32)
    out.reshape(-1)[flat] = np.clip(share, 0.0, 1.5) * scale
    return out


def _pivot_component_reference(
    candidates, contrast, pivot_px, radius_px, high, margin_px=8, *, crop_to_box=True
):
    height, width = candidates.shape
    x, y = float(pivot_px[0]), float(pivot_px[1])
    r = int(np.ceil(radius_px))
    x0, x1 = max(0, int(x) - r), min(width, int(x) + r + 1)
    y0, y1 = max(0, int(y) - r), min(height, int(y) + r + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    rows, columns = np.arange(y0, y1)[:, None], np.arange(x0, x1)[None, :]
    inside = ((columns - x) ** 2 + (rows - y) ** 2 <= radius_px**2) & (candidates[y0:y1, x0:x1] > 0)
    seed_rows, seed_columns = np.nonzero(inside)
    seeds = np.column_stack([seed_columns + x0, seed_rows + y0])
    fill = np.zeros((height + 2, width + 2), np.uint8)
    best = None
    label = 1
    while seeds.size and label < 255:
        label += 1
        flags = 8 | (label << 8) | cv2.FLOODFILL_MASK_ONLY
        area, _, _, (left, top, w, h) = cv2.floodFill(
            candidates, fill, (int(seeds[0, 0]), int(seeds[0, 1])), 0, 0, 0, flags
        )
        seeds = seeds[_pixels(fill, seeds[:, 1] + 1, seeds[:, 0] + 1) == 0]
        box = (fill[top + 1 : top + h + 1, left + 1 : left + w + 1] == label).view(np.uint8)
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


def _ridge_reference(centre, normal, contrast, offsets):
    """The profiles' centroids and smears as skeleton._ridge_shift computed them (cv2.remap, numpy sums)."""
    x = centre[:, 0:1] + offsets[None, :] * normal[:, 0:1]
    y = centre[:, 1:2] + offsets[None, :] * normal[:, 1:2]
    profile = cv2.remap(
        contrast,
        x.astype(np.float32),
        y.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    raw_peak = profile.max(axis=1)
    smeared = (np.minimum(profile[:, 0], profile[:, -1]) > 0.5 * raw_peak) & (raw_peak > 0)
    profile = np.maximum(profile - profile.min(axis=1, keepdims=True), 0.0)
    weight = profile.sum(axis=1)
    shift = np.where(weight > 0, (profile * offsets).sum(axis=1) / np.maximum(weight, 1e-9), 0.0)
    return shift, smeared


def _skeleton_graph_reference(rows, columns, shape):
    """skeleton._skeleton_graph as it was: numpy lookups of a padded index image, then a CSR matrix."""
    padded_width = shape[1] + 2
    index = np.full((shape[0] + 2) * padded_width, -1, dtype=np.int32)
    flat = (rows + 1) * padded_width + (columns + 1)
    index[flat] = np.arange(rows.size, dtype=np.int32)
    neighbours = np.stack([np.take(index, flat + (dr * padded_width + dc)) for dr, dc in _NEIGHBOURS], axis=1)
    present = neighbours >= 0
    indptr = np.concatenate(([0], np.cumsum(present.sum(axis=1)))).astype(np.int32)
    weights = np.broadcast_to(_NEIGHBOUR_PX, neighbours.shape)[present]
    return weights, neighbours[present], indptr


def _farthest_reference(graph, start):
    """skeleton._farthest as it was: scipy's Dijkstra search on a CSR matrix, then the predecessors."""
    distance, predecessors = dijkstra(graph, directed=True, indices=start, return_predecessors=True)
    distance[~np.isfinite(distance)] = -1.0
    node = int(np.argmax(distance))
    nodes = []
    while node >= 0:
        nodes.append(node)
        node = int(predecessors[node])
    return np.asarray(nodes[::-1], dtype=np.int64)


def _without_reference(graph, nodes):
    """skeleton._without as it was: a CSR matrix without the edges of ``nodes``."""
    gone = np.zeros(graph.shape[0], bool)
    gone[nodes] = True
    sources = np.repeat(np.arange(graph.shape[0]), np.diff(graph.indptr))
    kept = ~(gone[sources] | gone[graph.indices])
    indptr = np.concatenate(([0], np.cumsum(np.bincount(sources[kept], minlength=graph.shape[0]))))
    return csr_matrix((graph.data[kept], graph.indices[kept], indptr.astype(np.int32)), shape=graph.shape)


def _sharp_turn_reference(path, turn_px):
    """skeleton._sharp_turn as it was, in numpy."""
    s = arc_length(path)
    if s[-1] < 3 * turn_px:
        return None
    inner = np.flatnonzero((s > turn_px) & (s < s[-1] - turn_px))
    before = path[np.searchsorted(s, s[inner] - turn_px)]
    after = path[np.minimum(np.searchsorted(s, s[inner] + turn_px), len(path) - 1)]
    incoming, outgoing = path[inner] - before, after - path[inner]
    cosine = np.einsum("ij,ij->i", incoming, outgoing) / np.maximum(
        np.linalg.norm(incoming, axis=1) * np.linalg.norm(outgoing, axis=1), 1e-12
    )
    sharp = np.flatnonzero(cosine < np.cos(SPUR_TURN_RAD))
    return int(inner[sharp[0]]) if sharp.size else None


# ---------------------------------------------------------------- random scenes


def _blobs(rng, shape, count, max_radius):
    """(H, W) uint8 0/1 with ``count`` random discs and strokes (components of every size, touching)."""
    image = np.zeros((shape[0] + 5, shape[1] + 6), np.uint8)
    window = image[2 : 2 + shape[0], 3 : 3 + shape[1]]
    for _ in range(count):
        centre = (int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0])))
        if rng.random() < 0.5:
            cv2.circle(window, centre, int(rng.integers(0, max_radius + 1)), 1, -1)
        else:
            other = (int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0])))
            cv2.line(window, centre, other, 1, int(rng.integers(1, 4)))
    assert window.shape[0] == 1 or not window.flags.c_contiguous
    return window


def _colours(rng, shape, *, per_pixel=True, faint_end=False, whip_share=0.0, noise=3):
    """A searched window: the matched wall, the frame (the wall, noise, and the whip's colour mixed in by
    ``whip_share`` over a random band), the whip's colour and the low threshold."""
    matched = _window(rng, shape, low=20, high=230)
    frame = matched.astype(np.int16) + rng.integers(-noise, noise + 1, matched.shape)
    whip = rng.uniform(0.0, 255.0, 3).astype(np.float32)
    band = np.zeros(shape, bool)
    band[:, int(rng.integers(0, shape[1])) :] = rng.random() < 0.5
    frame = np.where(band[..., None], frame + whip_share * (whip - matched), frame)
    frame = np.ascontiguousarray(np.clip(np.rint(frame), 0, 255).astype(np.uint8))
    low = _window(rng, shape, 1, low=4, high=30) if per_pixel else float(rng.uniform(4.0, 30.0))
    return _Colours(frame, matched, whip, low, 2.5, faint_end)


# ---------------------------------------------------------------- the tests


@pytest.mark.parametrize("per_pixel", [True, False])
def test_shares_at_are_numpys(rng, per_pixel):
    for trial in range(20):
        shape = (int(rng.integers(1, 60)), int(rng.integers(1, 60)))
        colours = _colours(rng, shape, per_pixel=per_pixel, whip_share=rng.uniform(0.0, 1.5), noise=40)
        count = int(rng.integers(0, 200)) if trial else 0  # an empty batch first
        xs = rng.integers(0, shape[1], count)
        ys = rng.integers(0, shape[0], count)
        found = _share_at(colours, xs, ys)
        expected = _share_at_reference(colours, xs, ys)
        if per_pixel:  # the same float32 operations in the same order: to the bit
            for got, want in zip(found, expected, strict=True):
                np.testing.assert_array_equal(got, want)
        else:
            np.testing.assert_allclose(found[0], expected[0], rtol=SCALAR_LOW_RTOL, atol=SCALAR_LOW_RTOL)
            np.testing.assert_array_equal(found[1], expected[1])
            np.testing.assert_allclose(found[2], expected[2], rtol=SCALAR_LOW_RTOL)


def test_end_and_axis_are_numpys(rng):
    for _ in range(200):
        shape = (int(rng.integers(1, 80)), int(rng.integers(1, 80)))
        mask = _blobs(rng, shape, int(rng.integers(1, 4)), 6).view(bool)
        if not mask.any():
            mask[int(rng.integers(0, shape[0])), int(rng.integers(0, shape[1]))] = True
        origin = (int(rng.integers(0, 500)), int(rng.integers(0, 500)))
        pivot = np.array(origin, float) + rng.uniform(-50.0, 130.0, 2)
        width = float(rng.uniform(1.0, 12.0))
        end, axis = _end_and_axis((mask, (*origin, 0, 0)), pivot, width)
        expected_end, expected_axis = _end_and_axis_reference((mask, (*origin, 0, 0)), pivot, width)
        np.testing.assert_array_equal(end, expected_end)
        np.testing.assert_allclose(axis, expected_axis, rtol=0.0, atol=AXIS_TOL)


def test_end_of_one_pixel_and_of_nothing():
    one = np.zeros((3, 4), bool)
    one[1, 2] = True
    end_x, end_y, axis_x, axis_y = end_and_axis(one, 10, 20, 0.0, 0.0, 5.0)
    assert (end_x, end_y) == (12.0, 21.0)
    assert np.hypot(axis_x, axis_y) == pytest.approx(1.0, abs=1e-15)
    assert all(np.isnan(end_and_axis(np.zeros((2, 2), bool), 0, 0, 0.0, 0.0, 5.0)))


@pytest.mark.parametrize("faint_end", [False, True])
@pytest.mark.parametrize("per_pixel", [True, False])
def test_nothing_ahead_decides_as_numpy(rng, faint_end, per_pixel):
    outcomes = {True: 0, False: 0}
    for _ in range(300):
        shape = (int(rng.integers(5, 70)), int(rng.integers(5, 70)))
        colours = _colours(
            rng,
            shape,
            per_pixel=per_pixel,
            faint_end=faint_end,
            whip_share=rng.choice([0.0, 0.05, 0.3, 1.0]),
            noise=int(rng.integers(0, 8)),
        )
        candidates = (rng.random(shape) < rng.choice([0.0, 0.01, 0.2])).astype(np.uint8)
        mask = _blobs(rng, (int(rng.integers(1, 20)), int(rng.integers(1, 20))), 2, 4).view(bool)
        chosen = (mask, (int(rng.integers(-5, shape[1])), int(rng.integers(-5, shape[0])), 0, 0))
        end = np.array([rng.integers(0, shape[1]), rng.integers(0, shape[0])], float)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        axis = np.array([np.cos(angle), np.sin(angle)])
        width = float(rng.uniform(0.5, 6.0))
        across = np.arange(-np.ceil(width), np.ceil(width) + 1)
        found = _nothing_ahead(candidates, chosen, colours, end, axis, across, width)
        assert found == _nothing_ahead_reference(candidates, chosen, colours, end, axis, across, width)
        outcomes[found] += 1
    assert min(outcomes.values()) > 20, outcomes  # both answers were tried, many times


@pytest.mark.parametrize("per_pixel", [True, False])
def test_coverage_contrast_is_numpys(rng, per_pixel):
    for trial in range(40):
        shape = (int(rng.integers(3, 60)), int(rng.integers(3, 60)))
        colours = _colours(rng, shape, per_pixel=per_pixel, whip_share=rng.uniform(0.0, 1.5), noise=30)
        crop = (int(rng.integers(1, shape[0] + 1)), int(rng.integers(1, shape[1] + 1)))
        origin = (int(rng.integers(0, shape[1] - crop[1] + 1)), int(rng.integers(0, shape[0] - crop[0] + 1)))
        mask = _blobs(rng, crop, int(rng.integers(0, 4)) if trial else 0, 5).view(bool)  # empty first
        arguments = (colours.frame, colours.matched, colours.whip_bgr, colours.low, mask, origin)
        found = _coverage_contrast(*arguments)
        expected = _coverage_contrast_reference(*arguments)
        assert found.dtype == expected.dtype == np.float32
        if per_pixel:
            np.testing.assert_array_equal(found, expected)
        else:
            np.testing.assert_allclose(found, expected, rtol=SCALAR_LOW_RTOL, atol=SCALAR_LOW_RTOL)


@pytest.mark.parametrize("crop_to_box", [True, False])
def test_pivot_component_is_opencvs_flood_fill(rng, crop_to_box):
    chosen_some = 0
    for trial in range(150):
        shape = (int(rng.integers(1, 90)), int(rng.integers(1, 90)))
        candidates = _blobs(rng, shape, int(rng.integers(0, 12)), 8)
        # float32 contrast (the refined search's crop) at every third, else uint8
        contrast = _window(rng, shape, 1, np.float32 if trial % 3 == 0 else np.uint8)
        pivot = rng.uniform(-10.0, 100.0, 2)
        radius = float(rng.choice([0.0, 0.5, 3.0, 15.0, 60.0]))
        high = float(rng.uniform(100.0, 260.0))
        found = _pivot_component(candidates, contrast, pivot, radius, high, crop_to_box=crop_to_box)
        expected = _pivot_component_reference(
            candidates, contrast, pivot, radius, high, crop_to_box=crop_to_box
        )
        assert (found is None) == (expected is None)
        if found is not None:
            chosen_some += 1
            assert found[1] == expected[1]
            np.testing.assert_array_equal(found[0], expected[0])
    assert chosen_some > 20


def test_pivot_component_stops_after_254_fills_as_opencvs_mask_does():
    # 19 x 20 separate pixels in the disc, then a line below them, larger than any: the line would be
    # filled 381st, past the 254 labels an 8-bit mask holds, so the first pixel is the component.
    candidates = np.zeros((40, 40), np.uint8)
    candidates[:37:2, ::2] = 1
    candidates[38, :] = 1
    contrast = np.full((40, 40), 200, np.uint8)
    pivot = np.array([20.0, 20.0])
    for crop_to_box in (True, False):
        found = _pivot_component(candidates, contrast, pivot, 40.0, 100.0, crop_to_box=crop_to_box)
        expected = _pivot_component_reference(
            candidates, contrast, pivot, 40.0, 100.0, crop_to_box=crop_to_box
        )
        assert found is not None and expected is not None
        assert found[1] == expected[1]
        np.testing.assert_array_equal(found[0], expected[0])
        assert np.count_nonzero(found[0]) == 1 and found[0][0, 0]


def test_kernels_are_compiled_for_fixed_types_only():
    # A call with other types fails instead of compiling again (in every tracking worker).
    with pytest.raises(TypeError):
        end_and_axis(np.zeros((2, 2), np.uint8), 0, 0, 0.0, 0.0, 1.0)
    assert segment.end_and_axis.signatures  # compiled when imported


def test_ridge_centroids_are_remaps_and_numpys_to_the_bit(rng):
    # Profiles of 1 to 301 samples (numpy's pairwise sums: sequential below 8, eight running sums up to
    # 128, halves above), crossing the crop's edges and leaving it; flat, empty and smeared profiles.
    smeared_seen = 0
    for trial in range(120):
        shape = (int(rng.integers(1, 50)), int(rng.integers(1, 50)))
        contrast = _window(rng, shape, 1, np.float32, 0, 200)
        if trial % 4 == 0:
            contrast = np.ascontiguousarray(cv2.GaussianBlur(np.ascontiguousarray(contrast), (0, 0), 3.0))
        if trial % 10 == 0:
            contrast[:] = 7.0  # flat: no weight above the least sample
        count = int(rng.integers(1, 40))
        centre = rng.uniform(-5.0, max(shape) + 5.0, (count, 2))
        angle = rng.uniform(0.0, 2.0 * np.pi, count)
        normal = np.column_stack([np.cos(angle), np.sin(angle)])
        offsets = _offsets(float(rng.choice([0.2, 1.7, 3.0, 6.3, 31.9, 75.1])))
        shift, smeared = ridge_centroids(centre, normal, contrast, offsets)
        expected_shift, expected_smeared = _ridge_reference(centre, normal, contrast, offsets)
        np.testing.assert_array_equal(shift, expected_shift)
        np.testing.assert_array_equal(smeared, expected_smeared)
        smeared_seen += int(smeared.sum())
    assert smeared_seen > 0
    shift, smeared = ridge_centroids(np.zeros((0, 2)), np.zeros((0, 2)), contrast, offsets)
    assert shift.shape == smeared.shape == (0,)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_pairwise_sum_is_numpys_sum_to_the_bit(rng, dtype):
    for size in [*range(0, 140), 255, 256, 257, 1000, 4099]:
        values = (rng.uniform(-1.0, 1.0, size) * 10.0 ** rng.uniform(-4.0, 4.0, size)).astype(dtype)
        assert _pairwise_sum(values) == values.sum()


def test_skeleton_graph_is_numpys(rng):
    for trial in range(60):
        shape = (int(rng.integers(1, 70)), int(rng.integers(1, 70)))
        image = _blobs(rng, shape, int(rng.integers(0, 6)) if trial else 0, 6).view(bool)  # empty first
        skeleton = skeletonize(image) if trial % 2 else image  # thin, and thick (every neighbour present)
        rows, columns, graph = _skeleton_graph(skeleton)
        expected_rows, expected_columns = np.nonzero(skeleton)
        np.testing.assert_array_equal(rows, expected_rows)
        np.testing.assert_array_equal(columns, expected_columns)
        weights, indices, indptr = _skeleton_graph_reference(expected_rows, expected_columns, shape)
        np.testing.assert_array_equal(graph.data, weights)
        np.testing.assert_array_equal(graph.indices, indices)
        np.testing.assert_array_equal(graph.indptr, indptr)
        assert graph.gone.shape == (rows.size,) and not graph.gone.any()


def test_sharp_turn_is_numpys(rng):
    found_some = 0
    for trial in range(300):
        count = int(rng.integers(1, 120))
        # Pixel paths (steps of 1 and sqrt 2, repeated points), and smooth ones with kinks.
        if trial % 2:
            path = np.cumsum(rng.integers(-1, 2, (count, 2)), axis=0).astype(np.float64)
        else:
            angle = np.cumsum(rng.normal(0.0, 0.3, count) + (rng.random(count) < 0.03) * 1.5)
            path = np.cumsum(np.column_stack([np.cos(angle), np.sin(angle)]), axis=0)
        turn = float(rng.choice([0.5, 2.0, 4.0, 7.5]))
        found = _sharp_turn(path, turn)
        assert found == _sharp_turn_reference(path, turn)
        found_some += found is not None
    assert found_some > 30


def test_farthest_path_is_scipys_dijkstra_ties_and_all(rng):
    # Thin skeletons (spurs, loops where strokes cross) and thick blobs (every neighbour present: many
    # paths of exactly equal length, 1 and sqrt 2 steps summed in different orders), searched from
    # random starts, then again with pieces of the graph taken out as pivot_path cuts spurs off.
    ties_seen, cuts_seen = 0, 0
    for trial in range(400):
        shape = (int(rng.integers(1, 60)), int(rng.integers(1, 60)))
        image = _blobs(rng, shape, int(rng.integers(1, 8)), 8).view(bool)
        skeleton = skeletonize(image) if trial % 3 else image
        rows, _, graph = _skeleton_graph(skeleton)
        if rows.size == 0:
            continue
        reference = csr_matrix((graph.data, graph.indices, graph.indptr), shape=(rows.size,) * 2)
        start = int(rng.integers(0, rows.size))
        for _ in range(4):
            nodes = _farthest(graph, start)
            expected = _farthest_reference(reference, start)
            np.testing.assert_array_equal(nodes, expected)
            assert nodes.dtype == np.int64
            ties_seen += _tied_steps(reference, start, nodes)
            if nodes.size < 2:
                break
            # As pivot_path does: everything from some point of the path on is taken out.
            cut = nodes[int(rng.integers(0, nodes.size)) :]
            graph, reference = _without(graph, cut), _without_reference(reference, cut)
            cuts_seen += 1
    assert ties_seen > 500 and cuts_seen > 300


def _tied_steps(graph, start, nodes):
    """How many nodes of the path ``nodes`` are reached as near from more than one neighbour (where the
    search had to choose between paths of equal length)."""
    distance = dijkstra(graph, directed=True, indices=start)
    tied = 0
    for node in nodes[1:]:
        row = slice(graph.indptr[node], graph.indptr[node + 1])  # every edge is listed both ways
        tied += int(np.sum(distance[graph.indices[row]] + graph.data[row] == distance[node])) > 1
    return tied


def test_farthest_path_of_one_node_and_of_a_start_taken_out():
    _, _, graph = _skeleton_graph(np.ones((1, 1), bool))
    np.testing.assert_array_equal(_farthest(graph, 0), [0])
    _, _, graph = _skeleton_graph(np.ones((1, 5), bool))
    np.testing.assert_array_equal(_farthest(graph, 2), [2, 1, 0])  # of two ends as far, the first
    np.testing.assert_array_equal(_farthest(_without(graph, np.array([2])), 2), [2])
    np.testing.assert_array_equal(_farthest(_without(graph, np.array([1])), 2), [2, 3, 4])


def _random_camera(rng):
    """A 1280x720 camera of random focal length, centre and distortion (barrel to pincushion), looking at
    a plane of random tilt 1-4 m away, its board's pivot somewhere on it."""
    focal = rng.uniform(500.0, 2500.0)
    matrix = np.array(
        [
            [focal, 0, rng.uniform(560, 720)],
            [0, focal * rng.uniform(0.98, 1.02), rng.uniform(300, 420)],
            [0, 0, 1],
        ]
    )
    distortion = np.r_[
        rng.uniform(-0.4, 0.2), rng.uniform(-0.1, 0.2), rng.uniform(-2e-3, 2e-3, 2), rng.uniform(-0.05, 0.05)
    ]
    plane = PlanePose(
        rotation=rotation_from_euler(*rng.uniform(-0.5, 0.5, 3)),
        translation_m=np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(1.0, 4.0)],
        plane_rms_px=0.05,
    )
    board = BoardSpec("chessboard", 9, 6, 0.05, tuple(rng.uniform(-0.3, 0.3, 2)))
    return CameraModel((1280, 720), matrix, distortion[: int(rng.choice([4, 5]))], 0.1, board, plane=plane)


def test_plane_points_are_rays_to_board_to_the_bit(rng):
    unmet = 0
    for trial in range(200):
        count = int(rng.integers(0, 400))
        normalised = rng.uniform(-1.5, 1.5, (count, 2)) * 10.0 ** rng.uniform(-3.0, 1.0, (count, 1))
        rotation = rotation_from_euler(*rng.uniform(-np.pi, np.pi, 3))
        translation = rng.uniform(-3.0, 3.0, 3)
        if count and trial % 4 == 0:
            # NaN points, and rays along the plane (parallel to it to rounding: no point); random poses
            # give rays meeting the plane behind the camera besides.
            normalised[rng.random(count) < 0.1] = np.nan
            parallel = rng.random(count) < 0.1
            normalised[parallel, 1] = (
                -(normalised[parallel, 0] * rotation[0, 2] + rotation[2, 2]) / rotation[1, 2]
            )
        window = np.zeros((count, 4))
        window[:, 1:3] = normalised  # a strided window, as any layout is accepted
        reach = float(rotation[:, 2] @ translation)
        found = plane_points(window[:, 1:3], rotation, translation, reach)
        pose = PlanePose(rotation=rotation, translation_m=translation, plane_rms_px=0.0)
        expected = rays_to_board(pose, np.c_[normalised, np.ones(count)] if count else np.zeros((0, 3)))
        np.testing.assert_array_equal(found, expected)  # NaN where NaN, every other value to the bit
        assert found.shape == (count, 2)
        unmet += int(np.sum(np.isnan(expected[:, 0]) & np.isfinite(normalised[:, 0])))
    assert unmet > 1000


def test_tracked_points_to_world_are_pixel_to_world_to_the_bit(rng):
    missed = 0
    for _ in range(60):
        camera = _random_camera(rng)
        anchor = board_anchor(camera)
        count = int(rng.integers(1, 500))
        # Over the image and a little beyond it (a centreline's tip extended past the border).
        pixels = rng.uniform((-20.0, -20.0), (1300.0, 740.0), (count, 2))
        found = track._to_world(camera, anchor, pixels)
        expected = pixel_to_world(camera, anchor, pixels)
        np.testing.assert_array_equal(found, expected)
        missed += int(np.isnan(expected).any())
    assert missed < 60  # most cameras see the plane everywhere


def test_distinct_arc_is_arc_length_and_its_steps_to_the_bit(rng):
    # skeleton._spline's repeated points as numpy found them: arc_length, then its steps over 1e-6 px.
    repeats = 0
    for trial in range(300):
        count = int(rng.integers(1, 300))
        if trial % 2:  # pixel paths: steps of 0, 1 and sqrt 2
            points = np.cumsum(rng.integers(-1, 2, (count, 2)), axis=0).astype(np.float64)
        else:  # sub-pixel ridges, some points repeated or moved by less than the least step
            points = np.cumsum(rng.normal(0.0, 1.0, (count, 2)), axis=0) * 10.0 ** rng.uniform(-7.0, 2.0)
            points[rng.random(count) < 0.1] = points[0]
        window = np.zeros((count, 3))
        window[:, :2] = points  # a strided window
        least = float(rng.choice([0.0, 1e-6, 0.5]))
        length, distinct = distinct_arc(window[:, :2], least)
        expected = arc_length(points)
        np.testing.assert_array_equal(length, expected)
        np.testing.assert_array_equal(distinct, np.concatenate(([True], np.diff(expected) > least)))
        repeats += int((~distinct).sum())
    assert repeats > 1000
    length, distinct = distinct_arc(np.zeros((0, 2)), 1e-6)  # no points: [0.0], as arc_length gives
    np.testing.assert_array_equal(length, [0.0])
    np.testing.assert_array_equal(distinct, [True])
