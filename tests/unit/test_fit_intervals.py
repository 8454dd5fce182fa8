"""The score test of a held parameter against closed forms of linear least squares."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.fit_intervals import CHI2_1_95, score_test

# A linear model's score statistic is (restricted - full sum of squares) / s^2 exactly: only rounding.
LINEAR_IDENTITY_REL = 1e-9
DRAWS = 2000
# Under the null the statistic is chi-squared(1): mean 1 (standard error sqrt(2 / DRAWS) = 0.032) and
# rejected 5 % of the time (standard error 0.005); the tolerances are about 4.5 standard errors.
MEAN_TOLERANCE = 0.15
RATE_TOLERANCE = 0.022


def _restricted_fit(design, held, observed, held_value):
    """Least squares with the held column's coefficient fixed: (residual at the optimum, coefficients)."""
    target = observed - held_value * held
    coefficients, *_ = np.linalg.lstsq(design, target, rcond=None)
    return design @ coefficients - target, coefficients


def test_statistic_and_step_equal_the_full_fits_closed_forms(rng):
    rows = 200
    design = rng.normal(size=(rows, 3))
    held = rng.normal(size=rows) + design @ rng.normal(size=3)  # correlated with the fitted columns
    observed = design @ rng.normal(size=3) + 0.4 * held + rng.normal(0.0, 0.5, rows)
    residual, _ = _restricted_fit(design, held, observed, held_value=0.0)
    test = score_test(design, residual, rows, held)
    full, *_ = np.linalg.lstsq(np.column_stack([design, held]), observed, rcond=None)
    full_squares = float(np.sum((np.column_stack([design, held]) @ full - observed) ** 2))
    variance = float(residual @ residual) / (rows - 3)
    assert test.statistic == pytest.approx(
        (residual @ residual - full_squares) / variance, rel=LINEAR_IDENTITY_REL
    )
    assert test.step == pytest.approx(full[-1], rel=LINEAR_IDENTITY_REL)  # one step reaches the full fit
    assert test.rejected  # 0.4 of a unit-variance column over noise 0.5 on 200 rows: far beyond noise


def test_under_the_null_the_statistic_is_chi_squared_with_one_degree_of_freedom(rng):
    rows = 60
    statistics = np.empty(DRAWS)
    for draw in range(DRAWS):
        design = rng.normal(size=(rows, 2))
        held = rng.normal(size=rows)
        observed = design @ rng.normal(size=2) + rng.normal(0.0, rng.uniform(0.01, 10.0), rows)
        residual, _ = _restricted_fit(design, held, observed, held_value=0.0)
        statistics[draw] = score_test(design, residual, rows, held).statistic
    assert statistics.mean() == pytest.approx(1.0, abs=MEAN_TOLERANCE)
    assert np.mean(statistics > CHI2_1_95) == pytest.approx(0.05, abs=RATE_TOLERANCE)


def test_a_held_column_the_fitted_ones_already_span_tells_nothing(rng):
    design = rng.normal(size=(50, 2))
    observed = rng.normal(size=50)
    residual, _ = _restricted_fit(design, design[:, 0], observed, held_value=0.0)
    test = score_test(design, residual, 50, 2.0 * design[:, 0] - design[:, 1])
    assert test.statistic == 0.0 and test.step == 0.0 and not test.rejected
