"""Fit K_theta (and the damping, a release offset, a release angle) with IPOPT.

The objective is the least-squares distance between the model's stations and
the observed ones over every valid station of every frame from release to
the end of the window, in units of the whip length:

    f(z) = 1/(2 n) * sum_{t,k valid} |p_model,k(t; z) - p_obs,k(t)|^2 / L^2

with z = [log10 K_theta, damping scale, release offset in ms, release angle in
degrees]; the parameters not fitted stay at 1, 0 and 0 (the damping scale of a
law without a coefficient of its own, Kelvin-Voigt's beta, is always fitted).
The objective is flat towards small K_theta (the whip then moves as a free
chain) and has local minima, so the decade grid of the paper is evaluated
first and IPOPT (through CasADi, with exact gradients J^T r from the
integrator's forward sensitivities and the Gauss-Newton Hessian J^T J)
refines from its best point. Both are reported.

The model starts from the observed shape at release by default
(:func:`pipeline.kinematics.observed_start`; the ideal start, straight,
horizontal and at rest, when the release frame does not show the whole whip,
with a note), from the paper's ideal start, or straight at rest at a fitted
release angle. A driven base follows its measured angle
(:func:`pipeline.kinematics.base_angle_from_stations` or an encoder).

Intervals: 95 % Gauss-Newton intervals of every fitted parameter come from
the curvature J^T J of the residuals and their variance, with the correlation
of log10 K_theta and the damping scale. Residuals are correlated in time, so
they are lower bounds on the true uncertainty; they say how sharply the data
pin the parameters down, not how right the model is. A direction the data
do not inform (a damping scale whose interval would cover its whole allowed
range) is reported as unbounded and flagged, not given a number.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from pipeline.config import DAMPING_LAWS, FitParams, SimulationParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.kinematics import DriveError, base_angle_from_stations, observed_start, release_frames
from pipeline.metrics import relative_error_percent, summarise
from pipeline.prbm import build_model, spring_stiffness_n_m
from pipeline.records import BaseDrive, DampingStudy, FitResult, GridPoint, InitialState, StationTracks
from pipeline.simulate import initial_state_vector, make_simulator

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Solved_Step_Below_Resolution")
# z = [log10 K_theta, damping scale, release offset (ms), release angle (deg)]: every entry of order one.
Z_SIZE = 4
K_INDEX, DAMPING_INDEX, OFFSET_INDEX, ANGLE_INDEX = range(Z_SIZE)
OFFSET_UNIT_S = 1e-3
ANGLE_UNIT_RAD = math.pi / 180.0
Z95 = 1.959963984540054
# IPOPT's "acceptable" stop (see _ipopt_options). With f scaled to 1 at the start, a scaled gradient
# of 1e-3 leaves a Newton step of about 1e-3 in log10 K_theta (0.2 % in K_theta), far inside the
# interval any tracked video gives; a relative change of 1e-4 in f is the step before.
ACCEPTABLE_GRADIENT = 1e-3
ACCEPTABLE_OBJECTIVE_CHANGE = 1e-4
# Our own stop (_Converged): IPOPT's line search cannot resolve f below the integrator's noise and
# spends tens of integrations there (49R, Eq. 12, the sample: 418 evaluations for a last step of
# 0.08 % in K_theta). A Gauss-Newton step smaller than a tenth of each parameter's standard error,
# or than these steps (0.02 % in K_theta, 1e-4 of the damping scale, 1 us, 0.001 deg), changes nothing
# anyone could measure, so the fit stops there.
STEP_OF_STANDARD_ERROR = 0.1
# Backtracks of IPOPT's line search before a trial point is accepted anyway (see _ipopt_options): a
# Gauss-Newton step that three halvings do not make acceptable is lost in the integrator's noise.
LINE_SEARCH_TRIALS = 3
RESOLUTION_STEP = (1e-4, 1e-4, 1e-3, 1e-3)
# A direction of z whose scaled Jacobian column has a singular value below this share of the largest
# carries no information: its interval is unbounded.
NULL_SINGULAR_VALUE = 1e-8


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
        z (4) -> model stations (2S, T).
    residuals : casadi.Function
        z -> masked residuals / L, flattened (2 S T).
    objective : casadi.Function
        z -> f(z).
    valid_count : int
        Valid station observations the objective counts.
    damping : str
        The damping law.
    """

    order: int
    spec: WhipSpec
    observations: StationTracks
    positions: ca.Function
    residuals: ca.Function
    objective: ca.Function
    valid_count: int
    damping: str = "eq12"


def build_problem(
    spec: WhipSpec,
    order: int,
    observations: StationTracks,
    simulation: SimulationParams,
    *,
    initial: InitialState | None = None,
    drive: BaseDrive | None = None,
    fit_until_s: float | None = None,
) -> FitProblem:
    """Set up the model, integrator and objective for one order.

    Parameters
    ----------
    observations : StationTracks
        Those of the window (:func:`window`): NaN where not valid.
    initial : InitialState, optional
        The state at t = 0 (default the ideal start); z's release angle turns it about the pivot.
    drive : BaseDrive, optional
        The base angle over time, for ``simulation.base = "driven"``.
    fit_until_s : float, optional
        Only observations up to this time enter the residuals (the model's stations cover them all).
    """
    valid = observations.valid.copy()
    if fit_until_s is not None:
        valid &= (observations.t_s <= fit_until_s + 1e-9)[:, None]
    count = int(valid.sum())
    if count == 0:
        raise FitError("no valid station observations in the fit window; check the tracking quality")
    model = build_model(
        spec, order, damping=simulation.damping, station_s_m=observations.station_s_m, base=simulation.base
    )
    simulator = make_simulator(model, observations.t_s, simulation, drive=drive)
    z = ca.MX.sym("z", Z_SIZE)
    # In relative angles, adding the release angle to theta_0 turns the whole chain about the pivot.
    turn = np.zeros(2 * model.n_links)
    turn[0] = ANGLE_UNIT_RAD
    x0 = ca.DM(initial_state_vector(model, initial, simulator.drive)) + ca.DM(turn) * z[ANGLE_INDEX]
    states = simulator.integrator(x0=x0, p=ca.vertcat(z[K_INDEX], z[DAMPING_INDEX]))["xf"]
    n_times = observations.t_s.size
    # The states feed one mapped function only: CasADi integrates once more for every other use of
    # them when it differentiates the graph.
    offsets = ca.repmat(z[OFFSET_INDEX] * OFFSET_UNIT_S, 1, n_times)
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
        damping=simulation.damping,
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
    problem: FitProblem,
    grid_log10: tuple[float, ...],
    threads: int = 1,
    *,
    rest: tuple[float, float, float] = (1.0, 0.0, 0.0),
) -> tuple[GridPoint, ...]:
    """The objective and error summary at each grid value of log10 K_theta.

    ``rest`` holds the other entries of z (damping scale, release offset in ms, release angle in
    degrees). The simulations run in ``threads`` threads of one CasADi map. If any of them fails,
    each is run alone and the failed ones get an infinite objective.
    """
    values = np.asarray(grid_log10, dtype=float)
    z = np.vstack([values, *(np.full_like(values, v) for v in rest)])
    n_times = problem.observations.t_s.size
    try:
        workers = max(1, min(threads, values.size))
        # One thread: a serial map, so no C++ thread runs the integrator outside Python's own threads
        # (inside a Dask worker's task thread, a one-thread map ended once in an interpreter
        # SystemError; a serial map costs nothing there).
        positions = problem.positions
        mapped = positions.map(values.size, "thread", workers) if workers > 1 else positions.map(values.size)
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


def fits_damping(params: FitParams, damping: str) -> bool:
    """Whether the damping scale is fitted: asked for, or a law without a coefficient of its own.

    Never under ``"off"``, which has nothing to scale.
    """
    law = DAMPING_LAWS[damping]
    return law.name != "off" and (params.fit_damping or law.always_fitted)


def _free_indices(params: FitParams, damping: str = "eq12") -> list[int]:
    """Indices of z that are fitted: log10 K_theta always, then those the options ask for."""
    return (
        [K_INDEX]
        + [DAMPING_INDEX] * fits_damping(params, damping)
        + [OFFSET_INDEX] * params.fit_release_offset
        + [ANGLE_INDEX] * (params.start == "fitted")
    )


def _bounds(params: FitParams, problem: FitProblem) -> tuple[np.ndarray, np.ndarray]:
    lower = [params.lower_log10, 1.0, 0.0, 0.0]
    upper = [params.upper_log10, 1.0, 0.0, 0.0]
    if fits_damping(params, problem.damping):
        lower[DAMPING_INDEX], upper[DAMPING_INDEX] = 0.0, params.damping_scale_max
    if params.fit_release_offset:
        limit = params.max_release_offset_s / OFFSET_UNIT_S
        lower[OFFSET_INDEX], upper[OFFSET_INDEX] = -limit, limit
    if params.start == "fitted":
        lower[ANGLE_INDEX], upper[ANGLE_INDEX] = -params.max_release_angle_deg, params.max_release_angle_deg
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
        # Set when _Converged stopped IPOPT because the next step would be below resolution.
        self.converged = False

    def at(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r (2ST,), J (2ST, 4) with zero columns where z is fixed, model stations (2S, T)) at ``z``."""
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

    SPARSITY_IN = (ca.Sparsity.dense(Z_SIZE, 1),)
    SPARSITY_OUT = (ca.Sparsity.dense(1, 1),)

    def evaluate(self, arguments):
        return [self.terms.objective(np.asarray(arguments[0]).ravel())]


class _Gradient(_TermsCallback):
    """(z, p) -> (f, J^T r / n) for IPOPT."""

    SPARSITY_IN = (ca.Sparsity.dense(Z_SIZE, 1), ca.Sparsity.dense(0, 1))
    SPARSITY_OUT = (ca.Sparsity.dense(1, 1), ca.Sparsity.dense(Z_SIZE, 1))

    def evaluate(self, arguments):
        z = np.asarray(arguments[0]).ravel()
        r, jacobian, _ = self.terms.at(z)
        return [self.terms.objective(z), self.terms.scale * (jacobian.T @ r)]


class _Hessian(_TermsCallback):
    """(z, p, lam_f, lam_g) -> upper triangle of lam_f J^T J / n for IPOPT."""

    SPARSITY_IN = (
        ca.Sparsity.dense(Z_SIZE, 1),
        ca.Sparsity.dense(0, 1),
        ca.Sparsity.dense(1, 1),
        ca.Sparsity.dense(0, 1),
    )
    SPARSITY_OUT = (ca.Sparsity.upper(Z_SIZE),)

    def evaluate(self, arguments):
        _, jacobian, _ = self.terms.at(np.asarray(arguments[0]).ravel())
        hessian = float(arguments[2]) * self.terms.scale * (jacobian.T @ jacobian)
        return [ca.project(ca.DM(hessian), self.SPARSITY_OUT[0])]


class _Converged(_TermsCallback):
    """IPOPT's iteration callback: stop once the next Gauss-Newton step is below resolution.

    Below resolution: smaller in every fitted entry of z than STEP_OF_STANDARD_ERROR of its
    standard error or its RESOLUTION_STEP, the step clipped to the bounds.
    """

    SPARSITY_IN = tuple(
        ca.Sparsity.dense(Z_SIZE, 1)
        if name in ("x", "lam_x")
        else ca.Sparsity.dense(1, 1)
        if name == "f"
        else ca.Sparsity(0, 0)
        for name in ca.nlpsol_out()
    )
    SPARSITY_OUT = (ca.Sparsity.dense(1, 1),)

    def __init__(
        self, terms: _GaussNewtonTerms, free: list[int], bounds: tuple[np.ndarray, np.ndarray]
    ) -> None:
        self.free, self.bounds = free, bounds
        super().__init__(terms, "fit_converged")

    def evaluate(self, arguments):
        z = np.asarray(arguments[0]).ravel()
        r, jacobian, _ = self.terms.at(z)
        columns = jacobian[:, self.free]
        try:
            step = -np.linalg.lstsq(columns, r, rcond=None)[0]
        except np.linalg.LinAlgError:
            return [0]
        lower, upper = (bound[self.free] for bound in self.bounds)
        step = np.clip(z[self.free] + step, lower, upper) - z[self.free]
        standard_error = _standard_errors(columns, r, round(2.0 / self.terms.scale))
        floor = np.maximum(STEP_OF_STANDARD_ERROR * standard_error, np.take(RESOLUTION_STEP, self.free))
        self.terms.converged = bool(np.all(np.abs(step) <= floor))
        return [int(self.terms.converged)]


def _standard_errors(columns: np.ndarray, residual: np.ndarray, observed: int) -> np.ndarray:
    """Gauss-Newton standard errors of the parameters of ``columns`` (inf where uninformed)."""
    covariance = covariance_of(columns, residual, observed)
    return np.sqrt(np.maximum(np.diag(covariance), 0.0))


def covariance_of(columns: np.ndarray, residual: np.ndarray, observed: int) -> np.ndarray:
    """s^2 (J^T J)^-1 of the fitted parameters, infinite where a direction carries no information.

    ``observed`` residual entries count (twice the valid stations; the rest are
    masked zeros): s^2 = r.r / (observed - parameters).

    Columns are scaled to unit norm before the decomposition, so the test for
    an uninformed direction (a singular value below NULL_SINGULAR_VALUE of the
    largest) does not depend on the parameters' units; a parameter with any
    share in such a direction gets an infinite variance (and no covariance).
    """
    count = columns.shape[1]
    norms = np.linalg.norm(columns, axis=0)
    informed = norms > 0
    covariance = np.full((count, count), np.nan)
    np.fill_diagonal(covariance, np.inf)
    if not informed.any():
        return covariance
    scaled = columns[:, informed] / norms[informed]
    _, singular, rows = np.linalg.svd(scaled, full_matrices=False)
    kept = singular > NULL_SINGULAR_VALUE * singular.max()
    variance = float(residual @ residual) / max(observed - count, 1)
    inverse = (rows[kept].T / singular[kept] ** 2) @ rows[kept]
    sub = variance * inverse / np.outer(norms[informed], norms[informed])
    null_share = np.abs(rows[~kept]).max(axis=0) if (~kept).any() else np.zeros(kept.size)
    index = np.flatnonzero(informed)
    for a, i in enumerate(index):
        for b, j in enumerate(index):
            if null_share[a] > 1e-6 or null_share[b] > 1e-6:
                covariance[i, j] = np.inf if i == j else np.nan
            else:
                covariance[i, j] = sub[a, b]
    return covariance


@dataclass(frozen=True, eq=False)
class Refinement:
    """IPOPT's answer and what the fit reports from it, all at the solution z.

    Attributes
    ----------
    z : (4,) float64
        [log10 K_theta, damping scale, release offset in ms, release angle in degrees].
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
    free : tuple of int
        The fitted entries of z, in the order of the Jacobian's columns.
    valid_count : int
        Valid station observations in the residuals.
    """

    z: np.ndarray
    stats: dict
    residual: np.ndarray
    jacobian: np.ndarray
    stations_m: np.ndarray
    objective: float
    free: tuple[int, ...] = (K_INDEX,)
    valid_count: int = 1

    @property
    def status(self) -> str:
        """IPOPT's status, or ``Solved_Step_Below_Resolution`` when our own test stopped it."""
        return str(self.stats.get("return_status", "unknown"))

    @property
    def success(self) -> bool:
        return self.status in SUCCESS_STATUSES


def refine(
    problem: FitProblem,
    start_log10: float,
    params: FitParams,
    *,
    stop_requested: StopRequested | None = None,
    start: np.ndarray | None = None,
) -> Refinement:
    """IPOPT from ``start_log10`` (the rest of z at 1, 0 and 0), or from the whole of ``start``.

    The gradient J^T r and the Gauss-Newton Hessian J^T J are both built from
    the residual Jacobian J, which the integrator gives by forward sensitivities in
    the directions being fitted: far cheaper than an adjoint gradient plus a
    quasi-Newton Hessian for a problem this small. f comes from the same
    integration, so an accepted step costs one integration. IPOPT stops at its
    own tests or ours (:class:`_Converged`). When ``stop_requested()`` turns
    true, the solver is stopped at its next evaluation and KeyboardInterrupt raised.
    """
    z = ca.MX.sym("z", Z_SIZE)
    residual = problem.residuals(z)
    # Forward sensitivities only in the directions being fitted (fixed ones have zero columns).
    free = _free_indices(params, problem.damping)
    seeds = np.zeros((Z_SIZE, len(free)))
    seeds[free, range(len(free))] = 1.0
    jacobian = ca.jtimes(residual, z, ca.DM(seeds)) @ ca.DM(seeds.T)
    terms = _GaussNewtonTerms(
        ca.Function("r_J_positions", [z], [residual, jacobian, problem.positions(z)]),
        1.0 / problem.valid_count,
        stop_requested=stop_requested,
    )
    lower, upper = _bounds(params, problem)
    # Kept alive while the solver runs.
    objective = _Objective(terms, "fit_f")
    gradient, hessian = _Gradient(terms, "fit_grad_f"), _Hessian(terms, "fit_hess_lag")
    converged = _Converged(terms, free, (lower, upper))
    first = np.array([start_log10, 1.0, 0.0, 0.0]) if start is None else np.asarray(start, float)
    first = np.clip(first, np.minimum(lower, upper), np.maximum(lower, upper))
    solver = ca.nlpsol(
        "fit",
        "ipopt",
        {"x": z, "f": objective(z)},
        {
            "grad_f": gradient,
            "hess_lag": hessian,
            "iteration_callback": converged,
            "ipopt": _ipopt_options(params, terms.objective(first), joint=len(free) > 1),
            "print_time": False,
            "error_on_fail": False,
            # f is a callback without derivatives: no nlp_grad (it only serves multipliers we do not use).
            "no_nlp_grad": True,
            # A NaN answer is deliberate (a step the integrator could not take, or the solver being
            # stopped after Ctrl-C): IPOPT backtracks or stops; CasADi need not print each one.
            "show_eval_warnings": False,
        },
    )
    try:
        solution = solver(x0=first, lbx=lower, ubx=upper)
    except RuntimeError as error:
        if terms.interrupted:
            raise KeyboardInterrupt from None
        raise FitError(f"{problem.order}R: IPOPT could not run ({_first_line(error)})") from error
    if terms.interrupted:
        raise KeyboardInterrupt
    stats = dict(solver.stats())
    if terms.converged and stats.get("return_status") == "User_Requested_Stop":
        stats["return_status"] = "Solved_Step_Below_Resolution"
        stats["success"] = True  # our own convergence test stopped it, not a failure
    z_best = np.asarray(solution["x"]).ravel()
    r, jacobian_best, positions = terms.at(z_best)
    return Refinement(
        z=z_best,
        stats=stats,
        residual=r,
        jacobian=jacobian_best[:, free],
        stations_m=_as_stations(positions),
        objective=terms.objective(z_best),
        free=tuple(free),
        valid_count=problem.valid_count,
    )


def _ipopt_options(params: FitParams, start_objective: float, *, joint: bool = False) -> dict:
    """IPOPT's options: the objective scaled to about 1 at the start, so tol is relative to the fit.

    Gauss-Newton converges only linearly where the model cannot fit exactly,
    and f is only known to about the integrator's tolerance, so near the
    optimum IPOPT's line search ends up chasing integration noise (tens of
    backtracks, each an integration). A point is therefore accepted once its
    scaled gradient is below ACCEPTABLE_GRADIENT and f changed by less than
    ACCEPTABLE_OBJECTIVE_CHANGE (relative) in the last step, or once the next
    step would be below resolution (:class:`_Converged`).

    A ``joint`` fit (the damping or more with K_theta) relies on the second
    test alone: along a weakly curved direction (a damping scale) f changes by
    less than ACCEPTABLE_OBJECTIVE_CHANGE per step while the parameter is
    still far from its optimum (Kelvin-Voigt's beta stopped 4 % off, 10
    standard errors, on an exact model with 0.1 mm noise).

    Within one iteration the line search can still chase that noise: at 29R
    under the consistent law on the sample, 405 integrations for 13
    iterations (33 s) that moved K_theta by 0.02 %. A trial point is
    therefore accepted after LINE_SEARCH_TRIALS backtracks (7 integrations,
    0.9 s, the same K_theta to 0.02 %); the step test then ends the fit.
    """
    return {
        "max_iter": params.max_iter,
        "accept_after_max_steps": LINE_SEARCH_TRIALS,
        "tol": params.tol,
        "obj_scaling_factor": 1.0 / max(start_objective, 1e-300),
        "acceptable_tol": ACCEPTABLE_GRADIENT,
        "acceptable_iter": 0 if joint else 1,
        "acceptable_obj_change_tol": ACCEPTABLE_OBJECTIVE_CHANGE,
        "print_level": 0,
        "sb": "yes",
    }


def _first_line(error: Exception) -> str:
    return str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__


@dataclass(frozen=True)
class Intervals:
    """95 % Gauss-Newton intervals at the solution (module docstring).

    Attributes
    ----------
    log10_k_theta : (low, high)
    damping_scale : (low, high)
        (NaN, NaN) when the damping was not fitted; (-inf, inf) when the data do not inform it.
    damping_identifiable : bool
        False when the damping was fitted but its interval would cover its whole allowed range.
    correlation : float
        Correlation of log10 K_theta and the damping scale (NaN when not fitted or not identifiable).
    """

    log10_k_theta: tuple[float, float]
    damping_scale: tuple[float, float] = (math.nan, math.nan)
    damping_identifiable: bool = True
    correlation: float = math.nan


def intervals(refinement: Refinement, *, damping_scale_max: float = math.inf) -> Intervals:
    """The 95 % intervals of log10 K_theta and the damping scale and their correlation.

    A fitted damping scale whose half-width reaches ``damping_scale_max`` (its
    allowed range) is not identifiable: its interval is (-inf, inf) and K_theta's
    interval is taken with the damping held at its fitted value (a flat direction
    would otherwise be inverted into noise).
    """
    columns, free = refinement.jacobian, list(refinement.free)
    observed = 2 * refinement.valid_count
    covariance = covariance_of(columns, refinement.residual, observed)
    half = Z95 * np.sqrt(np.maximum(np.diag(covariance), 0.0))
    centre = refinement.z[free]
    if DAMPING_INDEX not in free:
        return Intervals(_around(centre[0], half[0]))
    d = free.index(DAMPING_INDEX)
    if not (np.isfinite(half[d]) and half[d] < damping_scale_max):
        alone = [i for i in range(len(free)) if i != d]
        reduced = covariance_of(columns[:, alone], refinement.residual, observed)
        k_half = Z95 * math.sqrt(max(reduced[0, 0], 0.0))
        return Intervals(_around(centre[0], k_half), (-math.inf, math.inf), False)
    correlation = covariance[0, d] / math.sqrt(covariance[0, 0] * covariance[d, d])
    low = max(centre[d] - half[d], 0.0)
    return Intervals(_around(centre[0], half[0]), (low, centre[d] + half[d]), True, float(correlation))


def _around(centre: float, half: float) -> tuple[float, float]:
    if not np.isfinite(half):
        return (-math.inf, math.inf)
    return (float(centre - half), float(centre + half))


def interval_log10(refinement: Refinement) -> tuple[float, float]:
    """95 % Gauss-Newton interval of log10 K_theta at the solution (see :func:`intervals`)."""
    return intervals(refinement).log10_k_theta


# ---------------------------------------------------------------- the start and the base


@dataclass(frozen=True)
class Start:
    """How one order's model starts.

    Attributes
    ----------
    initial : InitialState or None
        The state at t = 0 (None: the ideal start).
    used : {"observed", "ideal", "fitted"}
    release_angle_deg : float
        Where a fitted release angle starts (the observed chord from the pivot to the tip at release).
    notes : tuple of str
        What the user should know (an observed start that fell back to the ideal one).
    """

    initial: InitialState | None
    used: str
    release_angle_deg: float = 0.0
    notes: tuple[str, ...] = ()


def model_start(
    spec: WhipSpec, order: int, observations: StationTracks, params: FitParams, *, base: str = "free"
) -> Start:
    """The start ``params.start`` asks for, falling back to the ideal one with a note when it cannot be had.

    ``observations`` are every tracked frame (those before release give the observed start); a
    driven ``base``'s model has a hub before the whip's links (:mod:`pipeline.prbm`).
    """
    if params.start == "ideal":
        return Start(None, "ideal")
    if params.start == "fitted":
        frames, _ = release_frames(observations, params.start_window_s, gravity_m_s2=spec.gravity_m_s2)
        if frames.size == 0:
            return Start(None, "fitted")
        tip = observations.stations_m[frames[-1], -1]
        return Start(None, "fitted", float(np.clip(math.degrees(math.atan2(tip[1], tip[0])), -89.0, 89.0)))
    try:
        found = observed_start(
            observations,
            order + 1,
            spec.length_m,
            window_s=params.start_window_s,
            gravity_m_s2=spec.gravity_m_s2,
            hub=base == "driven",
        )
    except DriveError as error:
        note = (
            f"observed start unavailable ({error}); the ideal start (straight, horizontal, at rest) was used"
        )
        return Start(None, "ideal", notes=(note,))
    return Start(found.state, "observed")


def base_drive(observations: StationTracks, simulation: SimulationParams) -> BaseDrive | None:
    """A driven base's angle measured from the footage (None for a free base)."""
    if simulation.base != "driven":
        return None
    try:
        return base_angle_from_stations(observations)
    except DriveError as error:
        raise FitError(str(error)) from None


def _check_options(simulation: SimulationParams, params: FitParams) -> None:
    if simulation.base == "driven" and params.start == "fitted":
        raise FitError(
            'fit.start = "fitted" turns the whole whip about the pivot, but a driven base\'s angle is '
            'measured: use "observed" or "ideal" with simulation.base = "driven"'
        )
    if simulation.base == "driven" and params.fit_release_offset:
        raise FitError(
            "fit.fit_release_offset shifts the model against the video's clock, on which a driven "
            'base\'s angle is measured: turn it off with simulation.base = "driven"'
        )


# ---------------------------------------------------------------- one order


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
    _check_options(simulation, params)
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
        first = _damped_start(problem, params, threads, first, best)
    refined = refine(problem, first[0], params, stop_requested=stop_requested, start=first)
    if not refined.success and strict:
        raise FitError(
            f"{order}R: IPOPT did not converge ({refined.status}); try a wider window, other bounds "
            "or more iterations (fit.max_iter)"
        )
    holdout = math.nan
    if holdout_s is not None:
        holdout = _holdout_rms(spec, order, windowed, simulation, params, start, drive, refined, holdout_s)
    return _result(problem, refined, grid, best, start, simulation, params, started, holdout)


def _damped_start(
    problem: FitProblem, params: FitParams, threads: int, first: np.ndarray, best: GridPoint
) -> np.ndarray:
    """Where IPOPT starts a fit of K_theta and the damping: the better of the grid at the law's
    coefficient (scale 1) and the grid without damping (scale 0).

    Stiffness and damping trade: on a whip that barely damps, Eq. 12's optimum at scale 1 lies
    a decade or more of K_theta from the joint optimum, and IPOPT's path between them through
    heavily damped (stiff) models cost 20 iterations and 365 integrations at 19R on the sample,
    against 8 from the undamped grid's best point. One more grid is far cheaper.
    """
    undamped = evaluate_grid(problem, params.grid_log10, threads, rest=(0.0, *first[OFFSET_INDEX:]))
    finite = [point for point in undamped if math.isfinite(point.objective)]
    if not finite:
        return first
    best_undamped = min(finite, key=lambda point: point.objective)
    if best_undamped.objective >= best.objective:
        return first
    start = first.copy()
    start[K_INDEX], start[DAMPING_INDEX] = _bracketed_start(undamped, best_undamped), 0.0
    return start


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
        spec, order, windowed, simulation, initial=start.initial, drive=drive, fit_until_s=until_s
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


# ---------------------------------------------------------------- sweeps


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
    _check_options(simulation, params)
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
        _check_options(task.simulation, params)
    fits = _run(tasks, executor, progress, stop_requested)
    return DampingStudy(
        laws=tuple(params.study_laws),
        orders=tuple(params.orders),
        fits=tuple(fits),
        window_s=params.window_s,
        holdout_s=params.study_holdout_s,
    )
