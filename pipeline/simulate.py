"""Integrate a built PRBM and sample its stations.

Three SUNDIALS integrators through CasADi and a fixed-step implicit
Runge-Kutta method, chosen by :func:`default_method` from the damping law,
the size of the chain and the tolerances:

``"adams-sdirk"`` (undamped free chains of :data:`SDIRK_MIN_LINKS` links or more, default tolerances)
    ``"adams"`` below K_theta = :data:`SDIRK_MIN_K_THETA`, ``"sdirk"`` from it,
    chosen inside the integrator Function from its parameter (the fit varies
    K_theta inside one Function): each where it is accurate and, at 99R, the
    faster. The bundled sample's 99R undamped fit: 9.4 s against 36 s with
    Adams alone (load 4-6 on 2 cores), K_theta 1.7e-4 decade from Adams' (0.76
    of its 95 % half-width, inside its interval).
``"sdirk"``
    Hairer and Wanner's SDIRK4 (:data:`SDIRK_TABLEAU`: five stages, order 4,
    L-stable) with a fixed step (:data:`SDIRK_STEPS_PER_PENDULUM_TIME`), in
    relative angles. It does not resolve the highest chain modes: those whose
    period is shorter than a few steps it damps within a few steps, whatever
    K_theta, so its cost does not follow K_theta. Each stage's accelerations
    take :data:`SDIRK_ITERATIONS` simplified-Newton updates
    (:func:`pipeline.prbm.implicit_stage_update`): the residual is the joint
    torques the motion needs (Newton-Euler, O(N)); the Newton matrix M + c K
    + c C^T G C (mass matrix, springs, tension along the links) is solved in
    O(N) by the articulated-body algorithm with joint armatures and extra
    link inertias; no iteration count or step depends on the solution, so
    the stations are smooth in the parameters (the fit's difference
    quotients).

    Measured against a converged solution (Adams at rtol = atol = 1e-10),
    1 s from the straight start, 49R to 99R: at most 3.5e-5 m for K_theta =
    1e-8 to 100 (the tip's crack of the softest chains: 99R at 1e-8; 1.8e-5 m
    at 1e-4), 5e-7 m from K_theta = 1e-2. From the bundled sample's observed
    start, whose kinks between links excite every mode, 6.8e-5 m at 99R
    (Adams: 1.2e-7 m). After a soft chain's second crack (within 1 s for a
    whip shorter than 1 m, or in a longer window), millimetres: hence
    :data:`SDIRK_MIN_K_THETA`. CPU time for 1 s, K_theta = 1: 0.28 s at 99R
    against Adams' 0.68-0.74 s, 0.14 s at 49R against 0.17 s (load 4-6 on 2
    cores); at 10 Adams takes 13x as long (3.6 s at 99R), at 100 47x (13 s);
    at K_theta <= 1e-2, where Adams' steps are long, it takes 2.5-4x less
    (99R: 0.07-0.11 s). Tolerances tighter than the defaults
    (:data:`SDIRK_MIN_TOLERANCE`) ask for Adams.

    Rejected: CasADi's ``collocation`` integrator (Radau, 400 elements: 1e-5 m
    at 19R but 0.7 s there in the virtual machine, 30x Adams; a full Newton
    step and a sparse factorisation at every iteration of every element, its
    Newton failing at K_theta = 10); IDAS (BDF) on the DAE, undamped: 1.9 s
    (K_theta = 1) and 4.8 s (10) at 99R, rtol 1e-6, as BDF orders 3 to 5 are
    unstable near the imaginary axis (max order 3: 5.0 s and 19 s); IDAS at
    max order 2 (A-stable BDF2): 0.37 s at rtol 3e-5 with 7e-5 m, 0.6 s at
    1e-5, order 2 needing 7000 steps. Kept from the trials: the tension term
    of the Newton matrix (99R, K_theta = 1e-4, 1.25e-3 s steps, 3 updates:
    1.4e-3 m with it, 2.2e-3 m without), and one function for the residual
    and the solve, which share the angles' sines and cosines (1.5x less CPU
    time than two).
``"adams"`` (other undamped models)
    CVODES Adams-Moulton with functional iteration on the explicit ODE
    (:attr:`pipeline.prbm.PrbmModel.ode`) in absolute angles and rates.
    Without damping the highest chain modes persist and every method must
    step at their time scale; Adams then costs about two right-hand sides
    per step, with no Jacobian and no linear solve. (A looser corrector test,
    ``nonlin_conv_coeff`` 1.0 for SUNDIALS' 0.1, takes one and a half times
    less CPU time at 99R, K_theta = 1, but the solution is then rougher in
    the parameters: at rtol 1e-11 (4R) its finite differences miss the
    forward sensitivities by 1.3e-4 of their size, against 1e-5 with 0.1,
    and the fit's difference quotients would inherit that. At the default
    tolerances 0.2 keeps them as smooth as 0.1 does, but calls the right-hand
    side less often only for short or soft chains: over K_theta = 1e-4 to 100,
    1 s, 14 % fewer calls at 4R, 9 % at 9R, 2 % at 29R and 7 % more at 39R
    (19R, K_theta = 1: 3794 calls against 4608; 39R, K_theta = 10: 45395
    against 40563), the looser test failing CVODES' error test more often
    where the stiff modes bound the step. Not taken: it would buy speed where
    runs are short at the cost of the longer ones.) (A fixed-step velocity
    Verlet at its stability limit needs six times fewer right-hand sides at
    99R, K_theta = 1, for a station error of 3e-6 m; but with its step capped
    at 1e-4 s it errs by 1e-4 to 7e-4 m at N = 19 to 49, K_theta <= 1e-2,
    and its step would have to follow K_theta, which the fit varies inside
    one integrator Function.)
``"bdf-dae"`` (damped models of 45 links or more)
    IDAS (variable-order BDF) on the Newton-Euler DAE in absolute angles
    (:attr:`pipeline.prbm.PrbmModel.dae`). Joint damping damps a chain's
    modes the more the higher their frequency, so BDF steps over the fastest
    ones; each Newton step factorises a banded sparse Jacobian in O(N)
    instead of the explicit ODE's dense 2n x 2n one. Algebraic variables are
    excluded from the error test; their initial values are solved for.
``"bdf-ode"`` (damped models of fewer than 45 links)
    CVODES BDF on the explicit ODE with a dense Newton matrix, factorised by
    LAPACK's dense LU: for short chains the dense matrix is cheaper than the
    DAE's three-and-a-half times larger sparse one, and CVODES takes fewer
    steps than IDAS does on the DAE, with half the Newton iterations per
    step (29R: 220-510 steps and 1.1 iterations a step, against 280-600 and
    2.1-2.3). The Newton matrix holds only the springs' and dampers' part of
    the Jacobian (:func:`pipeline.prbm.ode_newton_jacobian`): the exact dense
    Jacobian cost 3x (19R) to 6x (29R) as many operations for the same
    iterations. Measured (1 s, rtol 1e-6, K_theta = 1, both compiled, CPU
    time, load 8-10 on 2 cores): the ODE is 1.8-2.2x faster than the DAE at
    29R, 1.9x at 39R, 1.3x at 49R (eq12) but its library then takes gcc 5x
    as long to compile (67 s against 10 s), and at 59R it is 7x slower
    (CasADi's OpenBLAS threads its 120 x 120 LU on a loaded machine).

The three SUNDIALS methods control the error in the angles (rad) and rates
(rad/s) with the same ``rtol`` and ``atol`` (the SDIRK's error is set by its
step, see above). At the defaults, rtol = atol = 1e-6, station
positions stay within about 1e-5 m of a converged solution over 1 s (N = 19
to 99, K_theta = 1e-4 to 100: at most 1.4e-5 m with the DAE, 1.7e-6 m with
Adams; the dense ODE at 19R and 29R at most 4e-6 m for K_theta <= 1 and
1e-5 m at 10, but under Eq. 12 at K_theta = 100 4.6e-5 m at 19R and 2e-5 m
at 29R; far below what a camera resolves); the tests that compare with an
independent scipy implementation tighten both to 1e-11.

Compiled right-hand sides
-------------------------
For models of :data:`COMPILE_MIN_LINKS` links or more, the right-hand
side, its Jacobian (BDF) and its first and
second forward derivatives (for sensitivities) are generated as C by
CasADi, compiled with the C compiler named by ``$CC`` (default ``gcc``, else
``cc``) and loaded as CasADi external functions (for the SDIRK, its whole
step and the step's forward derivative): several times faster than
CasADi's virtual machine (the dense ODE from :data:`ODE_COMPILE_MIN_LINKS`
to below :data:`DAE_MIN_LINKS` links, where it is the default: its C grows
faster than the DAE's). Libraries are cached in ``$WHIP_CACHE_DIR``
(default ``$XDG_CACHE_HOME/whip-pipeline``, else ``~/.cache/whip-pipeline``),
in ``casadi/``, named by a hash of the serialised model equations and the
CasADi version, so a model is compiled once per machine. A library is
compiled in a scratch directory and renamed into place, so concurrent
processes never load a partial file (two that miss together both compile
and the second rename wins, with identical content). Without a working
compiler the virtual machine evaluates the model and a
:class:`RuntimeWarning` says so. There the dense ODE's Newton matrix is
CasADi's exact Jacobian, not :func:`pipeline.prbm.ode_newton_jacobian`
(CasADi derives both the Jacobian and the sensitivities' forward derivatives
from one expression): the same solution within the tolerances, not to the
last digit. A library also holds the SUNDIALS integrators' entry point
``daeF`` and its forward derivative, so CVODES and IDAS call the compiled
code directly (:func:`_integrator_entry_points`).

What a call costs in CasADi
---------------------------
Short chains spend most of a run outside the model's equations. CasADi 3.8
times every call an integrator makes to its right-hand side or Jacobian
(``OracleFunction::calc_function`` reads ``std::clock()`` twice, a system
call of about 1 us on this 2-core machine), whatever ``record_time``,
``print_time`` or ``common_options`` say; with CasADi's own overhead a call
costs about 3 us beside 0.86 us of compiled right-hand side at 19R. With
``clock()`` stubbed out (a measurement, not a setting; 19R, K_theta = 1, CPU
time): undamped Adams 9.2 ms against 20.3 ms, the dense ODE 1.4 and 2.5 ms
against 2.1 and 3.7 ms (Eq. 12, consistent); ``benchmarks/bench_simulate.py
--timer-cost`` counts the timed calls, measures a read's cost and reruns the
benchmark's rows with ``clock()`` stubbed out. Adams takes two right-hand
sides a step (2376 steps, 4608 calls), so only fewer calls would pay, and
none of these gave fewer at equal accuracy (19R undamped, Adams 21.4 ms in
the same runs): Adams with Newton iterations (relative angles 24.9 ms;
absolute angles with the exact Jacobian 2640 steps and 2830 calls plus 138
Jacobians and their LU, by count no cheaper); BDF with Newton iterations
25.2 ms; the SDIRK 53 ms (Adams 19.9); CVODES' largest order (it picks 4; 3
and 2 take 1.5x and 3.3x as long); a given first step (the step count moves
by +-10 % with it, either way). The compiled code itself: -O2 and -O3 run
the 19R right-hand side slower than -O1 (0.99 against 0.86 us),
-fno-math-errno no faster. The dense ODE's linear solver: CasADi's ``qr``
22 %, ``csparse`` 8 %, ``lapackqr`` 40 % slower than LAPACK's LU. The dense
ODE in absolute angles (as Adams integrates; the springs' and dampers'
Newton matrix transformed to them), 19R: under the consistent law 10 %, 1.5 %
and 29 % faster at K_theta = 1e-2, 1 and 100 (fewer steps: 496 against 585,
403 against 423, 793 against 1062), under Eq. 12 3-7 % slower; not taken.

A driven base
-------------
A driven model (``base="driven"``) follows a :class:`~pipeline.records.BaseDrive`:
its samples are interpolated by a cubic spline, the spline over the simulated
time 0 .. T is fitted by a Chebyshev series of degree DRIVE_TERMS + 1
(within DRIVE_FIT_TOLERANCE_RAD of it, or an error says the drive is too fast
for the window), and the series' second derivative is the base link's angular
acceleration, a smooth function of time inside the integrator. Its
coefficients are appended to the oracle's parameters (no sensitivities are
asked for them), so one compiled library serves every drive. (CasADi's
piecewise-constant integrator input, one value per frame, would restart the
multistep methods at every frame and, at rtol = 1e-6, lose 0.3-0.7 degrees of
base angle over 1 s at 240 fps.)

A :class:`Simulator` is built once per model and output grid and can be
re-run for any parameters; its :attr:`Simulator.integrator` and
:attr:`Simulator.trajectory` are CasADi Functions, so the fit can
differentiate station positions with respect to log10 K_theta and the
damping scale (forward sensitivities of the integrator).
"""

from __future__ import annotations

import hashlib
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import casadi as ca
import numpy as np
from scipy.interpolate import CubicSpline

from pipeline import storage
from pipeline.config import SimulationParams
from pipeline.errors import PipelineError
from pipeline.prbm import (
    PrbmModel,
    absolute_from_state,
    implicit_stage_update,
    ode_newton_jacobian,
    state_from_absolute,
)
from pipeline.records import BaseDrive, InitialState, RecordError, SimResult, StationTracks, frozen_array

Method = Literal["adams", "bdf-dae", "bdf-ode", "sdirk", "adams-sdirk"]
"""Integration method (module docstring)."""

DAE_MIN_LINKS = 45
"""Smallest damped chain integrated as the banded DAE rather than the dense ODE: between the 40 links (39R)
where the ODE is 1.9x as fast and the 50 (49R) where it gains only 1.3x for five times the compile time
(module docstring)."""

SDIRK_MIN_LINKS = 45
"""Smallest undamped chain integrated by ``"adams-sdirk"`` rather than Adams alone, between the 40 links
(39R) where it takes 1.3x Adams' CPU time at K_theta = 1 and the 50 (49R) where it takes 0.84x: its cost
grows as the number of links, Adams' (stepping at the zigzag mode's time scale) about as its square
(module docstring)."""

SDIRK_MIN_K_THETA = 0.1
"""Where ``"adams-sdirk"`` switches: Adams below this K_theta, the SDIRK from it. Softer chains crack
again after their first swing (1.4 s sqrt(L / 1 m) after release) and the SDIRK, damping what it does not
resolve, then errs by millimetres (L = 0.5 m, 49R, K_theta = 1e-3: 1.1e-3 m at 1 s, Adams 4e-6 m; 1 m,
99R, K_theta = 1e-2 over 2 s: 5.6e-2 m, Adams 4.5e-3 m); from K_theta = 0.1 it stays within 8.3e-7 m
there (Adams 1.3e-7 m); and Adams is the faster below (99R: 0.33 s against 0.28 s at 0.1, 0.11 s
against 0.28 s at 1e-2)."""

SDIRK_MIN_TOLERANCE = 1e-6
"""The SDIRK serves only tolerances at least this loose (the defaults): its error (at most 3.5e-5 m over
1 s from a straight start, 6.8e-5 m from the sample's observed one) is fixed by its step, and tighter
tolerances ask for Adams' accuracy."""

SDIRK_STEPS_PER_PENDULUM_TIME = 768
"""Steps of the SDIRK per sqrt(L / g) (4.2e-4 s for a 1 m whip). What sets it: an observed start (the
fit's default) has kinks between links that excite every mode up to the zigzag, and the SDIRK damps
those it does not resolve (module docstring): on the bundled sample at 99R (K_theta = 0.99) the stations
then stay within 6.8e-5 m of a converged solution (1.3e-4 m at 512 steps, 2.5e-5 m at 2048: the error
falls about as the step) and the fitted K_theta lies 0.76 half-widths of Adams' 95 % interval from
Adams' (1.8 at 512 steps). The tip's crack of the softest chains needs less (99R, K_theta = 1e-4:
1.8e-5 m)."""

SDIRK_ITERATIONS = 3
"""Simplified-Newton updates of each SDIRK stage: at 768 steps per sqrt(L / g), 3 leave 1.8e-5 m at 99R,
K_theta = 1e-4 (at 512 steps 3 left 1.5e-4 m and 4 2e-5 m)."""

SDIRK_SEGMENT_STEPS = 64
"""Most steps of a segment of the SDIRK's step loop (:func:`_sdirk_segments`)."""

SDIRK_GAMMA = 0.25
SDIRK_TABLEAU = (
    (0.25,),
    (0.5, 0.25),
    (17 / 50, -1 / 25, 0.25),
    (371 / 1360, -137 / 2720, 15 / 544, 0.25),
    (25 / 24, -49 / 48, 125 / 16, -85 / 12, 0.25),
)
"""Hairer and Wanner's SDIRK4 (Solving ODEs II, Table IV.6.5): five stages, order 4, L-stable and stiffly
accurate (the last stage is the step's result)."""

COMPILE_MIN_LINKS = 10
"""Smallest chain whose equations are compiled to C; smaller ones run in milliseconds anyway."""

ODE_COMPILE_MIN_LINKS = 20
"""Smallest chain whose dense ODE (``"bdf-ode"``) is compiled: its library takes gcc several seconds per
model and law once per machine (12 s at 19R with the machine's two cores loaded five-fold), worth it where
a fit runs hundreds of simulations (19R up)."""

DRIVE_TERMS = 64
"""Chebyshev terms of a driven base's acceleration: follows drives up to about 20 Hz over 1 s."""

DRIVE_PARAMETERS = DRIVE_TERMS + 1
"""Drive coefficients appended to a driven model's oracle parameters (:class:`DriveProfile`)."""

DRIVE_FIT_TOLERANCE_RAD = math.radians(0.05)
"""Largest difference between a drive's series and its spline: a tenth of the half degree to which footage
measures a base angle (the series then misses only the residual wiggle of the spline through noisy angles)."""

COMPILER_FLAGS = ("-O1", "-fPIC")
"""Flags for the generated C: -O2 compiles it two to three times slower and runs it no faster."""

_CONSISTENCY_TRIAL_S = 1e-9  # "first_time" of IDAS (see _integrator_options)
_CODEGEN_FORMAT = "prbm-codegen-4"  # part of the cache key: bump when the generated functions change
_DYN_IN = ["t", "x", "z", "p", "u"]  # CasADi's DAE oracle scheme
_DYN_OUT = ["ode", "alg", "quad", "zero"]
_DAE_OUT = ["ode", "alg"]  # what a SUNDIALS integrator asks its "daeF" for
_JACOBIAN_OUT = ["jac_ode_x", "jac_alg_x", "jac_ode_z", "jac_alg_z"]  # what IDAS asks its oracle for


class SimulationError(PipelineError, RuntimeError):
    """The integrator failed or was given unusable inputs."""


@dataclass(frozen=True, eq=False)
class Simulator:
    """An integrator for one model and one output grid.

    Attributes
    ----------
    model : PrbmModel
    t_s : (T,) float64
        Output times, seconds from release (t = 0 is the initial state).
    params : SimulationParams
    integrator : casadi.Function
        ``(x0[2n], p[2]) -> xf[2n, T]`` in the model's public (relative-angle)
        state.
    trajectory : casadi.Function
        ``(x0[2n], p[2]) -> xy[2S, T]``: station positions at every output
        time, differentiable with respect to ``p`` and ``x0``.
    method : {"adams", "bdf-dae", "bdf-ode", "sdirk", "adams-sdirk"}
        Which integrator runs (module docstring).
    compiled : bool
        Whether the model's equations run as compiled C.
    drive : DriveProfile or None
        The base drive a driven model follows, as the integrator takes it (None for a free base).
    """

    model: PrbmModel
    t_s: np.ndarray
    params: SimulationParams
    integrator: ca.Function
    trajectory: ca.Function
    method: Method = "bdf-ode"
    compiled: bool = False
    drive: DriveProfile | None = None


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


def default_method(model: PrbmModel, params: SimulationParams | None = None) -> Method:
    """Without damping the SDIRK for long free chains at the default tolerances (or looser), else
    Adams; with damping BDF on the DAE for long chains and on the ODE for short ones."""
    if model.is_undamped:
        params = SimulationParams() if params is None else params
        loose = min(params.rtol, params.atol) >= SDIRK_MIN_TOLERANCE
        long_free = _sdirk_applies(model) and model.n_links >= SDIRK_MIN_LINKS
        return "adams-sdirk" if long_free and loose else "adams"
    return "bdf-dae" if model.n_links >= DAE_MIN_LINKS else "bdf-ode"


# ------------------------------------------------------------ oracles


def _oracle(name: str, t: ca.SX, x: ca.SX, z: ca.SX, p: ca.SX, ode: ca.SX, alg: ca.SX) -> ca.Function:
    """A DAE in CasADi's integrator oracle scheme (t, x, z, p, u) -> (ode, alg, quad, zero)."""
    empty = ca.SX(0, 1)
    return ca.Function(name, [t, x, z, p, ca.SX.sym("u", 0, 1)], [ode, alg, empty, empty], _DYN_IN, _DYN_OUT)


def _chebyshev(tau: ca.SX, coefficients: ca.SX) -> ca.SX:
    """sum_k c_k T_k(tau) by Clenshaw's recurrence (tau clamped to [-1, 1])."""
    tau = ca.fmin(ca.fmax(tau, -1.0), 1.0)
    b1, b2 = ca.SX(0.0), ca.SX(0.0)
    for k in range(coefficients.numel() - 1, 0, -1):
        b1, b2 = coefficients[k] + 2.0 * tau * b1 - b2, b1
    return coefficients[0] + tau * b1 - b2


def _oracle_symbols(model: PrbmModel) -> tuple[ca.SX, ca.SX, ca.SX, list]:
    """(t, the oracle's parameter vector, the model's p[2], the model's extra arguments).

    A driven model's oracle takes the drive's Chebyshev coefficients after p
    (:func:`drive_parameters`) and gives the model the base acceleration they
    make at time t.
    """
    t, p = ca.SX.sym("t"), ca.SX.sym("p", 2)
    if not model.n_controls:
        return t, p, p, []
    drive = ca.SX.sym("drive", DRIVE_PARAMETERS)
    acceleration = _chebyshev(t * drive[0] - 1.0, drive[1:])
    return t, ca.vertcat(p, drive), p, [acceleration]


def _ode_oracle(model: PrbmModel) -> ca.Function:
    """The explicit ODE in the public (relative-angle) state, for dense BDF."""
    t, oracle_p, p, extra = _oracle_symbols(model)
    x = ca.SX.sym("x", 2 * model.n_links)
    return _oracle(
        "prbm_ode_oracle", t, x, ca.SX.sym("z", 0, 1), oracle_p, model.ode(x, p, *extra), ca.SX(0, 1)
    )


def _absolute_ode_oracle(model: PrbmModel) -> ca.Function:
    """The explicit ODE in absolute angles and rates, for Adams.

    Same equations; but where a chain's fastest (zigzag) mode bends
    neighbouring joints by opposite amounts, its absolute angles and rates
    swing about half as far, so the error test on them admits steps about a
    quarter longer (99R undamped: 35k Adams steps instead of 46k).
    """
    n_links = model.n_links
    t, oracle_p, p, extra = _oracle_symbols(model)
    x = ca.SX.sym("x", 2 * n_links)
    relative = ca.mtimes(_differences(n_links), x)
    acceleration = ca.cumsum(model.ode(relative, p, *extra)[n_links:])
    ode = ca.vertcat(x[n_links:], acceleration)
    return _oracle("prbm_absolute_ode_oracle", t, x, ca.SX.sym("z", 0, 1), oracle_p, ode, ca.SX(0, 1))


def _dae_oracle(model: PrbmModel) -> ca.Function:
    """The Newton-Euler DAE in absolute angles, for IDAS."""
    t, oracle_p, p, extra = _oracle_symbols(model)
    x, z = ca.SX.sym("x", 2 * model.n_links), ca.SX.sym("z", model.n_algebraic)
    ode, alg = model.dae(x, z, p, *extra)
    return _oracle("prbm_dae_oracle", t, x, z, oracle_p, ode, alg)


def _jacobian_function(oracle: ca.Function) -> ca.Function:
    """The oracle's exact Jacobian blocks (the DAE's, banded), named as an integrator looks them up in a
    compiled library."""
    blocks = oracle.factory("prbm_jacobian", _DYN_IN, [name.replace("_", ":") for name in _JACOBIAN_OUT])
    inputs = blocks.sx_in()
    return ca.Function("jacF", inputs, blocks.call(inputs), _DYN_IN, _JACOBIAN_OUT)


def _ode_newton_jacobian_function(model: PrbmModel) -> ca.Function:
    """The dense ODE's Newton Jacobian (:func:`pipeline.prbm.ode_newton_jacobian`) in the same scheme.

    CVODES evaluates it at every linear-solver setup; the exact Jacobian of the dense
    ODE cost 3x (19R) to 6x (29R) more operations and changes neither the number of
    Newton iterations nor the solution (the error test does not use it).
    """
    t, oracle_p, p, extra = _oracle_symbols(model)
    n_states = 2 * model.n_links
    x, z, u = ca.SX.sym("x", n_states), ca.SX.sym("z", 0, 1), ca.SX.sym("u", 0, 1)
    jacobian = ode_newton_jacobian(model)(x, p, *extra)
    blocks = [jacobian, ca.SX(0, n_states), ca.SX(n_states, 0), ca.SX(0, 0)]
    return ca.Function("jacF", [t, x, z, oracle_p, u], blocks, _DYN_IN, _JACOBIAN_OUT)


# ------------------------------------------------------------ compiled libraries


def cache_dir() -> Path:
    """Where compiled model libraries are kept (module docstring)."""
    return storage.user_cache_dir("casadi")


def _compiler() -> list[str] | None:
    """The C compiler command (``$CC``, else gcc or cc on the PATH), or None when there is none."""
    command = shlex.split(os.environ.get("CC", "")) or [shutil.which("gcc") or shutil.which("cc") or "gcc"]
    executable = shutil.which(command[0])
    return None if executable is None else [executable, *command[1:]]


@dataclass(frozen=True)
class NewtonJacobian:
    """The Jacobian blocks an implicit integrator factorises, as a compiled library holds them.

    Attributes
    ----------
    kind : str
        Which Jacobian (part of the library's cache key; with the oracle and
        :data:`_CODEGEN_FORMAT` it determines the generated code).
    build : callable
        ``() -> casadi.Function`` named "jacF" with outputs :data:`_JACOBIAN_OUT`;
        called only when the library is compiled (building the dense ODE's
        takes longer than loading a cached library).
    """

    kind: str
    build: Callable[[], ca.Function]


def _library_key(oracle: ca.Function, jacobian: NewtonJacobian | None) -> str:
    """Hash of everything the generated code depends on: the equations and the code generator.

    The compiler is left out: any working compiler gives a library that computes the same.
    """
    digest = hashlib.sha256()
    kind = "explicit" if jacobian is None else jacobian.kind
    for part in (_CODEGEN_FORMAT, kind, ca.CasadiMeta.version(), sys.platform, *COMPILER_FLAGS):
        digest.update(part.encode() + b"\0")
    digest.update(oracle.serialize().encode())
    return digest.hexdigest()[:40]


def _integrator_entry_points(oracle: ca.Function) -> list[ca.Function]:
    """``daeF`` (the ODE and algebraic right-hand sides) and its forward derivative ``fwd1_daeF``, for a DAE
    oracle; none for another function (the SDIRK's step).

    A SUNDIALS integrator evaluates the oracle through a function it names
    "daeF" and takes it from a compiled library that holds one (as it takes
    "jacF"); otherwise it wraps the oracle in an MX function, whose evaluation
    cost 5-6 % of a 19R undamped simulation (Adams, 4600 calls; the same
    states to the last bit).
    """
    if oracle.name_in() != _DYN_IN or oracle.name_out() != _DYN_OUT:
        return []
    inputs = oracle.mx_in()
    dae = ca.Function("daeF", inputs, oracle.call(inputs)[:2], _DYN_IN, _DAE_OUT)
    return [dae, dae.forward(1)]


def _generate_sources(oracle: ca.Function, jacobian: NewtonJacobian | None, directory: Path) -> list[Path]:
    """C sources of the functions the integrator evaluates, one translation unit each.

    The oracle and, for an implicit integrator, its Newton ``jacobian``
    ("jacF"); the oracle's forward derivative (sensitivities); for an
    implicit integrator its second forward derivative too (the coupling of
    the sensitivity equations' Newton matrix); a DAE oracle's integrator entry
    points beside the oracle and its derivative (:func:`_integrator_entry_points`,
    which call them). Separate units compile in parallel.
    """
    derivative = oracle.forward(1)
    entry_points = _integrator_entry_points(oracle)
    groups = [[oracle] if jacobian is None else [oracle, jacobian.build()], [derivative]]
    for group, entry in zip(groups, entry_points, strict=False):
        group.append(entry)
    if jacobian is not None:
        groups.append([derivative.forward(1)])
    sources = []
    for index, functions in enumerate(groups):
        generator = ca.CodeGenerator(f"unit{index}.c", {"with_header": False, "avoid_stack": True})
        for function in functions:
            generator.add(function)
        sources.append(Path(generator.generate(str(directory) + os.sep)))
    sparsity = directory / "jacobian_sparsity.c"
    sparsity.write_text(_jacobian_sparsity_source([oracle, *entry_points]))
    return [*sources, sparsity]


def _jacobian_sparsity_source(functions: list[ca.Function]) -> str:
    """C for ``jac_<name>_sparsity_out`` of each function: its Jacobian's block patterns, for CasADi's loader.

    Without it CasADi takes a compiled oracle's Jacobian to be dense and spends
    a tenth of a second (99R) analysing that when it builds an integrator.
    """
    arrays, getters = [], []
    for index, function in enumerate(functions):
        blocks = [
            ", ".join(str(v) for v in function.jac_sparsity(out, inp).compress())
            for out in range(function.n_out())
            for inp in range(function.n_in())
        ]
        arrays += [f"static const casadi_int sp{index}_{k}[] = {{{b}}};\n" for k, b in enumerate(blocks)]
        cases = "".join(f"    case {k}: return sp{index}_{k};\n" for k in range(len(blocks)))
        getters.append(
            f"EXPORT const casadi_int* jac_{function.name()}_sparsity_out(casadi_int i) {{\n"
            f"  switch (i) {{\n{cases}    default: return 0;\n  }}\n}}\n"
        )
    return (
        "typedef long long int casadi_int;\n"
        "#if defined(_WIN32) || defined(__CYGWIN__)\n#define EXPORT __declspec(dllexport)\n"
        '#else\n#define EXPORT __attribute__((visibility("default")))\n#endif\n'
        + "".join(arrays)
        + "".join(getters)
    )


def _compile(sources: list[Path], library: Path, compiler: list[str]) -> None:
    """Compile ``sources`` in parallel and link them into the shared library ``library``."""
    objects = [source.with_suffix(".o") for source in sources]
    jobs = [
        subprocess.Popen(
            [*compiler, *COMPILER_FLAGS, "-c", str(source), "-o", str(obj)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        for source, obj in zip(sources, objects, strict=True)
    ]
    failures = [job.communicate()[1] for job in jobs]
    for job, failure in zip(jobs, failures, strict=True):
        if job.returncode != 0:
            raise OSError(f"{compiler[0]} failed: {failure.decode(errors='replace').strip()[:300]}")
    linked = subprocess.run(
        [*compiler, "-shared", *map(str, objects), "-o", str(library), "-lm"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        check=False,
    )
    if linked.returncode != 0:
        raise OSError(f"{compiler[0]} could not link: {linked.stderr.decode(errors='replace').strip()[:300]}")


def _build_library(
    oracle: ca.Function, jacobian: NewtonJacobian | None, library: Path, compiler: list[str]
) -> None:
    """Generate and compile the library in a scratch directory, then rename it into the cache."""
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent, prefix="build-") as scratch:
        built = Path(scratch) / library.name
        _compile(_generate_sources(oracle, jacobian, Path(scratch)), built, compiler)
        os.replace(built, library)


def compiled_oracle(oracle: ca.Function, *, jacobian: NewtonJacobian | None) -> ca.Function | None:
    """The oracle as a CasADi external function from a cached compiled library.

    Parameters
    ----------
    oracle : casadi.Function
        A DAE in CasADi's integrator oracle scheme, or the SDIRK's step (any Function whose
        forward derivative is wanted beside it).
    jacobian : NewtonJacobian or None
        For an implicit (Newton) integrator, the Jacobian blocks it
        factorises: the library then also holds them and the second
        derivatives the sensitivity equations need. None for an explicit
        integrator.

    Returns
    -------
    casadi.Function or None
        None, with a :class:`RuntimeWarning`, when no library could be
        compiled or loaded: the caller then uses ``oracle`` itself.
    """
    library = cache_dir() / f"prbm-{_library_key(oracle, jacobian)}.so"
    try:
        if not library.exists():
            compiler = _compiler()
            if compiler is None:
                _warn_virtual_machine(f"no C compiler found (CC={os.environ.get('CC', '')!r})")
                return None
            _build_library(oracle, jacobian, library, compiler)
        return ca.external(oracle.name(), str(library))
    except (OSError, RuntimeError) as error:
        _warn_virtual_machine(_error_summary(error))
        return None


def _warn_virtual_machine(reason: str) -> None:
    warnings.warn(
        f"{reason}; the PRBM's equations run in CasADi's virtual machine instead of compiled C "
        "(several times slower). Install a C compiler or set CC to use one.",
        RuntimeWarning,
        stacklevel=6,  # the caller of make_simulator
    )


# ------------------------------------------------------------ integrators


def _integrator_options(params: SimulationParams, method: Method) -> dict:
    options = {
        "abstol": params.atol,
        "reltol": params.rtol,
        "max_num_steps": params.max_num_steps,
        "disable_internal_warnings": True,
    }
    if method == "adams":
        # Functional iteration solves no linear system, so the sensitivity systems need no
        # Newton-matrix coupling (whose second derivatives the compiled library lacks).
        return options | {
            "linear_multistep_method": "adams",
            "nonlinear_solver_iteration": "functional",
            "second_order_correction": False,
        }
    if method == "bdf-dae":
        # IDAS makes the initial values consistent by Newton iterations with its step matrix at a
        # trial step of 1/1000 of "first_time" (default: the whole interval); the spring terms of
        # that matrix grow like K_theta N^2 and stall the iteration unless the trial step is tiny.
        return options | {
            "linear_solver": "csparse",
            "suppress_algebraic": True,
            "calc_ic": True,
            "first_time": _CONSISTENCY_TRIAL_S,
        }
    # The dense ODE's Newton matrix is dense: LAPACK's LU factorises it faster than CasADi's default
    # sparse LU (csparse), which cost 18-40 % more per simulation at 19R and 29R (compiled). CasADi 3.8's
    # LAPACK LU scales the matrix only where LAPACK's dgeequ fails (a zero row or column), so its
    # equilibration is a dgeequ per factorisation and nothing else: without it the same states to the last
    # bit, 1.3-4 % less CPU time at 19R (K_theta 1e-2 to 100, both laws).
    return options | {"linear_solver": "lapacklu", "linear_solver_options": {"equilibration": False}}


def _cumulative(n_links: int) -> ca.DM:
    """(2n, 2n) map from relative to absolute angles and rates (running sums)."""
    return ca.sparsify(ca.DM(np.kron(np.eye(2), np.tril(np.ones((n_links, n_links))))))


def _differences(n_links: int) -> ca.DM:
    """(2n, 2n) map from absolute to relative angles and rates (first differences)."""
    return ca.sparsify(ca.DM(np.kron(np.eye(2), np.eye(n_links) - np.eye(n_links, k=-1))))


def _consistent_algebraic(model: PrbmModel, x_abs: ca.MX, oracle_p: ca.MX) -> ca.MX:
    """The algebraic variables that solve the DAE's (linear) algebraic equations at t = 0."""
    t, p_sym, p, extra = _oracle_symbols(model)
    x, z = ca.SX.sym("x", 2 * model.n_links), ca.SX.sym("z", model.n_algebraic)
    residual = ca.substitute(model.dae(x, z, p, *extra)[1], t, ca.DM(0.0))
    linear = ca.Function(
        "prbm_dae_alg_linear",
        [x, p_sym],
        [ca.jacobian(residual, z), ca.substitute(residual, z, ca.DM.zeros(z.shape))],
    )
    matrix, offset = linear(x_abs, oracle_p)
    return ca.solve(matrix, -offset, "csparse")


def _dense_ode_states(
    model: PrbmModel, times: np.ndarray, options: dict, x0: ca.MX, p: ca.MX, compiled: bool
) -> tuple[ca.MX, bool]:
    """States (2n, T) in the public state from CVODES BDF on the relative-angle ODE, and whether it
    runs compiled C."""
    oracle = _ode_oracle(model)
    jacobian = NewtonJacobian("springs-and-dampers", lambda: _ode_newton_jacobian_function(model))
    external = compiled_oracle(oracle, jacobian=jacobian) if compiled else None
    solver = ca.integrator("prbm_cvodes", "cvodes", external or oracle, 0.0, list(times), options)
    return solver(x0=x0, p=p)["xf"], external is not None


def _dae_states(
    model: PrbmModel, times: np.ndarray, options: dict, x0_abs: ca.MX, p: ca.MX, compiled: bool
) -> tuple[ca.MX, bool]:
    """Absolute states (2n, T) from IDAS on the Newton-Euler DAE, and whether it runs compiled C."""
    oracle = _dae_oracle(model)
    jacobian = NewtonJacobian("exact", lambda: _jacobian_function(oracle))
    external = compiled_oracle(oracle, jacobian=jacobian) if compiled else None
    solver = ca.integrator("prbm_idas", "idas", external or oracle, 0.0, list(times), options)
    z0 = _consistent_algebraic(model, x0_abs, p)
    return solver(x0=x0_abs, z0=z0, p=p)["xf"], external is not None


def _adams_states(
    model: PrbmModel, times: np.ndarray, options: dict, x0_abs: ca.MX, p: ca.MX, compiled: bool
) -> tuple[ca.MX, bool]:
    """Absolute states (2n, T) from CVODES Adams on the absolute-angle ODE, and whether it runs compiled C."""
    oracle = _absolute_ode_oracle(model)
    external = compiled_oracle(oracle, jacobian=None) if compiled else None
    solver = ca.integrator("prbm_cvodes", "cvodes", external or oracle, 0.0, list(times), options)
    return solver(x0=x0_abs, p=p)["xf"], external is not None


def _integrator(
    model: PrbmModel,
    times: np.ndarray,
    params: SimulationParams,
    method: Method,
    compiled: bool,
    drive_p: np.ndarray | None,
) -> tuple[ca.Function, bool]:
    """``(x0[2n], p[2]) -> xf[2n, T]`` in the public state, and whether it runs compiled C.

    A driven model's drive coefficients ``drive_p`` are appended to p as constants: no
    sensitivity is asked for them.
    """
    x0, p = ca.MX.sym("x0", 2 * model.n_links), ca.MX.sym("p", 2)
    oracle_p = p if drive_p is None else ca.vertcat(p, ca.DM(drive_p))
    if method == "adams-sdirk":
        # Only the branch taken runs (short-circuiting); the stations jump by the SDIRK's error at the switch.
        adams, adams_compiled = _public_states(model, times, params, "adams", compiled, x0, oracle_p)
        sdirk, sdirk_compiled = _public_states(model, times, params, "sdirk", compiled, x0, oracle_p)
        xf = ca.if_else(p[0] >= math.log10(SDIRK_MIN_K_THETA), sdirk, adams, True)
        is_compiled = adams_compiled and sdirk_compiled
    else:
        xf, is_compiled = _public_states(model, times, params, method, compiled, x0, oracle_p)
    return ca.Function("prbm_integrator", [x0, p], [xf], ["x0", "p"], ["xf"]), is_compiled


def _public_states(
    model: PrbmModel,
    times: np.ndarray,
    params: SimulationParams,
    method: Method,
    compiled: bool,
    x0: ca.MX,
    oracle_p: ca.MX,
) -> tuple[ca.MX, bool]:
    """States (2n, T) in the public state from one method, and whether it runs compiled C."""
    if method == "sdirk":
        return _sdirk_states(model, times, x0, oracle_p, compiled)
    options = _integrator_options(params, method)
    if method == "bdf-ode":
        return _dense_ode_states(model, times, options, x0, oracle_p, compiled)
    # The DAE and the Adams ODE integrate absolute angles and rates.
    x0_abs = ca.mtimes(_cumulative(model.n_links), x0)
    states_of = _dae_states if method == "bdf-dae" else _adams_states
    states, is_compiled = states_of(model, times, options, x0_abs, oracle_p, compiled)
    return ca.mtimes(_differences(model.n_links), states), is_compiled


def _sdirk_applies(model: PrbmModel) -> bool:
    """Whether the SDIRK can integrate ``model``: its stage update is that of an undamped free chain."""
    return model.is_undamped and model.base == "free"


def _sdirk_step(model: PrbmModel) -> ca.Function:
    """``(x[2n], p[2], h) -> x[2n]``: one step of :data:`SDIRK_TABLEAU` in the public state.

    Each stage's accelerations start from the previous stage's (the first from the chain's
    acceleration at the step's start) and take :data:`SDIRK_ITERATIONS` simplified-Newton updates
    (:func:`pipeline.prbm.implicit_stage_update`): a fixed amount of work, so the states are smooth
    functions of the parameters (the fit's difference quotients need that).
    """
    n_links = model.n_links
    update = implicit_stage_update(model)
    x, p, h = ca.MX.sym("x", 2 * n_links), ca.MX.sym("p", 2), ca.MX.sym("h")
    theta, rate = x[:n_links], x[n_links:]
    accel = model.ode(x, p)[n_links:]
    stage_accels: list[ca.MX] = []
    stage_rates: list[ca.MX] = []
    for row in SDIRK_TABLEAU:
        earlier = row[:-1]  # the coefficients of the stages before this one (its own is SDIRK_GAMMA)
        rate_known = rate + h * sum(_weighted(earlier, stage_accels), ca.MX.zeros(n_links))
        theta_known = theta + h * sum(_weighted(earlier, stage_rates), ca.MX.zeros(n_links))
        for _ in range(SDIRK_ITERATIONS):
            accel = update(theta_known, rate_known, accel, p, SDIRK_GAMMA * h)
        stage_accels.append(accel)
        stage_rates.append(rate_known + SDIRK_GAMMA * h * accel)
    # Stiffly accurate: the last stage is the step's result.
    new_theta = theta_known + SDIRK_GAMMA * h * stage_rates[-1]
    return ca.Function("prbm_sdirk_step", [x, p, h], [ca.vertcat(new_theta, stage_rates[-1])])


def _weighted(coefficients: tuple[float, ...], values: list[ca.MX]) -> list[ca.MX]:
    return [a * value for a, value in zip(coefficients, values, strict=True)]


def _sdirk_segments(model: PrbmModel, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The SDIRK's steps from t = 0 over ``times``, in segments of equal numbers of steps.

    Each output interval is cut into equal steps of at most sqrt(L / g) /
    :data:`SDIRK_STEPS_PER_PENDULUM_TIME`, and its steps into segments of at most
    :data:`SDIRK_SEGMENT_STEPS`, padded with steps of zero length (which return their state).

    Returns
    -------
    lengths_s : (G, B) float64
        Each segment's step lengths, seconds (B the most steps any segment takes).
    ends : (T,) int
        The segment whose end is each output time (-1 for an output at t = 0).
    """
    longest_s = math.sqrt(model.spec.length_m / model.spec.gravity_m_s2) / SDIRK_STEPS_PER_PENDULUM_TIME
    intervals_s = np.diff(np.concatenate([[0.0], times]))
    # At least one step for every interval after the first (the times increase strictly).
    counts = np.where(intervals_s > 0, np.maximum(np.ceil(intervals_s / longest_s - 1e-9), 1), 0).astype(int)
    width = int(min(max(counts.max(), 1), SDIRK_SEGMENT_STEPS))
    rows: list[np.ndarray] = []
    ends = []
    for interval_s, count in zip(intervals_s, counts, strict=True):
        steps = np.full(count, interval_s / max(count, 1))
        for first in range(0, count, width):
            row = np.zeros(width)
            row[: steps[first : first + width].size] = steps[first : first + width]
            rows.append(row)
        ends.append(len(rows) - 1)
    return np.array(rows).reshape(-1, width), np.array(ends)


def _sdirk_states(
    model: PrbmModel, times: np.ndarray, x0: ca.MX, p: ca.MX, compiled: bool
) -> tuple[ca.MX, bool]:
    """States (2n, T) in the public state from the fixed-step SDIRK, and whether it runs compiled C."""
    step = _sdirk_step(model)
    external = compiled_oracle(step, jacobian=None) if compiled else None
    lengths_s, ends = _sdirk_segments(model, times)
    if lengths_s.size == 0:  # one output, at t = 0
        return x0, external is not None
    # A loop over segments of a loop over steps: CasADi builds a mapaccum over a few hundred segments
    # in milliseconds, one over thousands of steps in a tenth of a second (99R, 1 s).
    count, width = lengths_s.shape
    x, h, p_segment = ca.MX.sym("x", x0.numel()), ca.MX.sym("h", 1, width), ca.MX.sym("p", p.numel())
    steps = (external or step).mapaccum("prbm_sdirk_segment_steps", width)
    segment_end = steps(x, ca.repmat(p_segment, 1, width), h)[:, -1]
    segment = ca.Function("prbm_sdirk_segment", [x, p_segment, h], [segment_end])
    states = segment.mapaccum("prbm_sdirk_segments", count)(
        x0, ca.repmat(p, 1, count), ca.DM(lengths_s.ravel()).T
    )
    return ca.horzcat(*(x0 if end < 0 else states[:, int(end)] for end in ends)), external is not None


@dataclass(frozen=True)
class DriveProfile:
    """A base drive as the integrator takes it: a Chebyshev series over the simulated time.

    Attributes
    ----------
    angle0_rad, rate0_rad_s : float
        The base link's angle and rate at t = 0 (of the series).
    parameters : (DRIVE_PARAMETERS,) float64
        ``[2 / T, d_0 .. d_{DRIVE_TERMS - 1}]``: the base link's angular acceleration is
        sum_k d_k T_k(2 t / T - 1), rad/s^2, over 0 <= t <= T.
    fit_error_rad : float
        Largest difference between the series and the drive's spline over 0 .. T.
    """

    angle0_rad: float
    rate0_rad_s: float
    parameters: np.ndarray
    fit_error_rad: float


def drive_profile(drive: BaseDrive, end_s: float) -> DriveProfile:
    """The drive over 0 .. ``end_s`` as a Chebyshev series (module docstring).

    Raises
    ------
    SimulationError
        If the drive does not cover 0 .. end_s, or varies too fast for the series.
    """
    slack_s = 1e-9
    end_s = max(float(end_s), 1e-6)
    if drive.t_s[0] > slack_s or drive.t_s[-1] < end_s - slack_s:
        raise SimulationError(
            f"base drive ({drive.source}): covers {drive.t_s[0]:.3f} .. {drive.t_s[-1]:.3f} s, the "
            f"simulation needs 0 .. {end_s:.3f} s (seconds from release)"
        )
    spline = CubicSpline(drive.t_s, drive.angle_rad)
    # Least squares on Chebyshev points, several per term: the series follows the spline closely.
    nodes = 0.5 * end_s * (1.0 - np.cos(np.linspace(0.0, np.pi, 8 * DRIVE_TERMS)))
    series = np.polynomial.Chebyshev.fit(nodes, spline(nodes), DRIVE_TERMS + 1, domain=[0.0, end_s])
    dense = np.linspace(0.0, end_s, 16 * DRIVE_TERMS)
    error = float(np.max(np.abs(series(dense) - spline(dense))))
    if error > DRIVE_FIT_TOLERANCE_RAD:
        raise SimulationError(
            f"base drive ({drive.source}): varies too fast to follow over {end_s:.2f} s (a series of "
            f"{DRIVE_TERMS} terms misses it by {np.degrees(error):.3f} deg); fit a shorter window"
        )
    acceleration = series.deriv(2).coef
    parameters = np.concatenate([[2.0 / end_s], acceleration, np.zeros(DRIVE_TERMS - acceleration.size)])
    return DriveProfile(float(series(0.0)), float(series.deriv(1)(0.0)), parameters, error)


def make_simulator(
    model: PrbmModel,
    t_s: np.ndarray,
    params: SimulationParams | None = None,
    *,
    method: Method | None = None,
    compiled: bool | None = None,
    drive: BaseDrive | None = None,
) -> Simulator:
    """Build the integrator of ``model`` with outputs at ``t_s``.

    Parameters
    ----------
    model : PrbmModel
    t_s : (T,) array_like
        Output times, seconds, strictly increasing, >= 0; integration starts
        at t = 0.
    params : SimulationParams, optional
        Tolerances and step budget; defaults as in :class:`SimulationParams`.
    method : {"adams", "bdf-dae", "bdf-ode", "sdirk", "adams-sdirk"}, optional
        Integrator; default :func:`default_method`.
    compiled : bool, optional
        Run the model's equations as compiled C; default for models of
        :data:`COMPILE_MIN_LINKS` links or more, and for the dense ODE from
        :data:`ODE_COMPILE_MIN_LINKS` to below :data:`DAE_MIN_LINKS` links (not
        beyond, where it is not the default: its library took gcc 12 s at 19R, 31 s
        at 39R and 100 s at 59R on the loaded 2-core machine, the DAE's 6-14 s).
    drive : BaseDrive, optional
        The base angle over 0 .. t_s[-1]; required by a driven model, refused by a free one.

    Returns
    -------
    Simulator
    """
    params = SimulationParams() if params is None else params
    times = _check_times(t_s)
    method = default_method(model, params) if method is None else method
    if method not in get_args(Method):
        raise SimulationError(f"method: expected one of {get_args(Method)}, got {method!r}")
    if method in ("sdirk", "adams-sdirk") and not _sdirk_applies(model):
        raise SimulationError(
            f"method {method!r}: expected an undamped model with a free base; use 'adams' or a BDF method"
        )
    profile = _drive_profile_for(model, drive, times)
    if compiled is None:
        compiled = (
            ODE_COMPILE_MIN_LINKS <= model.n_links < DAE_MIN_LINKS
            if method == "bdf-ode"
            else model.n_links >= COMPILE_MIN_LINKS
        )
    drive_p = None if profile is None else profile.parameters
    integrator, is_compiled = _integrator(model, times, params, method, compiled, drive_p)
    x0, p = ca.MX.sym("x0", 2 * model.n_links), ca.MX.sym("p", 2)
    positions = model.stations.map(times.size)(integrator(x0, p))
    trajectory = ca.Function("prbm_trajectory", [x0, p], [positions], ["x0", "p"], ["xy"])
    return Simulator(
        model=model,
        t_s=times,
        params=params,
        integrator=integrator,
        trajectory=trajectory,
        method=method,
        compiled=is_compiled,
        drive=profile,
    )


def _drive_profile_for(model: PrbmModel, drive: BaseDrive | None, times: np.ndarray) -> DriveProfile | None:
    """A driven model's drive over 0 .. times[-1]; None for a free model."""
    if model.base == "driven" and drive is None:
        raise SimulationError("a driven base needs its angle over time (a BaseDrive); none was given")
    if model.base != "driven":
        if drive is not None:
            raise SimulationError("a base drive was given to a model whose base is free")
        return None
    assert drive is not None  # for mypy: checked above
    return drive_profile(drive, float(times[-1]))


def parameter_vector(k_theta: float, damping_scale: float) -> np.ndarray:
    """The model's parameter vector ``[log10 K_theta, damping_scale]``."""
    if not (math.isfinite(k_theta) and k_theta > 0):
        raise SimulationError(f"k_theta: expected a finite positive number, got {k_theta!r}")
    if not (math.isfinite(damping_scale) and damping_scale >= 0):
        raise SimulationError(f"damping_scale: expected a finite number >= 0, got {damping_scale!r}")
    return np.array([math.log10(k_theta), damping_scale])


def initial_state_vector(
    model: PrbmModel, initial: InitialState | None, drive: DriveProfile | None = None
) -> np.ndarray:
    """The CasADi state for ``initial`` (default: the paper's release, straight along +x at rest).

    With a driven base's ``drive`` (:attr:`Simulator.drive`), the base link takes
    the drive's angle and rate at t = 0; the other links keep their absolute
    angles and rates (a default start is then straight along the drive's
    angle, at rest beyond the base link).
    """
    if initial is None:
        angle0 = 0.0 if drive is None else drive.angle0_rad
        initial = InitialState(np.full(model.n_links, angle0), np.zeros(model.n_links))
    if initial.angles_rad.size != model.n_links:
        raise SimulationError(
            f"initial: expected {model.n_links} link angles for order {model.order}, "
            f"got {initial.angles_rad.size}"
        )
    angles, rates = initial.angles_rad.copy(), initial.rates_rad_s.copy()
    if drive is not None:
        angles[0], rates[0] = drive.angle0_rad, drive.rate0_rad_s
    return state_from_absolute(angles, rates)


_SOLVER_NAMES = {
    "adams": "CVODES",
    "bdf-dae": "IDAS",
    "bdf-ode": "CVODES",
    "sdirk": "SDIRK",
    "adams-sdirk": "CVODES or the SDIRK",
}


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
        If the integrator fails (the message says which settings to change).
    """
    model = simulator.model
    p = parameter_vector(k_theta, damping_scale)
    x0 = initial_state_vector(model, initial, simulator.drive)
    solver = _SOLVER_NAMES[simulator.method]
    try:
        states = np.asarray(simulator.integrator(x0=x0, p=p)["xf"]).T
    except RuntimeError as error:
        raise SimulationError(
            f"{solver} failed for order {model.order}, K_theta={k_theta:g}: {_error_summary(error)}; "
            "try looser tolerances or a larger simulation.max_num_steps"
        ) from error
    if not np.all(np.isfinite(states)):
        raise SimulationError(
            f"{solver} returned non-finite states for order {model.order}, K_theta={k_theta:g}"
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


def _error_summary(error: Exception) -> str:
    """The most specific line of an error: CasADi's last line names the solver's complaint."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__


def simulate(
    model: PrbmModel,
    k_theta: float,
    t_s: np.ndarray,
    *,
    initial: InitialState | None = None,
    damping_scale: float = 1.0,
    params: SimulationParams | None = None,
    drive: BaseDrive | None = None,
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
    drive : BaseDrive, optional
        The base angle over time, for a driven model (:func:`make_simulator`).

    Returns
    -------
    SimResult
        Angles and rates (T, N + 1), stations (T, S, 2) in metres.
    """
    simulator = make_simulator(model, t_s, params, drive=drive)
    return run(simulator, k_theta, initial=initial, damping_scale=damping_scale)
