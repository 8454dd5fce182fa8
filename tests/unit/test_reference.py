"""The reference motion: a Cosserat rod (PyElastica) and its PRBM fallback."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import WhipSpec
from pipeline.reference import (
    SOURCE_ROD,
    ReferenceError,
    ReferenceParams,
    compute_reference,
    reference_key,
    stations_from_nodes,
)

ENERGY_DRIFT_REL = 0.01  # < 1 % of the released potential energy over 1 s, damping off
CONVERGENCE_L = 0.002  # 100 vs 200 elements (0.5 s) within 0.2 % of L: far below what a camera resolves
# Measured 0.086 % of L (mean over stations and t >= 0.1 s) for the undamped 19R at K_theta = 1; the
# margin covers other CasADi and SUNDIALS builds, not a different model.
ROD_VS_PRBM_MEAN_L = 0.0015


def test_cached_reference_is_the_rod_released_at_rest(rod_reference, spec):
    assert rod_reference.source == SOURCE_ROD
    start = rod_reference.nodes_m[0]
    np.testing.assert_allclose(start[:, 0], rod_reference.node_s_m, atol=1e-9)
    np.testing.assert_allclose(start[:, 1], 0.0, atol=1e-9)
    # The base stays on the pivot while the tip falls.
    assert np.abs(rod_reference.nodes_m[:, 0]).max() < 1e-9
    assert rod_reference.nodes_m[-1, -1, 1] < -0.3 * spec.length_m


LENGTH_REL = 0.003  # the soft rod stretches about 0.15 % under the swing's tension (measured)


def test_rod_stays_inextensible(rod_reference, spec):
    segments = np.linalg.norm(np.diff(rod_reference.nodes_m, axis=1), axis=-1)
    np.testing.assert_allclose(segments.sum(axis=1), spec.length_m, rtol=LENGTH_REL)


def test_stations_interpolate_the_nodes(rod_reference):
    stations = stations_from_nodes(rod_reference)
    assert stations.shape == (rod_reference.t_s.size, 11, 2)
    # Nodes are 20 mm apart, so every even station sits on a node.
    np.testing.assert_allclose(stations[:, 5], rod_reference.nodes_m[:, 25], atol=1e-12)


def test_rod_agrees_with_a_fine_prbm(rod_reference, spec):
    from pipeline.prbm import build_model
    from pipeline.simulate import simulate

    t_s = rod_reference.t_s[::24]
    model = build_model(spec, 19, damping="off")
    prbm = simulate(model, 1.0, t_s).stations_m
    rod = stations_from_nodes(rod_reference)[::24]
    window = t_s >= 0.1
    error = np.linalg.norm(prbm - rod, axis=-1)[window]
    assert error.mean() < ROD_VS_PRBM_MEAN_L * spec.length_m


def test_key_changes_with_every_parameter(spec):
    base = reference_key(spec, ReferenceParams(), "pyelastica")
    assert reference_key(spec, ReferenceParams(elements=200), "pyelastica") != base
    assert reference_key(WhipSpec(mass_kg=0.2), ReferenceParams(), "pyelastica") != base
    assert reference_key(spec, ReferenceParams(), "prbm") != base


def test_bad_parameters_are_named():
    with pytest.raises(ReferenceError, match="backend"):
        ReferenceParams(backend="magic")
    with pytest.raises(ReferenceError, match="duration_s"):
        ReferenceParams(duration_s=0.0)


@pytest.mark.slow
def test_rod_energy_is_conserved_without_damping(spec):
    motion = compute_reference(spec, ReferenceParams(duration_s=1.0, output_rate_hz=500.0))
    scale = spec.mass_kg * spec.gravity_m_s2 * spec.length_m / 2  # the potential energy released
    drift = np.abs(motion.energy_j - motion.energy_j[0]).max()
    assert drift < ENERGY_DRIFT_REL * scale


@pytest.mark.slow
def test_rod_converges_in_elements(spec):
    coarse = compute_reference(spec, ReferenceParams(duration_s=0.5, output_rate_hz=500.0, elements=100))
    # The default step for both: the fine rod at 1e-5 s gives the same difference (measured 0.187 mm).
    fine = compute_reference(spec, ReferenceParams(duration_s=0.5, output_rate_hz=500.0, elements=200))
    difference = np.linalg.norm(stations_from_nodes(coarse) - stations_from_nodes(fine), axis=-1)
    assert difference.max() < CONVERGENCE_L * spec.length_m


@pytest.mark.slow
def test_a_driven_rod_converges_in_elements_with_its_clamp_centred_on_the_pivot(spec, rng):
    """The clamp's element centred on the pivot: 30 and 60 elements agree within 0.2 % of L (measured
    0.84 mm); a clamp element starting at the pivot would move the whip's root by half an element."""
    driven = {
        "duration_s": 0.3,
        "output_rate_hz": 500.0,
        "backend": "pyelastica",
        "base": "driven",
        "drive_amplitude_deg": rng.uniform(-40.0, -10.0),
    }
    coarse = compute_reference(spec, ReferenceParams(**driven, elements=30, max_time_step_s=5e-5))
    fine = compute_reference(spec, ReferenceParams(**driven, elements=60, max_time_step_s=2.5e-5))
    assert coarse.node_s_m[0] == 0.0 and np.abs(coarse.nodes_m[:, 0]).max() < 1e-12  # node 0: the pivot
    difference = np.linalg.norm(stations_from_nodes(coarse) - stations_from_nodes(fine), axis=-1)
    assert difference.max() < CONVERGENCE_L * spec.length_m


@pytest.mark.slow
def test_prbm_fallback_says_what_it_is(spec):
    motion = compute_reference(spec, ReferenceParams(duration_s=0.05, output_rate_hz=400.0, backend="prbm"))
    assert "prbm" in motion.source and "99" in motion.source
    assert np.isnan(motion.energy_j).all()


# The sag shape is the small-deflection beam's: at a sag of a few centimetres on 1 m the arc-length
# parametrisation shortens the chord by ~(16/5 sag)^2 / 2 ~ 0.1 %, a fraction of a millimetre.
SAG_SHAPE_M = 5e-4


def test_the_rod_starts_from_the_shape_asked_for(spec, rng):
    """Turned about the pivot by the release angle, and sagging by sag_m at its middle, tip on its support."""
    pytest.importorskip("elastica")
    angle_deg, sag_m = rng.uniform(-20.0, 10.0), rng.uniform(0.005, 0.05)
    params = ReferenceParams(
        duration_s=0.01, output_rate_hz=400.0, backend="pyelastica", release_angle_deg=angle_deg, sag_m=sag_m
    )
    motion = compute_reference(spec, params)
    start = motion.nodes_m[0]
    turn = np.radians(angle_deg)
    # Into the frame of the chord from the pivot to the tip: along it, and the sag below it.
    along = start @ np.array([np.cos(turn), np.sin(turn)])
    below = start @ np.array([np.sin(turn), -np.cos(turn)])
    assert below[-1] == pytest.approx(0.0, abs=SAG_SHAPE_M)  # the tip on its support
    middle = np.argmin(np.abs(motion.node_s_m - spec.length_m / 2))
    assert below[middle] == pytest.approx(sag_m, abs=SAG_SHAPE_M)
    np.testing.assert_allclose(along, motion.node_s_m, atol=SAG_SHAPE_M + (16 / 5 * sag_m) ** 2)
    # Each element keeps its rest length (the sag is a bend, not a stretch).
    segments = np.linalg.norm(np.diff(start, axis=0), axis=1)
    np.testing.assert_allclose(segments, spec.length_m / params.elements, rtol=1e-9)


def test_new_options_leave_old_keys_alone_and_change_the_key_when_set(spec):
    base = reference_key(spec, ReferenceParams(), "pyelastica")
    # A reference cached before these options existed keeps its key (the defaults are left out) ...
    assert reference_key(spec, ReferenceParams(base="free", drive_amplitude_deg=5.0), "pyelastica") == base
    # ... and each of them, set, makes a new one.
    for options in (
        {"release_angle_deg": -5.0},
        {"sag_m": 0.01},
        {"kelvin_voigt_pa_s": 1e4},
        {"base": "driven"},
    ):
        assert reference_key(spec, ReferenceParams(**options), "pyelastica") != base


def test_a_damped_rod_cached_before_its_forcing_held_the_rods_couples_is_not_reused(spec):
    """The key of a Kelvin-Voigt rod is not the one its parameters alone gave (the weakly damped rod's)."""
    import hashlib
    import json
    from dataclasses import asdict

    params = ReferenceParams(kelvin_voigt_pa_s=7e5)
    options = {k: v for k, v in asdict(params).items() if k not in ("release_angle_deg", "sag_m", "base")}
    for name in ("drive_amplitude_deg", "drive_frequency_hz"):
        del options[name]
    text = json.dumps({"spec": asdict(spec), "params": options, "backend": "pyelastica"}, sort_keys=True)
    assert reference_key(spec, params, "pyelastica") != hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------- Kelvin-Voigt bending damping

CANTILEVER_ROOT = 1.8751040687  # first root of cos x cosh x = -1: omega_1 = root^2 sqrt(EI / (rho A L^4))
# One damped mode m x'' + tau k x' + k x = 0, sampled where its displacement crosses zero (every half
# period, its energy all kinetic there), loses energy exactly as exp(-sigma t), sigma = tau omega^2, however
# damped, and omega^2 = omega_d^2 + sigma^2 / 4 from the crossings' spacing. The rod's sigma is measured
# 0.2-0.3 % below tau omega^2 at 10 and 20 elements and steps of 5e-5 and 2e-5 s: the share of the mode's
# energy held in shear, which the law (bending only) leaves undamped at L / r = 40. A forcing that took the
# couple at the step's rates without the rod's other couples was 9-18 % weak here at tau 4.5 ms (the longer
# the step, the weaker), and unstable at 20 elements and 5e-5 s.
MODE_DECAY_REL = 0.01
# The rod rings at Euler-Bernoulli's omega_1: omega^2 measured 0.4-0.6 % below it (shear, rotary inertia).
MODE_FREQUENCY_REL = 0.015


def _mode_crossings(motion) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) at which the tip crosses the clamp's line, and log energy there, by linear interpolation."""
    chord = motion.nodes_m[0, 1] - motion.nodes_m[0, 0]
    across = motion.nodes_m[:, -1] @ (np.array([-chord[1], chord[0]]) / np.linalg.norm(chord))
    i = np.nonzero(np.sign(across[:-1]) * np.sign(across[1:]) < 0)[0]
    part = across[i] / (across[i] - across[i + 1])
    t_s = motion.t_s[i] + part * (motion.t_s[i + 1] - motion.t_s[i])
    return t_s, np.log(motion.energy_j[i] * (1.0 - part) + motion.energy_j[i + 1] * part)


BALANCE_REL = 1e-9  # a tridiagonal solve of a diagonally dominant system: round-off only


@pytest.mark.parametrize("fixed_first", [False, True])
def test_the_kelvin_voigt_couples_are_backward_euler_over_the_whole_step(rng, fixed_first):
    """The couples the forcing adds are those of the rates the step ends with under them AND the rod's own
    couples (a free rod: they sum to zero; a driven base's element keeps its rate and gets none)."""
    from pipeline.reference import _kelvin_voigt_torques

    n, step_s, tau_s = int(rng.integers(5, 40)), rng.uniform(1e-5, 5e-5), rng.uniform(1e-3, 5e-2)
    angle = rng.uniform(-np.pi, np.pi, n)
    # Each element's directors as rows: d1 the plane's normal z, d2 and d3 in the plane.
    directors = np.zeros((3, 3, n))
    directors[0, 2] = 1.0
    directors[1, 0], directors[1, 1] = -np.sin(angle), np.cos(angle)
    directors[2, 0], directors[2, 1] = np.cos(angle), np.sin(angle)
    inertia = np.zeros((3, 3, n))
    inertia[[0, 1, 2], [0, 1, 2]] = rng.uniform(1e-10, 1e-8, (3, n))
    dilatation = rng.uniform(0.99, 1.01, n)
    bend = np.zeros((3, 3, n - 1))
    bend[0, 0] = rng.uniform(5e-3, 2e-2, n - 1)
    voronoi_m = rng.uniform(5e-3, 2e-2, n - 1)
    omega, internal, external = (rng.normal(0.0, scale, (3, n)) for scale in (10.0, 1e-3, 1e-4))
    added = external.copy()
    _kelvin_voigt_torques(
        directors, omega, inertia, dilatation, bend, voronoi_m, internal, added, tau_s, step_s, fixed_first
    )
    couple = (added - external)[0]  # about z
    assert np.abs(added - external)[1:].max() == 0.0
    ended = omega[0] + step_s * dilatation / inertia[0, 0] * (internal[0] + external[0] + couple)
    if fixed_first:
        ended[0] = omega[0, 0]
    between = tau_s * bend[0, 0] / voronoi_m * np.diff(ended)
    expected = np.pad(between, (0, 1)) - np.pad(between, (1, 0))
    if fixed_first:
        assert couple[0] == 0.0
        expected[0] = 0.0
    else:
        assert abs(couple.sum()) <= BALANCE_REL * np.abs(couple).max()
    np.testing.assert_allclose(couple, expected, rtol=0.0, atol=BALANCE_REL * np.abs(expected).max())


@pytest.mark.slow
@pytest.mark.parametrize(("elements", "step_s"), [(10, 5e-5), (10, 2e-5), (20, 5e-5)])
def test_kelvin_voigt_bending_damps_a_bending_mode_at_its_predicted_rate(rng, elements, step_s):
    """A short cantilever (its base clamped by a still drive) without gravity, released from a small
    bend: once the higher modes have died (each decays at tau omega_k^2, 39 times faster for the second),
    the energy falls as exp(-tau omega_1^2 t), the Kelvin-Voigt law for one mode, at any step and element
    count."""
    pytest.importorskip("elastica")
    from pipeline.config import WhipSpec

    short = WhipSpec(length_m=0.2, mass_kg=0.03, gravity_m_s2=1e-9)  # the whip's section, 0.2 m of it
    omega_eb2 = CANTILEVER_ROOT**4 * short.bending_stiffness_n_m2 / (short.mass_kg * short.length_m**3)
    tau_s = rng.uniform(3e-3, 6e-3)
    motion = compute_reference(
        short,
        ReferenceParams(
            duration_s=0.5,
            output_rate_hz=2000.0,
            elements=elements,
            max_time_step_s=step_s,
            backend="pyelastica",
            sag_m=0.002,
            base="driven",
            drive_amplitude_deg=0.0,
            kelvin_voigt_pa_s=tau_s * short.youngs_modulus_pa,
        ),
    )
    t_s, log_energy = _mode_crossings(motion)
    late = t_s >= 0.1  # the second mode's energy down by e^-7 or more
    assert late.sum() >= 3
    sigma = -np.polyfit(t_s[late], log_energy[late], 1)[0]
    omega2 = (np.pi / np.diff(t_s[late]).mean()) ** 2 + sigma**2 / 4
    assert omega2 == pytest.approx(omega_eb2, rel=MODE_FREQUENCY_REL)
    assert sigma == pytest.approx(tau_s * omega2, rel=MODE_DECAY_REL)


# The PRBM's beta is the rod's relaxation time eta / E (a joint of length gamma L has c / K = beta). Fitted at
# 29R to the rod, beta comes out 2-4 ms above it: the chain's damping also takes up some of the difference
# between the rod and any chain (an undamped rod gets 0.45 ms), and the more so the shorter the window, where
# less of the motion's change is the damping's (over 0.8 s: +14 % at 25 ms, +9 % at 40 ms; at 49R +12.5 % and
# 99R +12 % at 25 ms, so not the chain's order; two rods, damped through the directors or the centreline,
# agree to 0.1 %). Over the whole 1.2 s clip: +9.2 % at 25 ms, +8.1 % at 40 ms, within the 10 %.
KELVIN_VOIGT_BETA_REL = 0.10
K_THETA_REL = 0.05  # the rod's K_theta is 1; 29R fits it within 4 % over 1.2 s (measured 3.5 %)


@pytest.mark.slow
def test_the_kelvin_voigt_law_recovers_the_rods_damping(spec, rng):
    pytest.importorskip("elastica")
    from pipeline.config import KELVIN_VOIGT_UNIT_S, FitParams, SimulationParams
    from pipeline.fit import fit_order
    from pipeline.records import StationTracks, default_station_s_m

    tau_s = rng.uniform(25e-3, 40e-3)
    motion = compute_reference(
        spec,
        ReferenceParams(
            duration_s=1.2,
            output_rate_hz=240.0,
            backend="pyelastica",
            kelvin_voigt_pa_s=tau_s * spec.youngs_modulus_pa,
        ),
    )
    stations = stations_from_nodes(motion)[1:]
    tracks = StationTracks(
        motion.t_s[1:], default_station_s_m(1.0), stations + rng.normal(0.0, 1e-3, stations.shape)
    )
    # beta is in ms and bounded by damping_scale_max: 100 ms here, above any rod of this test.
    params = FitParams(start="ideal", window_s=1.2, damping_scale_max=100.0)
    fit = fit_order(spec, 29, tracks, SimulationParams(damping="kelvin-voigt"), params)
    assert fit.damping_scale * KELVIN_VOIGT_UNIT_S == pytest.approx(tau_s, rel=KELVIN_VOIGT_BETA_REL)
    assert fit.k_theta == pytest.approx(1.0, rel=K_THETA_REL)


# The clamp sets the first element's director each step; the rod's explicit step lets it lag by a
# fraction of a degree at the drive's fastest (measured 0.34 deg at 30 deg per half second).
CLAMP_FOLLOWS_DEG = 0.5


@pytest.mark.slow
def test_a_driven_rod_turns_its_root_as_the_motor_does(spec, rng):
    pytest.importorskip("elastica")
    from pipeline.reference import base_angle_rad

    params = ReferenceParams(
        duration_s=0.4,
        output_rate_hz=500.0,
        backend="pyelastica",
        base="driven",
        drive_amplitude_deg=rng.uniform(-40.0, -10.0),
        drive_frequency_hz=rng.uniform(0.5, 1.5),
        release_angle_deg=rng.uniform(-10.0, 10.0),
    )
    motion = compute_reference(spec, params)
    root = np.degrees(np.unwrap(np.arctan2(*np.diff(motion.nodes_m[:, :2], axis=1)[:, 0, ::-1].T)))
    np.testing.assert_allclose(
        root, np.degrees(base_angle_rad(spec, params, motion.t_s)), atol=CLAMP_FOLLOWS_DEG
    )
    assert np.abs(motion.nodes_m[:, 0]).max() < 1e-9  # the base node stays on the pivot
