"""The fit of one order: recovery of a known value, the plateau trap, the interval, missing stations."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import FitParams, SimulationParams
from pipeline.fit_one import fit_order
from pipeline.fit_problem import build_problem, evaluate_grid, window
from pipeline.fit_refine import _GaussNewtonTerms, refine
from pipeline.prbm import build_model
from pipeline.records import StationTracks, default_station_s_m
from pipeline.reference import stations_from_nodes
from pipeline.simulate import simulate

RECOVERY_REL = 0.05  # a known K_theta recovered within 5 %
NOISE_M = 0.001  # 1 mm Gaussian noise on every station, a camera's typical error
FPS = 120.0


def observed(spec, order, k_theta, rng, *, duration_s=1.0, damping="eq12"):
    t_s = np.arange(1, int(duration_s * FPS) + 1) / FPS
    truth = simulate(build_model(spec, order, damping=damping), k_theta, t_s).stations_m
    noisy = truth + rng.normal(0.0, NOISE_M, truth.shape)
    return StationTracks(t_s, default_station_s_m(spec.length_m), noisy)


@pytest.mark.parametrize(("order", "k_theta"), [(4, 0.8), (4, 2e-3), (9, 1.3), (9, 1e-3)])
def test_recovers_a_known_k_theta_with_its_interval(spec, rng, order, k_theta):
    observations = observed(spec, order, k_theta, rng)
    result = fit_order(spec, order, observations, SimulationParams(), FitParams())
    assert result.success
    assert result.k_theta == pytest.approx(k_theta, rel=RECOVERY_REL)
    low, high = result.interval_log10
    assert low < np.log10(k_theta) < high
    assert result.rms_m == pytest.approx(NOISE_M * np.sqrt(2), rel=0.2)  # residuals are the noise
    assert len(result.grid) == len(FitParams().grid_log10)


def test_grid_then_refine_escapes_the_local_minimum_that_traps_a_local_start(spec, rod_reference):
    """The Cosserat rod seen by an undamped 4R model has a second minimum near K_theta = 25 (an
    almost rigid whip); IPOPT started beyond it stays there, the grid + refine does not."""
    t_s = np.arange(1, 73) / FPS  # 0.6 s, what the cached rod covers
    rod = stations_from_nodes(rod_reference)
    index = np.searchsorted(rod_reference.t_s, t_s - 1e-9)
    observations = StationTracks(t_s, default_station_s_m(spec.length_m), rod[index])
    simulation = SimulationParams(damping="off")
    params = FitParams(window_s=0.6)
    problem = build_problem(spec, 4, window(observations, params.window_s), simulation)
    trapped = refine(problem, 1.8, params)
    found = fit_order(spec, 4, observations, simulation, params)
    assert trapped.stats["success"] and trapped.z[0] > 1.0  # IPOPT "converges" at the stiff local minimum ...
    assert float(problem.objective(trapped.z)) > 10 * found.objective  # ... far worse than the optimum
    assert abs(found.log10_k_theta) < 0.2  # grid + refine reaches the optimum near K_theta = 1
    assert found.objective <= min(point.objective for point in found.grid)


def test_fitting_damping_and_release_offset(spec, rng):
    t_s = np.arange(1, 121) / FPS
    model = build_model(spec, 4, damping="eq12")
    shift_s = 0.003
    truth = simulate(model, 0.5, t_s + shift_s, damping_scale=2.0).stations_m
    observations = StationTracks(t_s, default_station_s_m(1.0), truth + rng.normal(0, NOISE_M, truth.shape))
    params = FitParams(fit_damping=True, fit_release_offset=True)
    result = fit_order(spec, 4, observations, SimulationParams(), params)
    assert result.k_theta == pytest.approx(0.5, rel=0.1)
    assert result.damping_scale == pytest.approx(2.0, rel=0.2)
    assert result.release_offset_s == pytest.approx(shift_s, abs=0.001)


def test_missing_observations_are_skipped(spec, rng):
    observations = observed(spec, 4, 0.8, rng)
    stations = observations.stations_m.copy()
    stations[::3, 5:] = np.nan  # a third of the frames lose their outer half
    holed = StationTracks(observations.t_s, observations.station_s_m, stations)
    result = fit_order(spec, 4, holed, SimulationParams(), FitParams())
    assert result.stations_used == int(np.isfinite(stations[..., 0]).sum())
    assert result.k_theta == pytest.approx(0.8, rel=RECOVERY_REL)


def test_difference_jacobian_matches_the_sensitivities_and_the_fit_does_not_move(spec, rng):
    """The residual Jacobian by forward differences against the integrator's forward sensitivities,
    and the fitted K_theta with each, on an undamped chain at a random stiffness."""
    order, k_theta = 4, 10.0 ** rng.uniform(-2.0, 0.5)
    simulation, params = SimulationParams(damping="off"), FitParams(window_s=0.5)
    observations = window(observed(spec, order, k_theta, rng, duration_s=0.5, damping="off"), params.window_s)
    problem = build_problem(spec, order, observations, simulation)
    bounds = (np.array([params.lower_log10, 1, 0, 0]), np.array([params.upper_log10, 1, 0, 0]))
    z = np.array([np.log10(k_theta) + rng.uniform(-0.3, 0.3), 1.0, 0.0, 0.0])
    column = {
        method: _GaussNewtonTerms(problem, [0], bounds, method=method).at(z)[1][:, 0]
        for method in ("differences", "sensitivities")
    }
    # A forward difference at 1e-3 decade errs by about 1e-3 of the column (fit_refine.DIFFERENCE_STEP);
    # 1e-2 leaves room for the integrator's noise in both.
    difference = np.linalg.norm(column["differences"] - column["sensitivities"])
    assert difference < 1e-2 * np.linalg.norm(column["sensitivities"])
    fits = {
        method: refine(problem, float(z[0]), params, jacobian=method).z[0]
        for method in ("differences", "sensitivities")
    }
    # Both stop when the next step is below the fit's resolution: 1e-4 decade (fit_refine.RESOLUTION_STEP),
    # or 0.1 of a standard error; they agree to a few of those.
    assert fits["differences"] == pytest.approx(fits["sensitivities"], abs=5e-4)


def test_a_held_damping_the_data_reject_is_noted_and_one_they_accept_is_not(spec, rng):
    """Eq. 12's scale held at 1 on motion damped at 1 (no note) and at 0.3 (a note saying what to do)."""
    notes = {}
    for true_scale in (1.0, 0.3):
        t_s = np.arange(1, 121) / FPS
        truth = simulate(build_model(spec, 4, damping="eq12"), 0.8, t_s, damping_scale=true_scale).stations_m
        noisy = truth + rng.normal(0.0, NOISE_M, truth.shape)
        result = fit_order(
            spec, 4, StationTracks(t_s, default_station_s_m(1.0), noisy), SimulationParams(), FitParams()
        )
        notes[true_scale] = [note for note in result.notes if "score test" in note]
    assert notes[1.0] == []
    assert len(notes[0.3]) == 1 and "fit.fit_damping = true" in notes[0.3][0]


# The grid at fit_problem.GRID_TOLERANCE against the fit's own 1e-6: on the tracked sample its objectives
# moved by up to 3e-3 (undamped) and 1.3e-2 (Eq. 12) of themselves, while neighbouring decades differ by
# factors; twice the larger.
GRID_OBJECTIVE_REL = 3e-2


@pytest.mark.parametrize("damping", ["eq12", "off"])
def test_the_grid_at_its_looser_tolerance_picks_the_same_point(spec, rng, damping):
    """The decade grid integrates at GRID_TOLERANCE: the same best point and nearly the same objectives
    as integrating it at the fit's tolerance, on an exact model with camera noise."""
    order, k_theta = 4, 10.0 ** rng.uniform(-3.0, 0.5)
    params = FitParams(window_s=0.5)
    observations = window(observed(spec, order, k_theta, rng, duration_s=0.5, damping=damping), 0.5)
    simulation = SimulationParams(damping=damping)
    loose = build_problem(spec, order, observations, simulation)
    assert loose.grid_positions is not None
    exact = build_problem(spec, order, observations, simulation, grid=False)
    grids = [evaluate_grid(problem, params.grid_log10) for problem in (loose, exact)]
    best = [min(grid, key=lambda point: point.objective).log10_k_theta for grid in grids]
    assert best[0] == best[1]
    objectives = [[point.objective for point in grid] for grid in grids]
    np.testing.assert_allclose(objectives[0], objectives[1], rtol=GRID_OBJECTIVE_REL)
