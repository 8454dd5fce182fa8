"""A joint fit's projected Gauss-Newton steps and the fit's resolution test.

Pure numpy over the residual terms (:class:`ResidualTerms`, the shared
residuals and Jacobians of :mod:`pipeline.fit_refine`): the steps a joint fit
takes before IPOPT is asked (:func:`gauss_newton`), the bounded step both use
(:func:`bounded_step`), and the test that stops either once the next step
changes nothing anyone could measure (:func:`below_resolution`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pipeline.fit_intervals import standard_errors

# Our own stop (_Converged): IPOPT's line search cannot resolve f below the integrator's noise and
# spends tens of integrations there (49R, Eq. 12, the sample: 418 evaluations for a last step of
# 0.08 % in K_theta). A Gauss-Newton step smaller than a tenth of each parameter's standard error,
# or than these steps (0.02 % in K_theta, 1e-4 of the damping scale, 1 us, 0.001 deg), changes nothing
# anyone could measure, so the fit stops there.
STEP_OF_STANDARD_ERROR = 0.1
RESOLUTION_STEP = (1e-4, 1e-4, 1e-3, 1e-3)
# Backtracks of IPOPT's line search (and of the steps' own) before a trial point is accepted anyway (see
# pipeline.fit_refine._ipopt_options): a Gauss-Newton step that three halvings do not make acceptable is lost
# in the integrator's noise.
LINE_SEARCH_TRIALS = 3

# Projected Gauss-Newton iterations a joint fit takes before IPOPT is asked (see gauss_newton): from the
# grid's K_theta at scale 0 the sample's fits (1R to 29R, each law) converge in 1 to 8; a fit still moving
# after this many goes to IPOPT.
GAUSS_NEWTON_ITERATIONS = 12
# f is known only to the integrator's noise: at rtol 1e-6 it repeats to about 1e-3 of itself (19R, the
# sample, as z moves by 1e-4), while a step of one standard error changes it by about 1 / (2 S T) of itself
# (2e-4 at 240 fps over 1 s). The Gauss-Newton step is smooth in z (at 1e-6 it points to the optimum
# found at 1e-8 to within 0.05 standard errors on the same case), so a step within one standard error is
# taken without asking f, which cannot tell (IPOPT's line search, asking it, stopped the Eq. 12 fit there
# one standard error from that optimum). Within one standard error the Jacobian changes by far less than its
# own error, so such steps keep it.
NOISE_STEP_OF_STANDARD_ERROR = 1.0
# A bound on that repeatability of f (relative): 1e-3 with the dense ODE at 19R, a few 1e-3 with the DAE at
# 29R (the sample: f moved by 1e-3 between points 0.06 standard errors apart). A step near the optimum that
# raises f by more is not lost in the noise (1R under the consistent law on the sample: 6 %, the
# Gauss-Newton model being far from linear along a valley whose standard errors span decades).
OBJECTIVE_NOISE = 1e-2
# Near the optimum each step shrinks by the Jacobian's relative error and the model's curvature over it while
# the residuals are above the integrator's noise; a step no smaller than this share of the one before has
# reached that noise, and the fit stops there (29R, the sample: the DAE's stations repeat less closely than
# the dense ODE's at 19R, and steps of 1.1, 1.4, 1.5 standard errors followed one another).
CONTRACTION = 0.5


class ResidualTerms(Protocol):
    """What the steps need of the residual terms (:class:`pipeline.fit_refine._GaussNewtonTerms`).

    ``free`` lists the fitted entries of z, ``bounds`` their (lower, upper) over all of z, ``scale`` is one
    over the number of valid residuals; ``differences(z)`` gives (r, J) by forward differences,
    ``accurate(z, standard_error)`` (r, J) by second-order differences over steps of about one
    standard error, ``plain(z)`` (r, stations) from a plain
    integration.
    """

    free: list[int]
    bounds: tuple[np.ndarray, np.ndarray]
    scale: float
    stop_requested: Callable[[], bool]

    def differences(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def accurate(self, z: np.ndarray, standard_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def plain(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True, eq=False)
class Steps:
    """Where the Gauss-Newton steps ended.

    Attributes
    ----------
    z : (4,) float64
    steps : int
        Steps taken.
    status : str or None
        ``"Solved_Step_Below_Resolution"``, or None when the caller should hand z to IPOPT.
    residual : (2 S T,) float64 or None
        r at z (when solved).
    jacobian : (2 S T, 4) float64 or None
        J by second-order differences at z or at a point within NOISE_STEP_OF_STANDARD_ERROR of a
        standard error of it (when solved).
    """

    z: np.ndarray
    steps: int
    status: str | None = None
    residual: np.ndarray | None = None
    jacobian: np.ndarray | None = None


def bounded_step(
    columns: np.ndarray, r: np.ndarray, z: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """The Gauss-Newton step (F,) of the F fitted entries ``z`` within their bounds.

    An entry the full step would take past a bound is held at that bound and
    the step of the others solved again with it fixed (an active set: the
    minimum of the linearised problem within the box, for the few parameters
    a fit has), rather than clipped, which would leave the others where the
    unclipped step put them.
    """
    fixed = np.zeros(z.size, dtype=bool)
    step = np.zeros(z.size)
    for _ in range(z.size):
        moving = ~fixed
        if not moving.any():
            break
        rest = r + columns[:, fixed] @ step[fixed]
        step[moving] = -np.linalg.lstsq(columns[:, moving], rest, rcond=None)[0]
        target = z + step
        past = moving & ((target < lower) | (target > upper))
        if not past.any():
            break
        step[past] = np.clip(target[past], lower[past], upper[past]) - z[past]
        fixed |= past
    return np.clip(z + step, lower, upper) - z


def below_resolution(
    terms: ResidualTerms, free: list[int], columns: np.ndarray, r: np.ndarray, step: np.ndarray
) -> bool:
    """Whether every entry of ``step`` is below STEP_OF_STANDARD_ERROR of its standard error or its
    RESOLUTION_STEP (a step that changes nothing anyone could measure)."""
    standard_error = standard_errors(columns, r, round(2.0 / terms.scale))
    floor = np.maximum(STEP_OF_STANDARD_ERROR * standard_error, np.take(RESOLUTION_STEP, free))
    return bool(np.all(np.abs(step) <= floor))


def gauss_newton(terms: ResidualTerms, first: np.ndarray) -> Steps:
    """Projected Gauss-Newton steps of a joint fit from ``first``.

    The fit is a small nonlinear least-squares problem and J^T J its exact
    Gauss-Newton matrix, so full steps within the bounds (:func:`bounded_step`)
    converge in a few iterations; IPOPT's interior point instead pushed a
    damping scale starting at its bound 0 into the interior and crept back
    along the barrier (8 iterations, 10 sensitivity integrations at 19R under
    Eq. 12 on the sample). Far from the optimum the Jacobian is taken by
    forward differences and a step halved up to LINE_SEARCH_TRIALS times until
    f decreases (1 + F plain integrations a step): they only point the way.

    Once a step is within NOISE_STEP_OF_STANDARD_ERROR of a standard error (or
    below resolution), the Jacobian is taken again by the terms' ``accurate``
    (second-order differences over a few standard errors: 2 F plain
    integrations, within 3e-4 of the forward sensitivities at 19R on the
    sample under each law, where forward differences err by 2e-3 to 3e-2; a
    sensitivity integration near a barely damped optimum costs 6 to 30 plain
    ones there). From then on f barely tells whether a step decreases it, but
    the step itself is smooth in z: a step is taken unless it raises f beyond
    OBJECTIVE_NOISE (then it is searched along), steps within one standard
    error keep the Jacobian (a chord method: one plain integration a step),
    longer ones take it again. The fit stops once the next step is within
    STEP_OF_STANDARD_ERROR of every standard error, or no smaller than
    CONTRACTION of the one before (the noise reached):
    "Solved_Step_Below_Resolution", with r and that Jacobian. Status None (no
    decrease even by that Jacobian, a failed integration, or
    GAUSS_NEWTON_ITERATIONS spent): the caller hands z to IPOPT.
    """
    free = terms.free
    lower, upper = (bound[free] for bound in terms.bounds)
    z = first.copy()
    try:
        r, jacobian = terms.differences(z)
    except RuntimeError:
        return Steps(z, 0)
    # accurate: the Jacobian is one of second-order differences (at z, or within one standard error of it);
    # near: one has been taken, and every Jacobian after a searched step is one too (forward differences
    # over DIFFERENCE_STEP, many standard errors of a well-determined damping scale, point a step that
    # is within the noise astray: 4R, Eq. 12, the sample). last: the last step taken since, in standard
    # errors.
    accurate = near = False
    steps, last = 0, math.inf
    while steps < GAUSS_NEWTON_ITERATIONS:
        if terms.stop_requested():
            raise KeyboardInterrupt
        columns = jacobian[:, free]
        step = bounded_step(columns, r, z[free], lower, upper)
        standard_error = standard_errors(columns, r, round(2.0 / terms.scale))
        size = float(np.max(np.abs(step) / standard_error))
        try:
            if not accurate and (
                size <= NOISE_STEP_OF_STANDARD_ERROR or below_resolution(terms, free, columns, r, step)
            ):
                r, jacobian = terms.accurate(z, standard_error)  # near the optimum: a Jacobian fit to decide
                accurate = near = True
                continue
            if accurate and (size <= STEP_OF_STANDARD_ERROR or size > CONTRACTION * last):
                return Steps(z, steps, "Solved_Step_Below_Resolution", r, jacobian)
            if accurate:
                # Near the optimum f barely tells whether the step decreases it; the step itself is smooth
                # in z. Unless f rises beyond its noise: the model is then not linear over the step (a
                # flat, curved valley), and the step is searched along as far from the optimum.
                taken = _shifted(z, free, step)
                r_taken = terms.plain(taken)[0]
                if float(r_taken @ r_taken) <= (1.0 + OBJECTIVE_NOISE) * float(r @ r):
                    z, r, steps, last = taken, r_taken, steps + 1, size
                    if size > NOISE_STEP_OF_STANDARD_ERROR:  # beyond one standard error J is taken again
                        r, jacobian = terms.accurate(z, standard_error)
                    continue
            trial = _decrease(terms, z, step, float(r @ r))
            if trial is None and not accurate:
                # Forward differences' error may have pointed the step astray (the DAE's stations, from
                # pipeline.simulate.DAE_MIN_LINKS, are rougher than the dense ODE's): the second-order
                # Jacobian decides first.
                r, jacobian = terms.accurate(z, standard_error)
                accurate = near = True
                continue
            if trial is None:
                return Steps(z, steps)
            z, steps = trial, steps + 1
            if near:
                r, jacobian = terms.accurate(z, standard_error)
                last = size
            else:
                r, jacobian = terms.differences(z)  # far from the optimum differences point the way
            accurate = near
        except RuntimeError:
            return Steps(z, steps)
    return Steps(z, steps)


def _shifted(z: np.ndarray, free: list[int], step: np.ndarray) -> np.ndarray:
    """A copy of z with ``step`` added to its ``free`` entries."""
    moved = z.copy()
    moved[free] += step
    return moved


def _decrease(terms: ResidualTerms, z: np.ndarray, step: np.ndarray, squares: float) -> np.ndarray | None:
    """z plus ``step`` (halved up to LINE_SEARCH_TRIALS times) where r.r falls below ``squares``, or None."""
    for _ in range(LINE_SEARCH_TRIALS + 1):
        trial = _shifted(z, terms.free, step)
        try:
            r = terms.plain(trial)[0]
        except RuntimeError:  # the integrator failed there: a shorter step
            r = None
        if r is not None and np.all(np.isfinite(r)) and float(r @ r) < squares:
            return trial
        step = step / 2.0
    return None
