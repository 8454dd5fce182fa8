import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.config import WhipSpec
from pipeline.prbm import (
    ALGEBRAIC_PER_LINK,
    MAX_ORDER,
    ModelError,
    absolute_from_state,
    build_model,
    link_inertia_kg_m2,
    ode_newton_jacobian,
    spring_stiffness_n_m,
    state_from_absolute,
)
from tests.numpy_prbm import NumpyPrbm

# Tab. 2 of the paper: order, optimal K_theta, printed K (N m/rad), and the
# resolution of the printed K (half a unit in its last printed digit).
TABLE_2 = [
    (1, 1e-7, 2.07e-9, 0.005e-9),
    (4, 1e-4, 5.18e-6, 0.005e-6),
    (9, 1e-3, 1.04e-4, 0.005e-4),
    (19, 1e-2, 2.07e-3, 0.005e-3),
    (29, 1e-2, 3.11e-3, 0.005e-3),
    (39, 1e-2, 4.15e-3, 0.005e-3),
    (49, 0.1, 0.05, 0.005),
    (59, 0.1, 0.06, 0.005),
    (69, 0.1, 0.07, 0.005),
    (79, 0.1, 0.08, 0.005),
    (89, 0.1, 0.09, 0.005),
    (99, 0.1, 0.10, 0.005),
]
TABLE_2_REL_TOL = 0.02  # the paper's K column implies E I = 0.01036 N m^2; it is reproduced to ~2 %


@pytest.mark.parametrize(("order", "k_theta", "k_printed", "resolution"), TABLE_2)
def test_table_2_stiffness_follows_eq_3(order, k_theta, k_printed, resolution):
    spec = WhipSpec(youngs_modulus_pa=0.01036 / WhipSpec().second_moment_m4)
    k = spring_stiffness_n_m(spec, order, k_theta)
    assert abs(k - k_printed) <= TABLE_2_REL_TOL * k_printed + resolution


def test_model_stiffness_and_inertia_follow_eq_3_and_10(spec):
    model = build_model(spec, 4)
    link_m = spec.length_m / 5
    mass = spec.mass_kg / 5
    assert model.link_length_m == pytest.approx(0.2)
    assert model.link_inertia_kg_m2 == pytest.approx(mass * spec.radius_m**2 / 4 + mass * link_m**2 / 12)
    assert model.spring_stiffness_n_m(1e-4) == pytest.approx(1e-4 * spec.bending_stiffness_n_m2 / link_m)
    assert link_inertia_kg_m2(spec, 4) == model.link_inertia_kg_m2


@pytest.mark.parametrize("order", [0, -1, MAX_ORDER + 1, 2.5, True])
def test_bad_order_is_rejected(spec, order):
    with pytest.raises(ModelError, match="order"):
        build_model(spec, order)


def test_bad_damping_and_stations_are_rejected(spec):
    with pytest.raises(ModelError, match="damping"):
        build_model(spec, 2, damping="viscous")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="station_s_m"):
        build_model(spec, 2, station_s_m=[0.0, 1.5])


def test_expression_graph_grows_linearly(spec):
    # Doubling the links should roughly double the work, not quadruple it.
    small = build_model(spec, 49).ode.n_instructions()
    large = build_model(spec, 99).ode.n_instructions()
    assert 1.8 < large / small < 2.2


@given(st.integers(min_value=1, max_value=12), st.floats(-3.0, 3.0))
@settings(max_examples=25, deadline=None)
def test_straight_whip_stations_lie_on_a_line(order, angle):
    spec = WhipSpec()
    model = build_model(spec, order)
    state = state_from_absolute(np.full(order + 1, angle), np.zeros(order + 1))
    xy = np.asarray(model.stations(state)).reshape(-1, 2)
    expected = model.station_s_m[:, None] * np.array([math.cos(angle), math.sin(angle)])
    np.testing.assert_allclose(xy, expected, atol=1e-12)


def test_stations_interpolate_along_a_bent_chain(spec):
    # 1R: link 0 along +x, link 1 straight down; s = 0.75 m is 0.25 m below the joint.
    model = build_model(spec, 1, station_s_m=[0.0, 0.25, 0.5, 0.75, 1.0])
    state = state_from_absolute(np.array([0.0, -math.pi / 2]), np.zeros(2))
    xy = np.asarray(model.stations(state)).reshape(-1, 2)
    np.testing.assert_allclose(xy, [[0, 0], [0.25, 0], [0.5, 0], [0.5, -0.25], [0.5, -0.5]], atol=1e-12)


@given(st.lists(st.floats(-10, 10), min_size=2, max_size=30))
def test_absolute_relative_round_trip(angles):
    q = np.array(angles)
    w = q[::-1].copy()
    back_q, back_w = absolute_from_state(state_from_absolute(q, w))
    np.testing.assert_allclose(back_q, q, atol=1e-9)
    np.testing.assert_allclose(back_w, w, atol=1e-9)


def test_energy_function_of_a_hanging_whip(spec):
    # Straight down at rest: no kinetic or spring energy, gravity m g (-L/2).
    model = build_model(spec, 3)
    state = state_from_absolute(np.full(4, -math.pi / 2), np.zeros(4))
    kinetic, gravity, spring = np.asarray(model.energy(state, [0.0, 1.0])).ravel()
    assert kinetic == pytest.approx(0.0, abs=1e-15)
    assert spring == pytest.approx(0.0, abs=1e-15)
    assert gravity == pytest.approx(-spec.mass_kg * spec.gravity_m_s2 * spec.length_m / 2)


def _solve_dae(model, angles, rates, p):
    """Absolute link accelerations from the Newton-Euler DAE (its algebraic equations are linear in z)."""
    x = np.concatenate([angles, rates])
    z = ca.SX.sym("z", model.n_algebraic)
    residual = model.dae(x, z, p)[1]
    linear = ca.Function("linear", [z], [ca.jacobian(residual, z), residual])
    matrix, offset = (np.asarray(ca.densify(value), float) for value in linear(np.zeros(model.n_algebraic)))
    solution = np.linalg.solve(matrix, -offset.ravel())
    return np.asarray(model.dae(x, solution, p)[0]).ravel()[model.n_links :]


@pytest.mark.parametrize("order", [1, 4, 19])
@pytest.mark.parametrize("damping", ["eq12", "consistent", "off"])
def test_dae_and_ode_give_the_same_accelerations(spec, rng, order, damping):
    model = build_model(spec, order, damping=damping)
    angles, rates = rng.uniform(-1, 1, order + 1), rng.uniform(-3, 3, order + 1)
    p = [math.log10(0.05), 1.7]
    relative = np.asarray(model.ode(state_from_absolute(angles, rates), p)).ravel()[order + 1 :]
    absolute = _solve_dae(model, angles, rates, p)
    scale = np.abs(absolute).max()
    np.testing.assert_allclose(absolute, np.cumsum(relative), atol=1e-12 * scale)


@pytest.mark.parametrize("order", [1, 4])
def test_dae_accelerations_match_the_independent_numpy_model(spec, rng, order):
    model = build_model(spec, order, damping="eq12")
    k_theta, damping_scale = 3e-2, 2.0
    ref = NumpyPrbm(order, k_theta, damping_scale=damping_scale)
    angles, rates = rng.uniform(-1, 1, order + 1), rng.uniform(-3, 3, order + 1)
    expected = ref.rhs(0.0, np.concatenate([angles, rates]))[order + 1 :]
    got = _solve_dae(model, angles, rates, [math.log10(k_theta), damping_scale])
    np.testing.assert_allclose(got, expected, atol=1e-10 * np.abs(expected).max())


def test_dae_jacobian_is_banded(spec):
    # Each link's equations involve only its neighbours: the Jacobian's nonzeros grow like N
    # and sit within a fixed distance of the diagonal.
    counts = []
    for order in (49, 99):
        model = build_model(spec, order)
        x, z, p = ca.SX.sym("x", 2 * model.n_links), ca.SX.sym("z", model.n_algebraic), ca.SX.sym("p", 2)
        pattern = ca.jacobian(model.dae(x, z, p)[1], z).sparsity()
        rows, cols = np.array(pattern.get_triplet())
        assert np.abs(rows - cols).max() <= 2 * ALGEBRAIC_PER_LINK
        counts.append(pattern.nnz())
    assert 1.9 < counts[1] / counts[0] < 2.1


@pytest.mark.parametrize("order", [4, 19])
def test_newton_jacobian_is_the_inverse_mass_matrix_times_the_joints_derivatives(spec, rng, order):
    # The numpy model's mass matrix is in absolute angles q = C theta (C the running sums), so in the
    # relative angles M^-1 = D M_abs^-1 D^T with D = C^-1 the first differences; a joint's torque
    # -K theta_j - c theta_dot_j acts on theta_j alone.
    model = build_model(spec, order, damping="eq12")
    k_theta, damping_scale = 3e-2, 2.0
    ref = NumpyPrbm(order, k_theta, damping_scale=damping_scale)
    angles, rates = rng.uniform(-1, 1, order + 1), rng.uniform(-3, 3, order + 1)
    state = state_from_absolute(angles, rates)
    jacobian = np.asarray(ode_newton_jacobian(model)(state, [math.log10(k_theta), damping_scale]))
    n = order + 1
    differences = np.eye(n) - np.eye(n, k=-1)
    inverse_mass = differences @ np.linalg.inv(ref.mass_matrix(angles)) @ differences.T
    joints = np.r_[0.0, np.ones(order)]  # the pivot has no spring
    expected_lower = np.hstack(
        [inverse_mass * (-ref.stiffness * joints), inverse_mass * (-ref.damping * joints)]
    )
    upper = np.hstack([np.zeros((n, n)), np.eye(n)])
    np.testing.assert_array_equal(jacobian[:n], upper)
    # Both are the same exact quantity; they differ by floating-point rounding of the inverses only.
    np.testing.assert_allclose(jacobian[n:], expected_lower, atol=1e-10 * np.abs(expected_lower).max())


def test_undamped_is_a_property_of_the_law(spec):
    assert build_model(spec, 3, damping="off").is_undamped
    assert not build_model(spec, 3, damping="eq12").is_undamped
    assert not build_model(spec, 3, damping="consistent").is_undamped
