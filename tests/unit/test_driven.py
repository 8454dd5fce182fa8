"""A driven base: the model, the simulation following a drive, the fit from an encoder or the footage,
the convergence to the clamped rod, and a bad encoder said in one line.

The truth for the equations is written independently of ``pipeline.prbm``: behind a driven model's
zero-length hub the whip is a chain of N equal links pinned at the pivot (the independent numpy PRBM of
N links) with one more spring, at the clamp, between the hub's angle and the first link.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

from pipeline.config import KELVIN_VOIGT_UNIT_S, Config, FitParams, HubParams, SimulationParams, WhipSpec
from pipeline.fit import fit_order
from pipeline.jobs.common import load_config
from pipeline.jobs.drive import base_drive_of
from pipeline.kinematics import DriveError, base_angle_from_stations
from pipeline.options import ConfigError
from pipeline.prbm import build_model
from pipeline.records import BaseDrive, StationTracks, default_station_s_m
from pipeline.simulate import simulate
from tests.conftest import TEST_SEED
from tests.numpy_prbm import NumpyPrbm

S_M = default_station_s_m(1.0)
FPS = 240.0
ENCODER_HZ = 1000.0
EQUATIONS = 1e-9  # two evaluations of the same equations: rounding only


def clamp_weight(order: int) -> float:
    """The clamp's stiffness over an interior joint's: the chain's own-weight tip sag is the beam's.

    Interior springs at s = a .. (N - 1) a, a = L / N, under the moment q (L - s)^2 / 2 sag the tip by
    q a^4 sum k^3 / (2 E I) = q L^4 (1 - 1/N)^2 / (8 E I); the clamp's spring w E I / a must give the
    rest of q L^4 / (8 E I): q L^3 a / (2 w E I) = q L^4 (2N - 1) / (8 N^2 E I), so w = 4N / (2N - 1).
    """
    return 4.0 * order / (2.0 * order - 1.0)


class ClampedChain:
    """An independent driven N-R chain: N links of L / N behind a hub whose angle is prescribed."""

    def __init__(self, order: int, k_theta: float, *, kelvin_voigt_s: float = 0.0) -> None:
        self.whip = NumpyPrbm(order - 1, k_theta)  # N links, joint stiffness K = K_theta E I N / L
        self.whip.damping = kelvin_voigt_s * self.whip.stiffness
        self.clamp_n_m = clamp_weight(order) * self.whip.stiffness
        self.clamp_damping = kelvin_voigt_s * self.clamp_n_m
        self.n = order + 1

    def accelerations(self, q_whip, w_whip, hub_rad: float, hub_rate: float) -> np.ndarray:
        """Absolute angular accelerations of the whip's links (N,)."""
        whip = self.whip
        coriolis = (whip.coupling * np.sin(q_whip[:, None] - q_whip[None, :])) @ (w_whip**2)
        forces = (
            coriolis
            + whip.g * np.cos(q_whip) * whip.gravity_lever
            + whip.stiffness * whip.laplacian @ q_whip
            + whip.damping * whip.laplacian @ w_whip
        )
        forces[0] += self.clamp_n_m * (q_whip[0] - hub_rad) + self.clamp_damping * (w_whip[0] - hub_rate)
        return np.linalg.solve(whip.mass_matrix(q_whip), -forces)

    def simulate(self, t_s: np.ndarray, hub, hub_rate) -> np.ndarray:
        """Absolute whip states (T, 2N) from straight along the hub at rest; ``hub(t)``, ``hub_rate(t)``."""
        n = self.n - 1

        def rhs(t: float, y: np.ndarray) -> np.ndarray:
            return np.concatenate([y[n:], self.accelerations(y[:n], y[n:], hub(t), hub_rate(t))])

        y0 = np.concatenate([np.full(n, hub(0.0)), np.zeros(n)])
        solution = solve_ivp(
            rhs, (0.0, float(t_s[-1])), y0, t_eval=t_s, rtol=1e-10, atol=1e-10, method="DOP853"
        )
        assert solution.success
        return solution.y.T


@pytest.mark.parametrize("damping", ["off", "kelvin-voigt"])
def test_driven_equations_are_those_of_a_clamped_chain(spec, rng, damping):
    """ODE and Newton-Euler DAE against the independent Lagrangian chain, at random states and inputs."""
    order = int(rng.integers(1, 25))
    model = build_model(spec, order, damping=damping, base="driven")
    n = order + 1
    x, u = rng.normal(0.0, 0.5, 2 * n), rng.normal(0.0, 20.0)
    p = [rng.uniform(-2, 1), rng.uniform(0.1, 3) if damping == "kelvin-voigt" else 1.0]
    beta_s = p[1] * KELVIN_VOIGT_UNIT_S if damping == "kelvin-voigt" else 0.0
    chain = ClampedChain(order, 10 ** p[0], kelvin_voigt_s=beta_s)
    q, w = np.cumsum(x[:n]), np.cumsum(x[n:])
    expected = np.concatenate([[u], chain.accelerations(q[1:], w[1:], q[0], w[0])])
    relative = np.asarray(model.ode(x, p, u)).ravel()[n:]
    np.testing.assert_allclose(np.cumsum(relative), expected, atol=EQUATIONS * np.abs(expected).max())
    z = ca.SX.sym("z", model.n_algebraic)
    absolute = np.concatenate([q, w])
    ode, alg = model.dae(absolute, z, p, u)
    function = ca.Function("f", [z], [alg, ca.jacobian(alg, z), ode])
    residual, jacobian, _ = function(np.zeros(model.n_algebraic))
    solved = -np.linalg.solve(np.asarray(jacobian), np.asarray(residual).ravel())
    from_dae = np.asarray(function(solved)[2]).ravel()[n:]
    np.testing.assert_allclose(from_dae, expected, atol=EQUATIONS * np.abs(expected).max())


# Gravity's sag of a whip 1e5 times stiffer is 1.6e-4 L at the tip: the small-deflection formula then
# holds to (sag / L)^2 = 3e-8, and the rest is the root finder's tolerance.
STATIC_SAG_REL = 1e-6


def test_the_driven_chain_sags_under_its_weight_as_the_clamped_beam(rng):
    """At rest, clamped horizontally: the tip's sag is q L^4 / (8 E I) at every order (the clamp's weight)."""
    stiff = WhipSpec(youngs_modulus_pa=WhipSpec().youngs_modulus_pa * 1e5)
    order = int(rng.integers(1, 40))
    model = build_model(stiff, order, damping="off", base="driven")
    n = order + 1

    def accelerations(bends: np.ndarray) -> np.ndarray:
        x = np.concatenate([[0.0], bends, np.zeros(n)])
        return np.asarray(model.ode(x, [0.0, 1.0], 0.0)).ravel()[n + 1 :]

    bends = fsolve(accelerations, np.zeros(order), xtol=1e-12)
    tip_m = np.asarray(model.stations(np.concatenate([[0.0], bends, np.zeros(n)]))).ravel()[-1]
    q_n_m = stiff.mass_kg * stiff.gravity_m_s2 / stiff.length_m
    assert -tip_m == pytest.approx(
        q_n_m * stiff.length_m**4 / (8 * stiff.bending_stiffness_n_m2), rel=STATIC_SAG_REL
    )


def _free_truth(
    order: int, k_theta: float, duration_s: float, rate_hz: float
) -> tuple[NumpyPrbm, np.ndarray]:
    truth = NumpyPrbm(order, k_theta)
    t_s = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    return truth, np.vstack([np.zeros(2 * truth.n), truth.simulate(t_s[1:])])


def _swing(rng) -> tuple[float, float]:
    """A motor's swing from rest: amplitude (rad, downwards) and frequency (Hz), drawn from wide ranges."""
    return math.radians(rng.uniform(-40.0, -10.0)), rng.uniform(0.5, 1.5)


def _hub(amplitude_rad: float, frequency_hz: float):
    omega = 2 * math.pi * frequency_hz
    return (
        lambda t: amplitude_rad * 0.5 * (1 - math.cos(omega * t)),
        lambda t: amplitude_rad * 0.5 * omega * math.sin(omega * t),
    )


def _clamped_truth(order: int, k_theta: float, rng, duration_s: float) -> tuple[ClampedChain, np.ndarray]:
    """Encoder-rate absolute states (T, 2n), the hub first, of the independent chain swung by a motor."""
    chain = ClampedChain(order, k_theta)
    hub, hub_rate = _hub(*_swing(rng))
    t_s = np.arange(round(duration_s * ENCODER_HZ) + 1) / ENCODER_HZ
    whip = chain.simulate(t_s, hub, hub_rate)
    hub_states = np.column_stack([[hub(t) for t in t_s], [hub_rate(t) for t in t_s]])
    return chain, np.column_stack([hub_states[:, 0], whip[:, :order], hub_states[:, 1], whip[:, order:]])


def _chain_stations(states: np.ndarray, order: int) -> np.ndarray:
    """(T, S, 2) stations of the whip's N links (the hub has no length)."""
    whip = NumpyPrbm(order - 1, 1.0)
    return np.array([whip.stations(x[1 : order + 1], S_M) for x in states])


# The drive reaches the integrator as a Chebyshev series of the drive's spline; its rate differs by a
# few mrad/s from the truth's, which moves the whip by tenths of a millimetre over 0.5 s: below a camera's
# millimetre.
DRIVEN_FOLLOWS_M = 6e-4


def test_a_driven_model_moves_as_the_independent_clamped_chain(spec, rng):
    order, k_theta = 9, 10 ** rng.uniform(-1.0, 0.0)
    _, states = _clamped_truth(order, k_theta, rng, 0.5)
    t_s = np.arange(states.shape[0]) / ENCODER_HZ
    drive = BaseDrive(t_s, states[:, 0], "the motor")
    model = build_model(spec, order, damping="off", base="driven")
    driven = simulate(
        model, k_theta, t_s[4::4], params=SimulationParams(damping="off", base="driven"), drive=drive
    )
    assert np.abs(driven.stations_m - _chain_stations(states[4::4], order)).max() < DRIVEN_FOLLOWS_M
    np.testing.assert_allclose(driven.angles_rad[:, 0], states[4::4, 0], atol=1e-5)


# The clamped Cosserat rod (30 elements, its clamp centred on the pivot: converged to 0.3 % in K_theta
# against 100) swung by a motor: the driven chain converges to it at second order (K_theta - 1 measured
# 0.12-0.18 at 9R, 0.035-0.054 at 19R, 0.020-0.032 at 29R over windows of 0.3-0.5 s), so 5 % holds with a
# margin from 29R (the free base reaches it from 9R on the free rod: 0.95, 0.98 at 19R).
ROD_K_THETA_REL = 0.05


@pytest.mark.slow
def test_the_driven_chain_converges_to_the_clamped_rod(spec, rng):
    pytest.importorskip("elastica")
    from pipeline.reference import ReferenceParams, compute_reference, reference_drive, stations_from_nodes

    amplitude_rad, frequency_hz = _swing(rng)
    params = ReferenceParams(
        duration_s=0.4,
        output_rate_hz=FPS,
        elements=30,
        max_time_step_s=5e-5,
        backend="pyelastica",
        base="driven",
        drive_amplitude_deg=math.degrees(amplitude_rad),
        drive_frequency_hz=frequency_hz,
    )
    motion = compute_reference(spec, params)
    tracks = StationTracks(motion.t_s[1:], S_M, stations_from_nodes(motion)[1:])
    fit_params = FitParams(start="ideal", window_s=params.duration_s)
    simulation = SimulationParams(damping="off", base="driven")
    errors = {
        order: fit_order(
            spec, order, tracks, simulation, fit_params, drive=reference_drive(spec, params)
        ).k_theta
        - 1.0
        for order in (9, 29)
    }
    assert abs(errors[29]) < ROD_K_THETA_REL
    assert abs(errors[29]) < abs(errors[9]) / 3  # converging (at second order: by 10 from 9R), not luck


def _tracks(truth: NumpyPrbm | None, states: np.ndarray, rng, noise_m: float) -> StationTracks:
    """Frames at 240 fps from encoder-rate states, 12 still frames before release, Gaussian noise.

    ``truth`` None: the states are a clamped chain's (:func:`_clamped_truth`)."""
    t_encoder = np.arange(states.shape[0]) / ENCODER_HZ
    t_frames = np.arange(1, int(t_encoder[-1] * FPS) + 1) / FPS
    index = np.searchsorted(t_encoder, t_frames - 1e-12)
    if truth is None:
        moving = _chain_stations(states[index], states.shape[1] // 2 - 1)
        still = np.repeat(_chain_stations(states[:1], states.shape[1] // 2 - 1), 13, axis=0)
    else:
        moving = np.array([truth.stations(states[i, : truth.n], S_M) for i in index])
        still = np.repeat(truth.stations(np.zeros(truth.n), S_M)[None], 13, axis=0)
    t_s = np.concatenate([np.arange(-12, 1) / FPS, t_encoder[index]])
    stations = np.concatenate([still, moving])
    return StationTracks(t_s, S_M, stations + rng.normal(0.0, noise_m, stations.shape))


def _config(tmp_path, encoder: np.ndarray | None, window_s: float) -> Config:
    fit = FitParams(window_s=window_s, orders=(9,))
    if encoder is not None:
        path = tmp_path / "encoder.csv"
        np.savetxt(path, encoder, delimiter=",", header="t_s,angle_deg", comments="")
        fit = replace(fit, encoder_csv=str(path))
    return replace(Config(), fit=fit, simulation=SimulationParams(damping="off", base="driven"))


def test_a_driven_fit_recovers_k_theta_from_an_encoder(spec, rng, tmp_path):
    """The encoder's angles (a CSV in degrees at 1 kHz) of a motor swinging the independent clamped chain
    drive the model: K_theta within 5 %."""
    order, k_theta = 9, 10 ** rng.uniform(-0.5, 0.5)
    _, states = _clamped_truth(order, k_theta, rng, 0.6)
    tracks = _tracks(None, states, rng, noise_m=5e-4)
    t_encoder = np.arange(states.shape[0]) / ENCODER_HZ
    config = _config(tmp_path, np.column_stack([t_encoder, np.degrees(states[:, 0])]), 0.6)
    encoder = base_drive_of(config, tracks)
    assert encoder is not None and "encoder.csv" in encoder.source
    fit = fit_order(spec, order, tracks, config.simulation, config.fit, drive=encoder)
    assert fit.base == "driven" and fit.success
    assert fit.k_theta == pytest.approx(k_theta, rel=0.05)


def test_the_base_angle_of_a_stiff_whip_is_measured_from_the_footage(rng):
    """A whip whose root bends little between the pivot and the first station: its angle at the pivot
    from the stations (0.5 mm noise) within 0.5 deg of the truth's base link in every frame."""
    truth, states = _free_truth(9, 10 ** rng.uniform(1.6, 1.8), 0.6, ENCODER_HZ)
    tracks = _tracks(truth, states, rng, noise_m=5e-4)
    footage = base_angle_from_stations(tracks)
    seen = footage.t_s >= 0
    t_encoder = np.arange(states.shape[0]) / ENCODER_HZ
    error_deg = np.degrees(footage.angle_rad[seen] - np.interp(footage.t_s[seen], t_encoder, states[:, 0]))
    assert np.abs(error_deg).max() < 0.5


def test_a_bad_encoder_is_said_in_one_line(spec, rng, tmp_path):
    truth, states = _free_truth(9, 50.0, 1.0, ENCODER_HZ)
    tracks = _tracks(truth, states, rng, noise_m=5e-4)
    t_s, angle_deg = np.arange(states.shape[0]) / ENCODER_HZ, np.degrees(states[:, 0])
    cases = {
        "covers 0.000 .. 0.300 s": np.column_stack([t_s, angle_deg])[t_s <= 0.3],  # too short
        "its clock differs": np.column_stack([t_s - 0.1, angle_deg]),  # another clock: 0.1 s early
        "its zero differs from the footage's by": np.column_stack([t_s, angle_deg + 10.0]),
    }
    for message, encoder in cases.items():
        with pytest.raises(DriveError, match=message) as raised:
            base_drive_of(_config(tmp_path, encoder, 0.6), tracks)
        assert "\n" not in str(raised.value)
    wrong = tmp_path / "wrong.csv"
    wrong.write_text("time,degrees\n0,1\n")
    config = _config(tmp_path, None, 0.6)
    with pytest.raises(DriveError, match="expected columns t_s and angle_rad"):
        base_drive_of(replace(config, fit=replace(config.fit, encoder_csv=str(wrong))), tracks)


def test_a_soft_whip_bent_at_its_root_is_not_measured_from_the_footage(rng):
    """Released from rest, a soft whip's base link swings down while the links beyond lag: its angle at the
    pivot is far from what a smooth curve through the stations gives, so the footage is refused."""
    truth, states = _free_truth(19, 0.02, 0.6, ENCODER_HZ)
    tracks = _tracks(truth, states, rng, noise_m=5e-4)
    with pytest.raises(DriveError, match=r"bends by \d+ deg between the pivot and the first station"):
        base_angle_from_stations(tracks)
    assert math.isfinite(float(tracks.t_s[-1]))


# ---------------------------------------------------------------- where the drive comes from


def test_the_drive_comes_from_what_is_given_and_a_missing_input_is_said_at_load():
    """ "auto": the encoder if its CSV is given, else the hub if its geometry is, else the stations; a drive
    asked of an input that is not given is refused when the config is built, naming the key to set."""
    driven = SimulationParams(base="driven")
    hub = HubParams(radius_m=0.05, arm_width_m=0.015)
    encoder = FitParams(encoder_csv="encoder.csv")
    assert Config(simulation=driven).drive_source() == "stations"
    assert Config(simulation=driven, hub=hub).drive_source() == "hub"
    assert Config(simulation=driven, hub=hub, fit=encoder).drive_source() == "encoder"
    assert Config(hub=hub, fit=encoder).drive_source() == ""  # a free base has no drive
    assert Config(simulation=driven, hub=hub, fit=replace(encoder, drive="stations")).drive_source() == (
        "stations"
    )
    with pytest.raises(ConfigError, match=r"hub\.radius_m: .*set \[hub\] radius_m and arm_width_m"):
        Config(simulation=driven, fit=FitParams(drive="hub"))
    with pytest.raises(ConfigError, match=r"fit\.encoder_csv: expected the encoder's CSV"):
        Config(simulation=driven, fit=FitParams(drive="encoder"))
    with pytest.raises(ConfigError, match=r"hub\.arm_width_m: expected both"):
        HubParams(radius_m=0.05)
    with pytest.raises(ConfigError, match=r"hub\.arm_width_m: expected an arm narrower"):
        HubParams(radius_m=0.01, arm_width_m=0.02)


# ---------------------------------------------------------------- the hub's drive over time

FPS_HUB = 240.0


def _lagging(truth_rad: np.ndarray, rng, *, refresh_rad: float, noise_rad: float) -> np.ndarray:
    """What a decoder shows of a turning arm: the last refreshed angle, refreshed (to within a random share
    of the change) once the arm has moved on by more than a random threshold near ``refresh_rad``, plus
    white noise. Written from the encoder's behaviour, not from :mod:`pipeline.hub`."""
    shown, held = np.empty_like(truth_rad), truth_rad[0]
    for k, angle in enumerate(truth_rad):
        if abs(angle - held) > refresh_rad * rng.uniform(0.5, 1.5):
            held += (angle - held) * rng.uniform(0.7, 1.0)
        shown[k] = held
    return shown + rng.normal(0.0, noise_rad, truth_rad.shape)


# On a sawtooth of refreshes every ~0.6 deg (each 70-100 % complete) with 0.05 deg noise, a centred fit
# lags by 0.30-0.42 deg at worst; the fit that follows the leading frames by 0.14-0.26 deg (30 draws), 0.45
# to 0.81 of the centred fit's (60 draws): what is left is the refreshes' own shortfall.
LEAD_FOLLOWS_DEG = 0.3
LEAD_SHARE_OF_CENTRED = 0.85
# Without lag (every frame fresh, normal noise of sigma): the 0.9 expectile leads by 0.86 sigma, and the
# spline's own noise adds up to 1.75 sigma (a centred fit's worst frame over 30 draws); measured worst 3.2.
LEAD_BIAS_SIGMAS = 4.0


def test_the_hubs_drive_follows_the_leading_frames_of_a_lagging_decoder(rng):
    """A drive from rest at a random swing, shown by a decoder that holds each refresh: the drive fitted to
    it lags far less than a centred fit; on frames without lag it is not pushed ahead by much more than its
    noise."""
    from scipy.interpolate import make_smoothing_spline

    from pipeline.hub import smooth_drive

    amplitude_rad, frequency_hz = _swing(rng)
    t_s = np.arange(-4, round(0.3 * FPS_HUB)) / FPS_HUB
    hub, _ = _hub(amplitude_rad, frequency_hz)
    truth = np.array([hub(max(t, 0.0)) for t in t_s])
    shown = _lagging(truth, rng, refresh_rad=math.radians(0.6), noise_rad=math.radians(0.05))
    centred = np.abs(np.degrees(make_smoothing_spline(t_s, shown)(t_s) - truth)).max()
    lead = np.abs(np.degrees(smooth_drive(t_s, shown, source="test").angle_rad - truth)).max()
    assert lead < LEAD_FOLLOWS_DEG and lead < LEAD_SHARE_OF_CENTRED * centred
    sigma_rad = math.radians(0.1)
    fresh = truth + rng.normal(0.0, sigma_rad, truth.shape)
    bias = smooth_drive(t_s, fresh, source="test").angle_rad - truth
    assert np.abs(bias).max() < LEAD_BIAS_SIGMAS * sigma_rad


# Five bands of rings, each with its own sawtooth (H.264 refreshes the blocks along the arm at different
# frames; the decoder above drawn apart per band): each band's leading fit, then their mean, lagged by
# 0.14-0.20 deg at worst over 10 draws, 0.51-0.79 of the leading fit of the bands' mean (0.20-0.29); the
# bands' sawtooths averaged before the fit no longer show which frames lead. 0.9 leaves a margin.
BANDS_SHARE_OF_ONE_SERIES = 0.9
BANDS = 5


def test_bands_refreshed_apart_are_each_followed_before_their_mean(rng):
    """A drive shown by five bands whose decoder refreshes each at its own frames: the drive from the bands
    (smooth_drive of (B, F)) lags less than the leading fit of the bands' mean and within LEAD_FOLLOWS_DEG; it
    is the mean of the bands' own drives, its uncertainty their RMS about them and their spread at rest (a
    share of them), and the spread of their drives about their mean (weighted), in quadrature; a band series
    whose length differs from the times is refused."""
    from pipeline.hub import BAND_SPREAD_COVERAGE, FRAME_SCATTER_SHARE, HubError, smooth_drive

    amplitude_rad, frequency_hz = _swing(rng)
    t_s = np.arange(-4, round(0.3 * FPS_HUB)) / FPS_HUB
    hub, _ = _hub(amplitude_rad, frequency_hz)
    truth = np.array([hub(max(t, 0.0)) for t in t_s])
    bands = np.stack(
        [
            _lagging(truth, rng, refresh_rad=math.radians(0.6), noise_rad=math.radians(0.05))
            for _ in range(BANDS)
        ]
    )
    drive = smooth_drive(t_s, bands, source="test")
    worst_deg = np.abs(np.degrees(drive.angle_rad - truth)).max()
    one_series = smooth_drive(t_s, bands.mean(axis=0), source="test").angle_rad
    assert worst_deg < LEAD_FOLLOWS_DEG
    assert worst_deg < BANDS_SHARE_OF_ONE_SERIES * np.abs(np.degrees(one_series - truth)).max()
    each = np.stack([smooth_drive(t_s, band, source="test").angle_rad for band in bands])
    np.testing.assert_allclose(drive.angle_rad, each.mean(axis=0), rtol=0, atol=1e-12)
    # Its uncertainty: the bands' scatter about their fits, their disagreement at rest (before t = 0) and
    # their own drives' disagreement over the clip.
    at_rest = bands[:, t_s < 0].mean(axis=1)
    rest_rad = float(np.std(at_rest))
    scatter_rad = float(np.sqrt(np.mean((bands - each) ** 2)))
    spread_rad = float(np.sqrt(np.mean((each - each.mean(axis=0)) ** 2)))
    assert rest_rad > 0 and spread_rad > 0
    frames_rad = FRAME_SCATTER_SHARE * math.hypot(scatter_rad, rest_rad)
    expanded = math.hypot(frames_rad, BAND_SPREAD_COVERAGE * spread_rad)
    assert drive.sigma_rad == pytest.approx(expanded, rel=1e-12)
    with pytest.raises(HubError, match="one time per frame"):
        smooth_drive(t_s[1:], bands, source="test")


# A clip whose last STALE_TAIL_FRAMES frames no band refreshes (the encoder's end, seen on rendered clips
# at CRF 21-28: 8-10 frames at 0.08 deg a frame) while the arm turns by TAIL_TURN_DEG over them, less than
# the decoder's largest catch-up (a further turn would have been refreshed): the frames' own lag grows to
# that turn plus the hold's own lag (0.8-1.1 deg), the drive carried through them at the rate before lags
# by 0.41-0.51 of it (4 draws); a drive that flattens with them (the fit weighing them less, without the
# carry) lagged by 0.99-1.04 of it.
STALE_TAIL_FRAMES = 9
TAIL_TURN_DEG = (0.4, 0.8)
TAIL_SHARE_OF_LAG = 0.6


def test_a_stale_tail_is_carried_at_the_rate_before_it(rng):
    """Five bands shown by the lagging decoder, none refreshed over the clip's last frames while the arm
    turns (TAIL_TURN_DEG): the drive over those frames does not flatten with them (it lags by well under
    their own lag, TAIL_SHARE_OF_LAG)."""
    from pipeline.hub import smooth_drive

    t_s = np.arange(-4, round(0.3 * FPS_HUB)) / FPS_HUB
    while True:  # a swing that turns by TAIL_TURN_DEG over the tail
        amplitude_rad, frequency_hz = _swing(rng)
        hub, _ = _hub(amplitude_rad, frequency_hz)
        truth = np.array([hub(max(t, 0.0)) for t in t_s])
        turn_deg = abs(math.degrees(truth[-1] - truth[-1 - STALE_TAIL_FRAMES]))
        if TAIL_TURN_DEG[0] < turn_deg < TAIL_TURN_DEG[1]:
            break
    bands = np.stack(
        [
            _lagging(truth, rng, refresh_rad=math.radians(0.6), noise_rad=math.radians(0.05))
            for _ in range(BANDS)
        ]
    )
    held = bands[:, -1 - STALE_TAIL_FRAMES]
    tail = slice(-STALE_TAIL_FRAMES, None)
    bands[:, tail] = held[:, None] + rng.normal(0.0, math.radians(0.05), (BANDS, STALE_TAIL_FRAMES))
    lag_deg = np.abs(np.degrees(bands.mean(axis=0) - truth))[tail].max()
    drive = smooth_drive(t_s, bands, source="test")
    worst_deg = np.abs(np.degrees(drive.angle_rad - truth))[tail].max()
    assert lag_deg > TAIL_TURN_DEG[0] and worst_deg < TAIL_SHARE_OF_LAG * lag_deg


# The pivot's share of the hub's uncertainty: the measured turn of the arm's angle when the pivot is moved
# across the arm, against pivot_sensitivity_rad_per_px's d sum(r^-2) / sum(r^-1) over each band of rings,
# their mean. The dip's centroid weighs its rings only about as their dips' areas (anti-aliased edges, the
# window about it): 3.5 % apart on rendered arms measured as one profile; without the areas' weights (the
# rings' mean of 1 / r) 7 %.
PIVOT_SENSITIVITY_REL = 0.05
PIVOT_OFF_PX = 0.5  # well under the innermost ring's 8 px, where the turn is still d / r


def test_the_hubs_angle_turns_with_its_pivot_as_its_uncertainty_says(spec, rod_reference, rng):
    """A rendered hub (uncompressed) at random angles, measured about a pivot moved half a pixel across the
    arm: the angle turns by the pivot's sensitivity times the move; the drive's uncertainty adds the
    pivot's share to the frames' scatter in quadrature, and has no pivot share where the anchor knows no
    pivot uncertainty."""
    from pipeline.camera import Anchor, pivot_pixel, pixel_size_m
    from pipeline.hub import arm_angle_rad, drive_uncertainty, pivot_sensitivity_rad_per_px
    from pipeline.jobs.synth import driven_scene
    from pipeline.synthetic import SceneParams, frame_times_s, render_whip_video, scene_anchor, scene_camera

    camera = scene_camera()
    anchor = scene_anchor(camera)
    scene = driven_scene(SceneParams(still_frames=1, wall=str(rng.choice(["smooth", "brick", "grass"]))))
    times = frame_times_s(scene, 0.01)
    truth = dict(zip(times, rng.uniform(-np.pi, np.pi, times.size), strict=True))
    frames = render_whip_video(camera, spec, rod_reference, scene, 0.01, hub_angle=truth.__getitem__)
    hub = {"radius_m": scene.hub_radius_m, "arm_m": scene.hub_arm_m}
    sensitivity = pivot_sensitivity_rad_per_px(camera, anchor, radius_m=scene.hub_radius_m)
    pixel_m = pixel_size_m(camera, pivot_pixel(camera, anchor))
    for frame, angle in zip(frames, truth.values(), strict=True):
        across = PIVOT_OFF_PX * pixel_m * np.array([math.sin(angle), -math.cos(angle)])
        moved = Anchor(
            anchor.pivot_board_m + across @ anchor.world_axes_board,
            anchor.world_axes_board,
            anchor.source,
            pivot_sigma_px=PIVOT_OFF_PX,
        )
        turn = math.remainder(
            arm_angle_rad(frame.astype(np.uint8), camera, moved, **hub)
            - arm_angle_rad(frame.astype(np.uint8), camera, anchor, **hub),
            2 * math.pi,
        )
        assert abs(turn) == pytest.approx(sensitivity * PIVOT_OFF_PX, rel=PIVOT_SENSITIVITY_REL)
    scatter_rad = math.radians(rng.uniform(0.05, 0.3))
    total, pivot = drive_uncertainty(scatter_rad, camera, moved, radius_m=scene.hub_radius_m)
    moved_sensitivity = pivot_sensitivity_rad_per_px(camera, moved, radius_m=scene.hub_radius_m)
    assert pivot == pytest.approx(moved_sensitivity * PIVOT_OFF_PX, rel=1e-12)
    assert total == pytest.approx(math.hypot(scatter_rad, pivot), rel=1e-12)
    assert drive_uncertainty(scatter_rad, camera, anchor, radius_m=scene.hub_radius_m) == (scatter_rad, None)


def test_a_drives_uncertainty_must_be_a_finite_angle():
    """BaseDrive's sigma_rad: None or a finite angle >= 0, else refused."""
    from pipeline.records import RecordError

    t_s = np.linspace(0.0, 0.1, 5)
    assert BaseDrive(t_s, np.zeros(5), sigma_rad=0.01).sigma_rad == 0.01
    for bad in (-0.01, math.nan, math.inf):
        with pytest.raises(RecordError, match="sigma_rad"):
            BaseDrive(t_s, np.zeros(5), sigma_rad=bad)


def test_the_rims_centre_weighs_against_the_pivot_by_inverse_variance(rng):
    """combined_anchor: the pivot moved by the rim's offset times sigma_p^2 / (sigma_p^2 + sigma_r^2), its
    sigma sigma_p sigma_r / sqrt(sigma_p^2 + sigma_r^2); a pivot without an uncertainty (the board's,
    pivot_mm) or no rim leaves the anchor as it is."""
    from pipeline.camera import world_to_board
    from pipeline.hub import RimCentre, combined_anchor
    from pipeline.synthetic import scene_anchor, scene_camera

    anchor = replace(scene_anchor(scene_camera()), pivot_sigma_px=rng.uniform(0.1, 0.5))
    rim = RimCentre(rng.normal(0.0, 1e-3, 2), sigma_px=rng.uniform(0.05, 0.5), frames=10)
    pivot_var, rim_var = anchor.pivot_sigma_px**2, rim.sigma_px**2
    combined = combined_anchor(anchor, rim)
    moved_m = (combined.pivot_board_m - anchor.pivot_board_m) @ anchor.world_axes_board.T
    np.testing.assert_allclose(moved_m, rim.offset_m * pivot_var / (pivot_var + rim_var), rtol=1e-12)
    assert combined.pivot_sigma_px == pytest.approx(math.sqrt(pivot_var * rim_var / (pivot_var + rim_var)))
    np.testing.assert_array_equal(world_to_board(combined, np.zeros((1, 2)))[0], combined.pivot_board_m)
    board = replace(anchor, pivot_sigma_px=None)
    assert combined_anchor(board, rim) is board
    assert combined_anchor(anchor, None) is anchor


# The hub's centre from its rim (pipeline.hub.rim_centre) on 72 rendered clips of benchmarks/bench_hub.py:
# within 0.10 px of the disc's centre at CRF 18-20 (0.036 px RMS per axis). Combined with a pivot 0.3 px off
# whose sigma is 0.3 px, the rim weighs about 0.97 (its sigma ~0.055 px), so the combined centre is within
# 0.10 + 0.03 x 0.3 = 0.11 px of the truth: 0.15 px allows the band's worst clip and a margin (measured:
# 0.09 px worst, 0.04 median). The drive about it, per band of rings: worst frame 0.57 deg over 33 clips of
# four seeds (2 beyond half a degree; one profile over all rings: 0.64, 5 beyond), median 0.27; HUB_LAGS_DEG
# holds on this one.
RIM_CENTRE_PX = 0.15
RIM_PIVOT_OFF_PX = 0.3  # what the pivot from the whip's motion is known to


@pytest.mark.slow
def test_the_hubs_rim_corrects_a_pivot_known_to_its_uncertainty(spec, rod_reference, rng, tmp_path):
    """A rendered driven hub at CRF <= 20, the pivot given 0.3 px off in a random direction with that sigma:
    the pivot combined with the rim's centre is within RIM_CENTRE_PX of the disc's centre, and the drive
    measured about it (hub_drive) within half a degree of the truth in every frame; its uncertainty's
    pivot share is the combined centre's sigma times the pivot's sensitivity."""
    from pipeline.camera import pivot_pixel, pixel_size_m
    from pipeline.hub import combined_anchor, hub_drive, pivot_sensitivity_rad_per_px, rim_centre
    from pipeline.jobs.synth import driven_scene
    from pipeline.synthetic import SceneParams, frame_times_s, render_whip_video, scene_anchor, scene_camera
    from pipeline.video import FrameReader, write_video

    camera = scene_camera()
    anchor = scene_anchor(camera)
    wall = str(rng.choice(["smooth", "brick", "gravel", "coffee", "grass"]))
    scene = driven_scene(
        SceneParams(seed=int(rng.integers(1000)), still_frames=4, exposure_s=2e-4, blur_samples=2, wall=wall)
    )
    amplitude_rad, frequency_hz = _swing(rng)
    angle, _ = _hub(amplitude_rad, frequency_hz)

    def drive(t_s: float) -> float:
        return angle(max(t_s, 0.0))  # at rest before release

    duration_s = 0.15
    video = tmp_path / "hub.mp4"
    frames = render_whip_video(camera, spec, rod_reference, scene, duration_s, hub_angle=drive)
    write_video(video, frames, scene.fps, crf=int(rng.integers(18, 21)))
    t_s = frame_times_s(scene, duration_s)
    pixel_m = pixel_size_m(camera, pivot_pixel(camera, anchor))
    direction = rng.uniform(0.0, 2 * math.pi)
    off_m = RIM_PIVOT_OFF_PX * pixel_m * np.array([math.cos(direction), math.sin(direction)])
    given = replace(
        anchor, pivot_board_m=anchor.pivot_board_m + off_m @ anchor.world_axes_board, pivot_sigma_px=0.3
    )
    decoded = list(FrameReader(video, pixel_format="gray"))
    combined = combined_anchor(given, rim_centre(decoded, camera, given, radius_m=scene.hub_radius_m))
    assert np.hypot(*(pivot_pixel(camera, combined) - pivot_pixel(camera, anchor))) < RIM_CENTRE_PX
    measured = hub_drive(
        decoded, t_s, camera, given, radius_m=scene.hub_radius_m, arm_m=scene.hub_arm_m, source="test"
    )
    truth_rad = np.array([drive(t) for t in t_s])
    assert np.degrees(np.abs(measured.angle_rad - truth_rad)).max() < HUB_LAGS_DEG
    sensitivity = pivot_sensitivity_rad_per_px(camera, combined, radius_m=scene.hub_radius_m)
    assert measured.pivot_sigma_rad == pytest.approx(combined.pivot_sigma_px * sensitivity, rel=1e-12)


def _report_base_sentence(drive: dict) -> str:
    from pipeline.records import FitResult
    from pipeline.report.sections import _start_blocks

    fit = FitResult(
        29,
        1.0,
        0.0,
        (-0.1, 0.1),
        1.0,
        0.0,
        0.0,
        0.0,
        1e-3,
        1.0,
        1.0,
        1.0,
        10,
        10,
        "ok",
        True,
        1,
        0.1,
        0.0,
        base="driven",
        drive_source=str(drive.get("source", "")),
    )
    ((kind, text), *_) = _start_blocks([fit], drive)
    assert kind == "p"
    return text[text.index("Base:") :]


def test_the_reports_base_sentence_gives_the_drives_uncertainty():
    """The report's "Base:" sentence: a hub's drive's standard uncertainty and the pivot's share, in degrees;
    beyond half a degree it says the drive is uncertain by more than that; none said where none is known."""
    source = "the hub's arm in the footage (hub_drive.csv)"
    within = _report_base_sentence({"source": source, "sigma_deg": 0.31, "pivot_sigma_deg": 0.22})
    assert "standard uncertainty 0.31°" in within and "0.22° from where the pivot is" in within
    assert "half degree" not in within
    beyond = _report_base_sentence({"source": source, "sigma_deg": 1.26, "pivot_sigma_deg": 1.23})
    assert "standard uncertainty 1.26°" in beyond and "uncertain by more than 0.5°" in beyond
    board = _report_base_sentence({"source": source, "sigma_deg": 0.2, "pivot_sigma_deg": None})
    assert "standard uncertainty 0.20°" in board and "pivot" not in board
    encoder = _report_base_sentence({"source": "encoder.csv", "sigma_deg": None, "pivot_sigma_deg": None})
    assert "uncertainty" not in encoder


# ---------------------------------------------------------------- rendered footage, through the pipeline

# A 1280x720 clip of 0.3 s at 240 fps (2.2 mm a pixel) of the driven rod: tracked to ~0.3 mm at stations
# 1-9 in flight; at 29R the chain is within 3 % of the clamped rod (above), and the fit from the hub's
# drive found 1.021, so K_theta within 5 %.
RENDERED_K_THETA_REL = 0.05
# The hub's drive on H.264 footage at CRF 20 (whip synth's): a slowly turning arm's decoded image lags the
# truth in a sawtooth (the encoder refreshes its blocks only once the change outgrows the quantiser), which a
# fit centred on the frames followed by up to 0.43 deg over 9 rendered clips at CRF 18-20 (0.6 on this one);
# the fit that follows the leading frames (pipeline.hub.smooth_drive), per band of rings, kept within 0.43
# over 33 clips at CRF 18-20 of four seeds (one profile over all rings: 0.49). At 21-24 up to 0.82, at
# 25-28 up to 1.26 (benchmarks/bench_hub.py's scenes, exact pivot).
HUB_LAGS_DEG = 0.5
RENDERED_S = 0.3
CSV_DIGITS_REL = 1e-7  # the station table's codec writes about 9 significant digits (1.4e-8 seen)


@pytest.fixture(scope="module")
def driven_clip(tmp_path_factory, spec):
    """``whip synth``'s job renders the driven rod at a random swing (its hub and the hub's arm drawn, the
    encoder CSV beside the video), and ``whip process`` measures the hub and fits 29R to it, once for the
    module's tests: (video, camera.json, whip.toml, reference, scene, outcome)."""
    pytest.importorskip("elastica")
    from pipeline import storage
    from pipeline.camera_json import camera_to_json
    from pipeline.jobs.process import ProcessJob, run_process
    from pipeline.jobs.synth import SynthJob, driven_scene, run_synth
    from pipeline.reference import ReferenceParams
    from pipeline.synthetic import SceneParams, scene_camera

    rng = np.random.default_rng(TEST_SEED)
    root = tmp_path_factory.mktemp("driven")
    amplitude_rad, frequency_hz = _swing(rng)
    size = (1280, 720)
    reference = ReferenceParams(
        output_rate_hz=2400.0,
        elements=30,
        max_time_step_s=5e-5,
        backend="pyelastica",
        base="driven",
        drive_amplitude_deg=math.degrees(amplitude_rad),
        drive_frequency_hz=frequency_hz,
    )
    # A short exposure needs few blur sub-samples: the render is most of this fixture's time.
    scene = driven_scene(
        SceneParams(seed=int(rng.integers(1000)), still_frames=4, exposure_s=2e-4, blur_samples=2)
    )
    video = root / "driven.mp4"
    run_synth(SynthJob(video, None, RENDERED_S, scene, reference, size, cache_dir=root / "cache"), Config())
    camera_path = root / "camera.json"
    storage.write_json(camera_path, camera_to_json(scene_camera(image_size=size)))
    toml = root / "whip.toml"
    toml.write_text(
        '[simulation]\ndamping = "off"\nbase = "driven"\n'
        f'[fit]\norders = [29]\nwindow_s = {RENDERED_S}\ndrive = "hub"\n'
        f"[hub]\nradius_m = {scene.hub_radius_m}\narm_width_m = {scene.hub_arm_m}\n"
    )
    job = ProcessJob(video, camera_path, results_dir=root / "out", recording=False, config_file=toml)
    outcome = run_process(job, load_config(toml))
    return video, camera_path, toml, reference, scene, outcome


@pytest.mark.slow
def test_a_rendered_driven_swing_is_fitted_through_whip_process(driven_clip, spec):
    """``whip process`` with ``drive = "hub"``: the hub's arm measured over the tracked frames gives the base
    angle within half a degree of the truth in every frame, written to hub_drive.csv; the driven fit
    following it finds K_theta = 1 within 5 %; the fit, the report and the manifest say where the drive came
    from, and a second run takes every stage from the cache."""
    from pipeline import storage
    from pipeline.hub import FRAME_SCATTER_SHARE
    from pipeline.jobs.drive import HUB_COLUMNS, HUB_SIGMA_COLUMNS
    from pipeline.jobs.layout import ResultsDir, truth_files
    from pipeline.jobs.process import ProcessJob, run_process
    from pipeline.jobs.synth import encoder_file
    from pipeline.reference import base_angle_rad

    video, camera_path, toml, reference, _, outcome = driven_clip
    results = ResultsDir(outcome.results_dir)
    drive = storage.read_table(results.hub_drive)
    # Against the truth at each frame's true time: the tracker's release instant is its own estimate.
    truth = storage.read_table(truth_files(video)[0]).drop_duplicates("frame").sort_values("frame")
    assert np.array_equal(drive.frame, truth.frame)  # every frame, in order
    error_deg = np.degrees(drive.angle_rad - base_angle_rad(spec, reference, truth.t_s.to_numpy()))
    assert np.abs(error_deg).max() < HUB_LAGS_DEG
    encoder = storage.read_table(encoder_file(video))
    after = truth.t_s.to_numpy() >= 0
    np.testing.assert_allclose(
        np.interp(truth.t_s.to_numpy()[after], encoder.t_s, encoder.angle_deg),
        drive.angle_deg.to_numpy()[after],
        atol=HUB_LAGS_DEG,
    )
    (fit,) = outcome.fits
    assert fit.base == "driven" and fit.order == 29
    assert fit.k_theta == pytest.approx(1.0, rel=RENDERED_K_THETA_REL)
    assert "hub_drive.csv" in fit.drive_source
    assert "hub_drive.csv" in results.report_markdown.read_text()
    document = storage.read_table(results.hub_drive)
    assert set(document.columns) >= {*HUB_COLUMNS, *HUB_SIGMA_COLUMNS}
    # The drive's uncertainty: at least a share of the bands' frames' RMS about their own fits (the pivot is
    # the board's, its uncertainty unknown). The CSV holds the bands' mean (measured_rad) and the fits'
    # mean (angle_rad), whose difference is the mean of the bands' residuals: its RMS is at most theirs
    # (Cauchy-Schwarz).
    sigma_rad = float(document.sigma_rad.iloc[0])
    np.testing.assert_allclose(document.sigma_rad, sigma_rad, rtol=0)  # one value in every row
    scatter_rad = np.sqrt(np.mean((document.measured_rad - document.angle_rad) ** 2))
    assert 0 < FRAME_SCATTER_SHARE * scatter_rad <= sigma_rad * (1 + CSV_DIGITS_REL)
    assert document.pivot_sigma_rad.isna().all()
    manifest = json.loads(results.manifest.read_text())
    assert "hub" in manifest["stage_keys"] and "hub_drive.csv" in manifest["drive"]["source"]
    assert manifest["drive"]["sigma_deg"] == pytest.approx(math.degrees(sigma_rad), rel=CSV_DIGITS_REL)
    again = run_process(
        ProcessJob(video, camera_path, results_dir=results.root, recording=False, config_file=toml),
        load_config(toml),
    )
    assert again.cache_hits == {stage: True for stage in ("calibrate", "track", "hub", "fit", "report")}


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("whip: error: ") and "\n" not in err, err
    return err


@pytest.mark.slow
def test_a_hub_that_cannot_be_measured_is_said_in_one_line(driven_clip, tmp_path, capsys, rng):
    """No hub geometry with ``drive = "hub"``: refused at load, saying what to set. A frame where no arm is
    seen (the hub painted over in one random frame after release): ``whip fit`` names the frame and what to
    set, exits 1, and writes neither the drive nor any fit."""
    import cv2

    from pipeline import storage
    from pipeline.camera import world_to_pixel
    from pipeline.camera_json import anchor_from_json
    from pipeline.cli import main
    from pipeline.jobs.calibrate import load_camera
    from pipeline.jobs.layout import ResultsDir
    from pipeline.video import FrameReader, write_video

    video, _, toml, _, scene, outcome = driven_clip
    source = ResultsDir(outcome.results_dir)
    bare = tmp_path / "bare.toml"
    bare.write_text('[simulation]\nbase = "driven"\n[fit]\ndrive = "hub"\n')
    assert main(["fit", str(source.root), "--config", str(bare)]) == 1
    assert "set [hub] radius_m and arm_width_m" in _one_error_line(capsys)

    results = ResultsDir(tmp_path / "copy")
    results.root.mkdir()
    for name in ("tracks", "camera", "anchor"):
        storage.write_bytes(getattr(results, name), getattr(source, name).read_bytes())
    camera = load_camera(source.camera)
    anchor = anchor_from_json(json.loads(source.anchor.read_text()))
    centre, rim = world_to_pixel(camera, anchor, np.array([[0.0, 0.0], [scene.hub_radius_m, 0.0]]))
    radius_px = int(np.ceil(np.hypot(*(rim - centre)))) + 2
    frames = [frame.copy() for frame in FrameReader(video)]
    blank = int(rng.integers(scene.still_frames + 1, len(frames)))
    cv2.circle(frames[blank], tuple(round(c) for c in centre), radius_px, scene.hub_bgr, -1)
    painted = tmp_path / "painted.mp4"
    write_video(painted, frames, scene.fps)
    info = json.loads(source.track_info.read_text())
    info["video"]["path"] = str(painted)
    storage.write_json(results.track_info, info)
    assert main(["fit", str(results.root), "--config", str(toml)]) == 1
    message = _one_error_line(capsys)
    assert f"frame {blank}: no arm on the hub" in message and "check [hub] radius_m" in message
    assert not results.hub_drive.exists() and not results.fits_dir.exists()


# The drive gate's failing side: a drive this uncertain moves K_theta at 29R by far more than 5 %
# on the rendered clip (0.2 deg moved it by 2.2 %, about linearly), while the clip's own drive (within
# HUB_LAGS_DEG of the truth) passes.
UNRELIABLE_DRIVE_DEG = 5.0


@pytest.mark.slow
def test_a_driven_fits_drive_uncertainty_is_gated(driven_clip, spec):
    """The drive gate on the rendered driven swing: its hub's drive (within half a degree of the truth)
    moves K_theta by less than the driven target's 5 % under a one-sigma offset or scale, so the gate
    passes and the run is reliable; the same fit with the drive's uncertainty at UNRELIABLE_DRIVE_DEG
    fails it, with a one-line reason, and the verdict is then unreliable."""
    from pipeline.fit_drive import drive_shift, offset_drive, scaled_drive
    from pipeline.gates import DRIVEN_K_THETA_SHARE, drive_check, verdict
    from pipeline.jobs.drive import read_hub_drive
    from pipeline.jobs.fit import read_tracks
    from pipeline.jobs.layout import ResultsDir

    _, _, toml, _, _, outcome = driven_clip
    (gate,) = [check for check in outcome.verdict.checks if check.name == "drive"]
    assert gate.passed and outcome.verdict.reliable, gate.message
    results = ResultsDir(outcome.results_dir)
    config = load_config(toml)
    drive = read_hub_drive(results)
    (fit,) = outcome.fits
    assert 0 < gate.value <= math.log10(1.0 + DRIVEN_K_THETA_SHARE)
    sigma_rad = math.radians(UNRELIABLE_DRIVE_DEG)
    # The two ways the drive is changed: every angle sigma off, and the largest excursion sigma off.
    np.testing.assert_allclose(np.abs(offset_drive(drive, sigma_rad).angle_rad - drive.angle_rad), sigma_rad)
    excursion = drive.angle_rad - np.interp(0.0, drive.t_s, drive.angle_rad)
    grown = scaled_drive(drive, sigma_rad).angle_rad - drive.angle_rad
    assert np.abs(grown).max() == pytest.approx(sigma_rad, rel=1e-12)
    np.testing.assert_allclose(grown, excursion * sigma_rad / np.abs(excursion).max(), atol=1e-15)
    observations = read_tracks(results, config.whip.length_m)
    shift = drive_shift(
        config.whip, observations, config.simulation, config.fit, fit, replace(drive, sigma_rad=sigma_rad)
    )
    assert shift is not None and shift.sigma_rad == sigma_rad
    failed = drive_check(fit, shift.log10_k_theta, shift.sigma_rad)
    assert not failed.passed and "\n" not in failed.message
    assert "moves K_theta by" in failed.message and "measure the base better" in failed.message
    assert failed.value > math.log10(1.0 + DRIVEN_K_THETA_SHARE)
    judged = verdict([], [failed], fit.order)
    assert not judged.reliable and judged.failed == (failed,)


def test_a_drive_known_worse_than_half_a_degree_is_said_in_one_line(rng):
    """The drive's accuracy check: said (advisory, never deciding) when twice the drive's standard
    uncertainty exceeds the half degree a base angle is held to, in one line naming the encoder's file and
    less compression, or the board's pivot when the pivot's share alone exceeds it; passed within it."""
    from pipeline.gates import DRIVE_COVERAGE_SIGMAS, DRIVE_TARGET_DEG, drive_accuracy_check, verdict

    limit_rad = math.radians(DRIVE_TARGET_DEG) / DRIVE_COVERAGE_SIGMAS
    within = drive_accuracy_check(rng.uniform(0.05, 0.99) * limit_rad, None)
    assert within.passed and within.advisory
    sigma_rad = rng.uniform(1.01, 4.0) * limit_rad
    said = drive_accuracy_check(sigma_rad, rng.uniform(0.0, 0.99) * limit_rad)
    assert not said.passed and said.advisory and "\n" not in said.message
    assert said.value == pytest.approx(DRIVE_COVERAGE_SIGMAS * math.degrees(sigma_rad), rel=1e-12)
    assert "[fit] encoder_csv" in said.message and "compressed less" in said.message
    pivot = drive_accuracy_check(sigma_rad, rng.uniform(1.01, sigma_rad / limit_rad) * limit_rad)
    assert not pivot.passed and "pivot_mm" in pivot.message and "[fit] encoder_csv" in pivot.message
    judged = verdict([], [said], 29)
    assert judged.reliable and judged.notes == (said,)


# The fixture's clip compressed again at the top of bench_hub's range (CRF 28): its drive's stated
# uncertainty then exceeds the half degree (bench_hub's clips at CRF 25-28: median sigma about 0.5 deg).
RECOMPRESSED_CRF = 28


@pytest.mark.slow
def test_a_compressed_hubs_drive_says_it_cannot_give_half_a_degree(driven_clip, spec, tmp_path):
    """``whip process``'s verdict on the rendered driven swing carries the drive's accuracy check, at twice
    the drive's stated uncertainty, among the notes it prints when over half a degree. The same clip
    compressed again at RECOMPRESSED_CRF: the hub's drive states an uncertainty whose 95 % bound exceeds half
    a degree, its worst frame against the truth is within that bound, and the check says so in one line
    naming the encoder's file."""
    from pipeline import storage
    from pipeline.gates import DRIVE_COVERAGE_SIGMAS, DRIVE_TARGET_DEG, drive_accuracy_check
    from pipeline.jobs.drive import measure_hub
    from pipeline.jobs.layout import ResultsDir, truth_files
    from pipeline.reference import base_angle_rad
    from pipeline.video import FrameReader, write_video

    video, _, toml, reference, scene, outcome = driven_clip
    (check,) = [c for c in outcome.verdict.checks if c.name == "drive_accuracy"]
    source = ResultsDir(outcome.results_dir)
    sigma_deg = math.degrees(float(storage.read_table(source.hub_drive).sigma_rad.iloc[0]))
    assert check.value == pytest.approx(DRIVE_COVERAGE_SIGMAS * sigma_deg, rel=1e-12)
    assert check.advisory and check.passed == (check.value <= DRIVE_TARGET_DEG)
    assert (check in outcome.verdict.notes) == (not check.passed)  # whip process says it

    results = ResultsDir(tmp_path / "compressed")
    results.root.mkdir()
    for name in ("tracks", "camera", "anchor"):
        storage.write_bytes(getattr(results, name), getattr(source, name).read_bytes())
    compressed = tmp_path / "compressed.mp4"
    write_video(compressed, FrameReader(video), scene.fps, crf=RECOMPRESSED_CRF)
    info = json.loads(source.track_info.read_text())
    info["video"]["path"] = str(compressed)
    storage.write_json(results.track_info, info)
    drive = measure_hub(results, load_config(toml))
    assert drive.sigma_rad is not None
    said = drive_accuracy_check(drive.sigma_rad, drive.pivot_sigma_rad)
    assert not said.passed and "\n" not in said.message and "[fit] encoder_csv" in said.message
    truth = storage.read_table(truth_files(video)[0]).drop_duplicates("frame").sort_values("frame")
    tracked = storage.read_table(results.hub_drive)
    assert np.array_equal(tracked.frame, truth.frame)
    error_rad = tracked.angle_rad.to_numpy() - base_angle_rad(spec, reference, truth.t_s.to_numpy())
    assert np.abs(error_rad).max() <= DRIVE_COVERAGE_SIGMAS * drive.sigma_rad
