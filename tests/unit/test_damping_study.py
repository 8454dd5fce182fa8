"""The damping-law study: every order under every law on the same tracks, and the law the data prefer."""

from __future__ import annotations

import json

import numpy as np

from pipeline.config import FitParams, SimulationParams
from pipeline.fit import damping_study
from pipeline.records import DampingStudy, StationTracks, default_station_s_m
from pipeline.report.damping import convergence, finding
from tests.numpy_prbm import NumpyPrbm

FPS = 240.0
S_M = default_station_s_m(1.0)


def _kelvin_voigt_truth(rng, order: int = 9) -> tuple[StationTracks, float, float]:
    """An independent PRBM whose joints damp as c = beta K, 1 mm noise, 1 s at 240 fps."""
    k_theta, beta_s = 10 ** rng.uniform(-0.5, 0.0), rng.uniform(2e-3, 4e-3)
    truth = NumpyPrbm(order, k_theta)
    truth.damping = beta_s * truth.stiffness
    t_s = np.arange(1, 241) / FPS
    stations = np.array([truth.stations(x[: truth.n], S_M) for x in truth.simulate(t_s)])
    return StationTracks(t_s, S_M, stations + rng.normal(0.0, 1e-3, stations.shape)), k_theta, beta_s


def test_the_study_prefers_the_law_the_whip_damps_by(spec, rng):
    """On Kelvin-Voigt footage the held-out error picks Kelvin-Voigt over Eq. 12 at its printed
    coefficient and over no damping, and the study survives its JSON round trip."""
    tracks, _, _ = _kelvin_voigt_truth(rng)
    params = FitParams(orders=(4, 9), start="ideal", study_laws=("eq12", "kelvin-voigt", "off"))
    study = damping_study(spec, tracks, SimulationParams(), params)
    assert {(fit.damping, fit.order) for fit in study.fits} == {
        (law, order) for law in params.study_laws for order in params.orders
    }
    assert all(np.isfinite(fit.holdout_rms_m) for fit in study.fits)
    assert study.preferred_law == "kelvin-voigt"
    # At the truth's own order the preferred law predicts to the noise: 1 mm per coordinate, 1.4 mm in 2-D.
    nine = {fit.damping: fit for fit in study.fits if fit.order == 9}
    assert nine["kelvin-voigt"].holdout_rms_m < 2e-3
    assert study.holdout_rms_m("off") > 1.5 * study.holdout_rms_m("kelvin-voigt")
    again = DampingStudy.from_json(json.loads(json.dumps(study.to_json())))
    assert again.preferred_law == "kelvin-voigt" and len(again.fits) == len(study.fits)
    assert "The data prefer kelvin-voigt" in finding(study)


def _study_of(k_by_order: dict[str, list[float]], orders: tuple[int, ...]) -> DampingStudy:
    """A study record with given K_theta per law and order (the other numbers do not matter here)."""
    from dataclasses import replace

    from pipeline.records import FitResult

    template = FitResult.from_json(json.loads(json.dumps(_a_fit_document())))
    fits = tuple(
        replace(template, order=order, k_theta=k, damping=law, holdout_rms_m=1e-3 * (1 + i))
        for i, (law, values) in enumerate(k_by_order.items())
        for order, k in zip(orders, values, strict=True)
    )
    return DampingStudy(tuple(k_by_order), orders, fits, 1.0, 0.3)


def _a_fit_document() -> dict:
    from pipeline.records import FIT_SCHEMA, FitResult

    fit = FitResult(
        **dict.fromkeys(
            (
                "k_theta",
                "log10_k_theta",
                "k_n_m_per_rad",
                "damping_scale",
                "release_offset_s",
                "objective",
                "rms_m",
                "mean_average_percent",
                "max_maximum_percent",
                "sum_of_squares",
                "wall_s",
                "grid_best_log10",
            ),
            1.0,
        ),
        order=1,
        interval_log10=(0.0, 0.0),
        stations_used=1,
        frames_used=1,
        status="Solve_Succeeded",
        success=True,
        iterations=1,
    )
    document = fit.to_json()
    assert document["schema"] == FIT_SCHEMA
    return document


def test_the_finding_says_whether_k_theta_converges_with_n():
    """The paper's staircase under Eq. 12 does not converge; the issue's 'off' column does."""
    orders = (1, 4, 9, 19, 29, 49, 99)
    study = _study_of(
        {
            "eq12": [1.8e-5, 2.2e-3, 1.2e-2, 5.3e-2, 0.12, 0.30, 0.60],
            "off": [0.074, 0.84, 0.95, 0.98, 0.985, 0.988, 0.989],
        },
        orders,
    )
    assert convergence(study, "eq12")[0] is False
    converged, change, last = convergence(study, "off")
    assert converged and change < 0.01 and last == 0.989
    text = finding(study)
    assert "Under eq12, K_theta does not converge with N" in text
    assert "Under off, K_theta converges with N" in text
    assert "The data prefer eq12" in text  # the smaller held-out error in this made-up record
