"""Simulator benchmark: build time and wall time per simulated second, beside two baselines.

For each order and damping law (K_theta = 1 by default; 1 s simulated, 100
outputs/s, the default tolerances) it times, in the same run and with the
repeats interleaved:

* before: the simulator as it was (``benchmarks/legacy_simulator.py``:
  articulated-body ODE in relative angles built scalar by scalar, CVODES BDF
  with a dense Newton matrix, CasADi's virtual machine);
* after: ``pipeline.simulate`` (compiled when large enough; the build is
  timed with the compiled library already cached, and the first build, which
  compiles when the library is not cached yet, is reported apart);
* independent: a second CasADi formulation sharing no code with
  ``pipeline.prbm`` (``tests/casadi_prbm.py``: absolute angles, O(N)
  Newton-Euler recursion, CVODES with its default options);
* adams (undamped rows whose default is another method, the fixed-step
  SDIRK): CVODES Adams, the undamped default before it, with its error and
  the default's against a converged solution (Adams at rtol = atol = 1e-10)
  in a table of their own.

Run times are those of the integrator call alone (the same work for all
three: states at every output time), each run timed by both the wall clock
and this process's CPU time (the simulators run in one thread; CPU time is
steadier when others load the machine). Each figure is the fastest of
``--repeats`` runs by that clock; the spread column is the
largest (slowest - fastest) / fastest among the row's run times, a measure of
the machine's noise. The agreement column is the largest distance between
the stations of "after" and "independent". ``--sensitivities`` also times one
forward-sensitivity integration (d stations / d log10 K_theta, as the fit
uses) before and after. ``--timer-cost`` adds what CasADi's per-call timer
costs both CVODES implementations (``benchmarks/casadi_timer.py``): the timed
calls of one run, the cost of a ``clock()`` here, and the same rows measured
again in a child process whose ``clock()`` is stubbed out by ``LD_PRELOAD``.
Run from the repository root:

    python benchmarks/bench_simulate.py [--orders 19,49,99] [--repeats 5] [--sensitivities] [--cpu]
        [--timer-cost]

(``--cpu`` times the builds and sensitivities by CPU time too; runs are always timed by both.)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.casadi_timer import (
    CLOCK_READS_PER_CALL,
    clock_call_s,
    clock_stub,
    timed_calls_of,
    timed_oracle_calls,
)
from benchmarks.legacy_simulator import legacy_integrator, legacy_model
from pipeline.config import SimulationParams, WhipSpec
from pipeline.prbm import build_model, state_from_absolute
from pipeline.simulate import make_simulator, parameter_vector
from tests.casadi_prbm import CasadiPrbm

DURATION_S = 1.0
FPS = 100
SLOW_RUN_S = 3.0  # an implementation slower than this is run only twice


def fastest(function: Callable[[], object], repeats: int) -> float:
    """Fastest wall time of ``repeats`` calls (two when a call takes longer than SLOW_RUN_S)."""
    times: list[float] = []
    while len(times) < repeats and not (len(times) >= 2 and min(times) > SLOW_RUN_S):
        times.append(timed(function)[0])
    return min(times)


CLOCK: list[Callable[[], float]] = [time.perf_counter]  # --cpu: this process's CPU time instead


def timed_both(function: Callable[[], object]) -> tuple[float, float, object]:
    """(wall s, this process's CPU s, result) of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def timed(function: Callable[[], object]) -> tuple[float, object]:
    started = CLOCK[0]()
    result = function()
    return CLOCK[0]() - started, result


class Case:
    """The three simulators of one order and damping law, built and ready to run."""

    def __init__(self, spec: WhipSpec, order: int, damping: str, t_s: np.ndarray, params: SimulationParams):
        self.order, self.damping, self.t_s = order, damping, t_s
        self.compile_s, _ = timed(
            lambda: make_simulator(build_model(spec, order, damping=damping), t_s, params)
        )
        self.build_after_s, self.simulator = timed(
            lambda: make_simulator(build_model(spec, order, damping=damping), t_s, params)
        )
        self.build_before_s, legacy = timed(lambda: self._legacy(spec, order, damping, t_s, params))
        self.legacy_ode, self.legacy_stations, self.legacy = legacy
        independent = CasadiPrbm(
            order,
            damping=damping,
            length_m=spec.length_m,
            radius_m=spec.radius_m,
            mass_kg=spec.mass_kg,
            youngs_modulus_pa=spec.youngs_modulus_pa,
            gravity_m_s2=spec.gravity_m_s2,
        )
        self.build_independent_s, self.independent = timed(
            lambda: independent.integrator(t_s, rtol=params.rtol, atol=params.atol)
        )
        self.reference = independent
        self.adams = None
        if damping == "off" and self.simulator.method != "adams":
            self.adams = make_simulator(self.simulator.model, t_s, params, method="adams")
            converged = SimulationParams(rtol=1e-10, atol=1e-10, max_num_steps=10**7)
            self.converged = make_simulator(self.simulator.model, t_s, converged, method="adams")

    @staticmethod
    def _legacy(spec, order, damping, t_s, params):
        ode, stations, _ = legacy_model(spec, order, damping)
        return ode, stations, legacy_integrator(ode, t_s, params)

    def runners(self, k_theta: float) -> dict[str, Callable[[], object]]:
        scale = 0.0 if self.damping == "off" else 1.0
        n = self.order + 1
        p = parameter_vector(k_theta, scale)
        x0 = state_from_absolute(np.zeros(n), np.zeros(n))
        runners = {
            "before": lambda: np.asarray(self.legacy(x0=x0, p=p)["xf"]),
            "after": lambda: np.asarray(self.simulator.integrator(x0=x0, p=p)["xf"]),
            "independent": lambda: np.asarray(self.independent(x0=np.zeros(2 * n), p=p)["xf"]),
        }
        if self.adams is not None:
            adams = self.adams
            runners["adams"] = lambda: np.asarray(adams.integrator(x0=x0, p=p)["xf"])
        return runners

    def converged_error_m(self, states: np.ndarray, k_theta: float) -> float:
        """Largest distance of the stations of ``states`` (2n, T) from the converged solution's, metres."""
        p = parameter_vector(k_theta, 0.0)
        n = self.order + 1
        converged = np.asarray(self.converged.integrator(x0=np.zeros(2 * n), p=p)["xf"])
        stations = self.simulator.model.stations.map(states.shape[1])
        # (2S, T), x and y interleaved
        difference = np.asarray(stations(states)) - np.asarray(stations(converged))
        return float(np.linalg.norm(difference.reshape(-1, 2, states.shape[1]), axis=1).max())

    def agreement_m(self, after_states: np.ndarray, independent_states: np.ndarray) -> float:
        """Largest distance between the stations of "after" and "independent", metres."""
        n = self.order + 1
        model = self.simulator.model
        after = np.asarray(model.stations.map(after_states.shape[1])(after_states)).T.reshape(-1, 2)
        expected = np.vstack(
            [self.reference.stations(q, model.station_s_m) for q in independent_states[:n].T]
        )
        return float(np.linalg.norm(after - expected, axis=-1).max())

    def sensitivity_runners(self, k_theta: float) -> dict[str, Callable[[], object]]:
        """One forward-sensitivity integration, d stations / d log10 K_theta, before and after."""
        scale = 0.0 if self.damping == "off" else 1.0
        n = self.order + 1
        z = ca.MX.sym("z")
        x0 = np.zeros(2 * n)
        after = self.simulator.trajectory(x0, ca.vertcat(z, scale))
        before = self.legacy_stations.map(self.t_s.size)(self.legacy(x0=x0, p=ca.vertcat(z, scale))["xf"])
        functions = {
            name: ca.Function(f"sens_{name}", [z], [ca.jtimes(expr, z, ca.DM.ones(1))])
            for name, expr in (("before", before), ("after", after))
        }
        value = np.log10(k_theta)
        return {name: (lambda f=f: f(value)) for name, f in functions.items()}


@dataclass
class Row:
    """One order, damping law and K_theta: fastest times (s) and what else the table shows."""

    order: int
    damping: str
    k_theta: float
    case: Case
    run_s: dict[str, float]
    run_cpu_s: dict[str, float]
    spread: float
    agreement_m: float
    converged_m: dict[str, float] | None = None  # undamped rows with an Adams baseline


def measure(case: Case, k_theta: float, repeats: int) -> Row:
    """Interleave the three implementations' runs; keep each one's fastest."""
    runners = case.runners(k_theta)
    times: dict[str, list[float]] = {name: [] for name in runners}
    cpu_times: dict[str, list[float]] = {name: [] for name in runners}
    last: dict[str, np.ndarray] = {}
    names = list(runners)
    for repeat in range(repeats):
        # Each implementation in turn runs first: a run finds the caches holding the previous one's data
        # (19R, fastest of 60: 3-4 % more CPU time right after the independent implementation than after
        # another run of the same simulator).
        for name in names[repeat % len(names) :] + names[: repeat % len(names)]:
            runner = runners[name]
            if len(times[name]) >= 2 and min(times[name]) > SLOW_RUN_S:
                continue  # slow runs vary less than they cost
            wall, cpu, last[name] = timed_both(runner)
            times[name].append(wall)
            cpu_times[name].append(cpu)
    spread = max((max(values) - min(values)) / min(values) for values in times.values())
    agreement = case.agreement_m(last["after"], last["independent"])
    best = {name: min(values) for name, values in times.items()}
    best_cpu = {name: min(values) for name, values in cpu_times.items()}
    converged = None
    if case.adams is not None:
        converged = {name: case.converged_error_m(last[name], k_theta) for name in ("after", "adams")}
    return Row(case.order, case.damping, k_theta, case, best, best_cpu, spread, agreement, converged)


HEADER = (
    f"{'N':>3} {'damping':>7} {'K_th':>5} | {'build before':>12} {'after':>6} {'indep':>6} | "
    f"{'run before':>10} {'after':>7} {'indep':>7} | {'vs before':>9} {'vs indep':>8} | "
    f"{'CPU after':>9} {'indep':>7} {'vs indep':>8} | "
    f"{'spread':>6} {'agree m':>8} {'method':>10} {'1st build':>9}"
)


def print_row(row: Row) -> None:
    case, run_s, cpu_s = row.case, row.run_s, row.run_cpu_s
    method = case.simulator.method + ("/C" if case.simulator.compiled else "/VM")
    print(
        f"{row.order:>3} {row.damping:>7} {row.k_theta:>5g} | {case.build_before_s:>12.3f} "
        f"{case.build_after_s:>6.3f} {case.build_independent_s:>6.3f} | {run_s['before']:>10.4f} "
        f"{run_s['after']:>7.4f} {run_s['independent']:>7.4f} | "
        f"{run_s['before'] / run_s['after']:>8.1f}x {run_s['independent'] / run_s['after']:>7.2f}x | "
        f"{cpu_s['after']:>9.4f} {cpu_s['independent']:>7.4f} "
        f"{cpu_s['independent'] / cpu_s['after']:>7.2f}x | "
        f"{row.spread:>5.0%} {row.agreement_m:>8.1e} {method:>10} {case.compile_s:>9.2f}",
        flush=True,
    )


def print_adams_baseline(rows: list[Row]) -> None:
    """Undamped rows whose default is not Adams: the default against Adams, the undamped default before."""
    baseline = [row for row in rows if row.converged_m is not None]
    if not baseline:
        return
    print("\nundamped: the default against CVODES Adams (the default before), same runs; error = largest")
    print("station distance from a converged solution (Adams, rtol = atol = 1e-10), metres")
    print(
        f"{'N':>3} {'K_th':>6} {'method':>8} | {'wall':>7} {'CPU':>7} {'error m':>8} | {'Adams wall':>10} "
        f"{'CPU':>7} {'error m':>8} | {'CPU x':>6}"
    )
    for row in baseline:
        assert row.converged_m is not None  # for mypy: filtered above
        print(
            f"{row.order:>3} {row.k_theta:>6g} {row.case.simulator.method:>8} | {row.run_s['after']:>7.4f} "
            f"{row.run_cpu_s['after']:>7.4f} {row.converged_m['after']:>8.1e} | {row.run_s['adams']:>10.4f} "
            f"{row.run_cpu_s['adams']:>7.4f} {row.converged_m['adams']:>8.1e} | "
            f"{row.run_cpu_s['adams'] / row.run_cpu_s['after']:>5.2f}x"
        )


def print_targets(rows: list[Row]) -> None:
    """The measures the simulator's performance targets name, from the rows above."""
    by_key = {(row.order, row.damping, row.k_theta): row for row in rows}
    print("\ntargets (K_theta = 1), before -> after:")
    for damping, target in (("eq12", 0.08), ("off", 0.4)):
        row = by_key.get((99, damping, 1.0))
        if row:
            print(
                f"  simulate 1 s, 99R, {damping:>4}: {row.run_s['before']:.3f} -> {row.run_s['after']:.3f} s "
                f"wall, CPU {row.run_cpu_s['before']:.3f} -> {row.run_cpu_s['after']:.3f} s "
                f"(target <= {target} s)"
            )
    for damping in ("eq12", "off"):
        row = by_key.get((99, damping, 1.0))
        if row:
            case = row.case
            print(
                f"  build 99R {damping:>4}: {case.build_before_s:.3f} -> {case.build_after_s:.3f} s with the "
                f"library cached ({case.compile_s:.2f} s the first time) (target <= 0.3 s)"
            )
    for clock, key in (("wall", "run_s"), ("CPU", "run_cpu_s")):
        runs = [getattr(row, key) for row in rows if row.order >= 19]
        ratios = [run["independent"] / run["after"] for run in runs]
        if ratios:
            print(
                f"  vs independent at N >= 19, {clock}: {min(ratios):.2f}x to {max(ratios):.2f}x faster "
                "(target >= 3x)"
            )


TIMER_COUNTED_METHODS = ("adams", "bdf-ode")
"""Methods whose whole run is one CVODES integration (the SDIRK makes no timed calls; IDAS needs
consistent algebraic inputs to be run on its own)."""


def row_key(row: Row) -> str:
    return f"{row.order} {row.damping} {row.k_theta:g}"


def cpu_ratios(rows: list[Row]) -> dict[str, float]:
    """Independent / after CPU time per row, by :func:`row_key`."""
    return {row_key(row): row.run_cpu_s["independent"] / row.run_cpu_s["after"] for row in rows}


def timer_costs(rows: list[Row]) -> dict[str, tuple[int, int]]:
    """Timed oracle calls of one run, (after, independent), for the rows where both can be counted."""
    counts = {}
    for row in rows:
        case = row.case
        if case.simulator.method not in TIMER_COUNTED_METHODS:
            continue
        scale = 0.0 if row.damping == "off" else 1.0
        p = parameter_vector(row.k_theta, scale)
        x0 = np.zeros(2 * (row.order + 1))  # the straight start at rest, in relative and absolute angles
        after = timed_oracle_calls(case.simulator.integrator, x0, p)
        case.independent(x0=x0, p=p)
        if after is not None:
            counts[row_key(row)] = (after, timed_calls_of(case.independent))
    return counts


def stubbed_ratios(arguments: list[str]) -> dict | None:
    """The same rows' CPU ratios (``"ratios"``, by :func:`row_key`) and the cost of a ``clock()``
    (``"clock_s"``) from a child process whose ``clock()`` returns 0 (None without a C compiler or off
    Linux)."""
    with tempfile.TemporaryDirectory(prefix="whip-clock-stub-") as scratch:
        stub = clock_stub(Path(scratch))
        if stub is None:
            return None
        output = Path(scratch) / "rows.json"
        environment = os.environ | {"LD_PRELOAD": str(stub)}
        command = [sys.executable, __file__, *arguments, "--ratios-json", str(output)]
        subprocess.run(command, check=True, env=environment, stdout=subprocess.DEVNULL)
        return json.loads(output.read_text())


def print_timer_costs(rows: list[Row], arguments: list[str]) -> None:
    """CasADi's per-call timer: its calls, their cost here, and the ratios with it subtracted or stubbed."""
    clock_s = clock_call_s()
    counts = timer_costs(rows)
    stubbed = stubbed_ratios(arguments)
    print(
        f"\nCasADi's per-call timer: {CLOCK_READS_PER_CALL} clock() reads per timed call, "
        f"{clock_s * 1e6:.2f} us a read in this process (a system call on Linux); CPU times"
    )
    print(
        f"{'N':>3} {'damping':>7} {'K_th':>5} | {'calls after':>11} {'indep':>6} | {'timer after':>11} "
        f"{'indep':>7} | {'vs indep':>8} {'timer out':>9} {'stubbed':>8}"
    )
    ratios = cpu_ratios(rows)
    for row in rows:
        key = row_key(row)
        if key not in counts:
            continue
        calls_after, calls_independent = counts[key]
        timer_after_s = calls_after * CLOCK_READS_PER_CALL * clock_s
        timer_independent_s = calls_independent * CLOCK_READS_PER_CALL * clock_s
        without_timer_s = {
            "after": row.run_cpu_s["after"] - timer_after_s,
            "independent": row.run_cpu_s["independent"] - timer_independent_s,
        }
        subtracted = without_timer_s["independent"] / without_timer_s["after"]
        stub_ratios = stubbed["ratios"] if stubbed else {}
        stub_ratio = f"{stub_ratios[key]:>7.2f}x" if key in stub_ratios else f"{'-':>8}"
        print(
            f"{row.order:>3} {row.damping:>7} {row.k_theta:>5g} | {calls_after:>11} {calls_independent:>6} | "
            f"{timer_after_s * 1e3:>8.2f} ms {timer_independent_s * 1e3:>4.2f} ms | {ratios[key]:>7.2f}x "
            f"{subtracted:>8.2f}x {stub_ratio}"
        )
    print(
        "timer: calls x reads x cost of a read; timer out: the ratio with each implementation's timer "
        "subtracted; stubbed: the ratio measured again"
    )
    if stubbed is None:
        print("in a child process whose clock() returns 0: not measured (needs Linux and a C compiler)")
        return
    print(
        "in a child process whose clock() returns 0 (LD_PRELOAD; a measurement, not a setting), "
        f"where a clock() read cost {stubbed['clock_s'] * 1e6:.2f} us"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--orders", default="1,4,9,19,49,99")
    parser.add_argument("--dampings", default="eq12,off")
    parser.add_argument("--k-thetas", default="1")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sensitivities", action="store_true", help="also time forward sensitivities")
    parser.add_argument(
        "--cold", action="store_true", help="compile into a fresh cache (default: the user cache)"
    )
    parser.add_argument(
        "--cpu",
        action="store_true",
        help="time the builds and sensitivities by this process's CPU time rather than wall time (runs are "
        "always timed by both; a build's compiler runs in child processes and is not counted)",
    )
    parser.add_argument(
        "--timer-cost",
        action="store_true",
        help="also measure what CasADi's per-call timer costs both CVODES implementations",
    )
    parser.add_argument("--ratios-json", type=Path, help=argparse.SUPPRESS)  # --timer-cost's child run
    args = parser.parse_args()
    if args.cpu:
        CLOCK[0] = time.process_time
    if args.cold:
        os.environ["WHIP_CACHE_DIR"] = tempfile.mkdtemp(prefix="whip-bench-cache-")
    params, spec = SimulationParams(), WhipSpec()
    t_s = np.arange(int(DURATION_S * FPS) + 1) / FPS
    print(f"rtol = {params.rtol:g}, atol = {params.atol:g}; {DURATION_S:g} s simulated, {FPS} outputs/s")
    print(
        f"fastest of {args.repeats} interleaved runs; run times in seconds, wall then CPU; builds by "
        f"{'CPU' if args.cpu else 'wall'}; "
        f"x = how many times faster; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}"
    )
    print(HEADER)
    print("-" * len(HEADER))
    rows, sensitivity_rows = [], []
    for order in (int(n) for n in args.orders.split(",")):
        for damping in args.dampings.split(","):
            case = Case(spec, order, damping, t_s, params)
            for k_theta in (float(k) for k in args.k_thetas.split(",")):
                rows.append(measure(case, k_theta, args.repeats))
                print_row(rows[-1])
                if args.sensitivities:
                    sens = {
                        name: fastest(f, max(2, args.repeats // 2))
                        for name, f in case.sensitivity_runners(k_theta).items()
                    }
                    sensitivity_rows.append((order, damping, k_theta, sens["before"], sens["after"]))
    spreads = [row.spread for row in rows]
    print(f"\nspread of repeats: median {statistics.median(spreads):.0%}, worst {max(spreads):.0%}")
    print("1st build: the first build of the model in this process (compiles when not cached)")
    if args.ratios_json:
        args.ratios_json.write_text(json.dumps({"ratios": cpu_ratios(rows), "clock_s": clock_call_s()}))
        return
    print_adams_baseline(rows)
    print_targets(rows)
    if args.timer_cost:
        child_arguments = ["--orders", args.orders, "--dampings", args.dampings, "--k-thetas", args.k_thetas]
        print_timer_costs(rows, [*child_arguments, "--repeats", str(args.repeats)])
    if sensitivity_rows:
        print("\nforward sensitivities, d stations / d log10 K_theta (one integration)")
        print(f"{'N':>3} {'damping':>7} {'K_th':>5} | {'before s':>9} {'after s':>8} {'x':>6}")
        for order, damping, k_theta, before, after in sensitivity_rows:
            print(
                f"{order:>3} {damping:>7} {k_theta:>5g} | {before:>9.3f} {after:>8.3f} "
                f"{before / after:>5.1f}x"
            )


if __name__ == "__main__":
    main()
