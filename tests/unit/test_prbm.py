import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.config import WhipSpec
from pipeline.prbm import (
    MAX_ORDER,
    ModelError,
    absolute_from_state,
    build_model,
    link_inertia_kg_m2,
    spring_stiffness_n_m,
    state_from_absolute,
)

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
