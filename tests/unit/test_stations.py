"""Stations along a centreline, quality flags, and the release instant."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.config import StationParams
from pipeline.records import default_station_s_m
from pipeline.stations import (
    QUALITY_BAD_LENGTH,
    QUALITY_NOT_FOUND,
    QUALITY_OCCLUDED,
    QUALITY_OK,
    QUALITY_TRUNCATED,
    PivotFit,
    along_polyline,
    find_release,
    fit_pivot,
    frame_quality,
    place_stations,
)

# With 0.5 mm white noise per station: 0.6 frame, or 2.5 ms at high frame rates (the target is a frame).
RELEASE_TOL_FRAMES = 0.6
RELEASE_TOL_FLOOR_S = 0.0025  # at high frame rates the fall, not the frame, sets the precision
S_M = default_station_s_m(1.0)


def test_stations_on_a_straight_whip_are_equally_spaced():
    points = np.c_[np.linspace(0, 1.0, 301), np.zeros(301)]
    stations = place_stations(points, S_M, reach_m=1.0)
    np.testing.assert_allclose(stations[:, 0], S_M, atol=1e-12)


def test_stations_sit_at_their_arc_length_whatever_the_measured_length():
    """A whip measured 1 % long (a rounded tip's cap, or the tracker's error) moves no station: each is
    at its arc length from the pivot."""
    points = np.c_[np.linspace(0, 1.01, 301), np.zeros(301)]
    np.testing.assert_allclose(place_stations(points, S_M, reach_m=1.0)[:, 0], S_M, atol=1e-12)


def test_a_whole_whip_measured_short_reaches_s_equals_l_along_its_end_tangent():
    angle = np.radians(30.0)
    points = np.linspace(0, 0.98, 50)[:, None] * np.array([np.cos(angle), np.sin(angle)])
    stations = place_stations(points, S_M, reach_m=1.0)
    np.testing.assert_allclose(stations[-1], [np.cos(angle), np.sin(angle)], atol=1e-12)


def test_partly_seen_whip_leaves_unseen_stations_nan():
    points = np.c_[np.zeros(100), -np.linspace(0, 0.62, 100)]
    stations = place_stations(points, S_M, reach_m=0.62)
    assert np.isfinite(stations[:7]).all() and np.isnan(stations[7:]).all()
    np.testing.assert_allclose(stations[6], [0.0, -0.6], atol=1e-12)


def test_stations_follow_an_arc_by_arc_length():
    angle = np.linspace(0, np.pi / 2, 2001)
    radius = 2 / np.pi  # a quarter circle of length 1
    points = radius * np.c_[np.sin(angle), np.cos(angle) - 1]
    stations = place_stations(points, S_M, reach_m=1.0)
    expected = radius * np.c_[np.sin(S_M / radius), np.cos(S_M / radius) - 1]
    np.testing.assert_allclose(stations, expected, atol=1e-6)


def test_along_polyline_interpolates_and_continues_straight():
    points = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    got = along_polyline(points, np.array([0.5, 2.0, 4.0]))
    np.testing.assert_allclose(got, [[0.5, 0.0], [1.0, 1.0], [1.0, 3.0]], atol=1e-12)


@pytest.mark.parametrize(
    ("ratio", "border", "wide", "expected"),
    [
        (1.0, False, False, QUALITY_OK),
        (0.97, False, False, QUALITY_OK),
        (0.8, False, True, QUALITY_OCCLUDED),
        (0.8, True, False, QUALITY_TRUNCATED),
        (1.05, False, False, QUALITY_BAD_LENGTH),
        (float("nan"), False, False, QUALITY_NOT_FOUND),
    ],
)
def test_quality_flags(ratio, border, wide, expected):
    assert frame_quality(ratio, tip_at_border=border, touches_wide=wide, params=StationParams()) == expected


@settings(max_examples=20, deadline=None)
@given(
    still=st.integers(5, 20),
    phase=st.floats(0.2, 0.8),
    fps=st.sampled_from([120.0, 240.0, 500.0]),
    seed=st.integers(0, 99),
)
def test_release_is_found_below_a_frame(still, phase, fps, seed):
    """A few still frames (as the README asks for), then a free-fall start, with 0.5 mm noise."""
    rng = np.random.default_rng(seed)
    release_frame = still + phase
    t = np.arange(int(release_frame) + 0.3 * fps) / fps
    t0 = release_frame / fps
    fall = 0.5 * 9.81 * np.maximum(t - t0, 0.0) ** 2
    heights = -fall[:, None] * np.array([0.6, 0.8, 1.0]) + rng.normal(0, 0.0005, (t.size, 3))
    release = find_release(t, heights)
    assert release is not None
    assert abs(release.time_s - t0) < max(RELEASE_TOL_FRAMES / fps, RELEASE_TOL_FLOOR_S)
    assert t[release.frame] >= release.time_s - 1e-9 > t[release.frame - 1]


def test_a_whip_that_never_falls_has_no_release(rng):
    t = np.arange(100) / 240.0
    assert find_release(t, rng.normal(0, 0.0003, (100, 3))) is None


def test_a_station_that_rises_at_release_is_left_out_of_it():
    """The tip rested on a support taken away at release: it jumps up while the rest of the whip falls."""
    fps, t0 = 240.0, 12.4 / 240.0
    t = np.arange(80) / fps
    fall = 0.5 * 9.81 * np.maximum(t - t0, 0.0) ** 2
    heights = -fall[:, None] * np.array([0.6, 0.8, 1.0])
    heights[t < t0, 2] -= 0.05  # bent down the support before release
    release = find_release(t, heights)
    assert release is not None and abs(release.time_s - t0) < RELEASE_TOL_FRAMES / fps


# A pinned rod's centreline near its pivot, in its own frame: y = c x^3 + d x^4 (no curvature at the pin).
PIVOT_PX = np.array([412.3, 207.9])
# The least-squares intersection of 40 bases with 0.1 px scatter: a few hundredths of a pixel (the
# stated uncertainty), three times that at most.
PIVOT_TOL_SIGMAS = 4.0


def _pinned_bases(rng, count, *, swing_rad, noise_px, hidden_px=12.0, length_px=90.0):
    """Bases of a whip pinned at PIVOT_PX, turning through ``swing_rad`` (the first and last frames at
    its ends, the others between), bent as y = c x^3 + d x^4, seen from ``hidden_px`` out (a hub hides
    the rest)."""
    bases = []
    inner = rng.uniform(-0.5, 0.5, max(count - 2, 0))
    for angle in np.concatenate(([-0.5, 0.5], inner))[:count] * swing_rad - 0.3:
        along = np.array([np.cos(angle), np.sin(angle)])
        across = np.array([-along[1], along[0]])
        x = np.arange(hidden_px, hidden_px + length_px, 2.0)
        y = (
            rng.uniform(-4e-6, 4e-6) * x**3
            + rng.uniform(-2e-8, 2e-8) * x**4
            + rng.normal(0.0, noise_px, x.size)
        )
        bases.append(PIVOT_PX + x[:, None] * along + y[:, None] * across)
    return bases


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    swing=st.floats(1.0, 3.0),
    start=st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
)
def test_pivot_is_where_the_bent_bases_meet(seed, swing, start):
    rng = np.random.default_rng(seed)
    bases = _pinned_bases(rng, 40, swing_rad=swing, noise_px=0.1)
    fit = fit_pivot(bases, PIVOT_PX + np.array(start), scale_floor_px=0.05)
    assert isinstance(fit, PivotFit)
    assert np.hypot(*(fit.pivot_px - PIVOT_PX)) < PIVOT_TOL_SIGMAS * fit.sigma_px + 1e-3
    assert 0.01 < fit.sigma_px < 0.1
    assert fit.swing_rad == pytest.approx(swing, abs=0.25)


def test_frames_whose_base_was_misfound_do_not_move_the_pivot(rng):
    bases = _pinned_bases(rng, 40, swing_rad=1.5, noise_px=0.1)
    for index in range(6):  # 15 % of the frames: their whip found a hand's width off
        bases[index] = bases[index] + rng.normal(0, 6.0, 2)
    fit = fit_pivot(bases, PIVOT_PX + 3.0, scale_floor_px=0.05)
    assert fit is not None and np.hypot(*(fit.pivot_px - PIVOT_PX)) < 0.1
    assert fit.frames <= 36


def test_too_few_bases_fix_no_pivot(rng):
    assert (
        fit_pivot(_pinned_bases(rng, 2, swing_rad=1.5, noise_px=0.1), PIVOT_PX, scale_floor_px=0.05) is None
    )
