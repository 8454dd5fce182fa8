"""Integrate a built PRBM and sample its stations.

The integrator is SUNDIALS CVODES (variable-order BDF, Newton iteration with
a dense direct linear solver on the AD Jacobian) through CasADi. The state is
link angles (rad) and rates (rad/s). The default tolerances, rtol = atol =
1e-6, keep station positions within about 1e-7 m of a converged solution over
1 s at N = 99, K_theta = 1 (far below what a camera resolves); the tests that
compare with an independent scipy implementation tighten both to 1e-10.
Stiffness grows like N^2 K_theta; BDF copes at N = 99, K_theta = 1. Without
damping the highest chain modes stay excited and must be resolved, so
undamped high orders take many more steps than damped ones.

A :class:`Simulator` is built once per model and output grid and can be
re-run for any parameters; its :attr:`Simulator.trajectory` is a CasADi
Function, so the fit can differentiate station positions with respect to
log10 K_theta and the damping scale (CVODES forward sensitivities).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from pipeline.config import SimulationParams
from pipeline.errors import PipelineError
from pipeline.prbm import PrbmModel, absolute_from_state, state_from_absolute
from pipeline.records import InitialState, RecordError, SimResult, StationTracks, frozen_array


class SimulationError(PipelineError, RuntimeError):
    """The integrator failed or was given unusable inputs."""


@dataclass(frozen=True, eq=False)
class Simulator:
    """A CVODES integrator for one model and one output grid.

    Attributes
    ----------
    model : PrbmModel
    t_s : (T,) float64
        Output times, seconds from release (t = 0 is the initial state).
    params : SimulationParams
    integrator : casadi.Function
        ``(x0[2n], p[2]) -> xf[2n, T]``.
    trajectory : casadi.Function
        ``(x0[2n], p[2]) -> xy[2S, T]``: station positions at every output
        time, differentiable with respect to ``p`` and ``x0``.
    """

    model: PrbmModel
    t_s: np.ndarray
    params: SimulationParams
    integrator: ca.Function
    trajectory: ca.Function


def _check_times(t_s: np.ndarray) -> np.ndarray:
    try:
        times = frozen_array("t_s", t_s, (None,))
    except RecordError as error:
        raise SimulationError(str(error)) from error
    if times.size == 0:
        raise SimulationError("t_s: expected at least one output time, got none")
    if times[0] < 0 or np.any(np.diff(times) <= 0):
        raise SimulationError("t_s: expected strictly increasing times starting at or after 0 s")
    return times


def make_simulator(model: PrbmModel, t_s: np.ndarray, params: SimulationParams | None = None) -> Simulator:
    """Build the CVODES integrator of ``model`` with outputs at ``t_s``.

    Parameters
    ----------
    model : PrbmModel
    t_s : (T,) array_like
        Output times, seconds, strictly increasing, >= 0; integration starts
        at t = 0.
    params : SimulationParams, optional
        Tolerances and step budget; defaults as in :class:`SimulationParams`.

    Returns
    -------
    Simulator
    """
    params = SimulationParams() if params is None else params
    times = _check_times(t_s)
    x = ca.SX.sym("x", 2 * model.n_links)
    p = ca.SX.sym("p", 2)
    dae = {"x": x, "p": p, "ode": model.ode(x, p)}
    options = {
        "abstol": params.atol,
        "reltol": params.rtol,
        "max_num_steps": params.max_num_steps,
        "disable_internal_warnings": True,
    }
    integrator = ca.integrator("prbm_cvodes", "cvodes", dae, 0.0, list(times), options)
    x0 = ca.MX.sym("x0", 2 * model.n_links)
    p_mx = ca.MX.sym("p", 2)
    states = integrator(x0=x0, p=p_mx)["xf"]
    positions = model.stations.map(times.size)(states)
    trajectory = ca.Function("prbm_trajectory", [x0, p_mx], [positions], ["x0", "p"], ["xy"])
    return Simulator(model=model, t_s=times, params=params, integrator=integrator, trajectory=trajectory)


def parameter_vector(k_theta: float, damping_scale: float) -> np.ndarray:
    """The model's parameter vector ``[log10 K_theta, damping_scale]``."""
    if not (math.isfinite(k_theta) and k_theta > 0):
        raise SimulationError(f"k_theta: expected a finite positive number, got {k_theta!r}")
    if not (math.isfinite(damping_scale) and damping_scale >= 0):
        raise SimulationError(f"damping_scale: expected a finite number >= 0, got {damping_scale!r}")
    return np.array([math.log10(k_theta), damping_scale])


def initial_state_vector(model: PrbmModel, initial: InitialState | None) -> np.ndarray:
    """The CasADi state for ``initial`` (default: the paper's release, straight along +x at rest)."""
    initial = InitialState.at_rest_horizontal(model.n_links) if initial is None else initial
    if initial.angles_rad.size != model.n_links:
        raise SimulationError(
            f"initial: expected {model.n_links} link angles for order {model.order}, "
            f"got {initial.angles_rad.size}"
        )
    return state_from_absolute(initial.angles_rad, initial.rates_rad_s)


def run(
    simulator: Simulator,
    k_theta: float,
    *,
    initial: InitialState | None = None,
    damping_scale: float = 1.0,
) -> SimResult:
    """Run a built :class:`Simulator` for one set of parameters.

    Raises
    ------
    SimulationError
        If CVODES fails (the message says which settings to change).
    """
    model = simulator.model
    p = parameter_vector(k_theta, damping_scale)
    x0 = initial_state_vector(model, initial)
    try:
        states = np.asarray(simulator.integrator(x0=x0, p=p)["xf"]).T
    except RuntimeError as error:
        raise SimulationError(
            f"CVODES failed for order {model.order}, K_theta={k_theta:g}: {str(error).splitlines()[0]}; "
            "try looser tolerances or a larger simulation.max_num_steps"
        ) from error
    if not np.all(np.isfinite(states)):
        raise SimulationError(
            f"CVODES returned non-finite states for order {model.order}, K_theta={k_theta:g}"
        )
    angles, rates = absolute_from_state(states)
    positions = np.asarray(model.stations.map(states.shape[0])(states.T))
    stations = positions.T.reshape(states.shape[0], -1, 2)
    return SimResult(
        stations=StationTracks(t_s=simulator.t_s, station_s_m=model.station_s_m, stations_m=stations),
        angles_rad=angles,
        rates_rad_s=rates,
        order=model.order,
        k_theta=float(k_theta),
        damping_scale=float(damping_scale),
    )


def simulate(
    model: PrbmModel,
    k_theta: float,
    t_s: np.ndarray,
    *,
    initial: InitialState | None = None,
    damping_scale: float = 1.0,
    params: SimulationParams | None = None,
) -> SimResult:
    """Simulate the PRBM from ``initial`` and sample it at ``t_s``.

    Parameters
    ----------
    model : PrbmModel
        From :func:`pipeline.prbm.build_model`.
    k_theta : float
        Stiffness coefficient of Eq. 3, > 0.
    t_s : (T,) array_like
        Output times, seconds from release, strictly increasing, >= 0.
    initial : InitialState, optional
        Absolute link angles and rates at t = 0; default horizontal at rest.
    damping_scale : float
        Multiplier of the damping law's coefficient (0 turns it off).
    params : SimulationParams, optional
        Tolerances and step budget.

    Returns
    -------
    SimResult
        Angles and rates (T, N + 1), stations (T, S, 2) in metres.
    """
    return run(make_simulator(model, t_s, params), k_theta, initial=initial, damping_scale=damping_scale)
