"""Simulator benchmark: build time and wall time per simulated second.

For N in 1, 4, 9, 19, 29, 49, 99, K_theta in 1e-4, 1e-2, 1, with and without
damping, times the CasADi model (articulated-body ODE, CVODES BDF) beside the
same model written with numpy and ``scipy.integrate.solve_ivp`` (BDF, same
tolerances; tests/numpy_prbm.py) in the same run. The scipy baseline gets a
wall-clock budget per case; a case that runs out of it is reported as
"> budget". Run from the repository root:

    python benchmarks/bench_simulate.py [--budget 60] [--orders 1,4,9]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import SimulationParams, WhipSpec
from pipeline.prbm import build_model
from pipeline.simulate import make_simulator, run
from tests.numpy_prbm import NumpyPrbm

DURATION_S = 1.0
FPS = 100


class OutOfBudgetError(Exception):
    pass


def time_scipy(order: int, k_theta: float, damping_scale: float, params: SimulationParams, budget_s: float):
    reference = NumpyPrbm(order, k_theta, damping_scale=damping_scale)
    deadline = time.perf_counter() + budget_s
    rhs = reference.rhs

    def guarded(t, y):
        if time.perf_counter() > deadline:
            raise OutOfBudgetError
        return rhs(t, y)

    reference.rhs = guarded
    t_s = np.arange(int(DURATION_S * FPS) + 1) / FPS
    started = time.perf_counter()
    try:
        reference.simulate(t_s, rtol=params.rtol, atol=params.atol, method="BDF")
    except OutOfBudgetError:
        return None
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=60.0, help="scipy wall-clock budget per case, s")
    parser.add_argument("--orders", default="1,4,9,19,29,49,99")
    parser.add_argument("--k-thetas", default="1e-4,1e-2,1")
    args = parser.parse_args()
    params = SimulationParams()
    spec = WhipSpec()
    t_s = np.arange(int(DURATION_S * FPS) + 1) / FPS
    print(f"rtol = {params.rtol:g}, atol = {params.atol:g}; {DURATION_S:g} s simulated, {FPS} outputs/s")
    columns = [("N", 3), ("K_theta", 7), ("damping", 7), ("build s", 8), ("casadi s", 9), ("scipy s", 9)]
    header = " ".join(f"{name:>{width}}" for name, width in columns) + f" {'speed-up':>8}"
    print(header)
    print("-" * len(header))
    for order in (int(n) for n in args.orders.split(",")):
        for damping in ("eq12", "off"):
            started = time.perf_counter()
            model = build_model(spec, order, damping=damping)
            simulator = make_simulator(model, t_s, params)
            build_s = time.perf_counter() - started
            for k_theta in (float(k) for k in args.k_thetas.split(",")):
                scale = 1.0 if damping == "eq12" else 0.0
                started = time.perf_counter()
                run(simulator, k_theta, damping_scale=scale)
                casadi_s = time.perf_counter() - started
                scipy_s = time_scipy(order, k_theta, scale, params, args.budget)
                scipy_text = f"> {args.budget:.0f}" if scipy_s is None else f"{scipy_s:.3f}"
                ratio = args.budget / casadi_s if scipy_s is None else scipy_s / casadi_s
                ratio_text = f"{'>' if scipy_s is None else ''}{ratio:.0f}x"
                print(
                    f"{order:>3} {k_theta:>7g} {damping:>7} {build_s:>8.3f} {casadi_s:>9.3f} "
                    f"{scipy_text:>9} {ratio_text:>8}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
