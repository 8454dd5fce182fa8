"""Footage checks and result gates: when a measurement cannot be trusted, say so.

Footage checks run before tracking, from what the file declares: a frame rate
too low for the whip's motion is refused (the numbers come from the whip's
own length and gravity), a frame rate that disagrees with the timestamps or a
pixel format that needs converting is said. Result gates run after tracking
and after each fit; a gate that fails marks the result *unreliable*. Every
check carries its value, its limit and a one-line message that says what was
found and what to do about it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.config import GateParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.records import FitResult, StationTracks
from pipeline.stations import QUALITY_OK
from pipeline.video import VideoInfo

# The release is fitted on the first 2 cm of the fall (pipeline.stations.find_release's fit_drop_m).
RELEASE_FIT_DROP_M = 0.02
# Frame rates within this share of each other agree (timestamp rounding in some containers).
FPS_AGREEMENT = 0.02


class FootageError(PipelineError):
    """The footage cannot give a measurement (too slow for the whip's motion)."""


@dataclass(frozen=True)
class Check:
    """One check of footage or a result.

    Attributes
    ----------
    name : str
        Short identifier, e.g. "frames_ok" or "rms".
    stage : {"footage", "track", "fit"}
    passed : bool
    value : float
        What was measured (NaN when it could not be).
    limit : str
        The threshold, in words ("at least 80 %").
    message : str
        One line: what was found and, when failed, what to do.
    order : int or None
        The PRBM order, for fit gates.
    advisory : bool
        Only said (a warning), never marks the result unreliable.
    """

    name: str
    stage: str
    passed: bool
    value: float
    limit: str
    message: str
    order: int | None = None
    advisory: bool = False

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, document: dict) -> Check:
        return cls(**document)


# ---------------------------------------------------------------- footage


def tip_speed_m_s(spec: WhipSpec) -> float:
    """Peak tip speed of a rigid rod of the whip's length falling from horizontal: sqrt(3 g L), m/s."""
    return math.sqrt(3.0 * spec.gravity_m_s2 * spec.length_m)


def fall_time_s(spec: WhipSpec, drop_m: float = RELEASE_FIT_DROP_M) -> float:
    """Time to fall ``drop_m`` freely from rest, s (the whip's outer part falls about so at first)."""
    return math.sqrt(2.0 * drop_m / spec.gravity_m_s2)


def needed_fps(spec: WhipSpec, params: GateParams) -> tuple[float, float]:
    """The lowest frame rate accepted and the comfortable one, frames per second.

    The lowest: ``min_fall_frames`` in the first 2 cm of the fall (the release
    is fitted on them), and the tip moving at most ``max_tip_step_of_length`` of
    L per frame at its peak speed. Comfortable: ``comfortable_fall_frames`` in
    that drop.
    """
    fall_s = fall_time_s(spec)
    floor = max(
        params.min_fall_frames / fall_s,
        tip_speed_m_s(spec) / (params.max_tip_step_of_length * spec.length_m),
    )
    return floor, max(floor, params.comfortable_fall_frames / fall_s)


def footage_checks(info: VideoInfo, spec: WhipSpec, params: GateParams, *, fps: float) -> list[Check]:
    """Checks of the footage from its header, before any frame is decoded.

    Parameters
    ----------
    info : VideoInfo
        With ``timestamp_fps`` read from the packets.
    fps : float
        The frame rate tracking will use (the container's, or ``[video] fps``).

    Returns
    -------
    list of Check
        ``frame_rate`` fails (refuse the footage) below the lowest rate;
        the others are warnings: ``passed`` False means "say so".
    """
    floor, comfortable = needed_fps(spec, params)
    fall_ms = 1000 * fall_time_s(spec)
    why = (
        f"a {spec.length_m:g} m whip's tip moves up to {tip_speed_m_s(spec):.1f} m/s and the release "
        f"is found from the first 2 cm of the fall ({fall_ms:.0f} ms)"
    )
    checks = [
        Check(
            "frame_rate",
            "footage",
            fps >= floor,
            fps,
            f"at least {floor:.0f} fps",
            f"{fps:g} fps"
            + (
                " is enough"
                if fps >= floor
                else f" is too slow: {why}; film at {comfortable:.0f} fps or more (at least {floor:.0f}), "
                "or set [video] fps if the file's rate is not the filming rate"
            ),
        ),
        Check(
            "comfortable_frame_rate",
            "footage",
            fps >= comfortable,
            fps,
            f"at least {comfortable:.0f} fps",
            advisory=True,
            message=f"{fps:g} fps "
            + (
                "finds the release to a fraction of a frame"
                if fps >= comfortable
                else f"is below the {comfortable:.0f} fps that find the release to a fraction of a frame "
                f"({why})"
            ),
        ),
    ]
    if info.timestamp_fps is not None:
        agree = abs(info.timestamp_fps - info.fps) <= FPS_AGREEMENT * info.fps
        checks.append(
            Check(
                "timestamps",
                "footage",
                agree,
                info.timestamp_fps,
                f"within {100 * FPS_AGREEMENT:g} % of the container's {info.fps:g} fps",
                f"the frames' timestamps agree with the container's {info.fps:g} fps"
                if agree
                else f"the container says {info.fps:g} fps but the frames' timestamps say "
                f"{info.timestamp_fps:.4g} fps (variable frame rate?); times come from the frame count at "
                "the container's rate: re-encode at a constant rate, or set [video] fps",
                advisory=True,
            )
        )
    if info.greyscale:
        checks.append(
            Check(
                "colour",
                "footage",
                False,
                float(info.bits_per_sample),
                "colour footage",
                "greyscale footage: the whip is told from the background by brightness alone, so it is lost "
                "wherever it crosses something as bright as itself (those frames are flagged)",
                advisory=True,
            )
        )
    return checks


# ---------------------------------------------------------------- tracking


def initial_acceleration_m_s2(tracks: StationTracks, *, drop_m: float = 0.05) -> float:
    """The outer half's downward acceleration just after release, on the tracks' clock, m/s^2.

    For each station beyond half the length, y(t) = y0 - a t^2 / 2 is fitted
    (least squares, y0 from the still frames before release) over the frames
    after release until the mean drop reaches ``drop_m`` (at least three
    frames); the median of a. NaN when the tracks cannot say.
    """
    outer = tracks.station_s_m >= 0.5 * tracks.station_s_m[-1]
    y = tracks.observed_m[:, outer, 1]
    before, after = tracks.t_s <= 0, tracks.t_s > 0
    if before.sum() < 1 or after.sum() < 3:
        return math.nan
    with warnings.catch_warnings():  # stations never seen give all-NaN columns: they drop out below
        warnings.simplefilter("ignore", RuntimeWarning)
        y0 = np.nanmedian(y[before], axis=0)
        drop = y0 - y[after]
        t_s = tracks.t_s[after]
        mean_drop = np.nanmean(drop, axis=1)
    reach = np.flatnonzero(mean_drop > drop_m)
    last = max(int(reach[0]) if reach.size else t_s.size - 1, 2)
    drop, t_s = drop[: last + 1], t_s[: last + 1]
    accelerations = []
    for column in drop.T:
        seen = np.isfinite(column)
        if seen.sum() >= 3:
            half_t2 = 0.5 * t_s[seen] ** 2
            accelerations.append(float(half_t2 @ column[seen] / (half_t2 @ half_t2)))
    return float(np.median(accelerations)) if accelerations else math.nan


def tracking_checks(
    tracks: StationTracks, spec: WhipSpec, params: GateParams, *, release_time_s: float, fps: float
) -> list[Check]:
    """Gates on the tracked stations: frames ok, a plausible release, and the video's clock against gravity.

    Parameters
    ----------
    tracks : StationTracks
        Every frame, t_s from release, with quality.
    release_time_s : float
        The release on the video's clock (frame k at k / fps).
    fps : float
        The frame rate the times were computed with.
    """
    after = tracks.t_s >= 0
    quality = tracks.quality if tracks.quality is not None else np.full(tracks.n_times, QUALITY_OK)
    share_ok = float(np.mean(quality[after] == QUALITY_OK)) if after.any() else 0.0
    checks = [
        Check(
            "frames_ok",
            "track",
            share_ok >= params.min_share_ok,
            share_ok,
            f"at least {100 * params.min_share_ok:.0f} %",
            f"{100 * share_ok:.0f} % of the frames after release are tracked whole"
            + (
                ""
                if share_ok >= params.min_share_ok
                else "; the fit sees too little of the swing: check the frames flagged in the recording "
                "(contrast with the background, occluders, the whip leaving the view)"
            ),
        )
    ]
    first_frame_s = 0.0
    release_ok = release_time_s >= first_frame_s - 0.5 / fps and after.sum() >= 3
    checks.append(
        Check(
            "release",
            "track",
            release_ok,
            release_time_s,
            "at or after the first frame, with frames after it",
            f"the release is at {release_time_s:.4f} s on the video's clock"
            + (
                ""
                if release_ok
                else " (before the first frame or at the very end): start recording before the whip "
                "is let go and keep recording while it swings"
            ),
        )
    )
    acceleration = initial_acceleration_m_s2(tracks)
    low, high = params.gravity_ratio
    ratio = acceleration / spec.gravity_m_s2
    plausible = bool(np.isfinite(ratio) and low <= ratio <= high)
    message = f"the whip starts to fall at {ratio:.2g} g on the video's clock"
    if not plausible and np.isfinite(ratio) and ratio > 0:
        # Falling at g means the clock runs at fps * sqrt(g / a) frames per second of real time.
        implied = _common_rate(fps / math.sqrt(ratio))
        message += (
            f": the clock is wrong; the video was probably filmed at about {implied:.0f} fps, not {fps:g} "
            f"(slow-motion files often state their playback rate): set [video] fps = {implied:.0f}"
        )
    elif not plausible:
        message = "the whip's first fall could not be measured, so the video's clock cannot be checked"
    # A fall that cannot be measured says nothing against the clock: said, not deciding.
    checks.append(
        Check(
            "clock",
            "track",
            plausible,
            ratio,
            f"{low:g} to {high:g} g",
            message,
            advisory=not np.isfinite(ratio),
        )
    )
    return checks


# Frame rates cameras film at; a rate implied by gravity is only known to about 10 % (the whip's first
# fall is near, not exactly, free fall), so it is snapped to the nearest of these within 15 %.
COMMON_FPS = (24, 25, 30, 48, 50, 60, 90, 100, 120, 150, 180, 200, 240, 250, 300, 400, 480, 500, 960, 1000)


def _common_rate(estimate: float) -> float:
    nearest = min(COMMON_FPS, key=lambda rate: abs(math.log(rate / estimate)))
    return float(nearest) if abs(nearest / estimate - 1.0) <= 0.15 else estimate


# ---------------------------------------------------------------- fits


def fit_checks(
    fit: FitResult,
    model: StationTracks,
    observed: StationTracks,
    spec: WhipSpec,
    params: GateParams,
    *,
    window_s: float,
) -> list[Check]:
    """Gates on one order's fit: converged, RMS, a swing phase missed, the interval of K_theta.

    Parameters
    ----------
    model : StationTracks
        The fitted model's stations at the fit window's times.
    observed : StationTracks
        The tracked stations (every frame); those at the model's times are compared.
    window_s : float
        The fit window asked for; footage that stops earlier is said (advisory).
    """
    order = fit.order
    covered_s = float(model.t_s[-1]) if model.n_times else 0.0
    rms_share = fit.rms_m / spec.length_m
    width = fit.interval_log10[1] - fit.interval_log10[0]
    worst_share, worst_at_s = _worst_phase(model, observed, spec.length_m)
    return [
        Check(
            "coverage",
            "fit",
            covered_s >= 0.95 * window_s,
            covered_s,
            f"the {window_s:g} s fit window",
            f"{order}R: the tracked motion covers {covered_s:.2f} s of the {window_s:g} s fit window"
            + ("" if covered_s >= 0.95 * window_s else ": keep recording longer after release"),
            order,
            advisory=True,
        ),
        Check(
            "converged",
            "fit",
            fit.success,
            float(fit.iterations),
            "IPOPT converged",
            f"{order}R: IPOPT {'converged' if fit.success else 'did not converge'} ({fit.status})",
            order,
        ),
        Check(
            "rms",
            "fit",
            bool(rms_share <= params.max_rms_of_length),
            rms_share,
            f"at most {100 * params.max_rms_of_length:g} % of L",
            f"{order}R: RMS {1000 * fit.rms_m:.1f} mm = {100 * rms_share:.2f} % of L",
            order,
        ),
        Check(
            "phase",
            "fit",
            bool(worst_share <= params.max_phase_rms_of_length),
            worst_share,
            f"at most {100 * params.max_phase_rms_of_length:g} % of L in any tenth of the window",
            f"{order}R: worst tenth of the window (around {worst_at_s:.2f} s): "
            f"RMS {100 * worst_share:.1f} % of L"
            + (
                ""
                if worst_share <= params.max_phase_rms_of_length
                else ": the model misses that part of the swing"
            ),
            order,
        ),
        Check(
            "interval",
            "fit",
            bool(np.isfinite(width) and width <= params.max_interval_log10),
            width,
            f"at most {params.max_interval_log10:g} decades",
            f"{order}R: the 95 % interval of log10 K_theta spans {width:.3g} decades"
            + ("" if width <= params.max_interval_log10 else ": the data do not pin K_theta down"),
            order,
        ),
    ]


DRIVEN_K_THETA_SHARE = 0.05
"""The accuracy a driven fit's K_theta is held to (issue 18's target: within 5 % on a driven swing): a
drive whose one-sigma error moves K_theta by no more than this is not what decides K_theta."""


def drive_check(fit: FitResult, shift_log10: float, sigma_rad: float) -> Check:
    """Gate on a driven fit: its drive's uncertainty must not move K_theta beyond what K_theta is known to.

    ``shift_log10`` is how far log10 K_theta moves with the drive off by its standard uncertainty
    ``sigma_rad`` (:func:`pipeline.fit_drive.drive_shift`). The limit is the larger of the fit's 95 %
    interval's half-width (the nearer side) and :data:`DRIVEN_K_THETA_SHARE`: the interval is from the
    residuals' scatter, which are correlated in time, so it is a lower bound (a rendered driven swing
    fitted to 0.3 mm states +-0.4 % while its drive's 0.2 degrees move K_theta by 2 %); within the
    driven target the drive's share is said, beyond both K_theta follows the drive's error.
    """
    order = fit.order
    low, high = fit.interval_log10
    half = min(fit.log10_k_theta - low, high - fit.log10_k_theta)
    limit = max(half, math.log10(1.0 + DRIVEN_K_THETA_SHARE)) if np.isfinite(half) else math.nan
    passed = bool(np.isfinite(shift_log10) and np.isfinite(limit) and shift_log10 <= limit)
    percent = 100.0 * (10.0**shift_log10 - 1.0)
    return Check(
        "drive",
        "fit",
        passed,
        shift_log10,
        f"at most {limit:.3g} decades (the 95 % interval's half-width, or {100 * DRIVEN_K_THETA_SHARE:g} %)",
        f"{order}R: the drive's standard uncertainty ({math.degrees(sigma_rad):.2f} deg) moves K_theta by "
        f"{percent:.2g} % (its 95 % interval: +-{100.0 * (10.0**half - 1.0):.2g} %)"
        + (
            ""
            if passed
            else f", more than {100 * DRIVEN_K_THETA_SHARE:g} % and its interval: K_theta follows the "
            "drive's error; measure the base better (an encoder, or the hub filmed larger and sharper)"
        ),
        order,
    )


DRIVE_TARGET_DEG = 0.5
"""Issue 18's target for a base angle from the footage: within this in every frame. A drive whose stated
95 % bound (:data:`DRIVE_COVERAGE_SIGMAS` standard uncertainties) is wider cannot claim it."""

DRIVE_COVERAGE_SIGMAS = 2.0
"""Standard uncertainties a user reads as the 95 % bound; the hub's stated uncertainty is set so that a
clip's worst frame is within this many of it on 95 % of clips (:data:`pipeline.hub.BAND_SPREAD_COVERAGE`;
the exceptions are clips' last frames, which the encoder refreshes more coarsely)."""


def drive_accuracy_check(sigma_rad: float, pivot_sigma_rad: float | None = None) -> Check:
    """Said (advisory) when a measured drive's 95 % bound exceeds :data:`DRIVE_TARGET_DEG`.

    ``sigma_rad`` is the drive's whole standard uncertainty and ``pivot_sigma_rad`` the pivot's share of it
    (None when not estimated). The fit may still pass :func:`drive_check` (K_theta moved by less than its
    interval or 5 %); this says the angle itself is not known to the issue's half degree, and how to get it:
    an encoder's angles, footage compressed less, or a pivot known better when its share dominates.
    """
    bound_deg = DRIVE_COVERAGE_SIGMAS * math.degrees(sigma_rad)
    passed = bool(bound_deg <= DRIVE_TARGET_DEG)
    pivot_deg = None if pivot_sigma_rad is None else DRIVE_COVERAGE_SIGMAS * math.degrees(pivot_sigma_rad)
    if pivot_deg is not None and pivot_deg > DRIVE_TARGET_DEG:
        fix = f"the pivot measured on the board (board.toml's pivot_mm; its share is +-{pivot_deg:.2f} deg)"
    else:
        fix = "footage compressed less (a lower CRF or a higher bitrate)"
    return Check(
        "drive_accuracy",
        "fit",
        passed,
        bound_deg,
        f"at most {DRIVE_TARGET_DEG:g} deg ({DRIVE_COVERAGE_SIGMAS:g} sigma)",
        f"the drive measured from the footage is known to +-{bound_deg:.2f} deg "
        f"({DRIVE_COVERAGE_SIGMAS:g} sigma)"
        + (
            ""
            if passed
            else f", more than the {DRIVE_TARGET_DEG:g} deg the base angle is held to: give the encoder's "
            f"angles ([fit] encoder_csv), or {fix}"
        ),
        advisory=True,
    )


def _worst_phase(model: StationTracks, observed: StationTracks, length_m: float) -> tuple[float, float]:
    """RMS / L of the worst tenth of the model's window and its centre time, s."""
    index = np.clip(np.searchsorted(observed.t_s, model.t_s - 1e-9), 0, observed.n_times - 1)
    distance = np.linalg.norm(model.stations_m - observed.observed_m[index], axis=-1)
    worst, when = 0.0, math.nan
    for part in np.array_split(np.arange(model.n_times), min(10, model.n_times)):
        values = distance[part][np.isfinite(distance[part])]
        if values.size:
            rms = float(np.sqrt(np.mean(values**2))) / length_m
            if rms > worst:
                worst, when = rms, float(np.mean(model.t_s[part]))
    return worst, when


# ---------------------------------------------------------------- the verdict


@dataclass(frozen=True)
class Verdict:
    """Whether a result can be trusted: the tracking gates and the preferred order's fit gates all pass.

    Attributes
    ----------
    reliable : bool
    preferred_order : int or None
        The order the verdict judges (the converged order with the smallest RMS).
    checks : tuple of Check
        Every gate of the tracking and of every order.
    """

    reliable: bool
    preferred_order: int | None
    checks: tuple[Check, ...]

    @property
    def failed(self) -> tuple[Check, ...]:
        """The gates that decide the verdict and failed."""
        return tuple(
            c
            for c in self.checks
            if not c.passed and not c.advisory and c.order in (None, self.preferred_order)
        )

    @property
    def notes(self) -> tuple[Check, ...]:
        """Advisory checks after the footage's own that did not pass: said, not deciding."""
        return tuple(
            c
            for c in self.checks
            if not c.passed
            and c.advisory
            and c.stage != "footage"
            and c.order in (None, self.preferred_order)
        )

    def to_json(self) -> dict:
        return {
            "reliable": self.reliable,
            "preferred_order": self.preferred_order,
            "failed": [c.message for c in self.failed],
            "checks": [c.to_json() for c in self.checks],
        }

    @classmethod
    def from_json(cls, document: dict) -> Verdict:
        return cls(
            reliable=bool(document["reliable"]),
            preferred_order=document["preferred_order"],
            checks=tuple(Check.from_json(c) for c in document["checks"]),
        )


def verdict(track: Sequence[Check], fits: Sequence[Check], preferred_order: int | None) -> Verdict:
    """The result's verdict from the tracking gates and every order's fit gates."""
    checks = (*track, *fits)
    deciding = [c for c in checks if c.order in (None, preferred_order) and not c.advisory]
    reliable = preferred_order is not None and all(c.passed for c in deciding)
    return Verdict(reliable=reliable, preferred_order=preferred_order, checks=tuple(checks))
