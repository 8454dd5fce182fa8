"""Fit wall time: grid + IPOPT beside the paper's decade grid alone, on the bundled sample's truth.

Run from the repository root: ``python benchmarks/bench_fit.py [--quick] [--joint]``.
The observations are the 11 true stations of ``videos/sample.truth.parquet``
(240 fps, 1 s), so the numbers do not depend on the tracker. Damping is the
default (Eq. 12). ``--quick`` skips the 12-order sweep, ``--joint`` runs the joint-fit table alone,
``--accuracy`` the joint fits against the optimum at rtol 1e-9 (``--order N``, default 19).

The second table times the joint fit of K_theta and the damping scale at 19R
against the one-parameter fit of the same law (its coefficient fixed), both
measured in the same run: ``fit.fit_damping`` for Eq. 12 and its consistent
form, and Kelvin-Voigt (whose beta is always fitted) against the consistent
law's one-parameter fit, each by CPU time (this process, all its threads: steadier than wall time
when others load the machine) and wall time.
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's pipeline, not an installed one

from pipeline.config import PAPER_ORDERS, FitParams, SimulationParams, WhipSpec
from pipeline.fit import build_problem, covariance_of, evaluate_grid, fit_order, model_start, sweep, window
from pipeline.fit_intervals import Z95
from pipeline.fit_problem import DAMPING_INDEX, K_INDEX, bounds_of
from pipeline.fit_refine import _GaussNewtonTerms
from pipeline.records import StationTracks
from pipeline.tables import station_tracks

REPO = Path(__file__).resolve().parents[1]


THREADS = 2  # the grid's simulations, as the fit of one order runs them on 2 cores


def observations() -> StationTracks:
    truth = pd.read_parquet(REPO / "videos" / "sample.truth.parquet")
    tracks = station_tracks(truth[["frame", "t_s", "station", "s_m", "x_m", "y_m"]], source="truth")
    return tracks.select(tracks.t_s > 0)


def grid_only(spec, order, observed, simulation, params) -> tuple[float, float]:
    """The paper's method: the objective at each decade (threads as in the fit), keep the best."""
    started = time.perf_counter()
    problem = build_problem(spec, order, window(observed, params.window_s), simulation)
    grid = evaluate_grid(problem, params.grid_log10, THREADS)
    best = min(grid, key=lambda point: point.objective)
    return best.log10_k_theta, time.perf_counter() - started


def main() -> None:
    spec, simulation, params = WhipSpec(), SimulationParams(), FitParams()
    observed = observations()
    if "--joint" in sys.argv:
        joint_fit_table(spec, observed, params)
        return
    if "--accuracy" in sys.argv:
        accuracy_table(spec, observed, params)
        return
    print("| order | grid only s | grid best log10 | grid + IPOPT s | fitted log10 K_theta | iterations |")
    print("|---|---|---|---|---|---|")
    for order in (4, 99):
        best, grid_s = grid_only(spec, order, observed, simulation, params)
        started = time.perf_counter()
        result = fit_order(spec, order, observed, simulation, params, threads=THREADS)
        fit_s = time.perf_counter() - started
        print(
            f"| {order} | {grid_s:.2f} | {best:+.0f} | {fit_s:.2f} | {result.log10_k_theta:+.3f} "
            f"| {result.iterations} |"
        )
    joint_fit_table(spec, observed, params)
    if "--quick" in sys.argv:
        return
    paper = replace(params, orders=PAPER_ORDERS)
    for workers in (1, 2):
        started = time.perf_counter()
        if workers == 1:
            results = sweep(spec, observed, simulation, paper)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as executor:
                results = sweep(spec, observed, simulation, paper, executor=executor)
        wall = time.perf_counter() - started
        ok = sum(r.success for r in results)
        print(f"sweep of {len(PAPER_ORDERS)} orders, {workers} worker(s): {wall:.1f} s, {ok} converged")


def _timed_fit(spec, order, observed, law, params) -> tuple[float, float, object]:
    """(CPU s of this process, all its threads; wall s; the FitResult) of one fit."""
    started_cpu, started_wall = time.process_time(), time.perf_counter()
    result = fit_order(spec, order, observed, SimulationParams(damping=law), params, threads=THREADS)
    return time.process_time() - started_cpu, time.perf_counter() - started_wall, result


def joint_fit_table(spec, observed, params, order: int = 19, repeats: int = 5) -> None:
    """Joint (K_theta, damping) fits against one-parameter fits at ``order``: fastest of ``repeats`` each.

    Both are whole fits (``fit_order``: the start, the grid, the steps, the intervals), the baseline
    measured interleaved with the joint fit so a burst of load hits both alike; CPU time (this process,
    all threads) is the steadier figure on a loaded machine, wall time the one a user waits.
    """
    print(f"\njoint fits, fastest of {repeats}, load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(
        f"| {order}R | 1 parameter CPU s | 2 parameters CPU s | ratio CPU | 1 parameter wall s "
        "| 2 parameters wall s | ratio wall | K_theta (1 / 2) | damping scale (2) | iterations (1 / 2) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    one, joint = replace(params, fit_damping=False), replace(params, fit_damping=True)
    for law, baseline_law in (("eq12", "eq12"), ("consistent", "consistent"), ("kelvin-voigt", "consistent")):
        singles, doubles = [], []
        for _ in range(repeats):  # interleaved, so a burst of load hits both alike
            singles.append(_timed_fit(spec, order, observed, baseline_law, one))
            doubles.append(_timed_fit(spec, order, observed, law, joint))
        cpu_1, cpu_2 = min(r[0] for r in singles), min(r[0] for r in doubles)
        wall_1, wall_2 = min(r[1] for r in singles), min(r[1] for r in doubles)
        single, double = singles[-1][2], doubles[-1][2]
        name = law if law == baseline_law else f"{law} (vs {baseline_law})"
        print(
            f"| {name} | {cpu_1:.3f} | {cpu_2:.3f} | {cpu_2 / cpu_1:.2f} | {wall_1:.3f} | {wall_2:.3f} "
            f"| {wall_2 / wall_1:.2f} | {single.k_theta:.4g} / {double.k_theta:.4g} "
            f"| {double.damping_scale:.3g} | {single.iterations} / {double.iterations} |"
        )
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


# The reference optimum's integrator tolerances: a thousand times tighter than the default 1e-6, so its
# stations repeat to far below what the fit at the default can resolve.
REFERENCE_TOLERANCE = 1e-9


def _reference(spec, order, observed, law, params) -> tuple[np.ndarray, np.ndarray, float]:
    """The joint optimum (log10 K_theta, damping scale) at REFERENCE_TOLERANCE by scipy's least squares
    on the forward sensitivities (an independent solver), its standard errors and their correlation."""
    simulation = SimulationParams(damping=law, rtol=REFERENCE_TOLERANCE, atol=REFERENCE_TOLERANCE)
    start = model_start(spec, order, observed, params, base=simulation.base)
    problem = build_problem(spec, order, window(observed, params.window_s), simulation, initial=start.initial)
    free = [K_INDEX, DAMPING_INDEX]
    lower, upper = bounds_of(params, problem)
    terms = _GaussNewtonTerms(problem, free, (lower, upper), method="sensitivities")
    rest = np.zeros(2)

    def residual(x):
        return terms.at(np.concatenate([x, rest]))[0]

    def jacobian(x):
        return terms.at(np.concatenate([x, rest]))[1][:, free]

    first = fit_order(spec, order, observed, SimulationParams(damping=law), params, threads=THREADS)
    found = least_squares(
        residual,
        [first.log10_k_theta, first.damping_scale],
        jac=jacobian,
        bounds=(lower[free], upper[free]),
        xtol=1e-12,
        ftol=1e-15,
        gtol=1e-15,
    )
    covariance = covariance_of(found.jac, found.fun, 2 * problem.valid_count)
    error = np.sqrt(np.diag(covariance))
    return found.x, error, float(covariance[0, 1] / (error[0] * error[1]))


def accuracy_table(spec, observed, params) -> None:
    """Joint fits at the default tolerances against the optimum at REFERENCE_TOLERANCE, in its standard
    errors, with the 95 % half-widths and the correlation of both."""
    order = int(sys.argv[sys.argv.index("--order") + 1]) if "--order" in sys.argv else 19
    joint = replace(params, fit_damping=True)
    print(f"\n{order}R joint fits against the optimum at rtol {REFERENCE_TOLERANCE:g}")
    print(
        "| law | log10 K_theta off (SE) | damping off (SE) | K_theta half-width (reference) "
        "| damping half-width (reference) | correlation (reference) |"
    )
    print("|---|---|---|---|---|---|")
    for law in ("eq12", "consistent", "kelvin-voigt"):
        reference, error, correlation = _reference(spec, order, observed, law, joint)
        fit = fit_order(spec, order, observed, SimulationParams(damping=law), joint, threads=THREADS)
        off = (np.array([fit.log10_k_theta, fit.damping_scale]) - reference) / error
        half_k = (fit.interval_log10[1] - fit.interval_log10[0]) / 2
        half_d = (fit.damping_interval[1] - fit.damping_interval[0]) / 2
        print(
            f"| {law} | {off[0]:+.2f} | {off[1]:+.2f} | {half_k:.3g} ({Z95 * error[0]:.3g}) "
            f"| {half_d:.3g} ({Z95 * error[1]:.3g}) | {fit.correlation:.4f} ({correlation:.4f}) |"
        )


if __name__ == "__main__":
    main()
