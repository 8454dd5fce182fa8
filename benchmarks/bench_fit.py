"""Fit wall time: grid + IPOPT beside the paper's decade grid alone, on the bundled sample's truth.

Run from the repository root: ``python benchmarks/bench_fit.py [--quick]``.
The observations are the 11 true stations of ``videos/sample.truth.parquet``
(240 fps, 1 s), so the numbers do not depend on the tracker. Damping is the
default (Eq. 12). ``--quick`` skips the 12-order sweep.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import pandas as pd

from pipeline.config import PAPER_ORDERS, FitParams, SimulationParams, WhipSpec
from pipeline.fit import build_problem, evaluate_grid, fit_order, sweep, window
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


if __name__ == "__main__":
    main()
