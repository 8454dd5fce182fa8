"""Sweeps over orders: failures flagged, not raised; worker processes give the serial answer."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np
import pytest

from pipeline.config import FitParams, SimulationParams
from pipeline.fit import SUCCESS_STATUSES, sweep
from pipeline.prbm import build_model
from pipeline.records import StationTracks, default_station_s_m
from pipeline.simulate import simulate

NOISE_M = 0.001  # 1 mm Gaussian noise on every station, a camera's typical error
FPS = 120.0


def observed(spec, order, k_theta, rng, *, duration_s=1.0, damping="eq12"):
    t_s = np.arange(1, int(duration_s * FPS) + 1) / FPS
    truth = simulate(build_model(spec, order, damping=damping), k_theta, t_s).stations_m
    noisy = truth + rng.normal(0.0, NOISE_M, truth.shape)
    return StationTracks(t_s, default_station_s_m(spec.length_m), noisy)


def test_sweep_flags_failures_instead_of_raising(spec, rng):
    observations = observed(spec, 1, 1e-2, rng, duration_s=0.3)
    params = FitParams(orders=(1, 4), max_iter=1)
    results = sweep(spec, observations, SimulationParams(), params)
    assert [r.order for r in results] == [1, 4]
    # One iteration is too few for 4R from the grid's best point (1R may already stop on the step test).
    assert not results[1].success and results[1].status == "Maximum_Iterations_Exceeded"
    assert all(r.success == (r.status in SUCCESS_STATUSES) for r in results)


def test_sweep_in_worker_processes_matches_serial(spec, rng):
    observations = observed(spec, 1, 1e-2, rng, duration_s=0.3)
    params = FitParams(orders=(1, 2))
    serial = sweep(spec, observations, SimulationParams(), params)
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as executor:
        parallel = sweep(spec, observations, SimulationParams(), params, executor=executor)
    for a, b in zip(serial, parallel, strict=True):
        assert a.order == b.order
        assert a.log10_k_theta == pytest.approx(b.log10_k_theta, abs=1e-9)
