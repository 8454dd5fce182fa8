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
