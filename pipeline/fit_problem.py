"""One order's fit problem: the model, its integrator and the objective, and the decade grid.

The objective is the least-squares distance between the model's stations and
the observed ones over every valid station of every frame from release to
the end of the window, in units of the whip length:

    f(z) = 1/(2 n) * sum_{t,k valid} |p_model,k(t; z) - p_obs,k(t)|^2 / L^2

with z = [log10 K_theta, damping scale, release offset in ms, release angle in
degrees]; the parameters not fitted stay at 1, 0 and 0 (the damping scale of a
law without a coefficient of its own, Kelvin-Voigt's beta, is always fitted).
This module owns z's layout, the window of observations, the CasADi functions
of one order (:class:`FitProblem`), the paper's decade grid over them, and
which entries of z are fitted within which bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from pipeline.config import DAMPING_LAWS, FitParams, SimulationParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.metrics import relative_error_percent, summarise
from pipeline.prbm import PrbmModel, build_model
from pipeline.records import BaseDrive, GridPoint, InitialState, StationTracks
from pipeline.simulate import initial_state_vector, make_simulator

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Solved_Step_Below_Resolution")
# z = [log10 K_theta, damping scale, release offset (ms), release angle (deg)]: every entry of order one.
Z_SIZE = 4
K_INDEX, DAMPING_INDEX, OFFSET_INDEX, ANGLE_INDEX = range(Z_SIZE)
OFFSET_UNIT_S = 1e-3
ANGLE_UNIT_RAD = math.pi / 180.0


GRID_TOLERANCE = 1e-4
"""rtol and atol of the decade grid's integrations (the fit's own where looser). The grid only chooses
where IPOPT starts, among values a decade apart: on the tracked sample (Tab. 2's 12 orders, undamped,
under Eq. 12 and the consistent law) each grid's best point was the same as at the fit's 1e-6, its
objectives within 3e-3, 1.3e-2 and 7e-3 of theirs and its RMS errors within 4e-5, 1.3e-4 and 7e-5 m,
and the start drawn from it (:func:`pipeline.fit_one._bracketed_start`) moved by at most 1.5e-3, 4e-3
and 1.2e-4 decade, for 40 % less CPU time undamped (the dearest grids: 99R 7.7 s -> 4.5 s) and 20-60 %
less damped."""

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
    observed_m : (2S, T) float64
        The observed stations, interleaved x, y as the model's, zero where not valid.
    mask : (2S, T) float64
        1 where an observation enters the residuals, else 0.
    damping : str
        The damping law.
    method : {"adams", "bdf-dae", "bdf-ode", "sdirk", "adams-sdirk"}
        The integrator that runs (:func:`pipeline.simulate.default_method`).
    grid_positions : casadi.Function or None
        As :attr:`positions`, integrated at :data:`GRID_TOLERANCE`, for the decade grid (None: the
        grid uses :attr:`positions`).
    """

    order: int
    spec: WhipSpec
    observations: StationTracks
    positions: ca.Function
    residuals: ca.Function
    objective: ca.Function
    valid_count: int
    observed_m: np.ndarray
    mask: np.ndarray
    damping: str = "eq12"
    method: str = "bdf-ode"
    grid_positions: ca.Function | None = None

    def residual_of(self, positions_m: np.ndarray) -> np.ndarray:
        """Masked residuals / L (2 S T,) of model stations (2S, T), in the order of :attr:`residuals`."""
        return ((positions_m - self.observed_m) * self.mask).ravel(order="F") / self.spec.length_m


def build_problem(
    spec: WhipSpec,
    order: int,
    observations: StationTracks,
    simulation: SimulationParams,
    *,
    initial: InitialState | None = None,
    drive: BaseDrive | None = None,
    fit_until_s: float | None = None,
    grid: bool = True,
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
    grid : bool
        Also build :attr:`FitProblem.grid_positions` (a second integrator) for :func:`evaluate_grid`.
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
    z = ca.MX.sym("z", Z_SIZE)
    positions, method = _stations_of(model, z, observations.t_s, simulation, initial, drive)
    n_times = observations.t_s.size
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
        observed_m=observed,
        mask=mask,
        damping=simulation.damping,
        method=method,
        grid_positions=_grid_positions(model, observations.t_s, simulation, initial, drive) if grid else None,
    )


def _stations_of(
    model: PrbmModel,
    z: ca.MX,
    t_s: np.ndarray,
    simulation: SimulationParams,
    initial: InitialState | None,
    drive: BaseDrive | None,
) -> tuple[ca.MX, str]:
    """The model's stations (2S, T) at ``t_s`` as an expression of z, and the integrator's method."""
    simulator = make_simulator(model, t_s, simulation, drive=drive)
    # In relative angles, adding the release angle to theta_0 turns the whole chain about the pivot.
    turn = np.zeros(2 * model.n_links)
    turn[0] = ANGLE_UNIT_RAD
    x0 = ca.DM(initial_state_vector(model, initial, simulator.drive)) + ca.DM(turn) * z[ANGLE_INDEX]
    states = simulator.integrator(x0=x0, p=ca.vertcat(z[K_INDEX], z[DAMPING_INDEX]))["xf"]
    # The states feed one mapped function only: CasADi integrates once more for every other use of
    # them when it differentiates the graph.
    offsets = ca.repmat(z[OFFSET_INDEX] * OFFSET_UNIT_S, 1, t_s.size)
    return _shifted_stations(model).map(t_s.size)(states, offsets), simulator.method


def _grid_positions(
    model: PrbmModel,
    t_s: np.ndarray,
    simulation: SimulationParams,
    initial: InitialState | None,
    drive: BaseDrive | None,
) -> ca.Function:
    """z -> model stations (2S, T) integrated at GRID_TOLERANCE (or the fit's own, where looser)."""
    loose = replace(
        simulation, rtol=max(simulation.rtol, GRID_TOLERANCE), atol=max(simulation.atol, GRID_TOLERANCE)
    )
    z = ca.MX.sym("z", Z_SIZE)
    return ca.Function("grid_positions", [z], [_stations_of(model, z, t_s, loose, initial, drive)[0]])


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
    degrees). The simulations run in ``threads`` threads of one CasADi map, at :data:`GRID_TOLERANCE`
    when the problem has :attr:`FitProblem.grid_positions`. If any of them fails, each is run alone
    and the failed ones get an infinite objective.
    """
    values = np.asarray(grid_log10, dtype=float)
    z = np.vstack([values, *(np.full_like(values, v) for v in rest)])
    positions = problem.positions if problem.grid_positions is None else problem.grid_positions
    try:
        columns: list[np.ndarray | None] = list(positions_at(problem, z, threads, positions=positions))
    except RuntimeError:
        columns = [_positions_or_none(positions, z[:, i]) for i in range(values.size)]
    return tuple(
        _grid_point(problem, value, as_stations(column))
        if column is not None
        else GridPoint(float(value), math.inf, math.inf, math.inf, ())
        for value, column in zip(values, columns, strict=True)
    )


def positions_at(
    problem: FitProblem, z: np.ndarray, threads: int = 1, *, positions: ca.Function | None = None
) -> list[np.ndarray]:
    """The model's stations (2S, T) at each column of ``z`` (4, m), simulated in ``threads`` threads.

    ``positions`` is the function of z simulated (default :attr:`FitProblem.positions`).

    Raises
    ------
    RuntimeError
        When any of the simulations fails.
    """
    count = z.shape[1]
    n_times = problem.observations.t_s.size
    workers = max(1, min(threads, count))
    # One thread: a serial map, so no C++ thread runs the integrator outside Python's own threads
    # (inside a Dask worker's task thread, a one-thread map ended once in an interpreter
    # SystemError; a serial map costs nothing there).
    positions = problem.positions if positions is None else positions
    mapped = positions.map(count, "thread", workers) if workers > 1 else positions.map(count)
    flat = np.asarray(mapped(z))
    return [flat[:, i * n_times : (i + 1) * n_times] for i in range(count)]


def _positions_or_none(positions: ca.Function, z: np.ndarray) -> np.ndarray | None:
    try:
        return np.asarray(positions(z))
    except RuntimeError:
        return None


def as_stations(flat: np.ndarray) -> np.ndarray:
    """(2S, T) interleaved positions -> (T, S, 2)."""
    return flat.T.reshape(flat.shape[1], -1, 2)


def fits_damping(params: FitParams, damping: str) -> bool:
    """Whether the damping scale is fitted: asked for, or a law without a coefficient of its own.

    Never under ``"off"``, which has nothing to scale.
    """
    law = DAMPING_LAWS[damping]
    return law.name != "off" and (params.fit_damping or law.always_fitted)


def free_indices(params: FitParams, damping: str = "eq12") -> list[int]:
    """Indices of z that are fitted: log10 K_theta always, then those the options ask for."""
    return (
        [K_INDEX]
        + [DAMPING_INDEX] * fits_damping(params, damping)
        + [OFFSET_INDEX] * params.fit_release_offset
        + [ANGLE_INDEX] * (params.start == "fitted")
    )


def bounds_of(params: FitParams, problem: FitProblem) -> tuple[np.ndarray, np.ndarray]:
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
