"""Error metrics on small arrays computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.metrics import (
    PAPER_TIMES_S,
    average_error_percent,
    errors_at_times,
    maximum_error_percent,
    relative_error_by_arc_percent,
    relative_error_percent,
    stations_counted,
    summarise,
    tab2_sum_of_squares,
)


def test_relative_error_in_percent_of_length():
    model = np.zeros((1, 3, 2))
    observed = np.array([[[0.0, 0.0], [0.03, 0.04], [np.nan, np.nan]]])
    errors = relative_error_percent(model, observed, 2.0)
    np.testing.assert_allclose(errors[0, :2], [0.0, 2.5])  # 0.05 m of 2 m
    assert np.isnan(errors[0, 2])


def test_by_arc_length_is_undefined_at_the_base():
    model = np.zeros((1, 3, 2))
    observed = np.array([[[0.01, 0.0], [0.01, 0.0], [0.01, 0.0]]])
    errors = relative_error_by_arc_percent(model, observed, np.array([0.0, 0.5, 1.0]))
    assert np.isnan(errors[0, 0])
    np.testing.assert_allclose(errors[0, 1:], [2.0, 1.0])


def test_average_and_maximum_skip_missing_stations_and_frames():
    errors = np.array([[1.0, 3.0, np.nan], [np.nan, np.nan, np.nan], [2.0, 2.0, 8.0]])
    np.testing.assert_allclose(average_error_percent(errors), [2.0, np.nan, 4.0])
    np.testing.assert_allclose(maximum_error_percent(errors), [3.0, np.nan, 8.0])
    np.testing.assert_array_equal(stations_counted(errors), [2, 0, 3])


def test_tab2_sum_of_squares_over_the_five_times():
    t_s = np.arange(0, 101) / 100.0
    errors = np.full((t_s.size, 2), np.nan)
    for j, time in enumerate(PAPER_TIMES_S):
        errors[round(time * 100)] = [j + 1.0, j + 3.0]  # average j + 2
    expected = sum((j + 2.0) ** 2 for j in range(5))  # 4 + 9 + 16 + 25 + 36
    assert tab2_sum_of_squares(errors, t_s) == pytest.approx(expected)
    np.testing.assert_allclose(errors_at_times(errors, t_s)[:, 0], [1, 2, 3, 4, 5])


def test_missing_paper_time_makes_the_sum_undefined():
    t_s = np.arange(0, 60) / 100.0  # ends before 0.7 s
    assert np.isnan(tab2_sum_of_squares(np.ones((t_s.size, 3)), t_s))


def test_summary_counts_what_it_used():
    t_s = np.array([0.1, 0.2])
    errors = np.array([[1.0, np.nan], [3.0, 4.0]])
    summary = summarise(errors, t_s, 1.0)
    assert summary.stations_used == 3 and summary.frames_used == 2
    assert summary.mean_average_percent == pytest.approx((1.0 + 3.5) / 2)
    assert summary.max_maximum_percent == 4.0
    assert summary.rms_m == pytest.approx(np.sqrt((0.01**2 + 0.03**2 + 0.04**2) / 3))
