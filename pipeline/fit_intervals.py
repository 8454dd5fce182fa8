"""Gauss-Newton uncertainty of a fit: covariances, 95 % intervals and the damping's identifiability.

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
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pipeline.fit_problem import DAMPING_INDEX

Z95 = 1.959963984540054
CHI2_1_95 = 3.841458820694124
"""The 95 % point of chi-squared with one degree of freedom: a score test's threshold (:func:`score_test`)."""
# A direction of z whose scaled Jacobian column has a singular value below this share of the largest
# carries no information: its interval is unbounded.
NULL_SINGULAR_VALUE = 1e-8


class Solution(Protocol):
    """What the intervals need of a solver's answer (:class:`pipeline.fit_refine.Refinement`)."""

    @property
    def z(self) -> np.ndarray: ...
    @property
    def residual(self) -> np.ndarray: ...
    @property
    def jacobian(self) -> np.ndarray: ...
    @property
    def free(self) -> tuple[int, ...]: ...
    @property
    def valid_count(self) -> int: ...


def standard_errors(columns: np.ndarray, residual: np.ndarray, observed: int) -> np.ndarray:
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


def intervals(refinement: Solution, *, damping_scale_max: float = math.inf) -> Intervals:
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


@dataclass(frozen=True)
class ScoreTest:
    """Whether the data reject a parameter held fixed (:func:`score_test`).

    Attributes
    ----------
    statistic : float
        Chi-squared with one degree of freedom if the held value is right.
    step : float
        The Gauss-Newton step the data ask of the held parameter, in its units (its sign says which way).
    """

    statistic: float
    step: float

    @property
    def rejected(self) -> bool:
        """At 95 %: the held value is rejected."""
        return bool(self.statistic > CHI2_1_95)


def score_test(columns: np.ndarray, residual: np.ndarray, observed: int, held: np.ndarray) -> ScoreTest:
    """Rao's score (Lagrange multiplier) test of a parameter held fixed in a least-squares fit.

    At the fit's optimum the residuals r are orthogonal to the fitted parameters' columns J; the part
    of the held parameter's column h orthogonal to them, h_perp, is what freeing it could still
    explain: the statistic (h_perp . r)^2 / (s^2 h_perp . h_perp), with s^2 = r.r / (observed - p) as in
    :func:`covariance_of`, is chi-squared with one degree of freedom when the held value is right. It
    needs no second fit, only the held column at the optimum. Residuals correlated in time inflate it,
    as they narrow the intervals: a rejection says the held value is not what the data want, its
    p-value is optimistic.

    Parameters
    ----------
    columns : (R, P) float64
        d residual / d fitted parameters at the optimum.
    residual : (R,) float64
    observed : int
        Residual entries that count (the rest are masked zeros).
    held : (R,) float64
        d residual / d the held parameter at the optimum.
    """
    basis, singular, _ = np.linalg.svd(columns, full_matrices=False)
    basis = basis[:, singular > NULL_SINGULAR_VALUE * max(float(singular.max(initial=0.0)), 1e-300)]
    perpendicular = held - basis @ (basis.T @ held)
    squared_norm = float(perpendicular @ perpendicular)
    if squared_norm <= (NULL_SINGULAR_VALUE * float(np.linalg.norm(held))) ** 2:
        return ScoreTest(0.0, 0.0)  # freeing it could explain nothing the fitted ones do not
    variance = float(residual @ residual) / max(observed - columns.shape[1], 1)
    projection = float(perpendicular @ residual)
    return ScoreTest(projection**2 / (variance * squared_norm), -projection / squared_norm)


def interval_log10(refinement: Solution) -> tuple[float, float]:
    """95 % Gauss-Newton interval of log10 K_theta at the solution (see :func:`intervals`)."""
    return intervals(refinement).log10_k_theta
