"""Segmentation on images made in the test."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.config import ConfigError, SegmentParams
from pipeline.numerics import median, quantile
from pipeline.records import PlanarFrame
from pipeline.segment import (
    SegmentError,
    _could_be_wide,
    _gain,
    _opened,
    _wide_diameter_px,
    background_model,
    contrast_image,
    frame_levels,
    noise_map,
    segment_frame,
    uncut_radius_px,
)
from tests.drawing import rod_image

PARAMS = SegmentParams()
PIVOT = np.array([20.0, 60.0])
TIP = np.array([180.0, 60.0])


@pytest.mark.parametrize("count", [1, 3, 5, 31])
def test_background_is_the_temporal_median(rng, count):
    frames = [rng.integers(0, 256, (10, 12, 3), dtype=np.uint8) for _ in range(count)]
    np.testing.assert_array_equal(
        background_model(frames), np.median(np.stack(frames), axis=0).astype(np.uint8)
    )


@pytest.mark.parametrize("count", [2, 4, 30])
def test_background_of_an_even_count_is_the_upper_middle_value(rng, count):
    frames = [rng.integers(0, 256, (10, 12, 3), dtype=np.uint8) for _ in range(count)]
    np.testing.assert_array_equal(background_model(frames), np.sort(np.stack(frames), axis=0)[count // 2])


def test_background_rejects_no_frames_and_mixed_sizes():
    with pytest.raises(SegmentError, match="no frames"):
        background_model([])
    with pytest.raises(SegmentError, match="different sizes"):
        background_model([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)])


def test_flicker_is_divided_out():
    _, background = rod_image(np.array([PIVOT, TIP]))
    brighter = np.clip(background.astype(float) * 1.05, 0, 255).astype(np.uint8)
    assert contrast_image(brighter, background).max() <= 2


def test_straight_rod_is_found_and_its_width_is_right(rng):
    image, background = rod_image(np.array([PIVOT, TIP]), noise_sigma=2.0, rng=rng)
    seg = segment_frame(image, background, PIVOT, 5.0, PARAMS)
    assert seg is not None and not seg.touches_wide
    mask = np.zeros(background.shape[:2], bool)
    x0, y0 = seg.offset_px
    mask[y0 : y0 + seg.mask.shape[0], x0 : x0 + seg.mask.shape[1]] = seg.mask
    columns = mask[:, 40:160].sum(axis=0)
    assert np.all((columns >= 4) & (columns <= 6))
    assert mask[:, :15].sum() == 0 and mask[:, 185:].sum() == 0


def test_wide_blob_is_cut_away_and_reported(rng):
    image, background = rod_image(np.array([PIVOT, TIP]), noise_sigma=1.0, rng=rng)
    cv2.rectangle(image, (120, 30), (150, 100), (60, 60, 60), -1)  # a pole in front of the rod
    seg = segment_frame(image, background, PIVOT, 5.0, PARAMS)
    assert seg is not None and seg.touches_wide
    x0, _ = seg.offset_px
    assert x0 + np.flatnonzero(seg.mask.any(axis=0)).max() < 120  # the whip's component stops at the pole


def test_no_whip_at_the_pivot_gives_none(rng):
    image, background = rod_image(np.array([[100.0, 20.0], [180.0, 20.0]]), noise_sigma=1.0, rng=rng)
    assert segment_frame(image, background, PIVOT, 5.0, PARAMS) is None
    assert segment_frame(background, background, PIVOT, 5.0, PARAMS) is None


def test_bad_parameters_are_named():
    with pytest.raises(ConfigError, match="low_factor"):
        SegmentParams(low_factor=0.0)


@settings(max_examples=60, deadline=None)
@given(size=st.integers(1, 200), seed=st.integers(0, 10_000))
def test_median_is_numpys_to_the_bit(size, seed):
    rng = np.random.default_rng(seed)
    values = rng.normal(size=size) * 10.0 ** rng.uniform(-3.0, 3.0)
    window = np.repeat(values, 2)[::2]  # strided, as a slice of a larger array may be
    assert median(window) == float(np.median(window))
    tied = rng.integers(0, 6, size=size) * 0.5  # many ties (whole and half widths)
    assert median(tied) == float(np.median(tied))
    assert median(tied.reshape(1, -1)) == float(np.median(tied))  # any shape, flattened
    values[rng.integers(0, size)] = np.nan
    assert np.isnan(median(values)) and np.isnan(np.median(values))


def test_median_of_nothing_is_an_error():
    with pytest.raises(ValueError, match="no values"):
        median(np.zeros(0))


@settings(max_examples=40, deadline=None)
@given(size=st.integers(1, 400), fraction=st.floats(0.0, 1.0), seed=st.integers(0, 10_000))
def test_quantile_is_numpys(size, fraction, seed):
    values = np.random.default_rng(seed).normal(size=size).astype(np.float32)
    assert quantile(values, fraction) == pytest.approx(float(np.quantile(values, fraction)), abs=1e-6)
    # Many ties (uint8 contrasts, gains of whole grey levels): the order statistics either side are exact.
    tied = np.random.default_rng(seed).integers(0, 6, size=size).astype(np.uint8)
    assert quantile(tied, fraction) == pytest.approx(float(np.quantile(tied, fraction)), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 100_000),
    blob_px=st.integers(1, 20),
    whip_width_px=st.floats(2.0, 8.0),
    pivot=st.tuples(st.integers(0, 159), st.integers(0, 119)),
)
def test_the_cheap_wide_check_never_misses_what_the_opening_finds(seed, blob_px, whip_width_px, pivot):
    """Rods of any width, a blob of random size anywhere (also on the pivot), noise: whenever the check says
    nothing can be wide, the exact opening (outside the uncut disc) finds nothing either."""
    rng = np.random.default_rng(seed)
    foreground = (rng.random((120, 160)) < 0.02).astype(np.uint8)
    for _ in range(3):
        start, end = rng.integers(0, 160, 2), rng.integers(0, 120, 2)
        thickness = int(rng.integers(1, 14))
        cv2.line(
            foreground, (int(start[0]), int(end[0])), (int(start[1]), int(end[1])), 1, thickness=thickness
        )
    centre = rng.integers(0, 160), rng.integers(0, 120)
    cv2.circle(foreground, (int(centre[0]), int(centre[1])), blob_px, 1, -1)
    params = SegmentParams()
    diameter = _wide_diameter_px(whip_width_px, params.wide_factor)
    exempt_px = uncut_radius_px(whip_width_px, params)
    exact = _opened(foreground, diameter)
    cv2.circle(exact, pivot, exempt_px, 0, -1)
    assert _could_be_wide(foreground, pivot, diameter, exempt_px) or not exact.any()


def test_the_cheap_wide_check_passes_a_rod_with_a_fat_pivot_and_stops_at_a_pole():
    foreground = np.zeros((120, 200), np.uint8)
    cv2.line(foreground, (20, 60), (180, 60), 1, thickness=7)  # 9 px: the 5 px rod with its blurred edges
    cv2.circle(foreground, (20, 60), 12, 1, -1)  # the median's ghost of the whip at the pivot
    diameter, exempt_px = _wide_diameter_px(5.0, PARAMS.wide_factor), uncut_radius_px(5.0, PARAMS)
    assert not _could_be_wide(foreground, (20, 60), diameter, exempt_px)
    cv2.rectangle(foreground, (120, 30), (150, 100), 1, -1)
    assert _could_be_wide(foreground, (20, 60), diameter, exempt_px)


def _noisy_frames(rng, background, sigma_map, count):
    return [
        np.clip(background + rng.normal(0.0, 1.0, background.shape) * sigma_map[..., None], 0, 255).astype(
            np.uint8
        )
        for _ in range(count)
    ]


def test_noise_map_follows_each_pixels_own_noise(rng):
    """A wall three times noisier on its right quarter (a textured, compressed wall) has a map three times
    higher there; its median is the quiet part's level."""
    background = np.full((60, 160, 3), 150.0)
    sigma = np.where(np.arange(160)[None, :] < 120, 2.0, 6.0) * np.ones((60, 1))
    frames = _noisy_frames(rng, background, sigma, 31)
    noise = noise_map(frames, background_model(frames), PARAMS)
    quiet, loud = noise.level[10:50, 10:100].mean(), noise.level[10:50, 130:150].mean()
    assert loud / quiet == pytest.approx(3.0, rel=0.2)
    assert noise.median == pytest.approx(quiet, rel=0.25)


def test_thresholds_follow_the_local_noise_and_the_rod_stays_thin(rng):
    """A rod across a quiet wall and a noisy quarter: with the noise map nothing of the noisy part joins
    it; with one threshold for the frame (from its median, the quiet part's), noise blobs do."""
    nodes = np.array([PIVOT, TIP])
    image, background = rod_image(nodes, width_px=5.0, rod=40.0)
    sigma = np.where(np.arange(200)[None, :] < 150, 1.0, 12.0) * np.ones((120, 1))
    samples = _noisy_frames(rng, background.astype(float), sigma, 31)
    noise = noise_map(samples, background_model(samples), PARAMS)
    frame = _noisy_frames(rng, image.astype(float), sigma, 1)[0]
    mapped = segment_frame(frame, background, PIVOT, 5.0, PARAMS, noise=noise)
    plain = segment_frame(frame, background, PIVOT, 5.0, PARAMS)
    assert mapped is not None and plain is not None

    def columns(seg):
        mask = np.zeros((120, 200), bool)
        x0, y0 = seg.offset_px
        mask[y0 : y0 + seg.mask.shape[0], x0 : x0 + seg.mask.shape[1]] = seg.mask
        return mask

    mapped_mask, plain_mask = columns(mapped), columns(plain)
    assert mapped_mask[:, 30:175].any(axis=0).all()  # the whole rod
    assert mapped_mask[:, 155:175].sum(axis=0).max() <= 7  # and nothing beside it
    assert plain_mask[:, 155:175].sum(axis=0).max() > 30  # the frame's one threshold lets the noise in


def test_a_rod_whose_contrast_drops_along_it_stays_whole():
    """The wall behind the rod darkens to near the rod's own grey half-way: the rod is faint there but one
    piece (its edge's halo goes; its core, however faint beside the bright part, does not)."""
    image, background = rod_image(np.array([PIVOT, TIP]), width_px=5.0, background=200.0, rod=60.0)
    dark = (slice(None), slice(100, None))
    image[dark] = np.clip(image[dark].astype(int) - 110, 0, 255).astype(np.uint8)
    background[dark] = background[dark] - 110  # the rod's contrast there: 30 instead of 140
    seg = segment_frame(image, background, PIVOT, 5.0, PARAMS)
    assert seg is not None
    x0 = seg.offset_px[0]
    assert x0 + np.flatnonzero(seg.mask.any(axis=0)).max() >= 175


def test_a_smear_of_the_whip_is_no_occluder_but_a_pole_is():
    """A tip smeared by motion across four whip widths (a quarter of the whip's colour over the wall) is
    kept; a solid grey block of its size is cut away as wide."""
    whip = np.array([40.0, 70.0, 205.0])
    wall = np.array([175.0, 170.0, 163.0])
    background = np.tile(wall, (120, 200, 1)).astype(np.uint8)
    image = background.astype(float).copy()
    image[58:63, 20:150] = whip  # the sharp part of the whip
    image[52:70, 150:185] = wall + 0.25 * (whip - wall)  # its smear, 18 px wide
    smeared = segment_frame(image.astype(np.uint8), background, PIVOT, 5.0, PARAMS, whip_bgr=whip)
    assert smeared is not None and not smeared.touches_wide
    assert smeared.offset_px[0] + smeared.mask.shape[1] > 180
    image[52:70, 150:185] = (120.0, 135.0, 150.0)  # a grey support instead
    blocked = segment_frame(image.astype(np.uint8), background, PIVOT, 5.0, PARAMS, whip_bgr=whip)
    assert blocked is not None and blocked.touches_wide


# The faint end below is kept to within this many pixels of where it ends (the drawn bridge's round cap,
# half a whip width, and a pixel of rounding), and not beyond it.
TAIL_END_TOL_PX = 4


def test_a_faint_end_of_the_whip_below_the_thresholds_is_kept_by_its_colour():
    """The whip's last 25 px (five widths) lie over a wall of nearly its colour, smeared to half its
    colour there: their contrast (9) is under the low threshold (10), but each pixel is the wall's colour
    moved half-way to the whip's, which no wall does by itself. The mask reaches that end (before, it
    stopped where the contrast did, at x = 150), and no farther."""
    whip = np.array([60.0, 70.0, 180.0])
    wall = np.tile(np.array([175.0, 170.0, 163.0]), (120, 200, 1))
    wall[:, 140:] = whip + 18.0  # a wall of nearly the whip's colour (not blind: 18 > the low threshold)
    image = wall.copy()
    image[58:63, 20:150] = whip
    image[58:63, 150:175] = 0.5 * (wall[58:63, 150:175] + whip)
    background = wall.round().astype(np.uint8)
    seg = segment_frame(image.round().astype(np.uint8), background, PIVOT, 5.0, PARAMS, whip_bgr=whip)
    assert seg is not None
    end_px = seg.offset_px[0] + np.flatnonzero(seg.mask.any(axis=0)).max()
    assert 175 - TAIL_END_TOL_PX <= end_px <= 175 + TAIL_END_TOL_PX


# On a wall with an edge under the rod, the coverage's centroid stays on the rod: within 0.05 px (the
# interpolation of the profiles), where the colour difference's moves by over a tenth of a pixel.
COVERAGE_CENTRE_TOL_PX = 0.05


def test_coverage_centres_on_the_rod_over_a_wall_edge():
    whip = np.array([40.0, 40.0, 40.0])
    height, width = 120, 200
    rows = np.arange(height)[:, None, None]
    wall = np.where(rows < 60.3, 230.0, 120.0) * np.ones((height, width, 3))  # an edge under the rod
    distance = np.abs(np.arange(height) - 60.0)[:, None]
    coverage = np.clip(2.5 - distance + 0.5, 0.0, 1.0)[..., None] * (np.arange(width) > 15)[None, :, None]
    image = wall * (1 - coverage) + whip * coverage
    seg = segment_frame(
        image.round().astype(np.uint8), wall.round().astype(np.uint8), PIVOT, 5.0, PARAMS, whip_bgr=whip
    )
    plain = segment_frame(image.round().astype(np.uint8), wall.round().astype(np.uint8), PIVOT, 5.0, PARAMS)
    assert seg is not None and plain is not None

    def centroid(found):
        y0 = found.offset_px[1]
        column = found.contrast[:, 100 - found.offset_px[0]].astype(float)
        return float((column * (np.arange(column.size) + y0)).sum() / column.sum())

    assert abs(centroid(seg) - 60.0) < COVERAGE_CENTRE_TOL_PX
    assert abs(centroid(plain) - 60.0) > 2 * COVERAGE_CENTRE_TOL_PX


def test_a_rod_crossing_a_cable_of_its_own_colour_stays_whole():
    """The wall has a 3 px cable of the rod's grey across it: where the rod crosses it the rod has no
    contrast, but the gap is narrower than the rod and is bridged."""
    image, background = rod_image(np.array([PIVOT, TIP]), width_px=5.0, rod=60.0)
    for picture in (image, background):
        cv2.line(picture, (110, 0), (100, 119), (60, 60, 60), 3)
    seg = segment_frame(image, background, PIVOT, 5.0, PARAMS)
    assert seg is not None
    assert seg.offset_px[0] + np.flatnonzero(seg.mask.any(axis=0)).max() >= 175


# A whip crossing a band of the wall of nearly its own colour (b2 of bench_track_scenes --seed 7: a face
# in the astronaut photograph) is found whole beyond the band: its mask reaches within this share of the
# pivot-to-tip distance (the last few per cent are the tip's cap and the smear of its end).
BAND_REACH_SHARE = 0.95
BAND_M = (-0.30, -0.26)  # 4 cm of wall, four whip widths: more than closing the strong pixels bridges


@pytest.fixture(scope="module")
def band_clip(rod_reference):
    """Half a second at 48 fps over a photograph with a band of the whip's colour 0.26-0.30 m below the
    pivot, the whip's context as tracking prepares it, and the truth."""
    from pipeline.camera import board_anchor
    from pipeline.config import TrackParams, WhipSpec
    from pipeline.synthetic import SceneParams, render_whip_video, scene_camera, truth_tracks
    from pipeline.track import prepare

    spec, camera = WhipSpec(), scene_camera()
    params = SceneParams(
        fps=48.0,
        still_frames=3,
        wall="brick",
        whip_bgr=(60, 70, 190),
        wall_range=(100.0, 230.0),
        wall_scale=1.5,
        band_m=BAND_M,
        seed=3,
    )
    frames = list(render_whip_video(camera, spec, rod_reference, params, 0.5))
    context = prepare(camera, spec, frames, TrackParams(), anchor=board_anchor(camera))
    return frames, context, truth_tracks(camera, spec, rod_reference, params, 0.5)


def test_a_whip_crossing_a_band_of_its_own_colour_is_found_beyond_it(band_clip):
    """Where the whip crosses the band its contrast is gone over several of its widths; the segmentation
    follows its colour across and reaches the tip (before, it stopped at the band: 0.27-0.41 of the way)."""
    frames, context, truth = band_clip
    band_height_m = BAND_M[1] - BAND_M[0]
    # Frames where the whip crosses the band and its tip hangs clear below it (not along it).
    crossing = np.flatnonzero(truth.stations_m[:, -1, 1] < BAND_M[0] - band_height_m)
    assert crossing.size >= 5
    for index in crossing:
        seg = segment_frame(
            frames[index],
            context.background,
            context.pivot_px,
            context.whip_width_px,
            PARAMS,
            noise=context.noise,
            seed_radius_px=context.seed_radius_px,
            whip_bgr=context.whip_bgr,
        )
        assert seg is not None
        rows, columns = np.nonzero(seg.mask)
        reach_px = np.hypot(*(np.column_stack([columns, rows]) + seg.offset_px - context.pivot_px).T).max()
        tip_px = np.hypot(*(truth.stations_px[index, -1] - context.pivot_px))
        assert reach_px >= BAND_REACH_SHARE * tip_px, (index, reach_px / tip_px)


def _faint_end_frame(rng: np.random.Generator, noise_sigma: float, share: float):
    """A whip whose last 25 px (five widths) lie over a wall near its colour, smeared to ``share`` of its
    colour there, on a wall with Gaussian noise ``noise_sigma`` grey levels; the frame and background."""
    whip = np.array([60.0, 70.0, 180.0])
    wall = np.tile(np.array([175.0, 170.0, 163.0]), (120, 200, 1))
    wall[:, 140:] = whip + 18.0  # not blind (18 > the low threshold), but the smear's contrast is under it
    image = wall.copy()
    image[58:63, 20:150] = whip
    image[58:63, 150:175] = wall[58:63, 150:175] + share * (whip - wall[58:63, 150:175])
    image += rng.normal(0.0, noise_sigma, image.shape)
    background = wall.round().astype(np.uint8)
    return np.clip(image, 0, 255).round().astype(np.uint8), background, whip


def _mask_end_px(seg) -> int:
    return int(seg.offset_px[0] + np.flatnonzero(seg.mask.any(axis=0)).max())


def test_a_faint_end_below_a_third_of_the_whips_colour_is_kept_where_the_wall_is_quiet(rng):
    """The same faint end at a quarter of the whip's colour (under GAP_SHARE, a third), asked for as the
    tracker asks for it where the visible end stopped short: over a quiet wall the noise there amounts
    to a share of 0.06, so a quarter is plainly the whip and the mask reaches the end (before, and
    unasked, it stops at x = 150), no farther; over a wall whose noise amounts to a quarter there, it is
    not told from the wall, and the mask stops where the contrast does."""
    image, background, whip = _faint_end_frame(rng, 0.5, 0.25)
    seg = segment_frame(image, background, PIVOT, 5.0, PARAMS, whip_bgr=whip, faint_end=True)
    assert seg is not None
    assert 175 - TAIL_END_TOL_PX <= _mask_end_px(seg) <= 175 + TAIL_END_TOL_PX
    unasked = segment_frame(image, background, PIVOT, 5.0, PARAMS, whip_bgr=whip)
    assert unasked is not None and _mask_end_px(unasked) < 175 - TAIL_END_TOL_PX
    # Noise of sigma 6: its level (the frame's median contrast, about 7 grey levels) amounts to a share of
    # about 0.24 over |C - B| = 18 sqrt 3, and three times that is far above a quarter.
    image, background, whip = _faint_end_frame(rng, 6.0, 0.25)
    seg = segment_frame(image, background, PIVOT, 5.0, PARAMS, whip_bgr=whip, faint_end=True)
    assert seg is not None
    assert _mask_end_px(seg) < 175 - TAIL_END_TOL_PX


@pytest.mark.parametrize("size", [(160, 120), (162, 118)])  # (W, H): a whole number of grid cells, and not
def test_a_frames_levels_are_those_a_whole_frame_search_measures(rng, size):
    """The gain and median contrast from the frame's sparse grid (a PlanarFrame converted there only) are
    the numbers that the whole frame's conversion gives, exactly: a window thresholded with them is
    thresholded as the whole frame is."""
    width, height = size
    planes = PlanarFrame(
        luma=rng.integers(16, 236, (height, width), dtype=np.uint8),
        chroma_blue=rng.integers(16, 240, (height // 2, width // 2), dtype=np.uint8),
        chroma_red=rng.integers(16, 240, (height // 2, width // 2), dtype=np.uint8),
    )
    background = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    whole = planes.bgr()
    for frame in (planes, whole):
        levels = frame_levels(frame, background)
        assert levels.gain == _gain(whole, background)
        assert levels.observed == quantile(contrast_image(whole, background)[::4, ::4], 0.5)


def test_a_window_is_segmented_as_the_whole_frame(rng):
    """A window the rod fills a third of has a higher median contrast than the frame: thresholded with its
    own, its threshold is higher; with the frame's, the window's result is the whole frame's, pixel for
    pixel."""
    nodes = np.array([PIVOT, TIP])
    image, background = rod_image(nodes, width_px=5.0, rod=40.0)
    sigma = np.ones((120, 200)) * 3.0
    samples = _noisy_frames(rng, background.astype(float), sigma, 31)
    noise = noise_map(samples, background_model(samples), PARAMS)
    frame = _noisy_frames(rng, image.astype(float), sigma, 1)[0]
    roi = (5, 52, 195, 68)

    def searched(**options):
        seg = segment_frame(frame, background, PIVOT, 5.0, PARAMS, noise=noise, **options)
        assert seg is not None
        mask = np.zeros((120, 200), bool)
        x0, y0 = seg.offset_px
        mask[y0 : y0 + seg.mask.shape[0], x0 : x0 + seg.mask.shape[1]] = seg.mask
        return seg.threshold, mask

    whole_threshold, whole_mask = searched()
    window_threshold, window_mask = searched(roi=roi, frame_thresholds=True)
    own_threshold, _ = searched(roi=roi)
    assert own_threshold > whole_threshold
    assert window_threshold == whole_threshold
    np.testing.assert_array_equal(window_mask, whole_mask)
