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
    find_release,
    frame_quality,
    place_stations,
)

# With 0.5 mm white noise per station: 0.6 frame, or 2.5 ms at high frame rates (the target is a frame).
RELEASE_TOL_FRAMES = 0.6
RELEASE_TOL_FLOOR_S = 0.0025  # at high frame rates the fall, not the frame, sets the precision
S_M = default_station_s_m(1.0)


def test_stations_on_a_straight_whip_are_equally_spaced():
    points = np.c_[np.linspace(0, 1.0, 301), np.zeros(301)]
    stations = place_stations(points, S_M, 1.0, whole=True)
    np.testing.assert_allclose(stations[:, 0], S_M, atol=1e-12)


def test_whole_whip_scales_to_the_measured_length():
    points = np.c_[np.linspace(0, 1.01, 301), np.zeros(301)]
    stations = place_stations(points, S_M, 1.0, whole=True)
    np.testing.assert_allclose(stations[:, 0], S_M * 1.01, atol=1e-12)


def test_partly_seen_whip_leaves_unseen_stations_nan():
    points = np.c_[np.zeros(100), -np.linspace(0, 0.62, 100)]
    stations = place_stations(points, S_M, 1.0, whole=False)
    assert np.isfinite(stations[:7]).all() and np.isnan(stations[7:]).all()
    np.testing.assert_allclose(stations[6], [0.0, -0.6], atol=1e-12)


def test_stations_follow_an_arc_by_arc_length():
    angle = np.linspace(0, np.pi / 2, 2001)
    radius = 2 / np.pi  # a quarter circle of length 1
    points = radius * np.c_[np.sin(angle), np.cos(angle) - 1]
    stations = place_stations(points, S_M, 1.0, whole=True)
    expected = radius * np.c_[np.sin(S_M / radius), np.cos(S_M / radius) - 1]
    np.testing.assert_allclose(stations, expected, atol=1e-6)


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
