"""How far a driven fit's K_theta moves when its drive is off by the drive's stated uncertainty.

A driven model follows the base angle it is given, so an error in that angle is an error in the model's
input that the fit's own interval (from the residuals' scatter, :mod:`pipeline.fit_intervals`) does not
contain. Linearised at the optimum z: a drive changed by delta moves the residuals by dr, and the fitted
parameters by the Gauss-Newton step dz = -(J^T J)^-1 J^T dr over the fitted directions (J by forward
differences, :data:`pipeline.fit_refine.DIFFERENCE_STEP`). Two ways a measured drive is off by its
standard uncertainty sigma are tried: an offset (every angle sigma off: the pivot's share, the
compression at rest) and a scale (the swing's excursion from its angle at release scaled so that its
largest is sigma off: a lag that grows with the swing); the larger move of log10 K_theta is kept.
Each costs one build of the problem and one integration, the Jacobian one integration per fitted entry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipeline.config import FitParams, SimulationParams, WhipSpec
from pipeline.fit_problem import (
    ANGLE_INDEX,
    ANGLE_UNIT_RAD,
    DAMPING_INDEX,
    K_INDEX,
    OFFSET_INDEX,
    OFFSET_UNIT_S,
    build_problem,
    free_indices,
    positions_at,
    window,
)
from pipeline.fit_refine import DIFFERENCE_STEP
from pipeline.fit_start import model_start
from pipeline.records import BaseDrive, FitResult, StationTracks


@dataclass(frozen=True)
class DriveShift:
    """The move of a driven fit's log10 K_theta under its drive off by one standard uncertainty.

    Attributes
    ----------
    log10_k_theta : float
        The larger absolute move of log10 K_theta of the two ways tried (decades).
    way : {"offset", "scale"}
        Which way moved it more.
    sigma_rad : float
        The drive's standard uncertainty the moves are for, radians.
    """

    log10_k_theta: float
    way: str
    sigma_rad: float


def offset_drive(drive: BaseDrive, sigma_rad: float) -> BaseDrive:
    """The drive with every angle ``sigma_rad`` further in the direction it swings."""
    swing = _excursion(drive)
    direction = math.copysign(1.0, swing[np.argmax(np.abs(swing))]) if swing.size else 1.0
    return replace(drive, angle_rad=drive.angle_rad + direction * sigma_rad)


def scaled_drive(drive: BaseDrive, sigma_rad: float) -> BaseDrive:
    """The drive's excursion from its angle at release scaled so that its largest grows by ``sigma_rad``."""
    swing = _excursion(drive)
    largest = float(np.max(np.abs(swing)))
    if not largest > 0:
        return drive
    return replace(drive, angle_rad=drive.angle_rad + swing * (sigma_rad / largest))


def _excursion(drive: BaseDrive) -> np.ndarray:
    """(K,) the drive's angle from its angle at release (t = 0, interpolated), radians."""
    return drive.angle_rad - float(np.interp(0.0, drive.t_s, drive.angle_rad))


def fitted_z(fit: FitResult, release_rad: float) -> np.ndarray:
    """(4,) the problem's z at a fit's optimum; ``release_rad`` the start's base angle (0 when ideal)."""
    z = np.zeros(4)
    z[K_INDEX] = fit.log10_k_theta
    z[DAMPING_INDEX] = fit.damping_scale
    z[OFFSET_INDEX] = fit.release_offset_s / OFFSET_UNIT_S
    z[ANGLE_INDEX] = (fit.release_angle_rad - release_rad) / ANGLE_UNIT_RAD
    return z


def drive_shift(
    spec: WhipSpec,
    observations: StationTracks,
    simulation: SimulationParams,
    params: FitParams,
    fit: FitResult,
    drive: BaseDrive,
) -> DriveShift | None:
    """The move of ``fit``'s log10 K_theta with ``drive`` off by its ``sigma_rad`` (None when unknown).

    Parameters
    ----------
    observations : StationTracks
        Every tracked frame, as the fit was given them.
    params : FitParams
        The options the fit ran with (its window, start and fitted entries).
    fit : FitResult
        A driven fit to ``observations`` following ``drive``.

    Raises
    ------
    RuntimeError
        When the model cannot be simulated at the fit's optimum under a changed drive.
    """
    sigma_rad = drive.sigma_rad
    if sigma_rad is None or not sigma_rad > 0:
        return None
    start = model_start(spec, fit.order, observations, params, base=simulation.base)
    windowed = window(observations, params.window_s)
    release_rad = 0.0 if start.initial is None else float(start.initial.angles_rad[0])
    z = fitted_z(fit, release_rad)

    def problem_for(given: BaseDrive):
        return build_problem(
            spec, fit.order, windowed, simulation, initial=start.initial, drive=given, grid=False
        )

    problem = problem_for(drive)
    free = free_indices(params, problem.damping)
    steps = np.array([DIFFERENCE_STEP[index] for index in free])
    columns = np.repeat(z[:, None], 1 + len(free), axis=1)
    columns[free, np.arange(1, 1 + len(free))] += steps
    at_z, *moved = positions_at(problem, columns)
    residual = problem.residual_of(at_z)
    jacobian = np.stack([problem.residual_of(p) - residual for p in moved], axis=1) / steps
    shifts = {}
    for way, changed in (("offset", offset_drive), ("scale", scaled_drive)):
        other = problem_for(changed(drive, sigma_rad))
        (positions,) = positions_at(other, z[:, None])
        step = np.linalg.lstsq(jacobian, -(other.residual_of(positions) - residual), rcond=None)[0]
        shifts[way] = float(step[free.index(K_INDEX)])
    way = max(shifts, key=lambda name: abs(shifts[name]))
    return DriveShift(abs(shifts[way]), way, sigma_rad)
