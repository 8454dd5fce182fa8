"""How one order's model starts, and a driven base's angle.

The model starts from the observed shape at release by default
(:func:`pipeline.kinematics.observed_start`; the ideal start, straight,
horizontal and at rest, when the release frame does not show the whole whip,
with a note), from the paper's ideal start, or straight at rest at a fitted
release angle. A driven base follows its measured angle
(:func:`pipeline.kinematics.base_angle_from_stations` or an encoder).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.config import FitParams, SimulationParams, WhipSpec
from pipeline.fit_problem import FitError
from pipeline.kinematics import DriveError, base_angle_from_stations, observed_start, release_frames
from pipeline.records import BaseDrive, InitialState, StationTracks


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


def check_options(simulation: SimulationParams, params: FitParams) -> None:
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
