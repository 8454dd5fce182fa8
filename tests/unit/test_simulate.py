import math
import os
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from pipeline.config import SimulationParams, WhipSpec
from pipeline.prbm import build_model, implicit_stage_update, state_from_absolute
from pipeline.records import InitialState
from pipeline.simulate import (
    SDIRK_ITERATIONS,
    SDIRK_MIN_K_THETA,
    SDIRK_MIN_LINKS,
    SimulationError,
    default_method,
    make_simulator,
    parameter_vector,
    run,
    simulate,
)
from tests.casadi_prbm import CasadiPrbm
from tests.numpy_prbm import NumpyPrbm

TIGHT = SimulationParams(rtol=1e-11, atol=1e-11)  # for comparisons at 1e-6 m and 1e-6 relative energy
FREQUENCY_REL_TOL = 0.005  # small swings: the linearised eigenvalues predict the frequencies well within this
ENERGY_REL_TOL = 1e-6  # damping off: integrated at TIGHT tolerances, the energy drifts far less than this
AGREEMENT_M = 1e-6  # CasADi model vs the independent numpy model, both at TIGHT tolerances
DEFAULT_ACCURACY_M = 1e-5  # default tolerances: stations within 10 um of a converged solution (simulate docs)
# Adams (undamped) at default tolerances: the simulate docs state at most 1.7e-6 m (19R-99R, K_theta
# 1e-4..100; the error moves with the output grid); about twice that leaves room for another grid and
# platform.
ADAMS_DEFAULT_ACCURACY_M = 3e-6
# The fixed-step SDIRK against the independent model on short chains: its truncation error there is at
# most 2e-9 m over 1 s (measured 1.9e-9 m at 4R, K_theta = 100; 2e-10 m at K_theta <= 1); ten times that.
SDIRK_AGREEMENT_M = 2e-8
# One stage update with no step (h gamma = 0) is an exact Newton step on a residual linear in the
# accelerations: it lands on the chain's acceleration up to rounding (relative to the largest entry).
STAGE_UPDATE_EXACT_REL = 1e-9
# SDIRK_ITERATIONS updates from a zero guess, 9R at K_theta = 100 with h gamma = 2.5e-3 (about twenty
# times the SDIRK's own, so the springs' armature matters: c K / (m l^2) is about 0.5): measured 2e-8 of
# the stage's size (each update gains 50-90x); without the springs' armature the updates diverge there.
STAGE_UPDATE_CONVERGED_REL = 1e-6
CONVERGENCE_OF_L = 0.005  # 19R and 99R within 0.5 % of L at K_theta = 1: the PRBM converges with N


def numpy_stations(ref: NumpyPrbm, states: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    return np.array([ref.stations(q, s_m) for q in states[:, : ref.n]])


def numpy_total_energy(ref: NumpyPrbm, angles: np.ndarray, rates: np.ndarray) -> np.ndarray:
    return np.array([sum(ref.energy(q, w)) for q, w in zip(angles, rates, strict=True)])


def linearised_modes(ref: NumpyPrbm) -> tuple[np.ndarray, np.ndarray]:
    """Angular frequencies (rad/s) and mode shapes about hanging straight down."""
    q_eq = np.full(ref.n, -math.pi / 2)
    mass = ref.mass_matrix(q_eq)
    # Hessian of V at q_eq: gravity -g sin(q) lever on the diagonal, springs K L.
    hessian = np.diag(-ref.g * np.sin(q_eq) * ref.gravity_lever) + ref.stiffness * ref.laplacian
    eigenvalues, shapes = scipy.linalg.eigh(hessian, mass)
    return np.sqrt(eigenvalues), shapes


def measured_frequency(t_s: np.ndarray, signal: np.ndarray) -> float:
    """Angular frequency from the mean spacing of upward zero crossings (linear interpolation)."""
    up = np.flatnonzero((signal[:-1] < 0) & (signal[1:] >= 0))
    crossings = t_s[up] - signal[up] * (t_s[up + 1] - t_s[up]) / (signal[up + 1] - signal[up])
    assert crossings.size >= 5, "too few periods to measure a frequency"
    return 2 * math.pi * (crossings.size - 1) / (crossings[-1] - crossings[0])


@pytest.mark.parametrize("k_theta", [1e-3, 1.0])
def test_1r_small_oscillations_match_linearised_eigenvalues(spec, k_theta):
    ref = NumpyPrbm(1, k_theta, **_spec_kwargs(spec))
    omegas, shapes = linearised_modes(ref)
    model = build_model(spec, 1, damping="off")
    for omega, shape in zip(omegas, shapes.T, strict=True):
        periods = 12
        t_s = np.linspace(0, periods * 2 * math.pi / omega, 60 * periods)
        amplitude = 1e-4 * shape / np.abs(shape).max()
        initial = InitialState(np.full(2, -math.pi / 2) + amplitude, np.zeros(2))
        result = simulate(model, k_theta, t_s, initial=initial, params=TIGHT)
        # Project onto the mode (mass-orthonormal shapes) so the other mode cannot leak in.
        modal = (result.angles_rad + math.pi / 2) @ ref.mass_matrix(np.full(2, -math.pi / 2)) @ shape
        velocity_sign = np.gradient(modal, t_s)  # a cosine: zero crossings of its derivative
        assert measured_frequency(t_s, velocity_sign) == pytest.approx(omega, rel=FREQUENCY_REL_TOL)


def _spec_kwargs(spec: WhipSpec) -> dict:
    return {
        "length_m": spec.length_m,
        "radius_m": spec.radius_m,
        "mass_kg": spec.mass_kg,
        "youngs_modulus_pa": spec.youngs_modulus_pa,
        "gravity_m_s2": spec.gravity_m_s2,
    }


@pytest.mark.parametrize(("order", "k_theta"), [(1, 1e-3), (4, 1e-2), (19, 1e-4)])
def test_energy_is_conserved_without_damping(spec, order, k_theta):
    model = build_model(spec, order, damping="off")
    result = simulate(model, k_theta, np.linspace(0, 1, 201), params=TIGHT)
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    total = numpy_total_energy(ref, result.angles_rad, result.rates_rad_s)
    scale = spec.mass_kg * spec.gravity_m_s2 * spec.length_m  # energies are of order m g L
    assert np.abs(total - total[0]).max() / scale < ENERGY_REL_TOL
    # The fall must actually happen, or conservation would be trivial.
    assert result.stations_m[:, -1, 1].min() < -0.5 * spec.length_m


@pytest.mark.parametrize("damping", ["eq12", "consistent"])
def test_energy_never_rises_with_damping(spec, damping):
    model = build_model(spec, 4, damping=damping)
    result = simulate(model, 1e-2, np.linspace(0, 2, 801), damping_scale=5.0, params=TIGHT)
    ref = NumpyPrbm(4, 1e-2, **_spec_kwargs(spec))
    total = numpy_total_energy(ref, result.angles_rad, result.rates_rad_s)
    assert np.diff(total).max() < 1e-9  # integration noise only
    assert total[-1] < total[0] - 1e-4  # and something was dissipated


def test_damped_whip_settles_at_the_potential_minimum(spec):
    # With a frictionless pivot, joint damping cannot remove the rigid swing
    # mode, so the whip starts bent about the hanging state with no content
    # in its first (pendulum) mode; damping must remove all the rest.
    order, k_theta = 2, 1e-2
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    minimum = scipy.optimize.minimize(
        ref.potential,
        np.full(order + 1, -1.0),
        jac=ref.potential_gradient,
        method="BFGS",
        options={"gtol": 1e-10},
    )
    assert np.abs(ref.potential_gradient(minimum.x)).max() < 1e-8
    _, shapes = linearised_modes(ref)
    bend = 0.01 * (shapes[:, 1] / np.abs(shapes[:, 1]).max() + shapes[:, 2] / np.abs(shapes[:, 2]).max())
    initial = InitialState(minimum.x + bend, np.zeros(order + 1))
    model = build_model(spec, order)
    result = simulate(
        model, k_theta, np.linspace(0, 20, 41), initial=initial, damping_scale=20.0, params=TIGHT
    )
    final = result.angles_rad[-1]
    np.testing.assert_allclose(final, minimum.x, atol=1e-4)
    gradient = ref.potential_gradient(final)
    assert np.abs(gradient).max() < 1e-4 * spec.mass_kg * spec.gravity_m_s2 * spec.length_m


@pytest.mark.parametrize("order", [1, 2, 4])
@pytest.mark.parametrize(("k_theta", "damping_scale"), [(1e-3, 0.0), (1.0, 1.0), (1e-4, 3.0)])
def test_agrees_with_independent_numpy_model(spec, order, k_theta, damping_scale):
    t_s = np.linspace(0, 1, 41)
    model = build_model(spec, order)
    result = simulate(model, k_theta, t_s, damping_scale=damping_scale, params=TIGHT)
    ref = NumpyPrbm(order, k_theta, damping_scale=damping_scale, **_spec_kwargs(spec))
    expected = numpy_stations(ref, ref.simulate(t_s), model.station_s_m)
    assert result.stations_m.shape == (41, 11, 2)
    assert np.linalg.norm(result.stations_m - expected, axis=-1).max() < AGREEMENT_M


def test_any_initial_angles_and_rates_agree_with_numpy_model(spec, rng):
    order, k_theta = 4, 1e-2
    q0, w0 = rng.uniform(-1, 1, order + 1), rng.uniform(-2, 2, order + 1)
    t_s = np.linspace(0, 1, 21)
    model = build_model(spec, order, damping="off")
    result = simulate(model, k_theta, t_s, initial=InitialState(q0, w0), params=TIGHT)
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    states = ref.simulate(t_s, q0, w0)
    np.testing.assert_allclose(result.angles_rad, states[:, : order + 1], atol=1e-6)
    np.testing.assert_allclose(result.rates_rad_s, states[:, order + 1 :], atol=1e-5)


@pytest.mark.slow
def test_high_orders_converge_to_the_elastica(spec):
    t_s = np.linspace(0, 1, 21)
    low = simulate(build_model(spec, 19, damping="off"), 1.0, t_s).stations_m
    high = simulate(build_model(spec, 99, damping="off"), 1.0, t_s).stations_m
    assert np.linalg.norm(low - high, axis=-1).max() < CONVERGENCE_OF_L * spec.length_m


def test_default_tolerances_are_close_to_tight_ones(spec):
    model = build_model(spec, 9)
    t_s = np.linspace(0, 1, 11)
    loose = simulate(model, 1e-1, t_s).stations_m
    tight = simulate(model, 1e-1, t_s, params=TIGHT).stations_m
    assert np.abs(loose - tight).max() < 1e-5  # 10 um: far below a camera's resolution


def test_sensitivities_match_finite_differences(spec):
    model = build_model(spec, 4)
    simulator = make_simulator(model, np.linspace(0, 0.5, 11), TIGHT)
    x0 = np.zeros(2 * model.n_links)
    p = parameter_vector(1e-2, 1.0)
    p_sym = ca.MX.sym("p", 2)
    jacobian_fn = ca.Function(
        "station_jacobian", [p_sym], [ca.jacobian(simulator.trajectory(x0, p_sym), p_sym)]
    )
    analytic = np.asarray(jacobian_fn(p))
    step = 1e-5
    for column in range(2):
        dp = np.zeros(2)
        dp[column] = step
        plus = np.asarray(simulator.trajectory(x0, p + dp)).ravel(order="F")
        minus = np.asarray(simulator.trajectory(x0, p - dp)).ravel(order="F")
        numeric = (plus - minus) / (2 * step)
        assert np.abs(numeric).max() > 1e-3  # the parameter does move the stations
        np.testing.assert_allclose(analytic[:, column], numeric, atol=1e-5 * np.abs(numeric).max())


def test_simulator_reruns_with_new_parameters(spec):
    model = build_model(spec, 2)
    simulator = make_simulator(model, np.linspace(0, 1, 5))
    soft, stiff = run(simulator, 1e-4), run(simulator, 1.0)
    assert soft.k_theta == 1e-4 and stiff.k_theta == 1.0
    assert np.abs(soft.stations_m - stiff.stations_m).max() > 0.05


def test_initial_state_is_the_first_sample(spec):
    model = build_model(spec, 3)
    result = simulate(model, 1e-2, np.array([0.0, 0.1]))
    np.testing.assert_allclose(result.stations_m[0], np.c_[model.station_s_m, np.zeros(11)], atol=1e-14)
    assert result.angles_rad[1, 0] < 0 and result.stations_m[1, :, 1].mean() < 0  # the whip falls


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"k_theta": 0.0}, "k_theta"),
        ({"k_theta": float("nan")}, "k_theta"),
        ({"damping_scale": -1.0}, "damping_scale"),
        ({"t_s": np.array([0.2, 0.1])}, "t_s"),
        ({"t_s": np.array([-0.1, 0.1])}, "t_s"),
        ({"t_s": np.array([])}, "t_s"),
        ({"initial": InitialState(np.zeros(5), np.zeros(5))}, "initial"),
    ],
)
def test_bad_inputs_raise_simulation_error(spec, kwargs, message):
    model = build_model(spec, 2)
    arguments = {"k_theta": 1e-2, "t_s": np.linspace(0, 1, 3)} | kwargs
    k_theta, t_s = arguments.pop("k_theta"), arguments.pop("t_s")
    with pytest.raises(SimulationError, match=message):
        simulate(model, k_theta, t_s, **arguments)


def test_step_budget_exhaustion_is_a_simulation_error(spec):
    model = build_model(spec, 9, damping="off")
    with pytest.raises(SimulationError, match="max_num_steps"):
        simulate(model, 1.0, np.array([0.0, 1.0]), params=SimulationParams(max_num_steps=5))


def test_state_vector_conversion_used_by_simulate(spec):
    q = np.array([0.1, -0.2, 0.3])
    state = state_from_absolute(q, np.zeros(3))
    np.testing.assert_allclose(state[:3], [0.1, -0.3, 0.5])


# ---------------------------------------------------------------- integrators and compiled libraries

FD_STEP_DAE = 1e-3  # IDAS' step choices make its solution rougher in p than CVODES': a wider central step
# keeps finite-difference noise (1e-11 / step) well below the tolerance while truncation (step^2) stays
# smaller still.


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty compiled-library cache for this test."""
    monkeypatch.setenv("WHIP_CACHE_DIR", str(tmp_path))
    return tmp_path / "casadi"


def test_default_method_follows_damping_and_size(spec):
    assert make_simulator(build_model(spec, 4, damping="off"), np.array([0.1])).method == "adams"
    long_order = SDIRK_MIN_LINKS - 1  # the shortest chain the SDIRK takes
    assert default_method(build_model(spec, long_order, damping="off")) == "adams-sdirk"
    assert default_method(build_model(spec, long_order - 1, damping="off")) == "adams"
    assert default_method(build_model(spec, long_order, damping="off"), TIGHT) == "adams"
    assert default_method(build_model(spec, long_order, damping="off", base="driven")) == "adams"
    assert make_simulator(build_model(spec, 4), np.array([0.1])).method == "bdf-ode"
    assert make_simulator(build_model(spec, 19), np.array([0.1])).method == "bdf-ode"
    assert make_simulator(build_model(spec, 39, damping="consistent"), np.array([0.1])).method == "bdf-ode"
    assert make_simulator(build_model(spec, 49, damping="consistent"), np.array([0.1])).method == "bdf-dae"


@pytest.mark.parametrize("method", ["adams", "bdf-dae", "bdf-ode"])
@pytest.mark.parametrize(
    ("order", "k_theta", "damping_scale"), [(1, 1e-3, 0.0), (2, 1.0, 1.0), (4, 1e-4, 3.0)]
)
def test_every_method_agrees_with_independent_numpy_model(spec, method, order, k_theta, damping_scale):
    t_s = np.linspace(0, 1, 41)
    model = build_model(spec, order)
    simulator = make_simulator(model, t_s, TIGHT, method=method)
    result = run(simulator, k_theta, damping_scale=damping_scale)
    ref = NumpyPrbm(order, k_theta, damping_scale=damping_scale, **_spec_kwargs(spec))
    expected = numpy_stations(ref, ref.simulate(t_s), model.station_s_m)
    assert np.linalg.norm(result.stations_m - expected, axis=-1).max() < AGREEMENT_M


@pytest.mark.parametrize("method", ["adams", "bdf-dae", "bdf-ode"])
def test_compiled_and_virtual_machine_agree(spec, cache, method):
    model = build_model(spec, 4)
    t_s = np.linspace(0, 0.5, 11)
    compiled = make_simulator(model, t_s, TIGHT, method=method, compiled=True)
    interpreted = make_simulator(model, t_s, TIGHT, method=method, compiled=False)
    assert compiled.compiled and not interpreted.compiled
    a, b = run(compiled, 1e-2).stations_m, run(interpreted, 1e-2).stations_m
    np.testing.assert_allclose(a, b, atol=1e-12)


def _relative_accelerations(ref: NumpyPrbm, theta: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """The independent model's joint accelerations (relative angles) at relative angles and rates."""
    cumulative = np.tril(np.ones((ref.n, ref.n)))
    absolute = ref.rhs(0.0, np.concatenate([cumulative @ theta, cumulative @ rate]))[ref.n :]
    return np.diff(absolute, prepend=0.0)


def test_stage_update_without_a_step_lands_on_the_chain_acceleration(spec, rng):
    order, k_theta = 9, 1.0
    update = implicit_stage_update(build_model(spec, order, damping="off"))
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    theta = np.concatenate([[-0.5], rng.uniform(-0.1, 0.1, order)])
    rate = rng.uniform(-2, 2, order + 1)
    guess = rng.normal(0.0, 100.0, order + 1)
    expected = _relative_accelerations(ref, theta, rate)
    landed = np.asarray(update(theta, rate, guess, parameter_vector(k_theta, 0.0), 0.0)).ravel()
    assert np.abs(landed - expected).max() < STAGE_UPDATE_EXACT_REL * np.abs(expected).max()


def test_stage_updates_converge_to_the_implicit_stage(spec, rng):
    order, k_theta, h_gamma = 9, 100.0, 2.5e-3
    update = implicit_stage_update(build_model(spec, order, damping="off"))
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    theta_known = np.concatenate([[-0.5], rng.uniform(-0.05, 0.05, order)])
    rate_known = rng.uniform(-1, 1, order + 1)

    def stage_residual(accel):
        rate = rate_known + h_gamma * accel
        return accel - _relative_accelerations(ref, theta_known + h_gamma * rate, rate)

    stage = scipy.optimize.fsolve(stage_residual, np.zeros(order + 1), xtol=1e-13)
    assert np.abs(stage_residual(stage)).max() < 1e-9 * np.abs(stage).max()  # the independent solution
    accel = np.zeros(order + 1)
    for _ in range(SDIRK_ITERATIONS):
        accel = np.asarray(update(theta_known, rate_known, accel, parameter_vector(k_theta, 0.0), h_gamma))
        accel = accel.ravel()
    assert np.abs(accel - stage).max() < STAGE_UPDATE_CONVERGED_REL * np.abs(stage).max()


@pytest.mark.parametrize(("order", "k_theta"), [(1, 1e-3), (4, 1e-4), (4, 100.0)])
def test_sdirk_agrees_with_independent_numpy_model(spec, order, k_theta):
    # Uneven output times, the first after release: the steps are cut to each output interval.
    t_s = np.array([0.013, 0.05, 0.2, 0.21, 0.5, 0.77, 1.0])
    model = build_model(spec, order, damping="off")
    simulator = make_simulator(model, t_s, method="sdirk")
    assert simulator.method == "sdirk"
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    expected = numpy_stations(ref, ref.simulate(t_s), model.station_s_m)
    result = run(simulator, k_theta, damping_scale=0.0)
    assert np.linalg.norm(result.stations_m - expected, axis=-1).max() < SDIRK_AGREEMENT_M


def _sensitivities_match_differences(simulator, *, rel: float) -> None:
    """The stations' derivative in K_theta's parameter for a 4R chain bent at -0.3 rad: forward
    sensitivities against central differences, within ``rel`` of the largest."""
    x0 = state_from_absolute(np.full(5, -0.3), np.zeros(5))
    p = parameter_vector(1e-2, 0.0)
    analytic = _station_jacobian(simulator, x0, p)[:, 0]
    numeric = _finite_differences(simulator, x0, p, 1e-5)[:, 0]
    assert np.abs(numeric).max() > 1e-3
    np.testing.assert_allclose(analytic, numeric, atol=rel * np.abs(numeric).max())


def test_sdirk_sensitivities_match_finite_differences(spec):
    # A fixed amount of work per step: the stations are smooth in the parameters (the fit's differences).
    model = build_model(spec, 4, damping="off")
    simulator = make_simulator(model, np.linspace(0, 0.3, 7), method="sdirk")
    _sensitivities_match_differences(simulator, rel=1e-7)


def test_sdirk_compiled_and_virtual_machine_agree(spec, cache):
    model = build_model(spec, 4, damping="off")
    t_s = np.linspace(0, 0.5, 11)
    compiled = make_simulator(model, t_s, method="sdirk", compiled=True)
    interpreted = make_simulator(model, t_s, method="sdirk", compiled=False)
    assert compiled.compiled and not interpreted.compiled
    a, b = (
        run(compiled, 1e-2, damping_scale=0.0).stations_m,
        run(interpreted, 1e-2, damping_scale=0.0).stations_m,
    )
    np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize("method", ["sdirk", "adams-sdirk"])
@pytest.mark.parametrize(("damping", "base"), [("eq12", "free"), ("off", "driven")])
def test_sdirk_refuses_models_it_cannot_integrate(spec, damping, base, method):
    model = build_model(spec, 4, damping=damping, base=base)
    with pytest.raises(SimulationError, match="sdirk"):
        make_simulator(model, np.array([0.1]), method=method)


def test_adams_sdirk_runs_adams_below_its_switch_and_the_sdirk_from_it(spec):
    model = build_model(spec, 2, damping="off")
    t_s = np.linspace(0, 0.3, 7)
    switched = make_simulator(model, t_s, method="adams-sdirk")
    # Through the switch CVODES' forward sensitivities (default tolerances) are asked for in another batch of
    # directions, which moves them within its error control: measured 3e-5 of the largest; the SDIRK's are
    # the same operations.
    derivative_rel = {"adams": 1e-4, "sdirk": 0.0}
    for k_theta, method in ((0.5 * SDIRK_MIN_K_THETA, "adams"), (SDIRK_MIN_K_THETA, "sdirk")):
        alone = make_simulator(model, t_s, method=method)
        expected = run(alone, k_theta, damping_scale=0.0).stations_m
        np.testing.assert_array_equal(run(switched, k_theta, damping_scale=0.0).stations_m, expected)
        # Differentiated through the switch, as the fit's sensitivities would be.
        x0, p = np.zeros(2 * model.n_links), parameter_vector(k_theta, 0.0)
        jacobian = _station_jacobian(alone, x0, p)
        difference = np.abs(_station_jacobian(switched, x0, p) - jacobian).max()
        assert difference <= derivative_rel[method] * np.abs(jacobian).max()


def test_bdf_dae_agrees_with_the_dense_ode_at_high_order(spec):
    model = build_model(spec, 19)
    t_s = np.linspace(0, 1, 21)
    sparse = run(make_simulator(model, t_s, TIGHT, method="bdf-dae"), 1.0).stations_m
    dense = run(make_simulator(model, t_s, TIGHT, method="bdf-ode"), 1.0).stations_m
    assert np.linalg.norm(sparse - dense, axis=-1).max() < AGREEMENT_M


@pytest.mark.parametrize("k_theta", [10.0, 100.0])
def test_bdf_dae_starts_stiff_long_chains(spec, k_theta):
    # The fit's grid and bounds reach K_theta = 100, where the springs dominate IDAS's first matrix.
    model = build_model(spec, 99)
    t_s = np.array([0.005, 0.01])
    sparse = run(make_simulator(model, t_s), k_theta).stations_m
    dense = run(make_simulator(model, t_s, method="bdf-ode"), k_theta).stations_m
    assert np.linalg.norm(sparse - dense, axis=-1).max() < 1e-5


def test_bdf_dae_energy_never_rises(spec):
    model = build_model(spec, 19, damping="consistent")
    result = run(make_simulator(model, np.linspace(0, 1, 201), TIGHT), 1e-2, damping_scale=5.0)
    ref = NumpyPrbm(19, 1e-2, **_spec_kwargs(spec))
    total = numpy_total_energy(ref, result.angles_rad, result.rates_rad_s)
    assert np.diff(total).max() < 1e-9
    assert total[-1] < total[0] - 1e-4


def _station_jacobian(simulator, x0, p):
    p_sym = ca.MX.sym("p", 2)
    jacobian = ca.Function("station_jacobian", [p_sym], [ca.jacobian(simulator.trajectory(x0, p_sym), p_sym)])
    return np.asarray(jacobian(p))


def _finite_differences(simulator, x0, p, step):
    columns = []
    for column in range(2):
        dp = np.zeros(2)
        dp[column] = step
        plus = np.asarray(simulator.trajectory(x0, p + dp)).ravel(order="F")
        minus = np.asarray(simulator.trajectory(x0, p - dp)).ravel(order="F")
        columns.append((plus - minus) / (2 * step))
    return np.array(columns).T


@pytest.mark.parametrize("compiled", [False, True])
def test_bdf_dae_sensitivities_match_finite_differences_and_the_dense_ode(spec, cache, compiled):
    model = build_model(spec, 19)
    t_s = np.linspace(0, 0.5, 11)
    x0 = np.zeros(2 * model.n_links)
    p = parameter_vector(1e-2, 1.0)
    simulator = make_simulator(model, t_s, TIGHT, method="bdf-dae", compiled=compiled)
    assert simulator.method == "bdf-dae" and simulator.compiled == compiled
    analytic = _station_jacobian(simulator, x0, p)
    numeric = _finite_differences(simulator, x0, p, FD_STEP_DAE)
    for column in range(2):
        assert np.abs(numeric[:, column]).max() > 1e-3
        np.testing.assert_allclose(
            analytic[:, column], numeric[:, column], atol=1e-5 * np.abs(numeric[:, column]).max()
        )
    # The dense ODE, compiled or not as the DAE is (the fit's default at this order).
    dense = _station_jacobian(make_simulator(model, t_s, TIGHT, method="bdf-ode", compiled=compiled), x0, p)
    np.testing.assert_allclose(analytic, dense, atol=1e-7 * np.abs(dense).max())


@pytest.mark.parametrize("compiled", [False, True])
def test_adams_sensitivities_match_finite_differences(spec, cache, compiled):
    model = build_model(spec, 4, damping="off")
    simulator = make_simulator(model, np.linspace(0, 0.5, 11), TIGHT, compiled=compiled)
    assert simulator.method == "adams" and simulator.compiled == compiled
    _sensitivities_match_differences(simulator, rel=1e-5)


def _sundials_solver(simulator) -> ca.Function:
    """The CVODES or IDAS Function inside a simulator's integrator."""
    inner = [simulator.integrator.get_function(name) for name in simulator.integrator.get_function()]
    (solver,) = [f for f in inner if f.class_name() in ("CvodesInterface", "IdasInterface")]
    return solver


@pytest.mark.parametrize(("damping", "method"), [("off", "adams"), ("eq12", "bdf-ode"), ("eq12", "bdf-dae")])
def test_sundials_calls_the_compiled_right_hand_side_directly(spec, cache, monkeypatch, damping, method):
    # The library holds the integrators' entry point "daeF" (and its forward derivative): CVODES and IDAS
    # call it, not an MX wrapper around the oracle, and it computes exactly what the wrapper computes,
    # states and sensitivities (the same compiled code underneath).
    model = build_model(spec, 9, damping=damping)
    t_s, x0, p = np.linspace(0, 0.3, 4), np.zeros(2 * model.n_links), parameter_vector(1.0, 1.0)
    direct = make_simulator(model, t_s, method=method, compiled=True)
    monkeypatch.setenv("WHIP_CACHE_DIR", str(cache.parent / "without-entry-points"))
    monkeypatch.setattr("pipeline.simulate._integrator_entry_points", lambda oracle: [])
    wrapped = make_simulator(model, t_s, method=method, compiled=True)
    assert direct.compiled and wrapped.compiled
    assert _sundials_solver(direct).get_function("daeF").class_name() == "External"
    assert _sundials_solver(wrapped).get_function("daeF").class_name() == "MXFunction"
    np.testing.assert_array_equal(run(direct, 1.0).stations_m, run(wrapped, 1.0).stations_m)
    np.testing.assert_array_equal(_station_jacobian(direct, x0, p), _station_jacobian(wrapped, x0, p))


def test_compiled_library_is_cached_and_reused(spec, cache, monkeypatch):
    model = build_model(spec, 9, damping="off")
    first = make_simulator(model, np.array([0.1, 0.2]))
    libraries = sorted(cache.glob("*.so"))
    assert first.compiled and len(libraries) == 1
    assert not [path for path in cache.iterdir() if path.suffix != ".so"]  # no scratch left behind
    stamp = libraries[0].stat().st_mtime_ns
    # The same equations in another model object hit the cache: no compiler needed.
    monkeypatch.setenv("CC", str(cache / "no-such-compiler"))
    second = make_simulator(build_model(spec, 9, damping="off"), np.array([0.5]))
    assert second.compiled
    assert sorted(cache.glob("*.so")) == libraries and libraries[0].stat().st_mtime_ns == stamp
    # Different equations (another whip) get their own library.
    monkeypatch.delenv("CC")
    make_simulator(build_model(WhipSpec(length_m=2.0), 9, damping="off"), np.array([0.1]))
    assert len(list(cache.glob("*.so"))) == 2


def test_without_a_compiler_the_virtual_machine_runs(spec, cache, monkeypatch):
    # The DAE: its library holds the exact Jacobian CasADi's virtual machine derives, so the two runs are
    # the same computation (the dense ODE's library holds a Newton matrix of its own, tested below).
    monkeypatch.setenv("CC", str(cache / "no-such-compiler"))
    model = build_model(spec, 19)
    t_s = np.linspace(0, 0.3, 4)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        simulator = make_simulator(model, t_s, method="bdf-dae")
    assert not simulator.compiled and not list(cache.glob("*.so"))
    monkeypatch.delenv("CC")
    expected = run(make_simulator(model, t_s, method="bdf-dae", compiled=True), 1.0).stations_m
    np.testing.assert_allclose(run(simulator, 1.0).stations_m, expected, atol=1e-12)


@pytest.mark.parametrize("damping", ["eq12", "consistent"])
def test_compiled_dense_ode_at_default_tolerances_is_close_to_a_tight_solution(spec, damping):
    # The compiled dense ODE's Newton matrix holds only the springs' and dampers' Jacobian
    # (prbm.ode_newton_jacobian); the solution must still be as accurate as the defaults promise
    # (module docstring of pipeline.simulate: within about 1e-5 m of a converged solution).
    model = build_model(spec, 19, damping=damping)
    t_s = np.linspace(0, 1, 21)
    simulator = make_simulator(model, t_s)
    assert simulator.method == "bdf-ode" and simulator.compiled
    tight = run(make_simulator(model, t_s, TIGHT, compiled=False), 1.0).stations_m
    assert np.linalg.norm(run(simulator, 1.0).stations_m - tight, axis=-1).max() < DEFAULT_ACCURACY_M


@pytest.mark.parametrize("k_theta", [1e-4, 100.0])
def test_adams_at_default_tolerances_is_close_to_a_tight_solution(spec, k_theta):
    # The extremes of the fit's range: the softest and the stiffest chain (the most steps).
    model = build_model(spec, 19, damping="off")
    t_s = np.linspace(0, 1, 21)
    simulator = make_simulator(model, t_s)
    assert simulator.method == "adams"
    tight = run(make_simulator(model, t_s, TIGHT), k_theta, damping_scale=0.0).stations_m
    default = run(simulator, k_theta, damping_scale=0.0).stations_m
    assert np.linalg.norm(default - tight, axis=-1).max() < ADAMS_DEFAULT_ACCURACY_M


def test_a_failing_compiler_falls_back_to_the_virtual_machine(spec, cache, monkeypatch, tmp_path):
    failing = tmp_path / "failing-cc"
    failing.write_text("#!/bin/sh\necho 'broken compiler' >&2\nexit 1\n")
    failing.chmod(0o755)
    monkeypatch.setenv("CC", str(failing))
    with pytest.warns(RuntimeWarning, match="broken compiler"):
        simulator = make_simulator(build_model(spec, 9, damping="off"), np.array([0.1]))
    assert not simulator.compiled and not list(cache.glob("*.so"))
    assert not list(cache.glob("build-*"))  # the scratch directory is cleaned up


@pytest.mark.slow
def test_concurrent_processes_share_one_library(spec, cache, tmp_path):
    script = (
        "import numpy as np\n"
        "from pipeline.config import WhipSpec\n"
        "from pipeline.prbm import build_model\n"
        "from pipeline.simulate import make_simulator, run\n"
        "s = make_simulator(build_model(WhipSpec(), 14, damping='off'), np.array([0.2]))\n"
        "assert s.compiled\n"
        "print(repr(run(s, 1.0).stations_m[-1, -1].tolist()))\n"
    )
    root = str(Path(__file__).resolve().parents[2])
    environment = {**os.environ, "PYTHONPATH": root, "WHIP_CACHE_DIR": str(cache.parent)}
    jobs = [
        subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=environment, cwd=root)
        for _ in range(2)
    ]
    outputs = [job.communicate(timeout=300)[0] for job in jobs]
    assert [job.returncode for job in jobs] == [0, 0]
    assert outputs[0] == outputs[1]
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("build-*"))


def test_independent_casadi_baseline_agrees_with_numpy_model(spec):
    order, k_theta = 4, 1e-2
    t_s = np.linspace(0, 1, 21)
    baseline = CasadiPrbm(order, damping="off")
    states = np.asarray(
        baseline.integrator(t_s, rtol=1e-11, atol=1e-11)(x0=np.zeros(10), p=[-2.0, 0.0])["xf"]
    )
    ref = NumpyPrbm(order, k_theta, **_spec_kwargs(spec))
    np.testing.assert_allclose(states.T, ref.simulate(t_s), atol=1e-6)
