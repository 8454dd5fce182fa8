"""The fit of one order: the decade grid, then IPOPT from its best point, and the result.

The objective is flat towards small K_theta (the whip then moves as a free
chain) and has local minima, so the decade grid of the paper is evaluated
first and IPOPT refines from its best point (:mod:`pipeline.fit_refine`).
Both are reported, with the intervals of :mod:`pipeline.fit_intervals` and,
when asked, the error on a held-out tail of the window.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from pipeline.config import DAMPING_LAWS, FitParams, SimulationParams, WhipSpec
from pipeline.fit_intervals import intervals, score_test
from pipeline.fit_problem import (
    ANGLE_INDEX,
    ANGLE_UNIT_RAD,
    DAMPING_INDEX,
    K_INDEX,
    OFFSET_INDEX,
    OFFSET_UNIT_S,
    FitError,
    FitProblem,
    StopRequested,
    build_problem,
    evaluate_grid,
    fits_damping,
    positions_at,
    window,
)
from pipeline.fit_refine import Refinement, refine
from pipeline.fit_start import Start, base_drive, check_options, model_start
from pipeline.metrics import relative_error_percent, summarise
from pipeline.prbm import spring_stiffness_n_m
from pipeline.records import BaseDrive, FitResult, GridPoint, StationTracks


def fit_order(
    spec: WhipSpec,
    order: int,
    observations: StationTracks,
    simulation: SimulationParams,
    params: FitParams,
    *,
    strict: bool = True,
    threads: int = 1,
    stop_requested: StopRequested | None = None,
    drive: BaseDrive | None = None,
    holdout_s: float | None = None,
) -> FitResult:
    """Grid + IPOPT fit of one order to the valid observations in the window.

    Parameters
    ----------
    observations : StationTracks
        Every tracked frame: those before release give the observed start.
    drive : BaseDrive, optional
        A driven base's angle; default measured from ``observations`` (``simulation.base = "driven"``).
    holdout_s : float, optional
        Also fit without the last ``holdout_s`` of the window, from this fit's optimum, and record the
        RMS on them (:attr:`FitResult.holdout_rms_m`).

    The grid's simulations run in ``threads`` threads of one CasADi map.
    ``stop_requested()`` is polled between the grid and the solver and by the
    solver's callbacks; when it turns true, KeyboardInterrupt is raised.

    Raises
    ------
    FitError
        When IPOPT fails or does not converge and ``strict`` (otherwise the
        result is returned with ``success`` False and the solver's status).
    """
    started = time.perf_counter()
    check_options(simulation, params)
    drive = base_drive(observations, simulation) if drive is None else drive
    start = model_start(spec, order, observations, params, base=simulation.base)
    windowed = window(observations, params.window_s)
    problem = build_problem(spec, order, windowed, simulation, initial=start.initial, drive=drive)
    rest = (1.0, 0.0, start.release_angle_deg)
    grid = evaluate_grid(problem, params.grid_log10, threads, rest=rest)
    finite = [point for point in grid if math.isfinite(point.objective)]
    if not finite:
        raise FitError(f"{order}R: the model could not be simulated at any grid point")
    best = min(finite, key=lambda point: point.objective)
    if stop_requested is not None and stop_requested():
        raise KeyboardInterrupt
    first = np.array([_bracketed_start(grid, best), *rest])
    if fits_damping(params, problem.damping):
        refined = _joint_fit(problem, params, threads, first, best, stop_requested)
    else:
        refined = refine(
            problem, first[0], params, stop_requested=stop_requested, start=first, threads=threads
        )
    if not refined.success and strict:
        raise FitError(
            f"{order}R: IPOPT did not converge ({refined.status}); try a wider window, other bounds "
            "or more iterations (fit.max_iter)"
        )
    holdout = math.nan
    if holdout_s is not None:
        holdout = _holdout_rms(spec, order, windowed, simulation, params, start, drive, refined, holdout_s)
    result = _result(problem, refined, grid, best, start, simulation, params, started, holdout, drive)
    held = _held_damping_note(problem, refined, threads)
    return replace(result, notes=result.notes + held) if held else result


DAMPING_DIFFERENCE_SHARE = 0.05
"""Step of the held damping scale's central difference, a share of the scale: the stations move by
about 5e-4 of L for it on the sample's 4R, three decades above the integrator's noise at rtol 1e-6, and
the objective's curvature in the scale changes little over +-5 %."""


def _held_damping_note(problem: FitProblem, refined: Refinement, threads: int) -> tuple[str, ...]:
    """A note when the data reject the damping law's coefficient that the fit held fixed.

    Under a law with a coefficient of its own (Eq. 12's eta, the consistent law's), K_theta is fitted
    with the damping scale held at its configured value, and the two trade (the damping study shows
    how far): a score test at the optimum (:func:`pipeline.fit_intervals.score_test`, the scale's
    column by a central difference: two simulations) says whether freeing the scale would lower the
    squares by more than noise, without fitting it.
    """
    law = DAMPING_LAWS[problem.damping]
    scale = float(refined.z[DAMPING_INDEX])
    if law.name == "off" or DAMPING_INDEX in refined.free or not scale > 0 or not refined.success:
        return ()
    step = DAMPING_DIFFERENCE_SHARE * scale
    z = np.repeat(refined.z[:, None], 2, axis=1)
    z[DAMPING_INDEX] += (step, -step)
    try:
        above, below = positions_at(problem, z, threads)
    except RuntimeError:
        return ()  # a model that cannot be simulated beside the optimum tells nothing here
    held = (problem.residual_of(above) - problem.residual_of(below)) / (2 * step)
    test = score_test(refined.jacobian, refined.residual, 2 * refined.valid_count, held)
    if not test.rejected:
        return ()
    # The same words for every order (orders can differ in which way they want it), so a sweep's fits
    # say it once: notes are gathered without repeats.
    return (
        f"the data reject the {law.name} law's damping at scale {scale:g}, which the fits held fixed (a "
        "score test at 95 %), so K_theta depends on that choice: fit the damping too "
        "(fit.fit_damping = true) or compare the laws (whip process --study damping)",
    )


def _joint_fit(
    problem: FitProblem,
    params: FitParams,
    threads: int,
    first: np.ndarray,
    best: GridPoint,
    stop_requested: StopRequested | None,
) -> Refinement:
    """K_theta and the damping fitted together, from the grid's K_theta without damping (scale 0).

    Stiffness and damping trade: on a whip that barely damps, Eq. 12's optimum at scale 1 lies
    a decade or more of K_theta from the joint optimum, and the path from there through heavily
    damped (stiff) models is long (IPOPT: 20 iterations and 365 integrations at 19R on the sample;
    the Gauss-Newton steps: a first step to the bounds that no halving makes acceptable). From the
    grid's K_theta at scale 0 the steps move both the whole way (Eq. 12 at 19R: 6 steps of 3 plain
    integrations, 0.15 s), for less than a second grid without damping that would start them nearer
    (9 integrations, 0.19 to 0.25 s, 2 to 4 times the grid at scale 1: an undamped stiff whip is the
    dearest model to integrate), and to the same optimum on the sample from 1R to 29R under each
    law. Should the fit from there end worse than the grid's best point at scale 1 (a law whose
    coefficient the data do prefer, across a ridge in between), it is fitted again from that point
    and the better kept.
    """
    undamped = first.copy()
    undamped[DAMPING_INDEX] = 0.0
    refined = refine(
        problem, undamped[K_INDEX], params, stop_requested=stop_requested, start=undamped, threads=threads
    )
    if refined.success and refined.objective <= best.objective:
        return refined
    again = refine(
        problem, first[K_INDEX], params, stop_requested=stop_requested, start=first, threads=threads
    )
    better = again.success and (not refined.success or again.objective < refined.objective)
    return again if better else refined


def _result(
    problem: FitProblem,
    refined: Refinement,
    grid: tuple[GridPoint, ...],
    best: GridPoint,
    start: Start,
    simulation: SimulationParams,
    params: FitParams,
    started: float,
    holdout_rms_m: float,
    drive: BaseDrive | None,
) -> FitResult:
    spec, z = problem.spec, refined.z
    errors = relative_error_percent(refined.stations_m, problem.observations.stations_m, spec.length_m)
    summary = summarise(errors, problem.observations.t_s, spec.length_m)
    found = intervals(refined, damping_scale_max=params.damping_scale_max)
    notes = start.notes
    if not found.damping_identifiable:
        notes += (
            f"{problem.order}R: the data do not pin the damping down (its 95 % interval would span the "
            f"whole allowed range 0 .. {params.damping_scale_max:g}): it is reported as unbounded",
        )
    angles = None if start.initial is None else start.initial.angles_rad
    release_angle_rad = float(z[ANGLE_INDEX] * ANGLE_UNIT_RAD + (0.0 if angles is None else angles[0]))
    stats = refined.stats
    return FitResult(
        order=problem.order,
        k_theta=float(10.0 ** z[K_INDEX]),
        log10_k_theta=float(z[K_INDEX]),
        interval_log10=found.log10_k_theta,
        k_n_m_per_rad=float(
            spring_stiffness_n_m(spec, problem.order, float(10.0 ** z[K_INDEX]), base=simulation.base)
        ),
        damping_scale=float(z[DAMPING_INDEX]),
        release_offset_s=float(z[OFFSET_INDEX] * OFFSET_UNIT_S),
        objective=refined.objective,
        rms_m=summary.rms_m,
        mean_average_percent=summary.mean_average_percent,
        max_maximum_percent=summary.max_maximum_percent,
        sum_of_squares=summary.sum_of_squares,
        stations_used=summary.stations_used,
        frames_used=summary.frames_used,
        status=refined.status,
        success=refined.success,
        iterations=int(stats.get("iter_count", -1)),
        wall_s=time.perf_counter() - started,
        grid_best_log10=best.log10_k_theta,
        grid=grid,
        model_stations_m=refined.stations_m,
        damping=simulation.damping,
        damping_interval=found.damping_scale,
        damping_identifiable=found.damping_identifiable,
        correlation=found.correlation,
        start=start.used,
        release_angle_rad=release_angle_rad,
        base=simulation.base,
        drive_source=drive.source if drive is not None else "",
        holdout_rms_m=holdout_rms_m,
        notes=notes,
    )


def _holdout_rms(
    spec: WhipSpec,
    order: int,
    windowed: StationTracks,
    simulation: SimulationParams,
    params: FitParams,
    start: Start,
    drive: BaseDrive | None,
    full: Refinement,
    holdout_s: float,
) -> float:
    """RMS station distance on the last ``holdout_s`` of the window of a fit that did not see them.

    The fit starts from the full fit's optimum (no grid): the held-out fit is
    near it, and this costs a few sensitivity integrations instead of a sweep.
    """
    until_s = float(windowed.t_s[-1]) - holdout_s
    held = windowed.t_s > until_s + 1e-9
    if until_s <= 0 or not windowed.valid[held].any():
        return math.nan
    problem = build_problem(
        spec, order, windowed, simulation, initial=start.initial, drive=drive, fit_until_s=until_s, grid=False
    )
    refined = refine(problem, full.z[K_INDEX], params, start=full.z)
    distance = np.linalg.norm(refined.stations_m[held] - windowed.stations_m[held], axis=-1)
    return float(np.sqrt(np.mean(distance[np.isfinite(distance)] ** 2)))


def _bracketed_start(grid: tuple[GridPoint, ...], best: GridPoint) -> float:
    """Vertex of the parabola through log f at the best grid point and its neighbours.

    Starting IPOPT there, inside the bracket, saves it iterations (each costs
    a sensitivity integration); at the grid's ends, the best point itself.
    """
    values = sorted(grid, key=lambda point: point.log10_k_theta)
    index = values.index(best)
    if index in (0, len(values) - 1):
        return best.log10_k_theta
    left, right = values[index - 1], values[index + 1]
    x = np.array([left.log10_k_theta, best.log10_k_theta, right.log10_k_theta])
    y = np.log([max(p.objective, 1e-300) for p in (left, best, right)])
    curvature, slope, _ = np.polyfit(x, y, 2)
    if not (np.isfinite(curvature) and curvature > 0):
        return best.log10_k_theta
    return float(np.clip(-slope / (2 * curvature), x[0], x[2]))
