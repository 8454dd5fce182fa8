"""The pivot from the motion: the end lines' meeting point, the motion pivot's acceptance rules."""

from __future__ import annotations

import numpy as np

from pipeline.pivot import (
    MAX_HIDDEN_WIDTHS,
    MIN_SWING_RAD,
    PAIR_MIN_ANGLE_DEG,
    _intersections,
    _line_fits,
    _motion_pivot,
    _nearest_to_lines,
)

# Lines through one point, without noise: the normal equations recover it to rounding.
EXACT_TOL_PX = 1e-8


def _end_lines_towards(rng, pivot_px, *, count, hidden_px, swing_rad):
    """End points ``hidden_px`` from the pivot on a whip turning through ``swing_rad``, with the
    unit directions out of the whip there (pointing at the pivot)."""
    angles = rng.uniform(-0.5, 0.5, count) * swing_rad
    outward = np.column_stack([np.cos(angles), np.sin(angles)])
    return pivot_px + hidden_px * outward, -outward


def test_the_point_nearest_to_lines_through_one_point_is_that_point(rng):
    for _ in range(5):
        point = rng.uniform(0, 1000, 2)
        angles = rng.uniform(0, np.pi, int(rng.integers(2, 30)))
        directions = np.column_stack([np.cos(angles), np.sin(angles)])
        along = rng.uniform(-500, 500, angles.size)[:, None]
        found = _nearest_to_lines(point + along * directions, directions)
        assert np.hypot(*(found - point)) < EXACT_TOL_PX * max(1.0, np.abs(point).max())


def test_end_lines_of_a_whip_hidden_by_a_hub_meet_at_its_axis(rng):
    width_px = rng.uniform(3.0, 12.0)
    pivot_px = rng.uniform(200, 800, 2)
    hidden_px = rng.uniform(0.5, 0.9) * MAX_HIDDEN_WIDTHS * width_px
    ends, directions = _end_lines_towards(rng, pivot_px, count=12, hidden_px=hidden_px, swing_rad=2.0)
    candidates = _intersections(ends, directions, np.arange(12), width_px)
    assert len(candidates) > 0
    np.testing.assert_allclose(candidates, np.broadcast_to(pivot_px, candidates.shape), atol=1e-6)
    fits = _line_fits(candidates, ends, directions, width_px, 0.5 * width_px)
    assert all(len(fit) == 12 for fit in fits)


def test_end_lines_too_close_in_direction_or_of_one_frame_seed_nothing(rng):
    width_px = rng.uniform(3.0, 12.0)
    pivot_px = rng.uniform(200, 800, 2)
    swing_rad = 0.9 * np.radians(PAIR_MIN_ANGLE_DEG)
    ends, directions = _end_lines_towards(rng, pivot_px, count=8, hidden_px=4 * width_px, swing_rad=swing_rad)
    assert len(_intersections(ends, directions, np.arange(8), width_px)) == 0
    wide, wide_directions = _end_lines_towards(rng, pivot_px, count=8, hidden_px=4 * width_px, swing_rad=2.0)
    assert len(_intersections(wide, wide_directions, np.zeros(8, int), width_px)) == 0


def _bases(rng, pivot_px, *, count, swing_rad, hidden_px, width_px):
    angles = np.concatenate(([-0.5, 0.5], rng.uniform(-0.5, 0.5, count - 2))) * swing_rad
    x = np.arange(hidden_px, hidden_px + 30 * width_px, 2.0)
    return [
        pivot_px + x[:, None] * np.array([np.cos(a), np.sin(a)]) + rng.normal(0, 0.05, (x.size, 2))
        for a in angles
    ]


def test_a_wide_swing_fixes_the_pivot_and_a_narrow_one_says_why_not(rng):
    width_px = rng.uniform(4.0, 10.0)
    pivot_px = rng.uniform(200, 800, 2)
    start_px = pivot_px + rng.normal(0, width_px, 2)
    bases = _bases(rng, pivot_px, count=20, swing_rad=1.6, hidden_px=3 * width_px, width_px=width_px)
    fit, note = _motion_pivot(bases, start_px, width_px)
    assert note is None and fit is not None
    assert np.hypot(*(fit.pivot_px - pivot_px)) < 0.1 * width_px
    narrow = _bases(
        rng, pivot_px, count=20, swing_rad=0.8 * MIN_SWING_RAD, hidden_px=3 * width_px, width_px=width_px
    )
    fit, note = _motion_pivot(narrow, start_px, width_px)
    assert fit is None and note is not None and "too little" in note
    fit, note = _motion_pivot(bases[:2], start_px, width_px)
    assert fit is None and note is not None and "too few" in note
