"""A driven base's angle from the footage: the motor's hub and the dark arm painted on it.

A motor-driven whip is clamped in a rigid hub that turns with the drive. The
hub is a disc of known radius about the pivot with a dark arm (a stripe of
tape) from its centre to its rim, on the side opposite the whip's root; the
arm's direction, plus pi, is the drive's angle. Unlike the whip's first
centimetres, which a soft whip bends by tens of degrees within 10 cm of a
clamp, the hub is rigid, so its angle is the drive's however the whip bends.

Per frame (:func:`arm_band_angles_rad`): the image is sampled on rings about the
pivot in the swing plane (world coordinates through the camera model, so lens
distortion and the plane's tilt do not bend the angles) from
:data:`RING_FROM` to :data:`RING_TO` of the hub's radius, in :data:`RING_BANDS`
bands; each band's rings' mean brightness against the world angle is a profile
whose dip is the arm; the dip's centre is the centroid of the dip's depth below
the hub's own level (the profile's median, the disc being mostly bare) over the
arm's angular width. Over time (:func:`hub_drive`): each band's angles unwrapped
and smoothed by a cubic smoothing spline whose smoothing is chosen by generalised
cross-validation, as the stations' base angle is, fitted as an expectile where
the arm turns (below); the drive is the bands' mean.

Angles are absolute, from the world x axis, counter-clockwise positive.

Compression: H.264 refreshes the blocks of a slowly turning arm only once its change outgrows the
quantiser, so the decoded arm lags the truth in a sawtooth of up to 1.5 degrees (at CRF 28) and seldom
leads; the smoothing therefore follows the frames that lead where the arm turns, weighs less the stale
frames after the last refresh, and carries the fit through them at the rate before it
(:func:`smooth_drive`, :func:`_carried_tail`). The blocks along the arm refresh at different frames, so
each band is followed on its own. Measured on 79 rendered clips (``benchmarks/bench_hub.py``'s scenes,
seeds 1-24, 101-119, 201-224 and 301-312), the worst frame / the median clip's worst frame with the
exact pivot, at CRF 18-20: 0.40 / 0.20 degrees; 21-24: 0.75 / 0.33; 25-28: 1.26 / 0.60; with the pivot
0.3 px off and the rim's centre: 0.50 / 0.27, 0.93 / 0.44, 1.54 / 0.63 (0 of 32, 8 of 21 and 23 of 26
clips beyond half a degree). The issue's half degree is held at CRF 18-20 only. What is left is the
refreshes' own shortfall (a refreshed frame still 0.3-0.7 degrees behind at CRF 25-28, which no frame
shows) and the floor at rest (0.2-0.5 degrees).

Uncertainty (:func:`smooth_drive`, :func:`drive_uncertainty`): the bands' frames' RMS about their own fits
and the bands' disagreement at rest (:func:`rest_spread_rad`), a share of them
(:data:`FRAME_SCATTER_SHARE`), the bands' smoothed series' disagreement over the clip
(:func:`band_spread_rad`, weighted by :data:`BAND_SPREAD_COVERAGE`: the compression's share, which grows
with it), and the pivot's share, in quadrature: a pivot d pixels off across the arm turns the measure
by about d / r at ring radius r, 4.4 degrees a pixel on a 5 cm hub filmed at 2.2 mm a pixel
(:func:`pivot_sensitivity_rad_per_px`). On the same 79 clips a clip's worst frame was within two of it on
100 %, 95 % and 96 % of the clips at CRF 18-20, 21-24 and 25-28 with the exact pivot (median sigma 0.23,
0.32 and 0.50 degrees), and 100 %, 90 % and 92 % with the pivot off and the rim; the frames' scatter and
the rest spread alone (times 1.1) gave 97 %, 90 % and 85 % (median sigma 0.26, 0.34 and 0.42). On 16
clips of a seed never seen before (601), 1 / 5 / 10 at those CRF: 100 %, 100 % and 80 % (before: 100 %,
100 %, 70 %; with the pivot off and the rim 100 % in all). Every clip beyond two sigmas had its worst frame
at the clip's last: the fit's free end, which the stale tail's length or the carry's size did not foretell.

Centre: the arm is measured about the pivot combined with the disc's centre from its rim
(:func:`rim_centre`: a circle fitted to the rim's edge in every frame, their median, its uncertainty from
their scatter plus :data:`RIM_SYSTEMATIC_PX`) by inverse-variance weighting (:func:`combined_anchor`),
when the pivot's own uncertainty is known (the pivot from the whip's motion, about 0.3 px); a pivot from
the board or ``pivot_mm`` (no uncertainty) is used as it is. On the 72 rendered clips with the pivot 0.3 px
off the combined centre was within 0.03-0.3 px (the rim's error; median 0.05 px), the worst frame's error
falling from up to 1.4-2.4 degrees to near the exact pivot's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.interpolate import make_smoothing_spline

from pipeline.camera import Anchor, CameraModel, pivot_pixel, pixel_size_m, world_to_pixel
from pipeline.errors import PipelineError
from pipeline.records import BaseDrive

RING_FROM = 0.35
"""Innermost ring, as a share of the hub's radius. Each band of rings is measured and smoothed on its own
(:data:`RING_BANDS`), so an inner band's coarser error (an edge that compression shifts by a tenth of a
pixel turns it by more) weighs one band's share, not the whole profile's."""

RING_TO = 0.85
"""Outermost ring, as a share of the hub's radius: clear of the rim's anti-aliased edge and the whip."""

RING_BANDS = 5
"""The rings are split into this many bands from :data:`RING_FROM` to :data:`RING_TO`, each a tenth of the
radius wide (about 2.3 px on a 5 cm hub at 2.2 mm a pixel, so a band lies within one or two of H.264's
blocks along the arm): each band's arm is measured and smoothed in time apart and the drive is their mean.
The encoder refreshes the blocks along the arm at different frames, so one band's frames lead where
another's are stale; a profile averaged over all rings before the fit mixed their sawtooths. Measured on
84 rendered clips (seeds 1, 101, 201, 301), the worst frame with the pivot 0.3 px off and the rim's
centre, one profile from 0.45 of the radius -> these bands: 0.64 -> 0.57 deg at CRF 18-20 (5 -> 2 clips
beyond half a degree), 1.00 -> 1.08 at 21-24, 1.61 -> 1.55 at 25-28; the worst frame over its stated
uncertainty 2.3 -> 1.8, 4.2 -> 4.2, 4.4 -> 4.1."""

ANGLE_STEP_RAD = math.radians(0.25)
"""Spacing of a ring's samples: a fraction of the arm's angular width at the rings (degrees)."""

MIN_DIP_SIGMAS = 8.0
"""The arm's dip must stand this many times the profile's noise (its robust spread) above it, or the
frame does not show the arm (the hub hidden, or no arm on it)."""


class HubError(PipelineError, ValueError):
    """The hub's arm cannot be measured in the footage."""


def _rings_px(
    camera: CameraModel, anchor: Anchor, radius_m: float, angles_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (R, A) x and y of the rings' samples: world rings about the pivot."""
    pixel_m = radius_m * ANGLE_STEP_RAD  # rings about as far apart as the samples along them
    radii = np.arange(RING_FROM * radius_m, RING_TO * radius_m, max(pixel_m, 1e-6))
    world = np.stack(
        [radii[:, None] * np.cos(angles_rad)[None, :], radii[:, None] * np.sin(angles_rad)[None, :]],
        axis=-1,
    )
    pixels = world_to_pixel(camera, anchor, world.reshape(-1, 2)).reshape(world.shape)
    return pixels[..., 0].astype(np.float32), pixels[..., 1].astype(np.float32)


def _grey(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame


def _dip_centre_rad(angles_rad: np.ndarray, profile: np.ndarray, half_width_rad: float) -> float:
    """Centre of the profile's darkest dip: the centroid of its depth below the hub's level (the median).

    Within a window of the arm's widest angular half-width (at the innermost ring) about the deepest
    sample, re-centred on the centroid until it settles; the depth is not clipped at zero there, so the
    noise on either side of the arm weighs nothing on average instead of pulling the centroid to the
    window's middle.
    """
    level = float(np.median(profile))
    noise = 1.4826 * float(np.median(np.abs(profile - level)))
    depth = level - profile
    deepest = int(np.argmax(depth))
    if depth[deepest] < MIN_DIP_SIGMAS * max(noise, 1e-6):
        raise HubError(
            f"no arm on the hub: its darkest direction is {depth[deepest]:.1f} grey levels below the hub, "
            f"{MIN_DIP_SIGMAS:g} times its noise ({noise:.2f}) needed"
        )
    count = angles_rad.size
    reach = int(np.ceil(half_width_rad / ANGLE_STEP_RAD))
    offsets = np.arange(-reach, reach + 1)
    centre = float(deepest)
    for _ in range(5):
        index = (round(centre) + offsets) % count
        weights = depth[index]
        shift = float(np.sum(weights * (offsets + round(centre) - centre)) / np.sum(weights))
        centre += shift
        if abs(shift) < 1e-3:
            break
    return float(angles_rad[0] + centre * ANGLE_STEP_RAD)


def _band_rows(ring_count: int) -> list[np.ndarray]:
    """The rings' row indices of each band (:data:`RING_BANDS`), innermost first."""
    return np.array_split(np.arange(ring_count), min(RING_BANDS, ring_count))


def arm_band_angles_rad(
    frame: np.ndarray,
    camera: CameraModel,
    anchor: Anchor,
    *,
    radius_m: float,
    arm_m: float,
    rings: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None,
) -> np.ndarray:
    """The drive's angle in one frame from each band of rings (:data:`RING_BANDS`), (B,) radians (world).

    Each band's profile is its rings' mean brightness against the world angle; its dip's centre
    (:func:`_dip_centre_rad`), plus pi, is the band's angle.

    Parameters
    ----------
    frame : (H, W, 3) uint8 BGR or (H, W) grey
    camera, anchor : the scene's camera model and the whip's world frame.
    radius_m, arm_m : float
        The hub's radius and its arm's width, metres.
    rings : optional
        The rings' pixel coordinates from a previous call (:func:`hub_rings`), to reuse.

    Raises
    ------
    HubError
        When a band shows no arm (no dip well above its profile's noise).
    """
    angles, (map_x, map_y) = rings if rings is not None else hub_rings(camera, anchor, radius_m=radius_m)
    samples = cv2.remap(_grey(frame).astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    found = []
    for rows in _band_rows(samples.shape[0]):
        # The arm's angular half-width at the band's innermost ring, and a margin for its anti-aliased edges.
        inner_m = (RING_FROM + rows[0] * ANGLE_STEP_RAD) * radius_m
        half_width_rad = math.atan2(0.5 * arm_m, inner_m) + math.radians(5.0)
        centre = _dip_centre_rad(angles, samples[rows].mean(axis=0), half_width_rad)
        found.append(math.remainder(centre + math.pi, 2 * math.pi))
    return np.asarray(found)


def arm_angle_rad(
    frame: np.ndarray,
    camera: CameraModel,
    anchor: Anchor,
    *,
    radius_m: float,
    arm_m: float,
    rings: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None,
) -> float:
    """The drive's angle in one frame: the mean of :func:`arm_band_angles_rad`, radians (world).

    Raises
    ------
    HubError
        When a band of rings shows no arm (no dip well above its profile's noise).
    """
    bands = arm_band_angles_rad(frame, camera, anchor, radius_m=radius_m, arm_m=arm_m, rings=rings)
    return math.remainder(float(bands_mean_rad(bands[:, None])[0]), 2 * math.pi)


MIN_ARM_PX = 2.0
"""Narrowest arm measured, pixels across: narrower, the arm's dip is a blend of its two anti-aliased edges
and its centroid follows how the pixel grid cuts it rather than its direction."""

MIN_RING_SPAN_PX = 4.0
"""Fewest pixels from the innermost ring to the outermost: the profile is the mean of rings that sample
the arm at different pixels, which only averages the grid's bias away over a few of them."""


def hub_rings(
    camera: CameraModel, anchor: Anchor, *, radius_m: float, arm_m: float | None = None
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The rings' world angles (A,) and pixel maps, computed once per camera (:func:`arm_angle_rad`).

    Raises
    ------
    HubError
        For a radius that is not positive, or a hub (or, when ``arm_m`` is given, an arm) too small in
        the image to be measured (:data:`MIN_RING_SPAN_PX`, :data:`MIN_ARM_PX`).
    """
    if not radius_m > 0:
        raise HubError(f"hub radius: expected > 0 m, got {radius_m!r}")
    angles = np.arange(0.0, 2 * math.pi, ANGLE_STEP_RAD)
    map_x, map_y = _rings_px(camera, anchor, radius_m, angles)
    # Pixels per metre along the rings' radii, the smallest over the directions (the plane is tilted).
    span_px = float(np.min(np.hypot(map_x[-1] - map_x[0], map_y[-1] - map_y[0])))
    px_per_m = span_px / ((RING_TO - RING_FROM) * radius_m)
    if span_px < MIN_RING_SPAN_PX or (arm_m is not None and arm_m * px_per_m < MIN_ARM_PX):
        raise HubError(
            f"the hub is {radius_m * px_per_m:.1f} px in radius and its arm "
            f"{(arm_m or 0.0) * px_per_m:.1f} px wide in this video: too small to measure (at least "
            f"{MIN_RING_SPAN_PX / (RING_TO - RING_FROM):.0f} px and {MIN_ARM_PX:g} px); film the hub "
            "larger, or give the encoder's angles"
        )
    return angles, (map_x, map_y)


def band_angles_rad(
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    anchor: Anchor,
    *,
    radius_m: float,
    arm_m: float,
) -> np.ndarray:
    """:func:`arm_band_angles_rad` of every frame, each band unwrapped over time, (B, F) radians (world),
    before any smoothing.

    Raises
    ------
    HubError
        When a frame shows no arm (the message names the frame, counted from 0).
    """
    rings = hub_rings(camera, anchor, radius_m=radius_m, arm_m=arm_m)
    angles = []
    for index, frame in enumerate(frames):
        try:
            angles.append(
                arm_band_angles_rad(frame, camera, anchor, radius_m=radius_m, arm_m=arm_m, rings=rings)
            )
        except HubError as error:
            raise HubError(f"frame {index}: {error}") from None
    if not angles:
        return np.zeros((RING_BANDS, 0))
    return np.unwrap(np.asarray(angles, float), axis=0).T


def arm_angles_rad(
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    anchor: Anchor,
    *,
    radius_m: float,
    arm_m: float,
) -> np.ndarray:
    """Every frame's angle, the mean of its bands' (:func:`band_angles_rad`), unwrapped, (F,) radians.

    Raises
    ------
    HubError
        When a frame shows no arm (the message names the frame, counted from 0).
    """
    bands = band_angles_rad(frames, camera, anchor, radius_m=radius_m, arm_m=arm_m)
    return bands_mean_rad(bands)


def bands_mean_rad(bands_rad: np.ndarray) -> np.ndarray:
    """(F,) the mean over the bands of (B, F) unwrapped angles, each band on the first band's turn."""
    bands_rad = np.asarray(bands_rad, float)
    turns = np.round((bands_rad[:, :1] - bands_rad[:1, :1]) / (2 * math.pi)) * 2 * math.pi
    return np.mean(bands_rad - turns, axis=0)


LEAD_EXPECTILE = 0.9
"""The drive is the expectile of this level of the frames' angles in the direction the arm turns: a frame
ahead of the fit weighs LEAD_EXPECTILE / (1 - LEAD_EXPECTILE) = 9 times one behind it. H.264 refreshes a
block of a slowly turning arm only once its change outgrows the quantiser, so the decoded arm lags the truth
by a sawtooth of up to 1.5 degrees and seldom leads it (measured on rendered footage at CRF 18-28); a fit
centred on the frames lags by half the sawtooth, one that follows the leading frames does not. On noise
without lag the 0.9 expectile of a normal spread lies 0.86 sigma ahead of its centre, a few hundredths
of a degree for an arm measured sharply."""

TURNING_SHARE_OF_NOISE = 0.1
"""The arm turns (and may lag) where the fit moves by more than this share of one frame's noise from one
frame to the next; at rest the fit is centred (the expectile's lead would be a bias there)."""

STALE_SHARE_OF_STEP = 0.5
"""A frame is stale (its arm's blocks not refreshed) when its angle moved from the previous frame's by less
than this share of the fit's own step there: a refreshed frame catches up by at least the step."""

TRAILING_STALE_WEIGHT = 0.3
"""Weight, relative to the expectile's, of a frame behind the fit after the video's last refreshed frame.
Within a run of stale frames the lag grows by one step a frame, and a refresh ends it; after the last
refresh none does, so those frames say only that the drive is ahead of them, and at full weight they bent
the spline's free end back by up to 0.8 degrees (13 of 24 clips' worst frame was the last one). Not zero:
a clip that ends at rest has no refresh to come either, and its last frames are then the only measure of
its end (weights near zero left the end to the spline's extrapolation: 2-3 degrees off)."""

REFRESH_NOISE_SIGMAS = 4.0
"""A refresh moves a band's angle on by more than this many times one frame's noise (its robust spread,
:func:`_frame_noise_rad`): a stale frame moves only by that noise, which beside a fit flattened by the
stale frames themselves was as large as half the fit's step, so a stale tail was never found."""

CARRY_MIN_FRAMES = 4
"""The rate carried through a stale tail is the fit's secant over at least this many frames before the
last refresh (one frame's step is the fit's own noise)."""

EXPECTILE_ITERATIONS = 30


def _frame_noise_rad(angles_rad: np.ndarray) -> float:
    """One frame's noise: the robust spread of the second differences over sqrt(6) (white noise)."""
    second = np.diff(angles_rad, 2)
    return 1.4826 * float(np.median(np.abs(second - np.median(second)))) / math.sqrt(6.0)


def _trailing_stale(
    angles_rad: np.ndarray, fit_step_rad: np.ndarray, direction: np.ndarray, noise_rad: float
) -> np.ndarray:
    """(F,) bool: the frames after the last refresh, a frame that moved on in the ``direction`` (F,) the
    arm turns by a share of the fit's step (:data:`STALE_SHARE_OF_STEP`) and by more than its noise
    (:data:`REFRESH_NOISE_SIGMAS`)."""
    forward = direction * np.diff(angles_rad, prepend=angles_rad[0])
    moved = (forward >= STALE_SHARE_OF_STEP * fit_step_rad) & (forward > REFRESH_NOISE_SIGMAS * noise_rad)
    last = np.flatnonzero(moved)
    return np.arange(angles_rad.size) > (last[-1] if last.size else angles_rad.size)


def _carried_tail(
    t_s: np.ndarray,
    angles_rad: np.ndarray,
    fit_rad: np.ndarray,
    stale: np.ndarray,
    direction: float,
    refreshes: np.ndarray,
) -> np.ndarray:
    """(F,) the fit with the frames after the last refresh (``stale``) no further behind than the rate
    before it carries them, and no further ahead of their angle than the largest refresh seen.

    After the last refresh no frame says where the arm went, only that it is at least where it was last
    refreshed: the spline's free end, pulled back by them, flattens. The rate is the fit's own secant over
    as many frames before the last refresh as the tail has (:data:`CARRY_MIN_FRAMES` at least), so it comes
    from frames the refreshes kept up. The encoder refreshes a block once its change outgrows the
    quantiser, so an arm that had gone on further than the largest catch-up seen would have been refreshed:
    that bounds the carried line (a clip that ends at rest, whose tail is stale without motion).
    """
    if not stale.any() or stale.all():
        return fit_rad
    last = int(np.flatnonzero(~stale)[-1])
    first = max(last - max(int(stale.sum()), CARRY_MIN_FRAMES), 0)
    if first == last:
        return fit_rad
    rate = (fit_rad[last] - fit_rad[first]) / (t_s[last] - t_s[first])
    if direction * rate <= 0:
        return fit_rad
    line = fit_rad[last] + rate * (t_s - t_s[last])
    carried = np.where(stale & (direction * (line - fit_rad) > 0), line, fit_rad)
    catch_up = float(np.max(refreshes)) if refreshes.size else 0.0
    ceiling = angles_rad + direction * catch_up
    return np.where(stale & (direction * (carried - ceiling) > 0), ceiling, carried)


def _follow_leading(t_s: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """(F,) one series of angles smoothed in time, following its leading frames (:func:`smooth_drive`)."""
    spline = make_smoothing_spline(t_s, angles_rad)
    noise_rad = _frame_noise_rad(angles_rad)
    step_s = np.gradient(t_s)
    weights = np.ones_like(angles_rad)
    for _ in range(EXPECTILE_ITERATIONS):
        rate = spline.derivative()(t_s)
        fit_step_rad = np.abs(rate) * step_s
        turning = fit_step_rad > TURNING_SHARE_OF_NOISE * noise_rad
        ahead = (angles_rad - spline(t_s)) * np.sign(rate) > 0
        stale = _trailing_stale(angles_rad, fit_step_rad, np.sign(rate), noise_rad)
        behind = np.where(stale, TRAILING_STALE_WEIGHT, 1.0)
        lead = np.where(ahead, LEAD_EXPECTILE, (1.0 - LEAD_EXPECTILE) * behind) * 2.0
        updated = np.where(turning, lead, 1.0)
        if np.array_equal(updated, weights):
            break
        weights = updated
        spline = make_smoothing_spline(t_s, angles_rad, w=weights)
    fit_rad, rate = np.asarray(spline(t_s), float), spline.derivative()(t_s)
    stale = _trailing_stale(angles_rad, np.abs(rate) * step_s, np.sign(rate), noise_rad)
    last = int(np.flatnonzero(~stale)[-1]) if (~stale).any() else 0
    forward = np.sign(rate) * np.diff(angles_rad, prepend=angles_rad[0])
    refreshed = ~stale & (forward >= STALE_SHARE_OF_STEP * np.abs(rate) * step_s) & (forward > 0)
    direction = float(np.sign(rate[last]))
    return _carried_tail(t_s, angles_rad, fit_rad, stale, direction, forward[refreshed])


def smooth_drive(t_s: np.ndarray, angles_rad: np.ndarray, *, source: str) -> BaseDrive:
    """The per-frame angles smoothed in time, following the frames that lead where the arm turns.

    Each band's series (a row of (B, F) angles from :func:`band_angles_rad`, or one (F,) series) is
    smoothed by a cubic smoothing spline (its smoothing by generalised cross-validation, as the stations'
    base angle is), fitted by asymmetric least squares (an expectile, :data:`LEAD_EXPECTILE`) where it turns
    and by ordinary least squares where it rests (:data:`TURNING_SHARE_OF_NOISE`), with the stale frames
    after the last refresh weighed less behind it (:data:`TRAILING_STALE_WEIGHT`), reweighted until the
    weights stay the same; after the last refresh a band's fit is carried at the rate before it
    (:func:`_carried_tail`); the drive is the bands' mean. Its standard uncertainty (``sigma_rad``) is the
    RMS of the bands' frames about their own smoothed series (not divided by the square root of the bands'
    number: neighbouring bands share blocks, so their compression errors are alike) and the bands'
    disagreement at rest (:func:`rest_spread_rad`) in quadrature, times :data:`FRAME_SCATTER_SHARE`, and
    the bands' smoothed series' disagreement over the clip (:func:`band_spread_rad`) times
    :data:`BAND_SPREAD_COVERAGE`, in quadrature (the worst frame within two of it); the pivot's share is
    added by :func:`hub_drive` (:func:`drive_uncertainty`).

    Raises
    ------
    HubError
        When the times and angles differ in number, or there are fewer than 4.
    """
    t_s, angles_rad = np.asarray(t_s, float), np.asarray(angles_rad, float)
    bands = np.atleast_2d(angles_rad)
    if angles_rad.ndim > 2 or bands.shape[1] != t_s.size or t_s.size < 4:
        raise HubError(
            f"expected one time per frame and at least 4 frames, got {bands.shape[-1]} and {t_s.size}"
        )
    smooth = np.stack([_follow_leading(t_s, series) for series in bands])
    scatter_rad = float(np.sqrt(np.mean((bands - smooth) ** 2)))
    frames_rad = FRAME_SCATTER_SHARE * math.hypot(scatter_rad, rest_spread_rad(t_s, bands))
    sigma_rad = math.hypot(frames_rad, BAND_SPREAD_COVERAGE * band_spread_rad(smooth))
    return BaseDrive(t_s, bands_mean_rad(smooth), source, sigma_rad=sigma_rad)


FRAME_SCATTER_SHARE = 0.5
"""Weight of the frames' scatter about their fits and the bands' disagreement at rest in the drive's stated
standard uncertainty. The frames' scatter is mostly the encoder's sawtooth, which the leading fit sees past,
so at full weight it overstated a clean clip's error (the worst frame a median 0.75 of the uncertainty at
CRF 18-20 against 1.2 at 25-28, bench_hub's seed 1); least squares of the worst frames on the three terms
gave it no weight at all. Half is kept so that bands that happen to agree still state the frames' noise."""

BAND_SPREAD_COVERAGE = 1.7
"""Weight of the bands' disagreement (:func:`band_spread_rad`) in the drive's stated standard uncertainty.
The compression's share that the frames' scatter does not show: a refreshed frame is still short of the
truth by a share of the quantiser's step, which no frame reveals; but the encoder's blocks along the arm are
refreshed at different frames and carry different shortfalls, so the bands' smoothed series disagree by
about as much, a measure in the footage itself that grows with the compression (median over bench_hub's
seed 1: 0.11 degrees at CRF 18-20, 0.17 at 21-24, 0.31 at 25-28). Chosen on seed 1's 24 clips (exact
pivot, :data:`FRAME_SCATTER_SHARE` given) as the least weight whose one-sided 95 % prediction bound of a
new clip's log(worst frame / sigma) (per CRF band, pooled spread, Student's t) is log 2 in the worst band:
1.69, rounded up. What it leaves uncovered (2-5 % of clips at CRF 21-28) is a clip's last frame: x264's
macroblock tree spends fewer bits on the blocks no later frame refers to, so a file's last 10-15 frames
lag by 0.5-1.1 degrees (median by CRF band, against 0.2-0.5 mid-clip; the same frames encoded without the
tree: 0.26-0.43 at the last frame, with 40 more frames before the cut 0.05-0.23). A term for it (the
refreshes' catch-up) covered 94-100 % but raised clean clips' sigma by 29 %, past the half degree the
drive_accuracy advisory holds them to; the README's filming advice (record past the fitted part) avoids it."""


def rest_spread_rad(t_s: np.ndarray, bands_rad: np.ndarray) -> float:
    """The compression's floor at rest: the RMS over the bands of each band's mean angle over the frames
    before release (t_s < 0) about the bands' mean of them, radians; 0 without such frames or bands.

    At rest the arm is still and every band sees the same angle, so their disagreement is the encoder's
    static error of a band, which no fit over time removes (the bands' mean was off by 0.2 to 0.47 degrees
    at rest at CRF 18 to 28, bench_hub's scenes); it stays while the arm turns, so it is part of every
    frame's uncertainty.
    """
    bands_rad = np.atleast_2d(np.asarray(bands_rad, float))
    rest = np.asarray(t_s) < 0
    if not rest.any() or bands_rad.shape[0] < 2:
        return 0.0
    turns = np.round((bands_rad[:, :1] - bands_rad[:1, :1]) / (2 * math.pi)) * 2 * math.pi
    at_rest = (bands_rad - turns)[:, rest].mean(axis=1)
    return float(np.sqrt(np.mean((at_rest - at_rest.mean()) ** 2)))


def band_spread_rad(smooth_rad: np.ndarray) -> float:
    """The bands' disagreement over the clip: the RMS over bands and frames of each band's smoothed series
    (B, F) about the bands' mean (on the first band's turn), radians; 0 for one band.

    Each band sees the same arm, so their smoothed series differ only by their own errors: the encoder's
    shortfall at the blocks each band lies in, and the static error at rest (:func:`rest_spread_rad`).
    """
    smooth_rad = np.atleast_2d(np.asarray(smooth_rad, float))
    if smooth_rad.shape[0] < 2:
        return 0.0
    turns = np.round((smooth_rad[:, :1] - smooth_rad[:1, :1]) / (2 * math.pi)) * 2 * math.pi
    aligned = smooth_rad - turns
    return float(np.sqrt(np.mean((aligned - aligned.mean(axis=0)) ** 2)))


def pivot_sensitivity_rad_per_px(camera: CameraModel, anchor: Anchor, *, radius_m: float) -> float:
    """How far the arm's measured angle turns per pixel the pivot is off across the arm, radians per pixel.

    A ring of radius r (pixels) about a centre d pixels off the arm's axis, across it, sees the arm d / r
    radians aside (d much less than r). A band's profile is its rings' mean, so its dip's centroid weighs
    each ring by its dip's area, the arm's width over r: the band's angle moves by d sum(r^-2) / sum(r^-1)
    over its rings, and the drive (the bands' mean) by the mean of that over the bands. At 2.2 mm a pixel
    on a 5 cm hub that is about 4.4 degrees a pixel (one profile over 0.45-0.85 of the radius: 4.1), so a
    pivot found to 0.3 px turns the drive by up to 1.3 degrees.
    """
    _, (map_x, map_y) = hub_rings(camera, anchor, radius_m=radius_m)
    centre = pivot_pixel(camera, anchor)
    radius_px = np.hypot(map_x - centre[0], map_y - centre[1]).mean(axis=1)
    per_band = [
        np.sum(radius_px[rows] ** -2.0) / np.sum(1.0 / radius_px[rows]) for rows in _band_rows(radius_px.size)
    ]
    return float(np.mean(per_band))


def drive_uncertainty(
    scatter_rad: float, camera: CameraModel, anchor: Anchor, *, radius_m: float
) -> tuple[float, float | None]:
    """The hub's drive's standard uncertainty and the pivot's share of it, radians.

    ``scatter_rad`` (the frames' RMS about the drive) and, when the anchor knows its pivot's standard
    uncertainty, that times :func:`pivot_sensitivity_rad_per_px`, added in quadrature. The pivot's share
    is None when its uncertainty was not estimated (a pivot given on the board); the total is then the
    scatter alone.
    """
    if anchor.pivot_sigma_px is None:
        return scatter_rad, None
    pivot_rad = anchor.pivot_sigma_px * pivot_sensitivity_rad_per_px(camera, anchor, radius_m=radius_m)
    return math.hypot(scatter_rad, pivot_rad), pivot_rad


def hub_drive(
    frames: Iterable[np.ndarray],
    t_s: np.ndarray,
    camera: CameraModel,
    anchor: Anchor,
    *,
    radius_m: float,
    arm_m: float,
    source: str = "footage (hub)",
) -> BaseDrive:
    """The drive's angle over the video: :func:`band_angles_rad` about the pivot combined with the rim's
    centre (:func:`combined_anchor`), then :func:`smooth_drive`.

    Parameters
    ----------
    frames : iterable of (H, W, 3) uint8 or (H, W) uint8
        The video's frames, at times ``t_s`` (seconds from release, (F,)).

    Raises
    ------
    HubError
        When a frame shows no arm, the hub is too small in the image, or fewer than 4 frames are given.
    """
    frames = list(frames)  # twice over: the rim's centre, then the arm about it
    centred = combined_anchor(anchor, rim_centre(frames, camera, anchor, radius_m=radius_m))
    bands = band_angles_rad(frames, camera, centred, radius_m=radius_m, arm_m=arm_m)
    drive = smooth_drive(t_s, bands, source=source)
    sigma_rad, pivot_rad = drive_uncertainty(drive.sigma_rad or 0.0, camera, centred, radius_m=radius_m)
    return replace(drive, sigma_rad=sigma_rad, pivot_sigma_rad=pivot_rad)


RIM_REACH_PX = 4.0
"""The rim's edge is looked for this many pixels inside and outside the hub's radius about the pivot: a
pivot found from the motion is within a pixel or so, and the edge's anti-aliased ramp is one pixel wide."""

RIM_STEP_PX = 0.25
"""Spacing of the samples across the rim, pixels: a fraction of the edge's one-pixel ramp."""

RIM_ANGLES = 720
"""Directions the rim's edge is found in (every half degree): about 2 pi times the hub's radius in pixels,
so neighbouring directions see neighbouring pixels of the rim."""

MIN_RIM_SIGMAS = 8.0
"""A direction's edge counts when the hub's brightness differs from the wall's just outside it by this many
times the samples' noise: a wall as bright as the hub there (or the whip leaving it) shows no edge."""

RIM_OUTLIER_SIGMAS = 3.0
"""Directions whose edge is this many robust spreads off the fitted circle are dropped (the arm reaching
the rim, the whip's root, a wall edge next to the rim), and the circle fitted again."""


def rim_maps(
    camera: CameraModel, anchor: Anchor, *, radius_m: float
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Samples across the hub's rim: directions (A,) rad, radii (R,) m, and their pixel maps (R, A) x, y."""
    pixel_m = pixel_size_m(camera, pivot_pixel(camera, anchor))
    directions = np.arange(RIM_ANGLES) * (2 * math.pi / RIM_ANGLES)
    radii = radius_m + np.arange(-RIM_REACH_PX, RIM_REACH_PX + 0.5 * RIM_STEP_PX, RIM_STEP_PX) * pixel_m
    world = np.stack(
        [radii[:, None] * np.cos(directions)[None, :], radii[:, None] * np.sin(directions)[None, :]], axis=-1
    )
    pixels = world_to_pixel(camera, anchor, world.reshape(-1, 2)).reshape(world.shape)
    return directions, radii, (pixels[..., 0].astype(np.float32), pixels[..., 1].astype(np.float32))


def _rim_radii_m(samples: np.ndarray, radii_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A,) the rim's radius in each direction, metres (NaN without a clear edge), and (A,) the edge's
    contrast (grey levels), from (R, A) samples.

    The edge is where the samples cross halfway between the hub's level (the inner quarter's median) and
    the wall's (the outer quarter's), the crossing nearest the expected radius, interpolated linearly.
    """
    count = radii_m.size
    inside = np.median(samples[: count // 4], axis=0)
    outside = np.median(samples[-(count // 4) :], axis=0)
    contrast = inside - outside
    noise = 1.4826 * float(np.median(np.abs(samples[: count // 4] - inside)))
    above = (samples - 0.5 * (inside + outside)) * np.sign(contrast)
    crossing = (above[:-1] > 0) & (above[1:] <= 0)
    distance = np.where(crossing, np.abs(np.arange(count - 1) - 0.5 * count)[:, None], np.inf)
    index = np.argmin(distance, axis=0)
    columns = np.arange(samples.shape[1])
    before, after = above[index, columns], above[index + 1, columns]
    share = before / np.where(before != after, before - after, 1.0)
    edge = radii_m[index] + share * (radii_m[index + 1] - radii_m[index])
    clear = np.isfinite(distance[index, columns]) & (np.abs(contrast) > MIN_RIM_SIGMAS * max(noise, 1e-6))
    return np.where(clear, edge, np.nan), np.abs(contrast)


def _circle_offset_m(
    directions_rad: np.ndarray, rim_m: np.ndarray, contrast: np.ndarray
) -> np.ndarray | None:
    """(2,) the rim circle's centre from the pivot (world metres), robustly; None with too few edges.

    A circle of radius R about (a, b), seen from a pivot off its centre by much less than R, is at
    R + a cos(phi) + b sin(phi) in direction phi: least squares weighted by the edge's contrast squared
    (an edge's position error is the noise over its contrast: a wall nearly as bright as the hub places
    it by pixels), outliers dropped and refitted.
    """
    valid = np.isfinite(rim_m)
    keep = valid.copy()
    design = np.stack([np.ones_like(directions_rad), np.cos(directions_rad), np.sin(directions_rad)], 1)
    solution = None
    for _ in range(5):
        if keep.sum() < RIM_ANGLES // 4:  # a quarter of the rim: the offset is then well conditioned
            return None
        weight = contrast[keep]
        solution = np.linalg.lstsq(design[keep] * weight[:, None], rim_m[keep] * weight, rcond=None)[0]
        residual = np.where(valid, (rim_m - design @ solution) * contrast, np.inf)
        spread = 1.4826 * float(np.median(np.abs(residual[keep])))
        updated = np.abs(residual) <= RIM_OUTLIER_SIGMAS * max(spread, 1e-12)
        if np.array_equal(updated, keep):
            break
        keep = updated
    return None if solution is None else solution[1:]


@dataclass(frozen=True)
class RimCentre:
    """The hub's centre from its rim over a clip.

    Attributes
    ----------
    offset_m : (2,) float64
        The centre from the anchor's pivot, world metres (x, y in the swing plane).
    sigma_px : float
        Its standard uncertainty in the image, pixels (per axis), from the frames' scatter.
    frames : int
        Frames whose rim gave a centre.
    """

    offset_m: np.ndarray
    sigma_px: float
    frames: int


RIM_SYSTEMATIC_PX = 0.05
"""The rim's centre's error that the frames' scatter does not show, pixels per axis, added in quadrature:
still frames repeat the same pixels and a clip's compression and wall shift the edge alike in every frame.
Measured on 72 rendered clips (bench_hub's seeds 1-24, 101-124, 201-224, CRF 18-28, five walls): the
centre's RMS error 0.051 px per axis (0.036, 0.046 and 0.069 px at CRF 18-20, 21-24, 25-28; median 0.05 px,
worst 0.31 px from the true centre, at CRF 27), while the frames' scatter was a median 0.025 px; with this
added the errors are 0.84 of the stated sigma (RMS), 2 % beyond two sigmas."""


def rim_centre(
    frames: Iterable[np.ndarray], camera: CameraModel, anchor: Anchor, *, radius_m: float
) -> RimCentre | None:
    """The hub's centre from its rim: per frame a circle fitted to the rim's edge, then their median.

    The standard uncertainty is the frames' robust scatter (not divided by the square root of their number:
    consecutive frames share most of their compression error) and :data:`RIM_SYSTEMATIC_PX` in quadrature.
    None when no frame shows enough of the rim (a quarter of its directions with a clear edge).
    """
    directions, radii_m, (map_x, map_y) = rim_maps(camera, anchor, radius_m=radius_m)
    offsets = []
    for frame in frames:
        samples = cv2.remap(_grey(frame).astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
        offset = _circle_offset_m(directions, *_rim_radii_m(samples, radii_m))
        if offset is not None:
            offsets.append(offset)
    if not offsets:
        return None
    stacked = np.asarray(offsets)
    centre_m = np.median(stacked, axis=0)
    pixel_m = pixel_size_m(camera, pivot_pixel(camera, anchor))
    scatter_px = 1.4826 * np.median(np.abs(stacked - centre_m), axis=0) / pixel_m
    sigma_px = math.hypot(float(np.sqrt(np.mean(scatter_px**2))), RIM_SYSTEMATIC_PX)
    return RimCentre(centre_m, sigma_px, len(offsets))


def combined_anchor(anchor: Anchor, rim: RimCentre | None) -> Anchor:
    """The anchor with its pivot moved to the inverse-variance mean of itself and the rim's centre.

    Without the pivot's uncertainty (from the board, or ``pivot_mm``) or the rim's, the anchor as it is.
    The combined pivot's uncertainty is sigma_p sigma_r / sqrt(sigma_p^2 + sigma_r^2).
    """
    if rim is None or anchor.pivot_sigma_px is None or not anchor.pivot_sigma_px > 0:
        return anchor
    pivot_var, rim_var = anchor.pivot_sigma_px**2, rim.sigma_px**2
    weight = pivot_var / (pivot_var + rim_var)  # the rim's share of the combined centre
    moved_board_m = anchor.pivot_board_m + (weight * rim.offset_m) @ anchor.world_axes_board
    sigma_px = math.sqrt(pivot_var * rim_var / (pivot_var + rim_var))
    return replace(anchor, pivot_board_m=moved_board_m, pivot_sigma_px=sigma_px)
