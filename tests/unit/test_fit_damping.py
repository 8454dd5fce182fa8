"""Damping from data: the damping scale fitted with K_theta, its interval and correlation, the
Kelvin-Voigt law, and an unidentifiable damping reported as such."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.config import DAMPING_LAWS, KELVIN_VOIGT_UNIT_S, FitParams, SimulationParams
from pipeline.fit_one import fit_order
from pipeline.records import FitResult, StationTracks, default_station_s_m
from tests.numpy_prbm import NumpyPrbm

FPS = 240.0
S_M = default_station_s_m(1.0)
NOISE_M = 1e-3
# The truth is the model itself (written independently) with white noise: the 95 % Gauss-Newton interval
# is then a fair interval; three of its half-widths (99.7 %) keep a seeded test from failing by luck.
HALF_WIDTHS = 3.0


def _tracks(truth: NumpyPrbm, rng, duration_s: float = 1.0) -> StationTracks:
    t_s = np.arange(1, round(duration_s * FPS) + 1) / FPS
    stations = np.array([truth.stations(x[: truth.n], S_M) for x in truth.simulate(t_s)])
    return StationTracks(t_s, S_M, stations + rng.normal(0.0, NOISE_M, stations.shape))


def _within(value: float, centre: float, interval: tuple[float, float]) -> bool:
    half = (interval[1] - interval[0]) / 2
    return abs(value - centre) <= HALF_WIDTHS * half


def test_eq12_scale_and_k_theta_fitted_together_with_their_intervals(spec, rng):
    """An independent PRBM with Eq. 12 damping at a random scale: both recovered, inside their intervals,
    with the (negative: more damping, less stiffness) correlation the trade between them gives."""
    order = int(rng.choice([4, 9]))
    k_theta, scale = 10 ** rng.uniform(-0.5, 0.0), rng.uniform(0.5, 3.0)
    tracks = _tracks(NumpyPrbm(order, k_theta, damping_scale=scale), rng)
    params = FitParams(fit_damping=True, start="ideal")
    fit = fit_order(spec, order, tracks, SimulationParams(damping="eq12"), params)
    assert fit.success and fit.damping == "eq12" and fit.damping_identifiable
    assert _within(math.log10(k_theta), fit.log10_k_theta, fit.interval_log10)
    assert _within(scale, fit.damping_scale, fit.damping_interval)
    assert fit.damping_interval[0] < scale * 1.05 and fit.damping_interval[1] > scale * 0.95
    assert -1.0 < fit.correlation < 0.0
    # The JSON document keeps the interval and correlation.
    again = FitResult.from_json(json.loads(json.dumps(fit.to_json())))
    assert (
        again.damping_interval == pytest.approx(fit.damping_interval) and again.correlation == fit.correlation
    )


def test_kelvin_voigt_beta_is_always_fitted_and_recovered(spec, rng):
    """c_j = beta K_j on every joint (the truth's joints all have the same K, so one coefficient)."""
    order = 9
    k_theta, beta_s = 10 ** rng.uniform(-0.7, 0.0), rng.uniform(0.5e-3, 3e-3)
    truth = NumpyPrbm(order, k_theta)
    truth.damping = beta_s * truth.stiffness
    tracks = _tracks(truth, rng)
    # fit_damping is off: Kelvin-Voigt has no coefficient of its own, so its beta is fitted anyway.
    fit = fit_order(spec, order, tracks, SimulationParams(damping="kelvin-voigt"), FitParams(start="ideal"))
    assert DAMPING_LAWS["kelvin-voigt"].always_fitted and fit.damping_identifiable
    beta_fitted_s = fit.damping_scale * KELVIN_VOIGT_UNIT_S
    assert beta_fitted_s == pytest.approx(beta_s, rel=0.1)  # 1 mm noise: a standard error of ~2 %
    assert fit.k_theta == pytest.approx(k_theta, rel=0.02)
    assert _within(beta_s / KELVIN_VOIGT_UNIT_S, fit.damping_scale, fit.damping_interval)


def test_a_damping_the_data_cannot_see_is_reported_unbounded_and_flagged(spec, rng):
    """A whip so soft that it falls as a free chain: Eq. 12's c = eta sqrt(K m) is then too small for any
    allowed scale to change the motion, so the objective is flat along the damping."""
    truth = NumpyPrbm(4, 1e-6)
    tracks = _tracks(truth, rng, duration_s=0.5)
    params = FitParams(fit_damping=True, start="ideal", window_s=0.5)
    fit = fit_order(spec, 4, tracks, SimulationParams(damping="eq12"), params, strict=False)
    assert not fit.damping_identifiable
    assert fit.damping_interval == (-math.inf, math.inf) and math.isnan(fit.correlation)
    assert any("do not pin the damping down" in note for note in fit.notes)
    again = FitResult.from_json(json.loads(json.dumps(fit.to_json())))
    assert again.damping_interval == (-math.inf, math.inf) and not again.damping_identifiable


def test_a_law_that_is_off_has_no_damping_to_fit(spec, rng):
    tracks = _tracks(NumpyPrbm(4, 0.3), rng, duration_s=0.5)
    params = FitParams(fit_damping=True, start="ideal", window_s=0.5)
    fit = fit_order(spec, 4, tracks, SimulationParams(damping="off"), params)
    assert fit.k_theta == pytest.approx(0.3, rel=0.02)
    assert all(math.isnan(v) for v in fit.damping_interval) and fit.damping_identifiable
