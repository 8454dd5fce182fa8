"""Error metrics between a model and the observed whip.

The paper does not define its relative error; these are the choices made.

Definitions
-----------
Relative error (primary)
    e_k(t) = |p_model,k(t) - p_obs,k(t)| / L * 100, percent of the whip length,
    for each station k = 0..10 and time t.
Relative error by arc length (alternative, named separately)
    e_k(t) = |p_model,k(t) - p_obs,k(t)| / s_k * 100 for k >= 1; undefined
    (NaN) at the base, whose s_0 = 0.
Average / maximum
    Mean / maximum of e_k(t) over the stations observed at time t.
Tab. 2's sum of squares
    sum over t_j in {0.1, 0.3, 0.5, 0.7, 0.9} s of (average relative error at
    t_j, in percent)^2.

Stations or frames without a valid observation are NaN in the observation
and are excluded from every mean, maximum and sum; the counts used are
returned beside the values.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

PAPER_TIMES_S = (0.1, 0.3, 0.5, 0.7, 0.9)


def relative_error_percent(model_m: np.ndarray, observed_m: np.ndarray, length_m: float) -> np.ndarray:
    """Station errors in percent of L, (T, S); NaN where not observed.

    Parameters
    ----------
    model_m, observed_m : (T, S, 2) float64
        World positions, metres (observed NaN where not seen).
    length_m : float
    """
    return 100.0 * np.linalg.norm(np.asarray(model_m) - np.asarray(observed_m), axis=-1) / length_m


def relative_error_by_arc_percent(
    model_m: np.ndarray, observed_m: np.ndarray, station_s_m: np.ndarray
) -> np.ndarray:
    """Station errors in percent of each station's arc length s_k, (T, S); NaN at s = 0."""
    distance = np.linalg.norm(np.asarray(model_m) - np.asarray(observed_m), axis=-1)
    s = np.asarray(station_s_m, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s > 0, 100.0 * distance / np.where(s > 0, s, 1.0), np.nan)


def _quiet(function, errors: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():  # all-NaN rows are expected (frames without a whip)
        warnings.simplefilter("ignore", RuntimeWarning)
        return function(errors, axis=1)


def average_error_percent(errors: np.ndarray) -> np.ndarray:
    """Mean over observed stations at each time, (T,); NaN where none was observed."""
    return _quiet(np.nanmean, np.asarray(errors, float))


def maximum_error_percent(errors: np.ndarray) -> np.ndarray:
    """Maximum over observed stations at each time, (T,); NaN where none was observed."""
    return _quiet(np.nanmax, np.asarray(errors, float))


def stations_counted(errors: np.ndarray) -> np.ndarray:
    """Number of observed stations at each time, (T,) int."""
    return np.sum(np.isfinite(errors), axis=1)


def sample_indices(t_s: np.ndarray, times_s, tolerance_s: float | None = None) -> np.ndarray:
    """Index of the sample nearest each requested time, or -1 if none within ``tolerance_s``.

    The default tolerance is half the median sample interval.
    """
    t_s = np.asarray(t_s, float)
    if tolerance_s is None:
        tolerance_s = 0.5 * float(np.median(np.diff(t_s))) if t_s.size > 1 else 0.0
    indices = []
    for time in times_s:
        index = int(np.argmin(np.abs(t_s - time)))
        indices.append(index if abs(t_s[index] - time) <= tolerance_s + 1e-12 else -1)
    return np.array(indices)


def errors_at_times(errors: np.ndarray, t_s: np.ndarray, times_s=PAPER_TIMES_S) -> np.ndarray:
    """Per-station errors at the requested times (Fig. 5), (len(times), S); NaN rows if not sampled."""
    index = sample_indices(t_s, times_s)
    out = np.full((len(index), errors.shape[1]), np.nan)
    out[index >= 0] = errors[index[index >= 0]]
    return out


@dataclass(frozen=True)
class ErrorSummary:
    """Headline numbers of one model against the observations.

    Attributes
    ----------
    mean_average_percent : float
        Time mean of the average relative error.
    max_maximum_percent : float
        Largest station error over all times.
    sum_of_squares : float
        Tab. 2's sum of squared average errors at ``PAPER_TIMES_S`` (NaN if any is missing).
    rms_m : float
        Root mean square station distance, metres.
    stations_used : int
        Station observations counted.
    frames_used : int
        Times with at least one observed station.
    """

    mean_average_percent: float
    max_maximum_percent: float
    sum_of_squares: float
    rms_m: float
    stations_used: int
    frames_used: int


def tab2_sum_of_squares(errors: np.ndarray, t_s: np.ndarray, times_s=PAPER_TIMES_S) -> float:
    """Sum over ``times_s`` of (average relative error at that time, %)^2.

    Tab. 2's printed values (106 to 137) match this sum over the five instants of Figs. 4-5.
    """
    average = average_error_percent(errors_at_times(errors, t_s, times_s))
    return float(np.sum(average**2)) if np.all(np.isfinite(average)) else float("nan")


def summarise(errors: np.ndarray, t_s: np.ndarray, length_m: float) -> ErrorSummary:
    """The headline numbers from relative errors (T, S) in percent of L."""
    average = average_error_percent(errors)
    seen = np.isfinite(errors)
    distance_m = errors[seen] * length_m / 100.0
    return ErrorSummary(
        mean_average_percent=float(np.nanmean(average)) if np.isfinite(average).any() else float("nan"),
        max_maximum_percent=float(np.nanmax(errors)) if seen.any() else float("nan"),
        sum_of_squares=tab2_sum_of_squares(errors, t_s),
        rms_m=float(np.sqrt(np.mean(distance_m**2))) if seen.any() else float("nan"),
        stations_used=int(seen.sum()),
        frames_used=int(seen.any(axis=1).sum()),
    )
