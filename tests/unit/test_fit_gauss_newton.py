"""A joint fit's Gauss-Newton steps on a small least-squares problem whose optimum scipy finds independently:
a damped oscillation's log10 stiffness and damping from noisy samples, in the fit's z layout."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from pipeline.fit_gauss_newton import STEP_OF_STANDARD_ERROR, gauss_newton
from pipeline.fit_intervals import standard_errors

T_S = np.linspace(0.0, 1.0, 400)
FREE = [0, 1]  # log10 stiffness and damping, as a joint fit's z
NOISE = 0.01  # of the signal's amplitude (1): the residual the standard errors come from
# Forward differences over the fit's own steps (fit_refine.DIFFERENCE_STEP of both entries).
FORWARD_STEP = 1e-3
# The integrator's noise, simulated: every evaluation of the residuals repeats to a thousandth of them, as the
# PRBM's stations at rtol 1e-6 (about 1e-6 of L) against the sample's residuals (1.4e-3 of L) at 19R.
EVALUATION_NOISE = 1e-3 * NOISE


def _signal(z: np.ndarray) -> np.ndarray:
    """exp(-d t) cos(omega t), omega = 2 pi 10^(z0 / 2) * 3 rad/s: stiffness and damping trade as a whip's."""
    omega = 2 * np.pi * 3.0 * 10.0 ** (z[0] / 2)
    return np.exp(-z[1] * T_S) * np.cos(omega * T_S)


class _Terms:
    """The residual terms of :mod:`pipeline.fit_gauss_newton`'s protocol over :func:`_signal`."""

    def __init__(self, observed: np.ndarray, rng: np.random.Generator | None = None) -> None:
        self.observed, self.rng = observed, rng
        self.free = FREE
        self.bounds = (np.array([-2.0, 0.0, 0.0, 0.0]), np.array([2.0, 20.0, 0.0, 0.0]))
        self.scale = 1.0 / (T_S.size / 2)  # one over the "valid stations" (two residuals each)
        self.evaluations = 0

    def stop_requested(self) -> bool:
        return False

    def plain(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.evaluations += 1
        r = _signal(z) - self.observed
        if self.rng is not None:
            r = r + self.rng.normal(0.0, EVALUATION_NOISE, r.shape)
        return r, r

    def differences(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.plain(z)[0]
        jacobian = np.zeros((r.size, 4))
        for index in self.free:
            moved = z.copy()
            moved[index] += FORWARD_STEP
            jacobian[:, index] = (self.plain(moved)[0] - r) / FORWARD_STEP
        return r, jacobian

    def accurate(self, z: np.ndarray, standard_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.plain(z)[0]
        jacobian = np.zeros((r.size, 4))
        for index, error in zip(self.free, standard_error, strict=True):
            step = 3.0 * float(error)
            up, down = z.copy(), z.copy()
            up[index] += step
            down[index] -= step
            jacobian[:, index] = (self.plain(up)[0] - self.plain(down)[0]) / (2 * step)
        return r, jacobian


def _observed(rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
    return _signal(truth) + rng.normal(0.0, NOISE, T_S.size)


def _optimum(observed: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy's optimum (2,) and its standard errors (2,), to 1e-12 in z."""

    def residual(free: np.ndarray) -> np.ndarray:
        return _signal(np.array([*free, 0.0, 0.0])) - observed

    found = least_squares(residual, start[:2], xtol=1e-12, ftol=1e-12, gtol=1e-12, bounds=([-2, 0], [2, 20]))
    return found.x, standard_errors(found.jac, found.fun, observed.size)


def test_the_steps_reach_the_optimum_scipy_finds(rng):
    """From a start a decade off in stiffness and without damping, as a joint fit starts."""
    truth = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0.5, 3.0), 0.0, 0.0])
    observed = _observed(rng, truth)
    first = np.array([truth[0] - rng.uniform(0.05, 0.15), 0.0, 0.0, 0.0])
    found = gauss_newton(_Terms(observed), first)
    optimum, standard_error = _optimum(observed, truth)
    assert found.status == "Solved_Step_Below_Resolution"
    # The fit stops once the next step is below a tenth of a standard error: it is that close.
    assert np.all(np.abs(found.z[FREE] - optimum) <= STEP_OF_STANDARD_ERROR * standard_error)
    # The Jacobian it returns gives the standard errors of scipy's (its own, at the same optimum) to 1 %:
    # second-order differences over 3 standard errors of a smooth model.
    assert found.residual is not None and found.jacobian is not None
    mine = standard_errors(found.jacobian[:, FREE], found.residual, observed.size)
    np.testing.assert_allclose(mine, standard_error, rtol=0.01)


def test_a_damping_at_its_bound_stays_there(rng):
    """An undamped truth: the damping's optimum is the bound 0, where the projected steps hold it."""
    truth = np.array([rng.uniform(-0.5, 0.5), 0.0, 0.0, 0.0])
    observed = _observed(rng, truth)
    found = gauss_newton(_Terms(observed), truth + np.array([0.05, 0.5, 0.0, 0.0]))
    assert found.status == "Solved_Step_Below_Resolution"
    assert found.z[1] >= 0.0
    optimum, standard_error = _optimum(observed, truth)
    assert abs(found.z[0] - optimum[0]) <= STEP_OF_STANDARD_ERROR * standard_error[0]
    assert abs(found.z[1] - optimum[1]) <= STEP_OF_STANDARD_ERROR * standard_error[1] + 1e-12


def test_noisy_evaluations_still_stop_near_the_optimum(rng):
    """Residuals that repeat only to EVALUATION_NOISE (an integrator's): the steps stop, in a few
    evaluations, as close as without the noise."""
    truth = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0.5, 3.0), 0.0, 0.0])
    observed = _observed(rng, truth)
    terms = _Terms(observed, rng)
    found = gauss_newton(terms, np.array([truth[0] - 0.1, 0.0, 0.0, 0.0]))
    optimum, standard_error = _optimum(observed, truth)
    assert found.status == "Solved_Step_Below_Resolution"
    assert np.all(np.abs(found.z[FREE] - optimum) <= STEP_OF_STANDARD_ERROR * standard_error)
    assert terms.evaluations < 60  # far below GAUSS_NEWTON_ITERATIONS' worth of searched steps (12 x 7)
