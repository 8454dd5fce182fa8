"""Fit K_theta (and optionally the damping scale and a release offset) with IPOPT.

The objective is the least-squares distance between the model's stations and
the observed ones over every valid station of every frame from release to
the end of the window, in units of the whip length:

    f(z) = 1/(2 n) * sum_{t,k valid} |p_model,k(t; z) - p_obs,k(t)|^2 / L^2

with z = [log10 K_theta, damping scale, release offset in ms]. The objective is
flat towards small K_theta (the whip then moves as a free chain) and has
local minima, so the decade grid of the paper is evaluated first and IPOPT
(through CasADi, with exact gradients J^T r from CVODES forward sensitivities
and the Gauss-Newton Hessian J^T J) refines from its best point. Both are
reported.

A 95 % interval for log10 K_theta comes from the Gauss-Newton curvature
J^T J of the residuals and their variance. Residuals are correlated in time,
so it is a lower bound on the true uncertainty; it says how sharply the data
pin K_theta down, not how right the model is.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass

import casadi as ca
import numpy as np

from pipeline.config import FitParams, SimulationParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.metrics import relative_error_percent, summarise
from pipeline.prbm import build_model, spring_stiffness_n_m
from pipeline.records import FitResult, GridPoint, StationTracks
from pipeline.simulate import initial_state_vector, make_simulator

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
# The release offset is a decision variable in milliseconds, so all of z is of order one for IPOPT.
OFFSET_UNIT_S = 1e-3
Z95 = 1.959963984540054
# IPOPT's "acceptable" stop (see _ipopt_options). With f scaled to 1 at the start, a scaled gradient
# of 1e-3 leaves a Newton step of about 1e-3 in log10 K_theta (0.2 % in K_theta), far inside the
# interval any tracked video gives; a relative change of 1e-4 in f is the step before.
ACCEPTABLE_GRADIENT = 1e-3
ACCEPTABLE_OBJECTIVE_CHANGE = 1e-4


StopRequested = Callable[[], bool]
"""Polled during long computations: True asks them to stop (they raise KeyboardInterrupt)."""


class FitError(PipelineError):
    """The fit could not be set up, or the solver failed."""


def window(observations: StationTracks, window_s: float) -> StationTracks:
    """The valid observations with 0 < t <= window_s, invalid stations NaN.

    t = 0 is the known initial state, not data.
    """
    keep = (observations.t_s > 0) & (observations.t_s <= window_s + 1e-9)
    if keep.sum() < 2:
        raise FitError(f"fewer than 2 tracked frames between release and {window_s:g} s; nothing to fit")
    return observations.select(keep).observations()


@dataclass(frozen=True, eq=False)
class FitProblem:
    """The CasADi functions of one order's fit.

    Attributes
    ----------
    positions : casadi.Function
        z (3) -> model stations (2S, T).
    residuals : casadi.Function
        z -> masked residuals / L, flattened (2 S T).
    objective : casadi.Function
        z -> f(z).
    """

    order: int
    spec: WhipSpec
    observations: StationTracks
    positions: ca.Function
    residuals: ca.Function
    objective: ca.Function
    valid_count: int


def build_problem(
    spec: WhipSpec, order: int, observations: StationTracks, simulation: SimulationParams
) -> FitProblem:
    """Set up the model, integrator and objective for one order.

    ``observations`` are those of the window (:func:`window`): NaN where not valid.
    """
    valid = observations.valid
    count = int(valid.sum())
    if count == 0:
        raise FitError("no valid station observations in the fit window; check the tracking quality")
    model = build_model(spec, order, damping=simulation.damping, station_s_m=observations.station_s_m)
    simulator = make_simulator(model, observations.t_s, simulation)
    x0 = initial_state_vector(model, None)
    z = ca.MX.sym("z", 3)
    states = simulator.integrator(x0=x0, p=ca.vertcat(z[0], z[1]))["xf"]
    n_times = observations.t_s.size
    # The states feed one mapped function only: CasADi integrates once more for every other use of
    # them when it differentiates the graph.
    offsets = ca.repmat(z[2] * OFFSET_UNIT_S, 1, n_times)
    positions = _shifted_stations(model).map(n_times)(states, offsets)
    # (T, S, 2) -> (2S, T), matching the interleaved x, y of model.stations.
    observed = np.nan_to_num(observations.stations_m.reshape(n_times, -1).T)
    mask = np.repeat(valid, 2, axis=1).T.astype(float)
    residual = ca.vec((positions - observed) * mask) / spec.length_m
    objective = 0.5 * ca.sumsqr(residual) / count
    return FitProblem(
        order=order,
        spec=spec,
        observations=observations,
        positions=ca.Function("positions", [z], [positions]),
        residuals=ca.Function("residuals", [z], [residual]),
        objective=ca.Function("objective", [z], [objective]),
        valid_count=count,
    )


def _shifted_stations(model) -> ca.Function:
    """(state, offset_s) -> stations (2S) a time offset_s later, to first order.

    The shift is the stations' Jacobian times the link rates, times the offset.
    """
    x = ca.SX.sym("x", 2 * model.n_links)
    offset_s = ca.SX.sym("offset_s")
    direction = ca.vertcat(x[model.n_links :], ca.SX.zeros(model.n_links))
    stations = model.stations(x)
    shifted = stations + offset_s * ca.jtimes(stations, x, direction)
    return ca.Function("shifted_stations", [x, offset_s], [shifted])


def _grid_point(problem: FitProblem, log10_k: float, stations_m: np.ndarray) -> GridPoint:
    """Summarise the model's stations (T, S, 2) at one grid value against the observations."""
    errors = relative_error_percent(stations_m, problem.observations.stations_m, problem.spec.length_m)
    summary = summarise(errors, problem.observations.t_s, problem.spec.length_m)
    # f = 1/(2n) sum |d|^2 / L^2 over valid stations, from the same simulation as the errors.
    seen = np.isfinite(errors)
    objective = 0.5 * float(np.sum((errors[seen] / 100.0) ** 2)) / problem.valid_count
    with np.errstate(invalid="ignore"):
        station_mean = np.nanmean(np.where(np.isfinite(errors), errors, np.nan), axis=0)
    return GridPoint(
        log10_k_theta=float(log10_k),
        objective=objective,
        rms_m=summary.rms_m,
        mean_average_percent=summary.mean_average_percent,
        station_mean_percent=tuple(float(v) for v in station_mean),
    )


def evaluate_grid(
    problem: FitProblem, grid_log10: tuple[float, ...], threads: int = 1
) -> tuple[GridPoint, ...]:
    """The objective and error summary at each grid value (damping scale 1, no offset).

    The simulations run in ``threads`` threads of one CasADi map. If any of them
    fails, each is run alone and the failed ones get an infinite objective.
    """
    values = np.asarray(grid_log10, dtype=float)
    z = np.vstack([values, np.ones_like(values), np.zeros_like(values)])
    n_times = problem.observations.t_s.size
    try:
        mapped = problem.positions.map(values.size, "thread", max(1, min(threads, values.size)))
        flat = np.asarray(mapped(z))
        columns: list[np.ndarray | None] = [
            flat[:, i * n_times : (i + 1) * n_times] for i in range(values.size)
        ]
    except RuntimeError:
        columns = [_positions_or_none(problem, z[:, i]) for i in range(values.size)]
    return tuple(
        _grid_point(problem, value, _as_stations(column))
        if column is not None
        else GridPoint(float(value), math.inf, math.inf, math.inf, ())
        for value, column in zip(values, columns, strict=True)
    )


def _positions_or_none(problem: FitProblem, z: np.ndarray) -> np.ndarray | None:
    try:
        return np.asarray(problem.positions(z))
    except RuntimeError:
        return None


def _as_stations(flat: np.ndarray) -> np.ndarray:
    """(2S, T) interleaved positions -> (T, S, 2)."""
    return flat.T.reshape(flat.shape[1], -1, 2)


def _free_indices(params: FitParams) -> list[int]:
    """Indices of z that are fitted: log10 K_theta always, then damping scale and offset if asked."""
    return [0] + [1] * params.fit_damping + [2] * params.fit_release_offset


def _bounds(params: FitParams, problem: FitProblem) -> tuple[np.ndarray, np.ndarray]:
    lower = [params.lower_log10, 1.0, 0.0]
    upper = [params.upper_log10, 1.0, 0.0]
    if params.fit_damping:
        lower[1], upper[1] = 0.0, params.damping_scale_max
    if params.fit_release_offset:
        limit = params.max_release_offset_s / OFFSET_UNIT_S
        lower[2], upper[2] = -limit, limit
    return np.array(lower), np.array(upper)


class _GaussNewtonTerms:
    """Residuals r, their Jacobian J and the model's stations at recent z, shared by IPOPT's callbacks.

    IPOPT asks for f at a trial point and, once it accepts the point, for the
    gradient and the Hessian there: all three come from one forward-sensitivity
    integration. A few recent points are kept, since the solution IPOPT returns
    need not be the last point it tried.
    """

    def __init__(
        self, function: ca.Function, scale: float, keep: int = 8, stop_requested: StopRequested | None = None
    ) -> None:
        self.function, self.scale, self.keep = function, scale, keep
        self.stop_requested = stop_requested or (lambda: False)
        self.cache: OrderedDict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        # Set when Ctrl-C arrived inside a callback: from then on every callback answers NaN, so
        # IPOPT gives up at once, and refine() raises KeyboardInterrupt once the solver has returned.
        self.interrupted = False

    def at(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r (2ST,), J (2ST, 3) with zero columns where z is fixed, model stations (2S, T)) at ``z``."""
        key = np.asarray(z, dtype=float).tobytes()
        if key in self.cache:
            self.cache.move_to_end(key)
        else:
            r, jacobian, positions = self.function(z)
            self.cache[key] = (np.asarray(r).ravel(), np.asarray(jacobian), np.asarray(positions))
            if len(self.cache) > self.keep:
                self.cache.popitem(last=False)
        return self.cache[key]

    def objective(self, z: np.ndarray) -> float:
        r = self.at(z)[0]
        return 0.5 * self.scale * float(r @ r)


class _TermsCallback(ca.Callback):
    """A CasADi callback that reads the shared :class:`_GaussNewtonTerms`; subclasses give the
    input and output sparsities (``SPARSITY_IN``, ``SPARSITY_OUT``) and ``eval``."""

    SPARSITY_IN: tuple[ca.Sparsity, ...] = ()
    SPARSITY_OUT: tuple[ca.Sparsity, ...] = ()

    def __init__(self, terms: _GaussNewtonTerms, name: str) -> None:
        ca.Callback.__init__(self)
        self.terms = terms
        self.construct(name, {})

    def get_n_in(self) -> int:
        return len(self.SPARSITY_IN)

    def get_n_out(self) -> int:
        return len(self.SPARSITY_OUT)

    def get_sparsity_in(self, index: int) -> ca.Sparsity:
        return self.SPARSITY_IN[index]

    def get_sparsity_out(self, index: int) -> ca.Sparsity:
        return self.SPARSITY_OUT[index]

    def eval(self, arguments):
        # A KeyboardInterrupt must not unwind through CasADi and IPOPT's C++ frames (they would print it
        # as a failed evaluation and go on): note it, answer NaN until the solver stops.
        if self.terms.stop_requested():
            self.terms.interrupted = True
        if not self.terms.interrupted:
            try:
                return self.evaluate(arguments)
            except KeyboardInterrupt:
                self.terms.interrupted = True
        return [ca.DM(sparsity, np.nan) for sparsity in self.SPARSITY_OUT]

    def evaluate(self, arguments) -> list:
        raise TypeError(f"{type(self).__name__} must define evaluate")  # a programming error


class _Objective(_TermsCallback):
    """z -> f for IPOPT, from the shared terms."""

    SPARSITY_IN = (ca.Sparsity.dense(3, 1),)
    SPARSITY_OUT = (ca.Sparsity.dense(1, 1),)

    def evaluate(self, arguments):
        return [self.terms.objective(np.asarray(arguments[0]).ravel())]


class _Gradient(_TermsCallback):
    """(z, p) -> (f, J^T r / n) for IPOPT."""

    SPARSITY_IN = (ca.Sparsity.dense(3, 1), ca.Sparsity.dense(0, 1))
    SPARSITY_OUT = (ca.Sparsity.dense(1, 1), ca.Sparsity.dense(3, 1))

    def evaluate(self, arguments):
        z = np.asarray(arguments[0]).ravel()
        r, jacobian, _ = self.terms.at(z)
        return [self.terms.objective(z), self.terms.scale * (jacobian.T @ r)]


class _Hessian(_TermsCallback):
    """(z, p, lam_f, lam_g) -> upper triangle of lam_f J^T J / n for IPOPT."""

    SPARSITY_IN = (
        ca.Sparsity.dense(3, 1),
        ca.Sparsity.dense(0, 1),
        ca.Sparsity.dense(1, 1),
        ca.Sparsity.dense(0, 1),
    )
    SPARSITY_OUT = (ca.Sparsity.upper(3),)

    def evaluate(self, arguments):
        _, jacobian, _ = self.terms.at(np.asarray(arguments[0]).ravel())
        hessian = float(arguments[2]) * self.terms.scale * (jacobian.T @ jacobian)
        return [ca.project(ca.DM(hessian), self.SPARSITY_OUT[0])]


@dataclass(frozen=True, eq=False)
class Refinement:
    """IPOPT's answer and what the fit reports from it, all at the solution z.

    Attributes
    ----------
    z : (3,) float64
        [log10 K_theta, damping scale, release offset in ms].
    stats : dict
        IPOPT's statistics (``return_status``, ``iter_count``, ...).
    residual : (2 S T,) float64
        Masked residuals / L.
    jacobian : (2 S T, F) float64
        d residual / d z in the F fitted directions.
    stations_m : (T, S, 2) float64
        The model's stations.
    objective : float
        f(z).
    """

    z: np.ndarray
    stats: dict
    residual: np.ndarray
    jacobian: np.ndarray
    stations_m: np.ndarray
    objective: float


def refine(
    problem: FitProblem, start_log10: float, params: FitParams, *, stop_requested: StopRequested | None = None
) -> Refinement:
    """IPOPT from ``start_log10``.

    The gradient J^T r and the Gauss-Newton Hessian J^T J are both built from
    the residual Jacobian J, which CVODES gives by forward sensitivities in
    the directions being fitted: far cheaper than an adjoint gradient plus a
    quasi-Newton Hessian for a problem this small. f comes from the same
    integration, so an accepted step costs one integration. When
    ``stop_requested()`` turns true, the solver is stopped at its next
    evaluation and KeyboardInterrupt raised.
    """
    z = ca.MX.sym("z", 3)
    residual = problem.residuals(z)
    # Forward sensitivities only in the directions being fitted (fixed ones have zero columns).
    free = _free_indices(params)
    seeds = np.zeros((3, len(free)))
    seeds[free, range(len(free))] = 1.0
    jacobian = ca.jtimes(residual, z, ca.DM(seeds)) @ ca.DM(seeds.T)
    terms = _GaussNewtonTerms(
        ca.Function("r_J_positions", [z], [residual, jacobian, problem.positions(z)]),
        1.0 / problem.valid_count,
        stop_requested=stop_requested,
    )
    # Kept alive while the solver runs.
    objective = _Objective(terms, "fit_f")
    gradient, hessian = _Gradient(terms, "fit_grad_f"), _Hessian(terms, "fit_hess_lag")
    lower, upper = _bounds(params, problem)
    start = np.clip(np.array([start_log10, 1.0, 0.0]), np.minimum(lower, upper), np.maximum(lower, upper))
    solver = ca.nlpsol(
        "fit",
        "ipopt",
        {"x": z, "f": objective(z)},
        {
            "grad_f": gradient,
            "hess_lag": hessian,
            "ipopt": _ipopt_options(params, terms.objective(start)),
            "print_time": False,
            "error_on_fail": False,
            # f is a callback without derivatives: no nlp_grad (it only serves multipliers we do not use).
            "no_nlp_grad": True,
        },
    )
    try:
        solution = solver(x0=start, lbx=lower, ubx=upper)
    except RuntimeError as error:
        if terms.interrupted:
            raise KeyboardInterrupt from None
        raise FitError(f"{problem.order}R: IPOPT could not run ({_first_line(error)})") from error
    if terms.interrupted:
        raise KeyboardInterrupt
    z_best = np.asarray(solution["x"]).ravel()
    r, jacobian_best, positions = terms.at(z_best)
    return Refinement(
        z=z_best,
        stats=solver.stats(),
        residual=r,
        jacobian=jacobian_best[:, free],
        stations_m=_as_stations(positions),
        objective=terms.objective(z_best),
    )


def _ipopt_options(params: FitParams, start_objective: float) -> dict:
    """IPOPT's options: the objective scaled to about 1 at the start, so tol is relative to the fit.

    Gauss-Newton converges only linearly where the model cannot fit exactly,
    and f is only known to about the integrator's tolerance, so near the
    optimum IPOPT's line search ends up chasing integration noise (tens of
    backtracks, each an integration). A point is therefore accepted once its
    scaled gradient is below ACCEPTABLE_GRADIENT and f changed by less than
    ACCEPTABLE_OBJECTIVE_CHANGE (relative) in the last step.
    """
    return {
        "max_iter": params.max_iter,
        "tol": params.tol,
        "obj_scaling_factor": 1.0 / max(start_objective, 1e-300),
        "acceptable_tol": ACCEPTABLE_GRADIENT,
        "acceptable_iter": 1,
        "acceptable_obj_change_tol": ACCEPTABLE_OBJECTIVE_CHANGE,
        "print_level": 0,
        "sb": "yes",
    }


def _first_line(error: Exception) -> str:
    return str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__


def interval_log10(refinement: Refinement, valid_count: int) -> tuple[float, float]:
    """95 % Gauss-Newton interval of log10 K_theta at the solution (see the module docstring).

    Fitted directions whose Jacobian column is zero (a damping scale with
    damping off) carry no information and are left out of the curvature.
    """
    jacobian = refinement.jacobian
    keep = [0, *[i for i in range(1, jacobian.shape[1]) if np.any(jacobian[:, i])]]
    jacobian = jacobian[:, keep]
    dof = max(2 * valid_count - len(keep), 1)
    variance = float(refinement.residual @ refinement.residual) / dof
    try:
        covariance = variance * np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return (float("-inf"), float("inf"))
    half = Z95 * math.sqrt(max(covariance[0, 0], 0.0))
    centre = float(refinement.z[0])
    return (centre - half, centre + half)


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
) -> FitResult:
    """Grid + IPOPT fit of one order to the valid observations in the window.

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
    problem = build_problem(spec, order, window(observations, params.window_s), simulation)
    grid = evaluate_grid(problem, params.grid_log10, threads)
    finite = [point for point in grid if math.isfinite(point.objective)]
    if not finite:
        raise FitError(f"{order}R: the model could not be simulated at any grid point")
    best = min(finite, key=lambda point: point.objective)
    if stop_requested is not None and stop_requested():
        raise KeyboardInterrupt
    refined = refine(problem, _bracketed_start(grid, best), params, stop_requested=stop_requested)
    z, stats = refined.z, refined.stats
    status = str(stats.get("return_status", "unknown"))
    success = bool(stats.get("success", False)) and status in SUCCESS_STATUSES
    if not success and strict:
        raise FitError(
            f"{order}R: IPOPT did not converge ({status}); try a wider window, other bounds "
            "or more iterations (fit.max_iter)"
        )
    errors = relative_error_percent(refined.stations_m, problem.observations.stations_m, spec.length_m)
    summary = summarise(errors, problem.observations.t_s, spec.length_m)
    return FitResult(
        order=order,
        k_theta=float(10.0 ** z[0]),
        log10_k_theta=float(z[0]),
        interval_log10=interval_log10(refined, problem.valid_count),
        k_n_m_per_rad=float(spring_stiffness_n_m(spec, order, float(10.0 ** z[0]))),
        damping_scale=float(z[1]),
        release_offset_s=float(z[2] * OFFSET_UNIT_S),
        objective=refined.objective,
        rms_m=summary.rms_m,
        mean_average_percent=summary.mean_average_percent,
        max_maximum_percent=summary.max_maximum_percent,
        sum_of_squares=summary.sum_of_squares,
        stations_used=summary.stations_used,
        frames_used=summary.frames_used,
        status=status,
        success=success,
        iterations=int(stats.get("iter_count", -1)),
        wall_s=time.perf_counter() - started,
        grid_best_log10=best.log10_k_theta,
        grid=grid,
        model_stations_m=refined.stations_m,
    )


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


def _fit_in_worker(arguments, stop_requested: StopRequested | None = None) -> FitResult:
    spec, order, observations, simulation, params, threads = arguments
    return fit_order(
        spec,
        order,
        observations,
        simulation,
        params,
        strict=False,
        threads=threads,
        stop_requested=stop_requested,
    )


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

    Returns
    -------
    list of FitResult
        In the order of ``params.orders``.
    """
    tasks = [(spec, order, observations, simulation, params, threads) for order in params.orders]
    results: list[FitResult | None] = [None] * len(tasks)
    if executor is None:
        for index, task in enumerate(tasks):
            results[index] = _fit_in_worker(task, stop_requested)
            if progress is not None:
                progress(index + 1, len(tasks))
    else:
        largest_first = sorted(range(len(tasks)), key=lambda i: -tasks[i][1])
        futures = {executor.submit(_fit_in_worker, tasks[i]): i for i in largest_first}
        for done, future in enumerate(as_completed(futures), start=1):
            results[futures[future]] = future.result()
            if progress is not None:
                progress(done, len(tasks))
    return [result for result in results if result is not None]
