"""Fit K_theta (and the damping, a release offset, a release angle) with IPOPT: sweeps and the study.

This module runs sweeps over orders (each order a task, on an executor or
here in turn) and the damping-law study (every order under every law on the
same observations), and gathers the fit's public names from the modules that
own them:

- :mod:`pipeline.fit_problem`: z's layout, the window, one order's CasADi
  functions and the objective, the decade grid, the fitted entries and bounds;
- :mod:`pipeline.fit_refine`: IPOPT from the grid's best point, with
  Gauss-Newton terms from forward sensitivities and our own stop;
- :mod:`pipeline.fit_intervals`: covariances, 95 % intervals, identifiability;
- :mod:`pipeline.fit_start`: the observed, ideal or fitted start and a driven
  base's measured angle;
- :mod:`pipeline.fit_one`: the fit of one order (grid, then IPOPT) and its result.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, replace

from pipeline.config import FitParams, SimulationParams, WhipSpec
from pipeline.fit_intervals import Intervals, covariance_of, interval_log10, intervals
from pipeline.fit_one import fit_order
from pipeline.fit_problem import (
    SUCCESS_STATUSES,
    FitError,
    FitProblem,
    StopRequested,
    build_problem,
    evaluate_grid,
    fits_damping,
    window,
)
from pipeline.fit_refine import Refinement, refine
from pipeline.fit_start import Start, base_drive, check_options, model_start
from pipeline.records import BaseDrive, DampingStudy, FitResult, StationTracks

__all__ = [
    "SUCCESS_STATUSES",
    "FitError",
    "FitProblem",
    "Intervals",
    "Refinement",
    "Start",
    "StopRequested",
    "base_drive",
    "build_problem",
    "covariance_of",
    "damping_study",
    "evaluate_grid",
    "fit_order",
    "fits_damping",
    "interval_log10",
    "intervals",
    "model_start",
    "refine",
    "sweep",
    "window",
]


@dataclass(frozen=True)
class _Task:
    """One fit of a sweep, picklable for a worker process (CasADi objects are built inside)."""

    spec: WhipSpec
    order: int
    observations: StationTracks
    simulation: SimulationParams
    params: FitParams
    threads: int
    drive: BaseDrive | None
    holdout_s: float | None


def _fit_in_worker(task: _Task, stop_requested: StopRequested | None = None) -> FitResult:
    return fit_order(
        task.spec,
        task.order,
        task.observations,
        task.simulation,
        task.params,
        strict=False,
        threads=task.threads,
        stop_requested=stop_requested,
        drive=task.drive,
        holdout_s=task.holdout_s,
    )


def _run(
    tasks: list[_Task],
    executor: Executor | None,
    progress: Callable[[int, int], None] | None,
    stop_requested: StopRequested | None,
) -> list[FitResult]:
    """Run ``tasks`` here in turn, or on ``executor`` largest order first; results in task order."""
    results: list[FitResult | None] = [None] * len(tasks)
    if executor is None:
        for index, task in enumerate(tasks):
            results[index] = _fit_in_worker(task, stop_requested)
            if progress is not None:
                progress(index + 1, len(tasks))
    else:
        largest_first = sorted(range(len(tasks)), key=lambda i: -tasks[i].order)
        futures = {executor.submit(_fit_in_worker, tasks[i]): i for i in largest_first}
        for done, future in enumerate(as_completed(futures), start=1):
            results[futures[future]] = future.result()
            if progress is not None:
                progress(done, len(tasks))
    return [result for result in results if result is not None]


def sweep(
    spec: WhipSpec,
    observations: StationTracks,
    simulation: SimulationParams,
    params: FitParams,
    *,
    executor: Executor | None = None,
    threads: int = 1,
    progress: Callable[[int, int], None] | None = None,
    stop_requested: StopRequested | None = None,
    drive: BaseDrive | None = None,
) -> list[FitResult]:
    """Fit every order of ``params.orders``; failures are flagged (``success`` False), not raised.

    Parameters
    ----------
    executor : concurrent.futures.Executor, optional
        Runs each order as a task (largest orders first, so the slowest fits
        do not start last); CasADi objects are built inside each task, since
        they do not pickle. Without one, the orders run here in turn.
    threads : int
        Threads of each order's decade grid.
    progress : callable, optional
        ``progress(done, total)`` after each order.
    stop_requested : callable, optional
        Polled by fits run here (not by an executor's): true stops them (KeyboardInterrupt).
    drive : BaseDrive, optional
        A driven base's angle (default: measured once from the footage, for every order).

    Returns
    -------
    list of FitResult
        In the order of ``params.orders``.
    """
    check_options(simulation, params)
    drive = base_drive(observations, simulation) if drive is None else drive
    tasks = [
        _Task(spec, order, observations, simulation, params, threads, drive, None) for order in params.orders
    ]
    return _run(tasks, executor, progress, stop_requested)


def damping_study(
    spec: WhipSpec,
    observations: StationTracks,
    simulation: SimulationParams,
    params: FitParams,
    *,
    executor: Executor | None = None,
    progress: Callable[[int, int], None] | None = None,
    stop_requested: StopRequested | None = None,
    drive: BaseDrive | None = None,
) -> DampingStudy:
    """Fit every order under every law of ``params.study_laws`` on the same observations.

    Each fit also records its held-out error: the RMS over the last
    ``params.study_holdout_s`` of the window of the same law and order fitted
    without them (from the full fit's optimum, so it costs a few integrations
    rather than a second grid). Laws whose coefficient is printed (Eq. 12 and
    its consistent form) keep it unless ``params.fit_damping``; Kelvin-Voigt's
    beta is always fitted. All (law, order) fits go to ``executor`` at once.
    """
    if not params.study_holdout_s < params.window_s:
        # Checked here, not when the config loads: a short window is fine for every other job.
        raise FitError(
            f"fit.study_holdout_s: expected less than fit.window_s ({params.window_s:g} s) for the damping "
            f"study, got {params.study_holdout_s:g}; lower it or lengthen the window"
        )
    drive = base_drive(observations, simulation) if drive is None else drive
    tasks = [
        _Task(
            spec,
            order,
            observations,
            replace(simulation, damping=law),
            params,
            1,
            drive,
            params.study_holdout_s,
        )
        for law in params.study_laws
        for order in params.orders
    ]
    for task in tasks:
        check_options(task.simulation, params)
    fits = _run(tasks, executor, progress, stop_requested)
    return DampingStudy(
        laws=tuple(params.study_laws),
        orders=tuple(params.orders),
        fits=tuple(fits),
        window_s=params.window_s,
        holdout_s=params.study_holdout_s,
    )
