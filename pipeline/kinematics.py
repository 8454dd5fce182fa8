"""The whip's state from its tracked stations: the observed start, and a driven base's angle.

Pure functions of station positions (no model, no files), for the fit:

* :func:`fit_chain_angles`: the absolute angles of the chain of n equal links
  whose stations best fit the observed ones (least squares, with a light
  penalty on the change of the bend from link to link, which only decides
  what the stations leave open: chains of more than S - 1 links).
* :func:`observed_start`: the link angles at t = 0, and their rates when the
  whip was moving, from the frames just before release.
* :func:`base_angle_from_stations`: the whip's tangent at the pivot in every
  frame (a driven base), smoothed in time.
* :func:`encoder_drive` and :func:`check_encoder`: an encoder's base angles as
  a drive, checked against the footage (its clock, its zero, its length).

Angles are absolute, from the world x axis, counter-clockwise positive;
positions in metres with the pivot at the origin (DESIGN.md).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import UnivariateSpline, make_smoothing_spline
from scipy.optimize import least_squares

from pipeline.errors import PipelineError
from pipeline.records import BaseDrive, InitialState, StationTracks

SMOOTHING_M_PER_RAD = 1e-3
"""Weight of the bend-change penalty, metres of station misfit per radian of (q_{j+1} - 2 q_j + q_{j-1}).

A real whip's bend changes by at most a few hundredths of a radian from one
tenth of its length to the next, which this weight prices at tens of
micrometres: far below a camera's millimetre, so a chain the stations
determine is not bent by it, while a longer chain's free zigzags cost radians.
"""

MOVING_SIGMAS = 5.0
"""A station moves before release when its fitted speed exceeds this many standard errors ..."""

MOVING_SPEED_M_S = 0.02
"""... and this speed (2 cm/s: a whip released from rest moves metres per second within 0.1 s)."""

BASE_STATIONS = 4
"""Stations beyond the pivot that give the whip's tangent there (within 0.4 m for 11 stations on 1 m)."""

MAX_ROOT_BEND_RAD = math.radians(2.0)
"""The base angle is extrapolated from the stations to the pivot by a curve whose angle is quadratic in s;
when that curve bends by more than this between the pivot and the first station, the extrapolation
can miss by more than the half degree a driven fit needs (a soft whip clamped at 30 deg and falling bends
50 deg within its first 10 cm, and the extrapolated angle missed by 16 deg), so the footage is refused."""

ENCODER_MATCH_RAD = math.radians(2.0)
"""An encoder agrees with the footage when its angles are within this RMS of the tangent measured there."""

ENCODER_MIN_SWING_RAD = math.radians(5.0)
"""Below this swing of the base the footage cannot tell a clock or zero error; the check is skipped."""


class DriveError(PipelineError, ValueError):
    """A base drive cannot be used: too short, on another clock, or at odds with the footage."""


# ---------------------------------------------------------------- a chain of links


def _link_geometry(station_s_m: np.ndarray, n_links: int, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Each station's link (the last link holds the tip) and its distance along that link, metres."""
    link_m = length_m / n_links
    links = np.minimum(np.floor(station_s_m / link_m + 1e-12).astype(int), n_links - 1)
    return links, station_s_m - links * link_m


def chain_stations(angles_rad: np.ndarray, station_s_m: np.ndarray, length_m: float) -> np.ndarray:
    """Stations (S, 2), metres, of a chain of n = len(angles_rad) equal links from the pivot."""
    angles = np.asarray(angles_rad, float)
    link_m = length_m / angles.size
    axes = np.column_stack([np.cos(angles), np.sin(angles)])
    joints = np.vstack([[0.0, 0.0], np.cumsum(link_m * axes, axis=0)])
    links, along = _link_geometry(np.asarray(station_s_m, float), angles.size, length_m)
    return joints[links] + along[:, None] * axes[links]


def _chain_jacobian(angles: np.ndarray, station_s_m: np.ndarray, length_m: float) -> np.ndarray:
    """d stations / d angles, (2S, n): link i moves station k by its lever times the link's normal."""
    n_links = angles.size
    link_m = length_m / n_links
    links, along = _link_geometry(station_s_m, n_links, length_m)
    lever = np.where(np.arange(n_links)[None, :] < links[:, None], link_m, 0.0)
    lever[np.arange(links.size), links] = along
    jacobian = np.empty((2 * links.size, n_links))
    jacobian[0::2] = -lever * np.sin(angles)[None, :]
    jacobian[1::2] = lever * np.cos(angles)[None, :]
    return jacobian


def _chord_angles(
    stations_m: np.ndarray, station_s_m: np.ndarray, n_links: int, length_m: float
) -> np.ndarray:
    """A first guess: the observed polyline's chord angle at each link's middle."""
    chords = np.unwrap(np.arctan2(np.diff(stations_m[:, 1]), np.diff(stations_m[:, 0])))
    middles = 0.5 * (station_s_m[1:] + station_s_m[:-1])
    centres = (np.arange(n_links) + 0.5) * length_m / n_links
    return np.interp(centres, middles, chords)


def fit_chain_angles(
    stations_m: np.ndarray,
    station_s_m: np.ndarray,
    n_links: int,
    length_m: float,
    *,
    start_rad: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Absolute angles of the chain of ``n_links`` equal links that best fits the stations.

    Parameters
    ----------
    stations_m : (S, 2) float64
        Observed stations, metres; rows with NaN are left out.
    station_s_m : (S,) float64
        Their arc lengths, metres.
    n_links : int
        N + 1.
    length_m : float
        The whip's length L.
    start_rad : (n_links,) float64, optional
        Where the least squares start (default: the chord angles).

    Returns
    -------
    angles_rad : (n_links,) float64
    rms_m : float
        RMS distance of the chain's stations from the observed ones.
    """
    seen = np.all(np.isfinite(stations_m), axis=1)
    observed, s_m = stations_m[seen], np.asarray(station_s_m, float)[seen]
    if seen.sum() < 2:
        raise DriveError("fewer than 2 stations seen: the whip's shape cannot be fitted")
    weight = SMOOTHING_M_PER_RAD
    bend_change = np.diff(np.eye(n_links), 2, axis=0) if n_links > 2 else np.zeros((0, n_links))

    def residuals(angles: np.ndarray) -> np.ndarray:
        misfit = (chain_stations(angles, s_m, length_m) - observed).ravel()
        return np.concatenate([misfit, weight * (bend_change @ angles)])

    def jacobian(angles: np.ndarray) -> np.ndarray:
        return np.vstack([_chain_jacobian(angles, s_m, length_m), weight * bend_change])

    guess = _chord_angles(stations_m[seen], s_m, n_links, length_m) if start_rad is None else start_rad
    solution = least_squares(residuals, guess, jac=jacobian, method="lm", xtol=1e-12, ftol=1e-12)
    misfit = chain_stations(solution.x, s_m, length_m) - observed
    return solution.x, float(np.sqrt(np.mean(np.sum(misfit**2, axis=1))))


# ---------------------------------------------------------------- the observed start


@dataclass(frozen=True)
class ObservedStart:
    """The model's state at release, fitted to the frames before it.

    Attributes
    ----------
    state : InitialState
        Absolute link angles and rates at t = 0.
    at_rest : bool
        Whether the whip was still before release (rates then zero).
    frames : int
        Frames before release used.
    rms_m : float
        RMS distance of the fitted chain from the stations it was fitted to.
    """

    state: InitialState
    at_rest: bool
    frames: int
    rms_m: float


SETTLED_SHARE_OF_SCATTER = 0.1
"""A frame just after release still shows the release shape while the tip has fallen less than this
share of the stations' scatter in the frames before release (their measured noise)."""

RIGID_TIP_FALL = 1.5
"""Just after release a rigid rod pinned at one end drops its tip at 3 g / 2, the fastest a whip can."""


def _station_scatter_m(tracks: StationTracks, frames: np.ndarray) -> float:
    """Median over stations of the positions' standard deviation in ``frames`` (0 with fewer than 2)."""
    if frames.size < 2:
        return 0.0
    stations = np.where(tracks.valid[frames][..., None], tracks.stations_m[frames], np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a station never seen has no scatter
        spread = np.nanstd(stations, axis=0, ddof=1)
    spread = np.hypot(spread[:, 0], spread[:, 1])
    spread = spread[np.isfinite(spread)]
    return float(np.median(spread)) if spread.size else 0.0


def release_frames(
    tracks: StationTracks, window_s: float, *, gravity_m_s2: float = 9.81
) -> tuple[np.ndarray, str]:
    """The frames that show the whip's shape at release, or none and the reason.

    The frames in [-window_s, 0], and those just after release in which the
    whip cannot yet have moved by more than :data:`SETTLED_SHARE_OF_SCATTER` of
    the measured noise (a camera whose exposure straddles the release sees the
    release frame a fraction of a frame after it). The last of them, the release
    frame, must show every station: a start fitted to part of the whip would
    guess the rest.
    """
    t_s = tracks.t_s
    before = np.flatnonzero((t_s <= 1e-9) & (t_s >= -window_s - 1e-9))
    settled_m = SETTLED_SHARE_OF_SCATTER * _station_scatter_m(tracks, before)
    # The tip falls RIGID_TIP_FALL g t^2 / 2 at most in the first instants after release.
    near_s = math.sqrt(2.0 * settled_m / (RIGID_TIP_FALL * gravity_m_s2))
    frames = np.flatnonzero((t_s <= near_s + 1e-9) & (t_s >= -window_s - 1e-9))
    if frames.size == 0:
        return frames, f"no tracked frame in the {window_s:g} s before release"
    last = frames[-1]
    unseen = np.flatnonzero(~tracks.valid[last])
    if unseen.size:
        listed = ", ".join(str(k) for k in unseen)
        return frames[:0], (
            f"the release frame (t = {t_s[last]:+.4f} s) does not show the whole whip "
            f"(station{'s' if unseen.size > 1 else ''} {listed} not seen)"
        )
    return frames, ""


def _is_moving(t_s: np.ndarray, stations_m: np.ndarray) -> bool:
    """Whether any station's fitted speed is clearly non-zero (MOVING_SIGMAS and MOVING_SPEED_M_S)."""
    if t_s.size < 3:
        return False  # two frames cannot tell motion from noise
    centred = t_s - t_s.mean()
    spread = float(centred @ centred)
    flat = stations_m.reshape(t_s.size, -1)
    slope = centred @ (flat - flat.mean(axis=0)) / spread
    scatter = flat - flat.mean(axis=0) - np.outer(centred, slope)
    standard_error = np.sqrt(np.sum(scatter**2, axis=0) / (t_s.size - 2) / spread)
    speed = np.hypot(slope[0::2], slope[1::2])
    error = np.hypot(standard_error[0::2], standard_error[1::2])
    return bool(np.any((speed > MOVING_SIGMAS * error) & (speed > MOVING_SPEED_M_S)))


def observed_start(
    tracks: StationTracks,
    n_links: int,
    length_m: float,
    *,
    window_s: float,
    gravity_m_s2: float = 9.81,
    hub: bool = False,
) -> ObservedStart:
    """The chain's angles (and rates) at t = 0 from the frames around release (:func:`release_frames`).

    With ``hub`` (a driven model: link 0 a zero-length hub, the whip the other
    n_links - 1 equal links), the whip's links are fitted and the hub takes the
    first one's angle and rate (the drive then sets the hub's own).

    A whip at rest (no station's speed clearly non-zero) is fitted once to
    the mean of each station over the frames that show it, its rates zero. A
    moving whip is fitted frame by frame (the frames that show it whole) and
    each link angle extrapolated to t = 0 by a quadratic (a line with fewer
    than 4 frames), which gives the rates too.

    Raises
    ------
    DriveError
        When the release frame does not show the whole whip (the message says why).
    """
    if hub:
        found = observed_start(tracks, n_links - 1, length_m, window_s=window_s, gravity_m_s2=gravity_m_s2)
        state = InitialState(
            np.concatenate([found.state.angles_rad[:1], found.state.angles_rad]),
            np.concatenate([found.state.rates_rad_s[:1], found.state.rates_rad_s]),
        )
        return ObservedStart(state, found.at_rest, found.frames, found.rms_m)
    frames, reason = release_frames(tracks, window_s, gravity_m_s2=gravity_m_s2)
    if frames.size == 0:
        raise DriveError(reason)
    seen = tracks.valid[frames]
    if not _is_moving(tracks.t_s[frames], tracks.stations_m[frames][:, np.all(seen, axis=0)]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # every station is seen in the release frame
            mean = np.nanmean(np.where(seen[..., None], tracks.stations_m[frames], np.nan), axis=0)
        angles, rms_m = fit_chain_angles(mean, tracks.station_s_m, n_links, length_m)
        return ObservedStart(InitialState(angles, np.zeros(n_links)), True, int(frames.size), rms_m)
    whole = frames[np.all(seen, axis=1)]
    t_s, stations = tracks.t_s[whole], tracks.stations_m[whole]
    fitted, errors = [], []
    guess = None
    for frame in stations:
        guess, rms_m = fit_chain_angles(frame, tracks.station_s_m, n_links, length_m, start_rad=guess)
        fitted.append(guess)
        errors.append(rms_m)
    degree = 2 if t_s.size >= 4 else 1
    coefficients = np.polynomial.polynomial.polyfit(t_s, np.unwrap(np.array(fitted), axis=0), degree)
    state = InitialState(coefficients[0], coefficients[1])
    return ObservedStart(state, False, int(whole.size), float(np.sqrt(np.mean(np.square(errors)))))


# ---------------------------------------------------------------- a driven base


def _tangent_at_pivot(stations_m: np.ndarray, s_m: np.ndarray) -> tuple[float, float]:
    """Angle of the whip at the pivot: a curve whose tangent angle is quadratic in s, fitted to the stations.

    The curve starts at the pivot and has the stations' arc length, so its
    tangent at s = 0 is that of an inextensible whip through them. Returns
    that angle and the bend of the curve between the pivot and the first
    station (how far the angle at the pivot is extrapolated), radians.
    """
    guess = float(np.arctan2(stations_m[0, 1], stations_m[0, 0]))
    along = np.linspace(0.0, 1.0, 33)[:, None] * s_m[None, :]  # quadrature nodes (33, S), metres
    weights = np.full(along.shape[0], 1.0 / (along.shape[0] - 1))
    weights[[0, -1]] *= 0.5  # the trapezoidal rule, per unit of each station's arc length

    def positions(coefficients: np.ndarray) -> np.ndarray:
        a, b, c = coefficients
        angle = a + b * along + c * along**2
        return np.column_stack([weights @ np.cos(angle), weights @ np.sin(angle)]) * s_m[:, None]

    solution = least_squares(lambda c: (positions(c) - stations_m).ravel(), [guess, 0.0, 0.0], method="lm")
    a, b, c = solution.x
    return float(a), float(b * s_m[0] + c * s_m[0] ** 2)


def base_angle_from_stations(tracks: StationTracks, *, t_from_s: float = -math.inf) -> BaseDrive:
    """The whip's tangent at the pivot in every frame from ``t_from_s`` on, smoothed in time.

    Per frame: the tangent at s = 0 of an inextensible curve with a quadratic
    tangent angle through the first :data:`BASE_STATIONS` stations beyond the
    pivot. Over time: a cubic smoothing spline, its smoothing chosen by
    generalised cross-validation.

    Raises
    ------
    DriveError
        When fewer than 4 frames show those stations, or when the whip bends
        too much before the first station for its angle at the pivot to be
        measured (:data:`MAX_ROOT_BEND_RAD`).
    """
    near = slice(1, 1 + BASE_STATIONS)
    s_m = tracks.station_s_m[near]
    usable = np.flatnonzero(np.all(tracks.valid[:, near], axis=1) & (tracks.t_s >= t_from_s - 1e-9))
    if usable.size < 4:
        raise DriveError(
            f"only {usable.size} frames show the first {BASE_STATIONS} stations beyond the pivot; "
            "the base angle cannot be measured from the footage (give [fit] encoder_csv)"
        )
    found = np.array([_tangent_at_pivot(tracks.stations_m[i, near], s_m) for i in usable])
    # The bend, smoothed in time like the angle: the stations' noise bends the curve of one frame too.
    bend = np.abs(make_smoothing_spline(tracks.t_s[usable], found[:, 1])(tracks.t_s[usable]))
    if bend.max() > MAX_ROOT_BEND_RAD:
        worst = int(np.argmax(bend))
        raise DriveError(
            f"the whip bends by {math.degrees(bend[worst]):.0f} deg between the pivot and the first station "
            f"(t = {tracks.t_s[usable[worst]]:+.3f} s): its angle at the pivot cannot be measured from the "
            "stations; give the encoder's angles ([fit] encoder_csv)"
        )
    raw = np.unwrap(found[:, 0])
    t_s = tracks.t_s[usable]
    smooth = make_smoothing_spline(t_s, raw)
    return BaseDrive(t_s, smooth(t_s), "footage")


def encoder_drive(t_s: np.ndarray, angle_rad: np.ndarray, *, source: str) -> BaseDrive:
    """An encoder's base angles as a drive, smoothed only to its resolution.

    An encoder is exact to its count, so the angles are smoothed by a cubic
    spline allowed to miss each sample by the quantisation's standard
    deviation (step / sqrt 12, the step being the smallest change between
    samples): enough that the counts' staircase does not ring in the
    acceleration the model is driven with, far too little to round off the
    swing (a cross-validated smoothing spline missed a free whip's base by
    0.4 deg and moved K_theta by a third).

    Raises
    ------
    DriveError
        For fewer than 4 samples, or times that do not increase.
    """
    t_s, angle_rad = np.asarray(t_s, float), np.asarray(angle_rad, float)
    if t_s.size < 4 or not np.all(np.isfinite(t_s)) or not np.all(np.isfinite(angle_rad)):
        raise DriveError(f"{source}: expected at least 4 finite samples, got {t_s.size}")
    if np.any(np.diff(t_s) <= 0):
        raise DriveError(f"{source}: t_s must increase from row to row")
    angle_rad = np.unwrap(angle_rad)
    steps = np.abs(np.diff(angle_rad))
    steps = steps[steps > 1e-12]
    sigma_rad = float(steps.min()) / math.sqrt(12.0) if steps.size else 0.0
    smooth = UnivariateSpline(t_s, angle_rad, k=3, s=t_s.size * sigma_rad**2)
    return BaseDrive(t_s, smooth(t_s), source)


def check_encoder(encoder: BaseDrive, footage: BaseDrive | None, *, window_s: float) -> None:
    """Refuse an encoder drive that is too short, on another clock or with another zero than the footage.

    Parameters
    ----------
    encoder : BaseDrive
        From :func:`encoder_drive`.
    footage : BaseDrive or None
        The base angle measured from the footage (None: only the length is checked).
    window_s : float
        The fit's window: the encoder must cover 0 .. window_s.

    Raises
    ------
    DriveError
        One line saying what is wrong and how to fix it.
    """
    if encoder.t_s[0] > 1e-9 or encoder.t_s[-1] < window_s - 1e-9:
        raise DriveError(
            f"{encoder.source}: covers {encoder.t_s[0]:.3f} .. {encoder.t_s[-1]:.3f} s but the fit needs "
            f"0 .. {window_s:g} s from release: record the encoder for longer, or give t_s in seconds "
            "from release (the video's clock)"
        )
    if footage is None or np.ptp(footage.angle_rad) < ENCODER_MIN_SWING_RAD:
        return
    times = footage.t_s[(footage.t_s >= 0.0) & (footage.t_s <= window_s)]
    seen = np.interp(times, footage.t_s, footage.angle_rad)

    def mismatch(shift_s: float) -> float:
        inside = (times + shift_s >= encoder.t_s[0]) & (times + shift_s <= encoder.t_s[-1])
        if inside.sum() < max(4, times.size // 2):
            return math.inf
        given = np.interp(times[inside] + shift_s, encoder.t_s, encoder.angle_rad)
        return float(np.sqrt(np.mean((given - seen[inside]) ** 2)))

    aligned = mismatch(0.0)
    if aligned <= ENCODER_MATCH_RAD:
        return
    step_s = float(np.median(np.diff(footage.t_s)))
    shifts = np.arange(-1.0, 1.0 + step_s / 2, step_s)
    errors = np.array([mismatch(shift) for shift in shifts])
    best = int(np.argmin(errors))
    if errors[best] <= ENCODER_MATCH_RAD and abs(shifts[best]) > step_s / 2:
        raise DriveError(
            f"{encoder.source}: its clock differs from the video's: its angles match the footage's base "
            f"angle {shifts[best]:+.3f} s later (RMS {math.degrees(errors[best]):.2f} deg, against "
            f"{math.degrees(aligned):.1f} deg on the video's clock); give t_s in seconds from release"
        )
    offset = float(np.median(np.interp(times, encoder.t_s, encoder.angle_rad) - seen))
    if mismatch(0.0) > ENCODER_MATCH_RAD and _rms(encoder, times, seen + offset) <= ENCODER_MATCH_RAD:
        raise DriveError(
            f"{encoder.source}: its zero differs from the footage's by {math.degrees(offset):+.1f} deg; give "
            "the angle from the world x axis (horizontal, towards the whip), counter-clockwise positive"
        )
    raise DriveError(
        f"{encoder.source}: its angles differ from the footage's base angle by {math.degrees(aligned):.1f} "
        "deg RMS; check the units (angle_rad or angle_deg) and the sign (counter-clockwise positive)"
    )


def _rms(drive: BaseDrive, times: np.ndarray, expected: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.interp(times, drive.t_s, drive.angle_rad) - expected) ** 2)))
