"""Centrelines on rods drawn in the test: straight, arcs, with spurs, blur and noise."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline, make_lsq_spline

from pipeline import skeleton
from pipeline.config import SegmentParams, SkeletonParams
from pipeline.records import Segmentation
from pipeline.segment import segment_frame
from pipeline.skeleton import (
    _Curve,
    _extend_to_tip,
    _extension_on_ridge,
    _lsq_spline,
    _max_pooled,
    _sample,
    _spread_knots,
    centreline,
    end_run,
    pivot_path,
)
from tests.drawing import arc_nodes, distance_to_polyline, rod_image

CENTRE_TOL_PX = 0.2  # sub-pixel ridge on clean drawn rods
NOISY_CENTRE_TOL_PX = 0.35  # with sensor noise
TIP_TOL_PX = 1.0  # the end of the centreline, along the rod
HOOK_TIP_TOL_PX = 3.0  # a tip curled through 90 degrees in five whip widths
PARAMS = SkeletonParams()


def _line(image, background, pivot, width=5.0):
    seg = segment_frame(image, background, pivot, width, SegmentParams())
    assert seg is not None
    return centreline(seg, pivot, width, PARAMS)


def test_path_ignores_spurs():
    mask = np.zeros((60, 120), bool)
    mask[28:33, 10:110] = True
    mask[10:30, 60:63] = True  # a spur sticking up from the middle
    path = pivot_path(mask, np.array([10.0, 30.0]))
    assert path[0][0] <= 12 and path[-1][0] >= 105
    assert np.all(path[:, 1] >= 27)


@settings(max_examples=40, deadline=None)
@given(
    count=st.integers(2, 400),
    spacing_px=st.floats(0.5, 40.0),
    hold_end=st.booleans(),
    spread=st.booleans(),
    seed=st.integers(0, 10_000),
)
def test_lsq_spline_is_make_lsq_splines_to_the_bit(count, spacing_px, hold_end, spread, seed):
    """The splines' direct path gives make_lsq_spline's coefficients exactly, or its error.

    The direct path is asked for wherever this scipy has the kernel (a scipy that moved it makes the
    tracker call make_lsq_spline, which its check at the first spline decides; here it would fail loudly).
    """
    direct = skeleton._norm_eq_lsq is not None
    rng = np.random.default_rng(seed)
    length = np.cumsum(rng.uniform(0.05, 3.0, count))
    length -= length[0]
    points = np.column_stack([np.cos(length / 30.0), np.sin(length / 45.0)]) * 100.0 + rng.normal(
        0, 0.3, (count, 2)
    )
    weights = np.ones(count)
    if hold_end:
        weights[-1] = 100.0
    degree = 3 if count >= 8 else 1
    total = float(length[-1])
    if spread:
        inner = _spread_knots(
            length, rng.uniform(0.5 * spacing_px, 2.0 * spacing_px, count), spacing_px, total
        )
    else:
        inner = np.linspace(0.0, total, max(int(total // spacing_px), 1) + 1)[1:-1]
    knots = np.concatenate((np.zeros(degree + 1), inner, np.full(degree + 1, total)))
    try:
        expected = make_lsq_spline(
            length, points, knots, k=degree, w=weights, method="norm-eq", check_finite=False
        )
    except (ValueError, np.linalg.LinAlgError) as error:
        with pytest.raises(type(error)):
            _lsq_spline(length, points, knots, degree, weights, direct=direct)
        return
    found = _lsq_spline(length, points, knots, degree, weights, direct=direct)
    assert found.k == expected.k
    assert np.array_equal(found.t, expected.t)
    assert np.array_equal(found.c, expected.c)


def test_curves_are_bsplines_points_to_the_bit():
    """The curves' direct evaluation gives BSpline's points and first derivatives exactly, at numbers
    and arrays of arc lengths, inside the knots and beyond both ends (extrapolated), for cubic and
    linear splines (as _spline makes them); BSpline.__call__ is the reference."""
    assert skeleton._evaluation_agrees() == (skeleton._evaluate_spline is not None)
    rng = np.random.default_rng(2026)
    for trial in range(200):
        degree = 3 if trial % 4 else 1
        total = float(rng.uniform(1.0, 500.0))
        inner = np.sort(rng.uniform(0.0, total, int(rng.integers(0, 30))))
        knots = np.concatenate((np.zeros(degree + 1), inner, np.full(degree + 1, total)))
        coefficients = rng.normal(0.0, 300.0, (knots.size - degree - 1, 2))
        spline = BSpline.construct_fast(knots, coefficients, degree)
        curve = _Curve(spline)
        for u in (
            float(rng.uniform(-10.0, total + 10.0)),
            rng.uniform(-10.0, total + 10.0, int(rng.integers(0, 300))),
        ):
            for nu in (0, 1):
                found, expected = curve(u, nu), spline(u, nu).T
                assert found.shape == expected.shape
                assert np.array_equal(found, expected)
    # A spline that is not extrapolated (none here is) is left to BSpline.
    bounded = BSpline.construct_fast(knots, coefficients, degree, extrapolate=False)
    assert np.array_equal(
        _Curve(bounded)(np.array([-1.0, total + 1.0])),
        bounded(np.array([-1.0, total + 1.0])).T,
        equal_nan=True,
    )


@settings(max_examples=30, deadline=None)
@given(
    height=st.integers(1, 23), width=st.integers(1, 23), pool=st.integers(2, 5), seed=st.integers(0, 10_000)
)
def test_max_pooled_marks_every_block_holding_a_pixel(height, width, pool, seed):
    mask = np.random.default_rng(seed).random((height, width)) < 0.05
    expected = np.zeros((-(-height // pool), -(-width // pool)), bool)
    for row, column in zip(*np.nonzero(mask), strict=True):
        expected[row // pool, column // pool] = True
    assert np.array_equal(_max_pooled(mask, pool), expected)


@pytest.mark.parametrize("pool", [2, 3])
def test_pooled_path_follows_the_rod_to_its_ends(pool):
    """On the pooled grid the path is within a block of the rod's axis and reaches both ends."""
    pivot, tip = np.array([12.0, 20.0]), np.array([150.0, 110.0])
    mask = np.zeros((130, 170), np.uint8)
    cv2.line(mask, (12, 20), (150, 110), 1, thickness=7)
    path = pivot_path(mask.astype(bool), pivot, pool=pool)
    assert distance_to_polyline(path, np.array([pivot, tip])).max() <= pool
    assert np.linalg.norm(path[0] - pivot) <= pool and np.linalg.norm(path[-1] - tip) <= 3 + pool


@settings(max_examples=15, deadline=None)
@given(angle=st.floats(-0.6, 0.6), length=st.floats(100.0, 170.0))
def test_straight_rod_centreline_and_tip(angle, length):
    pivot = np.array([15.0, 100.0])
    tip = pivot + length * np.array([np.cos(angle), np.sin(angle)])
    image, background = rod_image(np.array([pivot, tip]), size=(200, 200))
    line = _line(image, background, pivot)
    distance = distance_to_polyline(line.points_px[5:-5], np.array([pivot - 100 * (tip - pivot), tip]))
    assert distance.max() < CENTRE_TOL_PX
    assert np.linalg.norm(line.points_px[-1] - tip) < TIP_TOL_PX
    assert not line.tip_at_border


@settings(max_examples=10, deadline=None)
@given(radius=st.floats(90.0, 300.0), seed=st.integers(0, 1000))
def test_noisy_arc_centreline(radius, seed):
    rng = np.random.default_rng(seed)
    centre = np.array([20.0, 100.0 + radius])
    nodes = arc_nodes(centre, radius, -np.pi / 2, -np.pi / 2 + 150.0 / radius)
    image, background = rod_image(nodes, size=(200, 200), noise_sigma=3.0, rng=rng)
    line = _line(image, background, nodes[0])
    interior = line.points_px[10:-10]
    error = np.abs(np.linalg.norm(interior - centre, axis=1) - radius)
    assert error.mean() < NOISY_CENTRE_TOL_PX / 2 and error.max() < 3 * NOISY_CENTRE_TOL_PX
    assert np.linalg.norm(line.points_px[-1] - nodes[-1]) < 2 * TIP_TOL_PX


def test_motion_blurred_rod_keeps_its_centre():
    pivot, tip = np.array([15.0, 60.0]), np.array([175.0, 60.0])
    image, background = rod_image(np.array([pivot, tip]))
    blurred = cv2.blur(image, (1, 5))  # blur across the rod, symmetric about its centre
    line = _line(blurred, background, pivot)
    assert np.abs(line.points_px[10:-10, 1] - 60.0).max() < CENTRE_TOL_PX


def test_rod_leaving_the_image_is_at_the_border():
    pivot = np.array([15.0, 60.0])
    image, background = rod_image(np.array([pivot, [260.0, 60.0]]))
    line = _line(image, background, pivot)
    assert line.tip_at_border
    assert line.points_px[-1][0] > 196


def test_hooked_tip_is_followed_by_the_second_pass():
    """The end turns through 90 degrees on a 25 px radius: the straight extension leaves the ridge,
    so the second pass runs (without it the tip is 3.6 px off)."""
    pivot = np.array([15.0, 60.0])
    straight = np.linspace(pivot, [130.0, 60.0], 40)
    hook = arc_nodes(np.array([130.0, 85.0]), 25.0, -np.pi / 2, 0.0)
    nodes = np.vstack([straight, hook[1:]])
    image, background = rod_image(nodes, size=(220, 160))
    line = _line(image, background, pivot)
    assert np.linalg.norm(line.points_px[-1] - nodes[-1]) < HOOK_TIP_TOL_PX


def test_extension_on_the_ridge_only_when_the_rod_goes_straight_on():
    pivot = np.array([15.0, 60.0])
    image, background = rod_image(np.array([pivot, [120.0, 60.0], [150.0, 80.0]]), size=(200, 120))
    seg = segment_frame(image, background, pivot, 5.0, SegmentParams())
    contrast, offset = seg.contrast, seg.offset_px.astype(float)
    start = np.array([100.0, 60.0]) - offset
    assert _extension_on_ridge(start, np.array([118.0, 60.0]) - offset, contrast, 5.0, PARAMS)
    assert not _extension_on_ridge(start, np.array([150.0, 60.0]) - offset, contrast, 5.0, PARAMS)


def test_centreline_starts_where_the_rod_comes_into_view_not_at_the_pivot():
    """A hub hides the rod's first 12 px: the centreline starts on the rod's axis beyond it (the tracker,
    not the skeleton, joins it to the pivot)."""
    pivot = np.array([15.0, 60.0])
    image, background = rod_image(np.array([[pivot[0] + 12.0, pivot[1]], [180.0, 60.0]]))
    seg = segment_frame(image, background, pivot, 5.0, SegmentParams(pivot_radius_px=20.0))
    line = centreline(seg, pivot, 5.0, PARAMS)
    assert line is not None
    assert 12.0 <= line.points_px[0, 0] - pivot[0] <= 12.0 + 2 * 5.0
    assert np.abs(line.points_px[:-3, 1] - 60.0).max() < CENTRE_TOL_PX


def _smeared_rod(width_px: float, smear_px: float, size=(220, 160)):
    """A rod along y = 80 from x = 15 to 200, smeared across by motion over ``smear_px`` beyond x = 120
    (the box blur of its coverage along y), and its background."""
    width, height = size
    rows = np.arange(height)[:, None].astype(float)
    coverage = np.zeros((height, width))
    steps = np.linspace(-0.5, 0.5, 64)
    for column in range(15, 200):
        spread = smear_px * min(max((column - 120) / 40.0, 0.0), 1.0)  # the smear grows towards the tip
        centre = 80.0 + steps * spread
        coverage[:, column] = np.mean(np.clip(width_px / 2 - np.abs(rows - centre) + 0.5, 0, 1), axis=1)
    image = 180.0 * (1 - coverage) + 50.0 * coverage
    to_bgr = lambda grey: np.repeat(np.round(grey).astype(np.uint8)[..., None], 3, axis=2)  # noqa: E731
    return to_bgr(image), to_bgr(np.full((height, width), 180.0))


# Across a smear of several widths the centre is found to a tenth of the whip's width.
SMEAR_CENTRE_TOL_PX = 0.5


@pytest.mark.parametrize("smear_px", [15.0, 25.0])
def test_a_smeared_rod_is_followed_at_the_smears_centre(smear_px):
    """Motion blur over three to five whip widths at the tip, the base sharp: the centreline stays on
    the smear's centre (the rod at mid-exposure) to the tip."""
    image, background = _smeared_rod(5.0, smear_px)
    pivot = np.array([15.0, 80.0])
    seg = segment_frame(image, background, pivot, 5.0, SegmentParams(), whip_bgr=np.full(3, 50.0))
    line = centreline(seg, pivot, 5.0, PARAMS)
    assert line is not None and line.points_px[-1, 0] > 190
    assert np.abs(line.points_px[:, 1] - 80.0).max() < SMEAR_CENTRE_TOL_PX
    # Above a quarter of its peak a smear b wide of a whip w wide spans b + w / 2.
    assert line.tip_width_px == pytest.approx(smear_px + 2.5, rel=0.15)


# The run across the end is found to the profiles' sampling (half a pixel) at either of its ends; its
# centre to half of that over the median of several profiles.
END_SPAN_TOL_PX = 1.0
END_OFFSET_TOL_PX = 0.5


@pytest.mark.parametrize("smear_px", [15.0, 25.0])
@pytest.mark.parametrize("off_px", [0.0, 3.0, -5.0])
def test_the_run_across_the_end_spans_the_smear_and_tells_a_tip_off_its_centre(smear_px, off_px):
    """Across a smear b wide of a whip w wide, the contrast stays above a quarter of its peak over
    b + w / 2, wherever the centreline lies in it: on the smear's centre, or off it towards one side
    (where the ridge search, whose window then has one end outside the smear, sees no smear at all);
    and the centreline's offset from the run's centre is where it lies."""
    image, background = _smeared_rod(5.0, smear_px)
    contrast = cv2.absdiff(image, background)[..., 0].astype(np.float32)
    points = np.column_stack([np.arange(15.0, 197.0, 2.0), np.full(91, 80.0 + off_px)])
    span_px, offset_px = end_run(points, contrast, 5.0, PARAMS.sample_step_px)
    assert span_px == pytest.approx(smear_px + 2.5, abs=END_SPAN_TOL_PX)
    assert offset_px == pytest.approx(off_px, abs=END_OFFSET_TOL_PX)


def _extend_to_tip_reference(spline, total_px, segmentation, width_px, params, *, beyond_px=0.0):
    """skeleton._extend_to_tip as it was: the whole ray sampled by cv2.remap, then the first below."""
    contrast, offset = segmentation.contrast, segmentation.offset_px.astype(np.float64)
    start = spline(total_px)
    direction = start - spline(max(0.0, total_px - 2.0 * width_px))
    direction = direction / np.linalg.norm(direction)
    tail_u = np.linspace(max(0.0, total_px - params.tangent_widths * width_px), total_px, 9)
    level = 0.5 * skeleton.quantile(_sample(contrast, spline(tail_u).T), 0.5)
    steps = np.arange(0.0, params.max_extension_widths * width_px + beyond_px, 0.25)
    ray = start + steps[:, None] * direction
    width, height = segmentation.image_size
    image_ray = ray + offset
    inside = (
        (image_ray[:, 0] >= 0)
        & (image_ray[:, 0] <= width - 1)
        & (image_ray[:, 1] >= 0)
        & (image_ray[:, 1] <= height - 1)
    )
    values = np.where(inside, _sample(contrast, ray), 0.0)
    below = np.flatnonzero(values < level)
    if below.size == 0:
        return ray[-1], False
    first = int(below[0])
    if first == 0:
        return start, False
    fraction = (values[first - 1] - level) / max(values[first - 1] - values[first], 1e-9)
    end = ray[first - 1] + fraction * (ray[first] - ray[first - 1])
    end_image = end + offset
    at_border = not inside[first] or bool(
        end_image[0] < 1.5 or end_image[1] < 1.5 or end_image[0] > width - 2.5 or end_image[1] > height - 2.5
    )
    return end, at_border


def test_extend_to_tip_is_the_whole_rays_march_to_the_bit():
    """The march sampled up to the first point below the level gives the tip the whole ray's samples
    gave: random rods of contrast (float32, as a Segmentation holds it) fading out, crops anywhere in
    the image (tips run off it), ends curved any way, smeared extensions (beyond_px)."""
    rng = np.random.default_rng(7)
    kinds = {"none below": 0, "first below": 0, "crossing": 0, "border": 0}
    for trial in range(400):
        crop_h, crop_w = int(rng.integers(5, 120)), int(rng.integers(5, 120))
        contrast = np.zeros((crop_h, crop_w), np.float32)
        # A rod towards a random end, its contrast fading over a random length, with noise.
        a = rng.uniform((0, 0), (crop_w, crop_h))
        b = rng.uniform((-20, -20), (crop_w + 20, crop_h + 20))
        width_px = float(rng.uniform(2.0, 12.0))
        cv2.line(
            contrast,
            tuple(int(v) for v in a),
            tuple(int(v) for v in b),
            float(rng.uniform(20, 200)),
            max(1, int(width_px)),
        )
        contrast += rng.uniform(0.0, 15.0, contrast.shape).astype(np.float32) * (trial % 3 == 0)
        if trial % 5 == 0:
            contrast[:] = rng.uniform(0.0, 255.0)  # flat: nothing below, or everything
        length = np.linspace(0.0, float(np.hypot(*(b - a))) + 1.0, 40)
        bend = rng.normal(0.0, 0.002)
        direction = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
        normal = np.array([-direction[1], direction[0]])
        points = a + length[:, None] * direction + (bend * length**2)[:, None] * normal
        total = float(length[-1] * rng.uniform(0.3, 1.0))
        spline = _Curve(make_lsq_spline(length, points, np.r_[[0.0] * 4, [length[-1]] * 4], k=3))
        image_size = (crop_w + int(rng.integers(0, 40)), crop_h + int(rng.integers(0, 40)))
        offset = np.array(
            [
                int(rng.integers(0, image_size[0] - crop_w + 1)),
                int(rng.integers(0, image_size[1] - crop_h + 1)),
            ]
        )
        segmentation = Segmentation(
            mask=contrast > 0,
            contrast=contrast,
            offset_px=offset,
            touches_wide=False,
            threshold=10.0,
            image_size=image_size,
        )
        beyond = float(rng.choice([0.0, rng.uniform(0.0, 30.0)]))
        found = _extend_to_tip(spline, total, segmentation, width_px, PARAMS, beyond_px=beyond)
        expected = _extend_to_tip_reference(spline, total, segmentation, width_px, PARAMS, beyond_px=beyond)
        np.testing.assert_array_equal(found[0], expected[0])
        assert found[1] == expected[1]
        start = spline(total)
        if np.array_equal(found[0], start):
            kinds["first below"] += 1
        elif found[1]:
            kinds["border"] += 1
        else:
            kinds[
                "crossing"
                if np.hypot(*(found[0] - start)) < PARAMS.max_extension_widths * width_px + beyond - 0.25
                else "none below"
            ] += 1
    assert min(kinds.values()) >= 10, kinds
