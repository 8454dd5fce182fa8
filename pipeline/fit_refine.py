"""IPOPT's refinement of one order's fit from the grid's best point.

IPOPT runs through CasADi, with exact gradients J^T r from the integrator's
forward sensitivities and the Gauss-Newton Hessian J^T J, both from one
integration per accepted point (:class:`_GaussNewtonTerms`), and stops at its
own tests or once the next Gauss-Newton step is below resolution
(:class:`_Converged`; a short step by forward differences is decided by a
second-order Jacobian, since their error alone makes steps of about a
standard error near the optimum). A joint fit (the damping, a release offset or angle
with K_theta) first takes projected Gauss-Newton steps of its own
(:func:`pipeline.fit_gauss_newton.gauss_newton`) on Jacobians by differences
(second-order ones near the optimum, except with the DAE, whose stations are
too rough for them: its sensitivities there); IPOPT continues only from where
they stall.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from pipeline.config import DAMPING_LAWS, FitParams
from pipeline.fit_gauss_newton import LINE_SEARCH_TRIALS, Steps, below_resolution, gauss_newton
from pipeline.fit_intervals import standard_errors
from pipeline.fit_problem import (
    K_INDEX,
    SUCCESS_STATUSES,
    Z_SIZE,
    FitError,
    FitProblem,
    StopRequested,
    as_stations,
    bounds_of,
    free_indices,
    positions_at,
)

# IPOPT's "acceptable" stop (see _ipopt_options). With f scaled to 1 at the start, a scaled gradient
# of 1e-3 leaves a Newton step of about 1e-3 in log10 K_theta (0.2 % in K_theta), far inside the
# interval any tracked video gives; a relative change of 1e-4 in f is the step before.
ACCEPTABLE_GRADIENT = 1e-3
ACCEPTABLE_OBJECTIVE_CHANGE = 1e-4
# Forward-difference steps of z's entries for the residual Jacobian. A forward difference errs by
# about step / 2 times the curvature over the slope (truncation) plus the integrator's noise
# (rtol 1e-6: stations repeat to ~1e-6 of L as the parameters move) over the step: 1e-3 of a decade
# of K_theta (0.23 %) and 1e-3 of the damping scale keep both near 1e-3 of J, which moves a
# Gauss-Newton step by as much and an interval's width by 0.1 %. The release offset enters linearly
# (a first-order time shift), so any step is exact: 0.01 ms. 1e-3 degree of release angle.
DIFFERENCE_STEP = (1e-3, 1e-3, 1e-2, 1e-3)
# Near the optimum the Jacobian the fit decides by (and its intervals come from) is taken by second-order
# differences over ACCURATE_STEP_OF_STANDARD_ERROR standard errors of each parameter: about the span over
# which the fit uses its linear model, where central differences' truncation (growing as h^2) and the
# integrator's noise (as 1/h, relative to the column as that noise is to the residuals) are both small.
# The damping column against the forward sensitivities on the sample, over 1, 3 and 10 standard errors:
# 19R (dense ODE) 2e-4, 3e-4, 3e-3 under Eq. 12 (the consistent law and Kelvin-Voigt alike within 2x);
# 29R and 39R (the compiled dense ODE, its approximate Newton matrix) 2e-4, 4e-4, 2e-3 and 4e-4, 2e-3, 2e-3
# under Eq. 12 (29R consistent 2e-4, 1e-3, 2e-3); 29R on the DAE (the simulator's choice from
# pipeline.simulate.DAE_MIN_LINKS links), noisier: 3e-2, 7e-3, 3e-3 under Eq. 12 (1e-2, 1e-2, 7e-3
# consistent; 3e-2, 7e-3, 3e-3 Kelvin-Voigt). Over DIFFERENCE_STEP instead (15, 0.2 and 0.05 standard
# errors at 19R): 3e-3, 2e-3, 4e-3.
# 4R under Kelvin-Voigt (1 mm noise, standard error 0.04 of the scale), against a reference at rtol 1e-11:
# 2.6e-2, 6.4e-3, 6.5e-4 over 0.01, 0.03, 0.1. The step is kept within ACCURATE_STEP_RANGE of
# DIFFERENCE_STEP, so that a standard error that noise-free data shrink to the integrator's noise, or a
# flat direction widens (an unbounded one), does not take it there.
ACCURATE_STEP_OF_STANDARD_ERROR = 3.0
ACCURATE_STEP_RANGE = (0.1, 100.0)
# A step within this factor of DIFFERENCE_STEP is DIFFERENCE_STEP itself, so that the forward point of the
# differences just taken at the same z serves (one plain integration fewer): at 19R on the sample K_theta's
# column over DIFFERENCE_STEP (5 standard errors) errs by 1e-4 to 5e-4, as over 3.
ACCURATE_STEP_REUSE = 3.0

JacobianMethod = Literal["differences", "sensitivities"]
"""How the residual Jacobian is computed (:func:`refine`)."""


def default_jacobian(damping: str) -> JacobianMethod:
    """Differences for an undamped model, sensitivities for a damped one.

    Undamped models run CVODES Adams, or for long stiff chains a fixed-step
    SDIRK (:func:`pipeline.simulate.default_method`), whose stations move
    smoothly with the parameters (the SDIRK's work never depends on the
    solution): differences agree with
    the sensitivities to about 1e-3 and the fitted K_theta moves by at most
    1.6e-4 decade (tracked sample, 1R to 99R), at 2 plain integrations per
    Jacobian instead of one sensitivity integration costing 6 to 13. Damped
    models run BDF, whose variable order and Newton iterations make the
    stations rough at the scale of a difference step: with differences the
    fitted K_theta moved by 0.017 decade at 19R under Eq. 12 (0.7 of its
    95 % half-width) and 49R took 34 iterations instead of 2.
    """
    return "differences" if DAMPING_LAWS[damping].name == "off" else "sensitivities"


class _GaussNewtonTerms:
    """Residuals r, their Jacobian J and the model's stations at recent z, shared by IPOPT's callbacks.

    IPOPT asks for f at a trial point and, once it accepts the point, for the
    gradient and the Hessian there. With differences, f needs one plain
    integration and J, asked for only at accepted points, one more per fitted
    direction (:data:`DIFFERENCE_STEP`, all in one mapped call). With
    sensitivities (``method = "sensitivities"``), r, J and the stations come
    from one forward-sensitivity integration at every trial point, since damped
    fits accept nearly all of them. A few
    recent points are kept, since the solution IPOPT returns need not be the
    last point it tried.
    """

    def __init__(
        self,
        problem: FitProblem,
        free: list[int],
        bounds: tuple[np.ndarray, np.ndarray],
        *,
        method: JacobianMethod = "differences",
        threads: int = 1,
        keep: int = 8,
        stop_requested: StopRequested | None = None,
    ) -> None:
        self.problem, self.free, self.bounds, self.threads, self.keep = problem, free, bounds, threads, keep
        self.scale = 1.0 / problem.valid_count
        self.method = method
        self._sensitivities: ca.Function | None = None
        self.stop_requested = stop_requested or (lambda: False)
        self.points: OrderedDict[bytes, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.jacobians: OrderedDict[bytes, np.ndarray] = OrderedDict()
        # Plain integrations and Jacobians computed, for the benchmarks.
        self.integrations = 0
        self.jacobian_count = 0
        # Set when Ctrl-C arrived inside a callback: from then on every callback answers NaN, so
        # IPOPT gives up at once, and refine() raises KeyboardInterrupt once the solver has returned.
        self.interrupted = False
        # Set when _Converged stopped IPOPT because the next step would be below resolution.
        self.converged = False

    @property
    def sensitivities(self) -> ca.Function | None:
        """z -> (r, J, stations) by forward sensitivities (``method = "sensitivities"``), else None.

        Built when first asked for: a joint fit's Gauss-Newton steps, which take differences, never
        ask, and building it (differentiating the integrator) costs 15 ms at 19R.
        """
        if self.method == "sensitivities" and self._sensitivities is None:
            self._sensitivities = _sensitivity_function(self.problem, self.free)
        return self._sensitivities

    def residual(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (2ST,), model stations (2S, T)) at ``z``: one plain integration unless cached."""
        key = np.asarray(z, dtype=float).tobytes()
        if key not in self.points and self.method == "sensitivities":
            # Damped fits accept nearly every trial point: its sensitivities come with it.
            return self.at(z)[::2]
        return self.plain(z)

    def plain(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r, model stations) at ``z`` from the cache or one plain integration."""
        key = np.asarray(z, dtype=float).tobytes()
        if key not in self.points:
            positions = positions_at(self.problem, np.asarray(z, float).reshape(-1, 1))[0]
            self.integrations += 1
            self._keep(self.points, key, (self.problem.residual_of(positions), positions))
        self.points.move_to_end(key)
        return self.points[key]

    def at(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r (2ST,), J (2ST, 4) with zero columns where z is fixed, model stations (2S, T)) at ``z``."""
        z = np.asarray(z, dtype=float)
        key = z.tobytes()
        sensitivities = self.sensitivities
        if sensitivities is not None and (key not in self.jacobians or key not in self.points):
            r, jacobian, positions = (np.asarray(v) for v in sensitivities(z))
            self._keep(self.points, key, (r.ravel(), positions))
            self._keep(self.jacobians, key, jacobian)
            self.jacobian_count += 1
        elif key not in self.jacobians:
            self._keep(self.jacobians, key, self.differences(z)[1])
            self.jacobian_count += 1
        self.jacobians.move_to_end(key)
        r, positions = self.residual(z)
        return r, self.jacobians[key], positions

    def differences(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r, J (2ST, 4)) at ``z`` by plain integrations only: forward differences of r in the free
        directions (backwards at an upper bound). J is not kept: :meth:`at` gives the terms' own."""
        steps = {index: self._difference_step(z, index) for index in self.free}
        r, shifted = self._residuals(z, [_moved(z, index, step) for index, step in steps.items()])
        jacobian = np.zeros((r.size, Z_SIZE))
        for (index, step), moved in zip(steps.items(), shifted, strict=True):
            jacobian[:, index] = (moved - r) / step
        return r, jacobian

    def accurate(self, z: np.ndarray, standard_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r, J (2ST, 4)) at ``z`` by second-order differences of r in the free directions.

        Each direction's step is ACCURATE_STEP_OF_STANDARD_ERROR of its ``standard_error`` (F,), within
        ACCURATE_STEP_RANGE of its DIFFERENCE_STEP (see there); central differences, or one-sided ones
        of second order (4 r1 - 3 r0 - r2) / 2h where z - h would pass a bound. Up to 2 F plain
        integrations, in one mapped call (fewer where a step is DIFFERENCE_STEP: ACCURATE_STEP_REUSE).
        """
        if self.problem.method == "bdf-dae":
            # The integrator the simulator chose (pipeline.simulate.default_method). The DAE's stations are
            # rougher at the scale of these steps (29R on the DAE, the sample: the damping column erred by
            # 1e-2 over 1 to 3 standard errors, which left a fit 2 standard errors short).
            r, jacobian, _ = self.at(z) if self.method == "sensitivities" else (*self.differences(z), None)
            return r, jacobian
        low, high = ACCURATE_STEP_RANGE
        points, formulas = [], []
        for index, error in zip(self.free, standard_error, strict=True):
            forward = DIFFERENCE_STEP[index]
            step = float(np.clip(ACCURATE_STEP_OF_STANDARD_ERROR * error, low * forward, high * forward))
            if forward / ACCURATE_STEP_REUSE <= step <= forward * ACCURATE_STEP_REUSE:
                step = forward  # the forward point of differences() at this z serves
            step = -step if z[index] + step > self.bounds[1][index] else step
            central = self.bounds[0][index] <= z[index] - step <= self.bounds[1][index]
            points += [_moved(z, index, step), _moved(z, index, -step if central else 2.0 * step)]
            formulas.append((index, step, central))
        r, shifted = self._residuals(z, points)
        jacobian = np.zeros((r.size, Z_SIZE))
        for number, (index, step, central) in enumerate(formulas):
            near, far = shifted[2 * number], shifted[2 * number + 1]
            jacobian[:, index] = (
                (near - far) / (2 * step) if central else (4 * near - 3 * r - far) / (2 * step)
            )
        return r, jacobian

    def second_order_jacobian(self, z: np.ndarray, forward: np.ndarray) -> np.ndarray:
        """J (2ST, 4) at ``z`` by second-order differences (:meth:`accurate`), kept as z's Jacobian.

        A forward difference over h errs by about h / 2 times the residuals' curvature, so near the
        optimum its Gauss-Newton step is off by a share of h: on the tracked sample (undamped, 69R and
        89R) steps of 1.0-1.2e-4 decade, one standard error and just above RESOLUTION_STEP, each way
        in turn, which IPOPT's line search then chased through the integrator's noise (8 to 11
        iterations, 16 to 21 integrations, against 3 to 4 and 7 to 8 on the orders beside them). One
        second-order Jacobian (one or two plain integrations) decides instead: there 4 iterations
        each, and every order's K_theta within 2e-4 decade of the forward-only fit's (both stop within
        about RESOLUTION_STEP of the optimum: at 39R 1.2e-4 and 8e-5 decade from the vertex of f
        sampled every 1e-4 decade). ``forward`` (at z) gives the standard errors that set its steps.
        """
        columns = forward[:, self.free]
        r, _ = self.plain(z)
        standard_error = standard_errors(columns, r, round(2.0 / self.scale))
        _, jacobian = self.accurate(z, standard_error)
        key = np.asarray(z, dtype=float).tobytes()
        self._keep(self.jacobians, key, jacobian)
        return jacobian

    def _difference_step(self, z: np.ndarray, index: int) -> float:
        """DIFFERENCE_STEP of entry ``index``, negative where a forward step would pass its upper bound."""
        step = DIFFERENCE_STEP[index]
        return -step if z[index] + step > self.bounds[1][index] else step

    def _residuals(self, z: np.ndarray, shifted: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        """r at ``z`` and at each of ``shifted``: those not cached simulated together in one mapped call
        of ``threads`` threads (the point at z alone, as a trial point is simulated alone)."""
        r, _ = self.plain(z)
        found = {
            point.tobytes(): self.points[point.tobytes()][0]
            for point in shifted
            if point.tobytes() in self.points
        }
        missing = [point for point in shifted if point.tobytes() not in found]
        if missing:
            columns = positions_at(self.problem, np.column_stack(missing), self.threads)
            self.integrations += len(missing)
            for point, positions in zip(missing, columns, strict=True):
                found[point.tobytes()] = self.problem.residual_of(positions)
                self._keep(self.points, point.tobytes(), (found[point.tobytes()], positions))
        return r, [found[point.tobytes()] for point in shifted]

    def _keep(self, cache: OrderedDict, key: bytes, value) -> None:
        cache[key] = value
        if len(cache) > self.keep:
            cache.popitem(last=False)

    def objective(self, z: np.ndarray) -> float:
        r = self.residual(z)[0]
        return 0.5 * self.scale * float(r @ r)


def _moved(z: np.ndarray, index: int, step: float) -> np.ndarray:
    """A copy of z with ``step`` added to entry ``index``."""
    moved = np.array(z, dtype=float)
    moved[index] += step
    return moved


def _sensitivity_function(problem: FitProblem, free: list[int]) -> ca.Function:
    """z -> (r, J (2ST, 4), positions) by forward sensitivities in the ``free`` directions."""
    z = ca.MX.sym("z", Z_SIZE)
    # One integration feeds every output: the residuals are formed from the positions.
    positions = problem.positions(z)
    residual = ca.vec((positions - problem.observed_m) * problem.mask) / problem.spec.length_m
    seeds = np.zeros((Z_SIZE, len(free)))
    seeds[free, range(len(free))] = 1.0
    jacobian = ca.jtimes(residual, z, ca.DM(seeds)) @ ca.DM(seeds.T)
    return ca.Function("r_J_positions", [z], [residual, jacobian, positions])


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

    Below resolution: smaller in every fitted entry of z than fit_gauss_newton.STEP_OF_STANDARD_ERROR of its
    standard error or its RESOLUTION_STEP there, the step clipped to the bounds.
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
        step = self._step(z, jacobian, r)
        if step is None:
            return [0]
        converged = below_resolution(self.terms, self.free, jacobian[:, self.free], r, step)
        if not converged and self._within_difference_step(step):
            jacobian = self.terms.second_order_jacobian(z, jacobian)
            step = self._step(z, jacobian, r)
            if step is None:
                return [0]
            converged = below_resolution(self.terms, self.free, jacobian[:, self.free], r, step)
        self.terms.converged = converged
        return [int(converged)]

    def _step(self, z: np.ndarray, jacobian: np.ndarray, r: np.ndarray) -> np.ndarray | None:
        """The Gauss-Newton step (F,) of the fitted entries from ``z`` within the bounds (None: singular)."""
        lower, upper = (bound[self.free] for bound in self.bounds)
        try:
            solved = np.linalg.lstsq(jacobian[:, self.free], r, rcond=None)[0]
        except np.linalg.LinAlgError:
            return None
        return np.clip(z[self.free] - solved, lower, upper) - z[self.free]

    def _within_difference_step(self, step: np.ndarray) -> bool:
        """Whether a step by forward differences may be their own error: every entry within half its
        DIFFERENCE_STEP h (see _GaussNewtonTerms.second_order_jacobian).

        The step's error is about h / 2 times the ratio of the residuals' curvature term to J^T J,
        which is Gauss-Newton's rate of convergence and below 1 wherever it converges: a longer step
        is not the error alone, and IPOPT goes on without a second-order Jacobian.
        """
        if self.terms.method != "differences":
            return False  # the sensitivities' Jacobian has no such error
        return bool(np.all(np.abs(step) <= 0.5 * np.take(DIFFERENCE_STEP, self.free)))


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
    integrations : int
        Integrations the solver ran (a sensitivity integration counts as one).
    """

    z: np.ndarray
    stats: dict
    residual: np.ndarray
    jacobian: np.ndarray
    stations_m: np.ndarray
    objective: float
    free: tuple[int, ...] = (K_INDEX,)
    valid_count: int = 1
    integrations: int = 0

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
    threads: int = 1,
    jacobian: JacobianMethod | None = None,
) -> Refinement:
    """IPOPT from ``start_log10`` (the rest of z at 1, 0 and 0), or from the whole of ``start``.

    The gradient J^T r and the Gauss-Newton Hessian J^T J are both built from
    the residual Jacobian J in the directions being fitted, by forward
    differences (``jacobian = "differences"``: one plain integration per
    fitted direction, run in ``threads`` threads) or the integrator's forward
    sensitivities (``"sensitivities"``); by default differences for an
    undamped model only (:func:`default_jacobian`). On an undamped model a
    sensitivity integration costs 6 to 13 plain ones (measured at 49R and
    99R), so differences make an accepted step cost 1 + F plain integrations;
    the two Jacobians agree to about 1e-3 (:data:`DIFFERENCE_STEP`). Either
    way a trial point costs one plain integration. IPOPT stops at its own tests or
    ours (:class:`_Converged`). A joint fit (two or more fitted entries) first
    takes projected Gauss-Newton steps (:func:`pipeline.fit_gauss_newton.gauss_newton`) and asks IPOPT
    only if those do not converge; the statistics then count both's iterations.
    When ``stop_requested()`` turns true, the solver is stopped at its next
    evaluation and KeyboardInterrupt raised.
    """
    free = free_indices(params, problem.damping)
    lower, upper = bounds_of(params, problem)
    terms = _GaussNewtonTerms(
        problem,
        free,
        (lower, upper),
        method=jacobian or default_jacobian(problem.damping),
        threads=threads,
        stop_requested=stop_requested,
    )
    first = np.array([start_log10, 1.0, 0.0, 0.0]) if start is None else np.asarray(start, float)
    first = np.clip(first, np.minimum(lower, upper), np.maximum(lower, upper))
    found = gauss_newton(terms, first) if len(free) > 1 else Steps(first, 0)
    if found.status is not None and found.residual is not None and found.jacobian is not None:
        stats: dict = {"return_status": found.status, "success": True, "iter_count": found.steps}
        z_best, r, jacobian_best = found.z, found.residual, found.jacobian
        positions = terms.plain(z_best)[1]
    else:
        stats, z_best = _ipopt(problem, terms, found.z, params, objective_scale=terms.objective(first))
        stats["iter_count"] = int(stats.get("iter_count", 0)) + found.steps
        r, jacobian_best, positions = terms.at(z_best)
    return Refinement(
        z=z_best,
        stats=stats,
        residual=r,
        jacobian=jacobian_best[:, free],
        stations_m=as_stations(positions),
        objective=terms.objective(z_best),
        free=tuple(free),
        valid_count=problem.valid_count,
        integrations=terms.integrations + (terms.jacobian_count if terms.method == "sensitivities" else 0),
    )


def _ipopt(
    problem: FitProblem,
    terms: _GaussNewtonTerms,
    first: np.ndarray,
    params: FitParams,
    *,
    objective_scale: float,
) -> tuple[dict, np.ndarray]:
    """IPOPT from ``first`` on the shared terms: (its statistics, its solution z)."""
    z = ca.MX.sym("z", Z_SIZE)
    lower, upper = terms.bounds
    # Kept alive while the solver runs.
    objective = _Objective(terms, "fit_f")
    gradient, hessian = _Gradient(terms, "fit_grad_f"), _Hessian(terms, "fit_hess_lag")
    converged = _Converged(terms, terms.free, (lower, upper))
    solver = ca.nlpsol(
        "fit",
        "ipopt",
        {"x": z, "f": objective(z)},
        {
            "grad_f": gradient,
            "hess_lag": hessian,
            "iteration_callback": converged,
            "ipopt": _ipopt_options(params, objective_scale, joint=len(terms.free) > 1),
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
    return stats, np.asarray(solution["x"]).ravel()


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
