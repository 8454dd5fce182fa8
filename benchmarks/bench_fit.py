"""Fit wall time: grid + IPOPT beside the paper's decade grid alone, on the bundled sample's truth.

Run from the repository root: ``python benchmarks/bench_fit.py [--quick]``.
The observations are the 11 true stations of ``videos/sample.truth.parquet``
(240 fps, 1 s), so the numbers do not depend on the tracker. Damping is the
default (Eq. 12). ``--quick`` skips the 12-order sweep.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.config import PAPER_ORDERS, FitParams, SimulationParams, WhipSpec
from pipeline.fit import build_problem, evaluate_grid, fit_order, sweep, window
from pipeline.records import ObservedStations

REPO = Path(__file__).resolve().parents[1]


def observations() -> ObservedStations:
    truth = pd.read_parquet(REPO / "videos" / "sample.truth.parquet")
    truth = truth[truth.t_s > 0]
    t_s = np.sort(truth.t_s.unique())
    stations = truth.sort_values(["frame", "station"])[["x_m", "y_m"]].to_numpy().reshape(t_s.size, -1, 2)
    return ObservedStations(t_s, stations, np.sort(truth.s_m.unique()))


def grid_only(spec, order, observed, simulation, params) -> tuple[float, float]:
    """The paper's method: the objective at each decade (threads as in the fit), keep the best."""
    started = time.perf_counter()
    problem = build_problem(spec, order, window(observed, params.window_s), simulation)
    grid = evaluate_grid(problem, params.grid_log10, params.workers)
    best = min(grid, key=lambda point: point.objective)
    return best.log10_k_theta, time.perf_counter() - started


def main() -> None:
    spec, simulation, params = WhipSpec(), SimulationParams(), FitParams()
    observed = observations()
    print("| order | grid only s | grid best log10 | grid + IPOPT s | fitted log10 K_theta | iterations |")
    print("|---|---|---|---|---|---|")
    for order in (4, 99):
        best, grid_s = grid_only(spec, order, observed, simulation, params)
        started = time.perf_counter()
        result = fit_order(spec, order, observed, simulation, params)
        fit_s = time.perf_counter() - started
        print(
            f"| {order} | {grid_s:.2f} | {best:+.0f} | {fit_s:.2f} | {result.log10_k_theta:+.3f} "
            f"| {result.iterations} |"
        )
    if "--quick" in sys.argv:
        return
    for workers in (1, 2):
        started = time.perf_counter()
        results = sweep(spec, observed, simulation, replace(params, orders=PAPER_ORDERS, workers=workers))
        wall = time.perf_counter() - started
        ok = sum(r.success for r in results)
        print(f"sweep of {len(PAPER_ORDERS)} orders, {workers} worker(s): {wall:.1f} s, {ok} converged")


if __name__ == "__main__":
    main()
