"""The refinement's residual terms: the second-order differences Jacobian a joint fit decides by near its
optimum, against the integrator's forward sensitivities."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import FitParams, SimulationParams
from pipeline.fit_intervals import standard_errors
from pipeline.fit_problem import DAMPING_INDEX, K_INDEX, bounds_of, build_problem, window
from pipeline.fit_refine import _GaussNewtonTerms
from pipeline.prbm import build_model
from pipeline.records import StationTracks, default_station_s_m
from pipeline.simulate import default_method, simulate

FPS = 120.0
NOISE_M = 0.001  # 1 mm on every station, a camera's typical error
# Second-order differences over 3 standard errors erred by 2e-4 to 3e-4 of each column at 19R on the sample
# (fit_refine.ACCURATE_STEP_OF_STANDARD_ERROR); a tenfold margin for other orders and truths.
COLUMN_TOLERANCE = 3e-3
# The standard errors from either Jacobian: a column error of COLUMN_TOLERANCE moves them by about as much.
STANDARD_ERROR_REL = 1e-2


# 4R runs the interpreted dense ODE; 29R the compiled one with its approximate Newton matrix
# (pipeline.simulate.ODE_COMPILE_MIN_LINKS to DAE_MIN_LINKS), whose stations the fit now differences there.
@pytest.mark.parametrize("order", [4, 29])
@pytest.mark.parametrize("damping", ["eq12", "kelvin-voigt"])
def test_accurate_jacobian_matches_the_sensitivities(spec, rng, damping, order):
    k_theta, scale = 10 ** rng.uniform(-0.5, 0.0), rng.uniform(0.5, 2.0)
    t_s = np.arange(1, int(FPS) + 1) / FPS
    truth = simulate(build_model(spec, order, damping=damping), k_theta, t_s, damping_scale=scale).stations_m
    tracks = StationTracks(
        t_s, default_station_s_m(spec.length_m), truth + rng.normal(0, NOISE_M, truth.shape)
    )
    params = FitParams(fit_damping=True, start="ideal")
    problem = build_problem(spec, order, window(tracks, params.window_s), SimulationParams(damping=damping))
    # The Jacobian's choice follows the integrator the simulator itself picks for this model.
    assert problem.method == default_method(build_model(spec, order, damping=damping))
    free = [K_INDEX, DAMPING_INDEX]
    terms = _GaussNewtonTerms(problem, free, bounds_of(params, problem), method="sensitivities")
    z = np.array([np.log10(k_theta), scale, 0.0, 0.0])
    r, exact, _ = terms.at(z)
    error = standard_errors(exact[:, free], r, 2 * problem.valid_count)
    r_accurate, accurate = terms.accurate(z, error)
    np.testing.assert_array_equal(r_accurate, r)
    for index in free:
        column = np.linalg.norm(accurate[:, index] - exact[:, index]) / np.linalg.norm(exact[:, index])
        assert column < COLUMN_TOLERANCE
    mine = standard_errors(accurate[:, free], r, 2 * problem.valid_count)
    np.testing.assert_allclose(mine, error, rtol=STANDARD_ERROR_REL)


# On an undamped 4R model (1 mm noise, 120 fps) forward differences over DIFFERENCE_STEP erred by 5e-3 to
# 9e-3 of K_theta's column at K_theta = 0.1, 0.3 and 1, the second-order Jacobian by 2e-4 to 2.4e-3: both
# carry the integrator's noise over their steps, only the forward one its truncation (h / 2 times the
# column's slope). The smallest gain measured was 2.0.
SECOND_ORDER_GAIN = 1.5


def test_second_order_jacobian_of_an_undamped_fit_beats_forward_differences_and_is_kept(spec, rng):
    """IPOPT's stop of an undamped fit decides a short step by the second-order Jacobian
    (fit_refine._Converged): closer to the forward sensitivities than the forward differences it
    replaces, and kept as z's Jacobian for the gradient, the Hessian and the intervals."""
    k_theta = 10 ** rng.uniform(-1.0, 0.0)
    t_s = np.arange(1, int(FPS) + 1) / FPS
    truth = simulate(build_model(spec, 4, damping="off"), k_theta, t_s).stations_m
    tracks = StationTracks(
        t_s, default_station_s_m(spec.length_m), truth + rng.normal(0, NOISE_M, truth.shape)
    )
    params = FitParams(start="ideal")
    problem = build_problem(spec, 4, window(tracks, params.window_s), SimulationParams(damping="off"))
    bounds = bounds_of(params, problem)
    terms = _GaussNewtonTerms(problem, [K_INDEX], bounds, method="differences")
    z = np.array([np.log10(k_theta), 1.0, 0.0, 0.0])
    _, forward, _ = terms.at(z)
    second = terms.second_order_jacobian(z, forward)
    np.testing.assert_array_equal(terms.at(z)[1], second)
    exact = _GaussNewtonTerms(problem, [K_INDEX], bounds, method="sensitivities").at(z)[1][:, K_INDEX]
    forward_error, second_error = (
        np.linalg.norm(column[:, K_INDEX] - exact) / np.linalg.norm(exact) for column in (forward, second)
    )
    assert second_error < COLUMN_TOLERANCE
    assert second_error * SECOND_ORDER_GAIN < forward_error
