"""A driven base: the model, the simulation following a drive, the fit from an encoder or the footage,
and a bad encoder said in one line.

A free whip is also a driven one: driven by its own base link's motion, the other links must move as
they do free. The truth here is the independent numpy PRBM swinging freely, its base angle the drive.
"""

from __future__ import annotations

import math
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from pipeline.config import Config, FitParams, SimulationParams
from pipeline.fit import fit_order
from pipeline.jobs.fit import base_drive_of
from pipeline.kinematics import DriveError, base_angle_from_stations
from pipeline.prbm import build_model
from pipeline.records import BaseDrive, StationTracks, default_station_s_m
from pipeline.simulate import simulate
from tests.numpy_prbm import NumpyPrbm

S_M = default_station_s_m(1.0)
FPS = 240.0
ENCODER_HZ = 1000.0
EQUATIONS = 1e-9  # two evaluations of the same equations: rounding only


@pytest.mark.parametrize("damping", ["off", "eq12", "kelvin-voigt"])
def test_driven_equations_are_the_free_ones_at_the_free_base_acceleration(spec, rng, damping):
    """ODE and Newton-Euler DAE: given the base acceleration the free model has, the driven model gives
    every other joint the free model's acceleration."""
    order = int(rng.integers(1, 30))
    free, driven = (
        build_model(spec, order, damping=damping),
        build_model(spec, order, damping=damping, base="driven"),
    )
    n = order + 1
    x, p = rng.normal(0.0, 0.5, 2 * n), [rng.uniform(-2, 1), rng.uniform(0.1, 3)]
    f = np.asarray(free.ode(x, p)).ravel()
    np.testing.assert_allclose(
        np.asarray(driven.ode(x, p, f[n])).ravel(), f, atol=EQUATIONS * np.abs(f).max()
    )
    z = ca.SX.sym("z", free.n_algebraic)

    def accelerations(model, *u):
        ode, alg = model.dae(x, z, p, *u)
        function = ca.Function("f", [z], [alg, ca.jacobian(alg, z), ode])
        residual, jacobian, _ = function(np.zeros(free.n_algebraic))
        solved = -np.linalg.solve(np.asarray(jacobian), np.asarray(residual).ravel())
        return np.asarray(function(solved)[2]).ravel()

    a = accelerations(free)
    np.testing.assert_allclose(accelerations(driven, a[n]), a, atol=EQUATIONS * np.abs(a).max())


def _free_truth(
    order: int, k_theta: float, duration_s: float, rate_hz: float
) -> tuple[NumpyPrbm, np.ndarray]:
    truth = NumpyPrbm(order, k_theta)
    t_s = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    return truth, np.vstack([np.zeros(2 * truth.n), truth.simulate(t_s[1:])])


# The drive reaches the integrator as a Chebyshev series of the drive's spline; its base rate then
# differs by a few mrad/s from the truth's, which moves the rest of the whip by 0.07 to 0.45 mm over 0.5 s
# (measured; more for a softer whip, whose base moves faster): below a camera's millimetre.
DRIVEN_FOLLOWS_M = 6e-4


def test_a_driven_model_moves_as_the_free_whip_whose_base_drives_it(spec, rng):
    order, k_theta = 9, 10 ** rng.uniform(-1.0, 0.0)
    truth, states = _free_truth(order, k_theta, 0.5, ENCODER_HZ)
    t_s = np.arange(states.shape[0]) / ENCODER_HZ
    drive = BaseDrive(t_s, states[:, 0], "the free truth")
    frames = t_s[4::4]
    model = build_model(spec, order, damping="off", base="driven")
    driven = simulate(
        model, k_theta, frames, params=SimulationParams(damping="off", base="driven"), drive=drive
    )
    expected = np.array([truth.stations(x[: truth.n], S_M) for x in states[4::4]])
    assert np.abs(driven.stations_m - expected).max() < DRIVEN_FOLLOWS_M
    np.testing.assert_allclose(driven.angles_rad[:, 0], states[4::4, 0], atol=1e-5)


def _tracks(truth: NumpyPrbm, states: np.ndarray, rng, noise_m: float) -> StationTracks:
    """Frames at 240 fps from encoder-rate states, 12 still frames before release, Gaussian noise."""
    t_encoder = np.arange(states.shape[0]) / ENCODER_HZ
    t_frames = np.arange(1, int(t_encoder[-1] * FPS) + 1) / FPS
    index = np.searchsorted(t_encoder, t_frames - 1e-12)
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
    """The encoder's angles (a CSV in degrees at 1 kHz) drive the model: K_theta within 5 %."""
    order, k_theta = 9, 10 ** rng.uniform(-0.5, 0.5)
    truth, states = _free_truth(order, k_theta, 0.6, ENCODER_HZ)
    tracks = _tracks(truth, states, rng, noise_m=5e-4)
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
