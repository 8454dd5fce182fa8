"""Frozen parameter records, their TOML loading, and the registries of choices.

Every option of every stage lives in one of these records, one record per
``whip.toml`` section. Each option's bounds are declared beside it (see
:func:`pipeline.options.option`) and checked when the record is built, so a
value out of range fails at load time with a message naming the key, never
later in a stage. :func:`config_from_mapping` also rejects unknown keys and
wrong types.

Choices that can be extended are registries: a damping law is one entry of
:data:`DAMPING_LAWS`; the CLI and the error messages list the registry.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pipeline.options import ConfigError, check_options, option, record_from_mapping, require

MAX_ORDER = 199
"""Largest PRBM order accepted (orders are 1..MAX_ORDER)."""

PAPER_ORDERS = (1, 4, 9, 19, 29, 39, 49, 59, 69, 79, 89, 99)
"""The twelve orders of the paper's Tab. 2."""

BASES = ("free", "driven")
"""How the whip's base link moves: turning freely about the pivot, or prescribed (a motor)."""

STARTS = ("observed", "ideal", "fitted")
"""Initial states of a fit: the tracked shape at release, the paper's (straight, horizontal, at
rest), or straight at rest at a fitted release angle."""

DRIVES = ("auto", "encoder", "hub", "stations")
"""Where a driven base's angle comes from (``[fit] drive``): "auto" takes the encoder when
``[fit] encoder_csv`` is given, else the hub when ``[hub]`` gives its geometry, else the stations."""

STUDIES = ("damping",)
"""Studies ``whip process --study`` can add to the report."""


# ---------------------------------------------------------------- registries


@dataclass(frozen=True)
class DampingLaw:
    """A joint damping law of the PRBM: the viscous coefficient of every spring joint.

    Attributes
    ----------
    name : str
        The value of ``[simulation] damping``.
    summary : str
        One line for the CLI's help and the report.
    coefficient : callable
        ``coefficient(stiffness, link_mass_kg, link_inertia_kg_m2, loss_coefficient, scale)`` -> the
        joint's coefficient c (N m s/rad for a physical law). Written with arithmetic and ``** 0.5``
        only, so it works on floats and on CasADi expressions alike; ``scale`` is the fitted or
        configured damping multiplier. A law that is off must give an exact zero (the simulator
        tests for it to choose its integrator), any other law a non-zero expression.
    scale_meaning : str
        What the damping scale is under this law, for the report ("multiplier of eta", "beta in ms").
    always_fitted : bool
        The law has no coefficient of its own (Kelvin-Voigt's beta): its scale is always fitted.
    """

    name: str
    summary: str
    coefficient: Callable[..., Any]
    scale_meaning: str = "multiplier of the law's coefficient"
    always_fitted: bool = False


KELVIN_VOIGT_UNIT_S = 1e-3
"""Kelvin-Voigt's damping scale is beta in this unit (milliseconds), so the fitted scale is of order one."""


def _eq12(stiffness, link_mass_kg, link_inertia_kg_m2, loss_coefficient, scale):
    # The paper's Eq. 12 as printed, in SI units: sqrt(K m) is kg m/s, not a rotational damping.
    return scale * loss_coefficient * (stiffness * link_mass_kg) ** 0.5


def _consistent(stiffness, link_mass_kg, link_inertia_kg_m2, loss_coefficient, scale):
    # Eq. 12 with the link's centroidal inertia instead of its mass: N m s/rad, as a joint needs.
    return scale * loss_coefficient * (stiffness * link_inertia_kg_m2) ** 0.5


def _kelvin_voigt(stiffness, link_mass_kg, link_inertia_kg_m2, loss_coefficient, scale):
    # Stiffness-proportional (Kelvin-Voigt) damping c_j = beta K_j: a material whose bending moment
    # is E I (kappa + beta kappa_dot) gives joints of gamma L this c / K = beta for every N, so the
    # coefficient converges as N grows (Eq. 12's sqrt(K m_i) goes as N^0 and sqrt(K I_C) as N^-1/2).
    return scale * KELVIN_VOIGT_UNIT_S * stiffness


def _off(stiffness, link_mass_kg, link_inertia_kg_m2, loss_coefficient, scale):
    return 0.0 * scale


DAMPING_LAWS: dict[str, DampingLaw] = {
    law.name: law
    for law in (
        DampingLaw("eq12", "the paper's Eq. 12 as printed: c = eta sqrt(K m_i)", _eq12, "multiplier of eta"),
        DampingLaw(
            "consistent",
            "dimensionally consistent Eq. 12: c = eta sqrt(K I_C)",
            _consistent,
            "multiplier of eta",
        ),
        DampingLaw(
            "kelvin-voigt",
            "stiffness-proportional (Kelvin-Voigt): c = beta K, beta fitted",
            _kelvin_voigt,
            "beta in ms",
            always_fitted=True,
        ),
        DampingLaw("off", "no damping", _off, "unused"),
    )
}
"""Damping laws by name; adding a law is adding an entry here."""


# ---------------------------------------------------------------- the whip and the model

TIP_SHAPES = ("flat", "rounded")
"""How a whip's end may be shaped (``[whip] tip_shape``)."""


@dataclass(frozen=True)
class WhipSpec:
    """Geometry and material of the whip (paper Tab. 1).

    Attributes
    ----------
    length_m : float
        Length L of the whip from the pivot O to the tip, metres.
    radius_m : float
        Radius r of the circular cross-section, metres.
    mass_kg : float
        Total mass m, kilograms.
    youngs_modulus_pa : float
        Elastic modulus E, pascals (Tab. 1: 0.0229 GPa).
    gravity_m_s2 : float
        Gravitational acceleration g, m/s^2.
    tip_shape : {"flat", "rounded"}
        How the whip ends at s = L: cut flat (the visible end is at s = L), or
        with a hemispherical cap of radius r beyond it (the visible end is r
        further out, at s = L + r along the end tangent).
    """

    SECTION: ClassVar[str] = "whip"

    length_m: float = option(1.0, low=0.0, low_open=True)
    radius_m: float = option(0.005, low=0.0, low_open=True)
    mass_kg: float = option(0.15, low=0.0, low_open=True)
    youngs_modulus_pa: float = option(0.0229e9, low=0.0, low_open=True)
    gravity_m_s2: float = option(9.81, low=0.0, low_open=True)
    tip_shape: str = option("flat", choices=TIP_SHAPES)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        require(
            self.radius_m < 0.5 * self.length_m,
            "whip.radius_m",
            f"expected a radius below half the length ({self.length_m:g} m), got {self.radius_m!r}",
        )

    @property
    def tip_cap_m(self) -> float:
        """How far the visible end lies beyond s = L along the end tangent, metres (r if rounded, else 0)."""
        return self.radius_m if self.tip_shape == "rounded" else 0.0

    @property
    def second_moment_m4(self) -> float:
        """Second moment of area I = pi r^4 / 4 of the solid circular section, m^4."""
        return math.pi * self.radius_m**4 / 4.0

    @property
    def bending_stiffness_n_m2(self) -> float:
        """Flexural rigidity E I, N m^2 (0.01124 for Tab. 1)."""
        return self.youngs_modulus_pa * self.second_moment_m4

    @property
    def loss_coefficient(self) -> float:
        """Ashby's loss coefficient eta = 4e-2 / E with E in GPa (the paper, before Eq. 12)."""
        return 4e-2 / (self.youngs_modulus_pa / 1e9)


@dataclass(frozen=True)
class SimulationParams:
    """Options of the PRBM simulator.

    Attributes
    ----------
    damping : str
        A key of :data:`DAMPING_LAWS` (``eq12``, ``consistent``, ``off``).
    rtol, atol : float
        Relative and absolute tolerances of the integrator (SUNDIALS IDAS or
        CVODES, chosen by :func:`pipeline.simulate.default_method`). The state
        is link angles (rad) and rates (rad/s); ``atol`` applies to both.
    max_num_steps : int
        The integrator's step budget between two output times.
    base : {"free", "driven"}
        ``"free"``: link 0 turns freely about the pivot (the paper's whip). ``"driven"``: its
        angle over time is prescribed (a motor swings the whip; see ``[fit] encoder_csv``)
        and the N joints beyond respond.
    """

    SECTION: ClassVar[str] = "simulation"

    damping: str = option("eq12", choices=lambda: DAMPING_LAWS)
    rtol: float = option(1e-6, low=0.0, high=0.1, low_open=True)
    atol: float = option(1e-6, low=0.0, high=0.1, low_open=True)
    max_num_steps: int = option(100_000, low=1)
    base: str = option("free", choices=BASES)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)


# ---------------------------------------------------------------- calibration


@dataclass(frozen=True)
class DistortionModel:
    """A lens distortion model OpenCV can fit.

    Attributes
    ----------
    name : str
        The value in ``[calibrate] distortion_models`` and in camera.json.
    summary : str
        One line for the CLI and the report.
    coefficients : tuple of str
        The coefficients the model stores, in OpenCV's order (k1 k2 p1 p2 k3 k4 k5 k6 ...).
    opencv_flags : tuple of str
        The ``cv2.CALIB_*`` flags that make ``calibrateCamera`` fit exactly those.
    """

    name: str
    summary: str
    coefficients: tuple[str, ...]
    opencv_flags: tuple[str, ...]


DISTORTION_COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")
"""OpenCV's distortion coefficients, in its order."""

DISTORTION_MODELS: dict[str, DistortionModel] = {
    model.name: model
    for model in (
        DistortionModel(
            "k1k2p1p2",
            "radial k1 k2, tangential p1 p2 (the Matlab toolbox's default)",
            DISTORTION_COEFFICIENTS[:4],
            ("CALIB_FIX_K3",),
        ),
        DistortionModel(
            "k1k2p1p2k3",
            "radial k1 k2 k3, tangential p1 p2 (OpenCV's default)",
            DISTORTION_COEFFICIENTS[:5],
            (),
        ),
        DistortionModel(
            "rational",
            "rational radial (k1 k2 k3) / (k4 k5 k6), tangential p1 p2 (wide-angle lenses)",
            DISTORTION_COEFFICIENTS[:8],
            ("CALIB_RATIONAL_MODEL",),
        ),
        DistortionModel(
            "thin-prism",
            "rational with thin-prism s1..s4 (decentred or tilted elements)",
            DISTORTION_COEFFICIENTS[:12],
            ("CALIB_RATIONAL_MODEL", "CALIB_THIN_PRISM_MODEL"),
        ),
    )
}
"""Distortion models by name; adding a model is adding an entry here."""


def distortion_model_for(count: int) -> DistortionModel:
    """The model that stores ``count`` coefficients.

    Raises
    ------
    ConfigError
        If no model stores that many.
    """
    for model in DISTORTION_MODELS.values():
        if len(model.coefficients) == count:
            return model
    counts = ", ".join(str(len(m.coefficients)) for m in DISTORTION_MODELS.values())
    raise ConfigError(f"distortion: expected {counts} coefficients, got {count}")


@dataclass(frozen=True)
class CalibrationParams:
    """Options of the calibration stage.

    Attributes
    ----------
    min_views : int
        Fewest usable board views accepted for the intrinsics (after views
        whose error is far above the rest are dropped).
    subpix_window_fraction : float
        cornerSubPix half-window as a fraction of the view's median square
        side in pixels (capped so the window stays within one square).
    subpix_window_px : int
        A fixed half-window instead (OpenCV's own sample uses 5); 0 chooses it
        from the square size.
    rms_warning_px : float
        Above this overall RMS, the result carries a warning naming the worst views.
    distortion_models : tuple of str
        Candidate distortion models (keys of :data:`DISTORTION_MODELS`),
        simplest first; the one with the lowest held-out error is kept, or a
        simpler one within a standard error of it.
    holdout_folds : int
        Folds over views for the held-out error (views are dealt round-robin;
        as many folds as views is leave-one-view-out).
    outlier_factor : float
        A view whose reprojection RMS exceeds this multiple of the median
        view's is dropped, with the reason.
    coverage_cells : int
        Cells across the image width of the coverage map (square cells).
    plane_error_warning_mm : float
        Warn when the pixel -> plane mapping's standard uncertainty exceeds
        this anywhere in the swing area, millimetres.
    """

    SECTION: ClassVar[str] = "calibrate"

    min_views: int = option(8, low=3)
    subpix_window_fraction: float = option(0.2, low=0.0, high=0.5, low_open=True)
    subpix_window_px: int = option(0, low=0, high=50)
    rms_warning_px: float = option(1.0, low=0.0, low_open=True)
    distortion_models: tuple[str, ...] = option(
        ("k1k2p1p2", "k1k2p1p2k3", "rational"), choices=lambda: DISTORTION_MODELS, unique=True
    )
    holdout_folds: int = option(5, low=2, high=1000)
    outlier_factor: float = option(3.0, low=1.0, low_open=True)
    coverage_cells: int = option(16, low=2, high=200)
    plane_error_warning_mm: float = option(1.0, low=0.0, low_open=True)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        require(
            bool(self.distortion_models), f"{self.SECTION}.distortion_models", "expected at least one model"
        )


# ---------------------------------------------------------------- tracking


@dataclass(frozen=True)
class SegmentParams:
    """Segmentation settings; thresholds are relative to each frame's noise.

    Attributes
    ----------
    background_frames : int
        Frames sampled evenly through the video for the temporal median.
    low_factor, high_factor : float
        Hysteresis thresholds as multiples of the frame's noise level (the
        median background difference): pixels above low join the whip if
        their component holds a pixel above high.
    min_contrast : float
        Floor of the low threshold, grey levels (0..255).
    wide_factor : float
        Foreground regions wider than this many whip widths (plus 4 px for
        blurred edges) are not whip.
    pivot_radius_px : float
        The whip's component must come this close to the pivot.
    relative_low : float
        Second pass: pixels below this fraction of the whip's own core
        contrast are dropped (faint halos, compression ringing at edges).
    """

    SECTION: ClassVar[str] = "track.segment"

    background_frames: int = option(31, low=3, high=255)
    low_factor: float = option(5.0, low=0.0, low_open=True)
    high_factor: float = option(12.0, low=0.0, low_open=True)
    min_contrast: float = option(10.0, low=0.0, high=255.0)
    wide_factor: float = option(2.5, low=1.0, low_open=True)
    pivot_radius_px: float = option(15.0, low=0.0, low_open=True)
    relative_low: float = option(0.3, low=0.0, high=1.0, high_open=True)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        require(
            self.low_factor <= self.high_factor,
            f"{self.SECTION}.high_factor",
            f"expected at least low_factor ({self.low_factor:g}), got {self.high_factor!r}",
        )


@dataclass(frozen=True)
class SkeletonParams:
    """Centreline settings (lengths in whip widths, so they scale with the image).

    Attributes
    ----------
    trim_widths : float
        Skeleton length trimmed at the tip before extending (forked ends).
    tangent_widths : float
        Length of skeleton used to estimate the end tangent.
    max_extension_widths : float
        Furthest the end is extended along the tangent.
    ridge_half_widths : float
        Half-length of the cross profiles used to find the ridge.
    sample_step_px : float
        Spacing of the cross profiles along the whip.
    knot_spacing_widths : float
        Knot spacing of the centreline's least-squares spline: smaller
        follows tighter bends, larger averages more noise.
    """

    SECTION: ClassVar[str] = "track.skeleton"

    trim_widths: float = option(1.5, low=0.0)
    tangent_widths: float = option(4.0, low=0.0, low_open=True)
    max_extension_widths: float = option(5.0, low=0.0)
    ridge_half_widths: float = option(1.2, low=0.0, low_open=True)
    sample_step_px: float = option(2.0, low=0.0, low_open=True)
    knot_spacing_widths: float = option(3.0, low=0.0, low_open=True)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)


@dataclass(frozen=True)
class StationParams:
    """How stations are placed and frames judged.

    Attributes
    ----------
    length_tolerance : (low, high)
        Measured length as a fraction of nominal L that counts as the whole
        whip (97-102 %: the tracker's length error on sharp footage is under
        1 %, and a whip cannot be longer than itself).
    """

    SECTION: ClassVar[str] = "track.stations"

    length_tolerance: tuple[float, float] = option((0.97, 1.02), low=0.5, high=1.5, increasing=True)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        low, high = self.length_tolerance
        require(
            low <= 1.0 <= high,
            f"{self.SECTION}.length_tolerance",
            f"expected [low, high] with low <= 1 <= high, got {[low, high]!r}",
        )


@dataclass(frozen=True)
class TrackParams:
    """Every tracking setting, by stage."""

    SECTION: ClassVar[str] = "track"

    segment: SegmentParams = field(default_factory=SegmentParams)
    skeleton: SkeletonParams = field(default_factory=SkeletonParams)
    stations: StationParams = field(default_factory=StationParams)


# ---------------------------------------------------------------- fitting


@dataclass(frozen=True)
class FitParams:
    """How K_theta is fitted: the decade grid of the paper, then IPOPT on log10 K_theta.

    Attributes
    ----------
    orders : tuple of int
        PRBM orders to fit (``PAPER_ORDERS`` reproduces Tab. 2), each once.
    window_s : float
        Observations from release to this time are fitted.
    grid_log10 : tuple of float
        Decade grid of log10 K_theta evaluated first (the paper's method and
        Figs. 6-7); IPOPT refines from its best point.
    lower_log10, upper_log10 : float
        Bounds on log10 K_theta; the grid lies within them.
    fit_damping : bool
        Also fit the damping scale (bounds 0..damping_scale_max). A law without a coefficient of
        its own (Kelvin-Voigt) always has its scale fitted.
    damping_scale_max : float
    fit_release_offset : bool
        Also fit a shift of the tracked release time, within +-max_release_offset_s.
    max_release_offset_s : float
    max_iter : int
        IPOPT iteration limit.
    tol : float
        IPOPT convergence tolerance.
    start : {"observed", "ideal", "fitted"}
        The model's state at t = 0: the link angles fitted to the tracked stations at release
        (and rates, when the whip was moving), the paper's straight horizontal whip at rest, or
        a straight whip at rest at a fitted release angle.
    start_window_s : float
        The observed start is taken from the frames this long before release.
    max_release_angle_deg : float
        Bound of the fitted release angle (start = "fitted"), degrees either side of horizontal.
    drive : {"auto", "encoder", "hub", "stations"}
        With a driven base (``[simulation] base = "driven"``), where its angle comes from: the
        encoder's CSV (``encoder_csv``), the motor's hub in the footage (its arm; ``[hub]`` gives its
        geometry), or the whip's tangent at the pivot from the first stations (a stiff root only).
        "auto": the encoder if ``encoder_csv`` is given, else the hub if ``[hub] radius_m`` is,
        else the stations (the most direct measure the user has given first).
    encoder_csv : str
        With a driven base (``[simulation] base = "driven"``): a CSV of the base angle with columns
        ``t_s`` (seconds from release) and ``angle_rad`` or ``angle_deg`` (from the world x axis,
        counter-clockwise); empty: the base angle is measured from the footage.
    study_laws : tuple of str
        The damping laws ``whip process --study damping`` compares.
    study_holdout_s : float
        The damping study fits each law again without the last ``study_holdout_s`` of the window
        and scores it on them (the held-out error that says which law the data prefer).
    """

    SECTION: ClassVar[str] = "fit"

    orders: tuple[int, ...] = option((1, 4, 9, 19), low=1, high=MAX_ORDER, unique=True)
    window_s: float = option(1.0, low=0.0, low_open=True)
    grid_log10: tuple[float, ...] = option(
        (-7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0), low=-20.0, high=20.0, increasing=True
    )
    lower_log10: float = option(-8.0, low=-20.0, high=20.0)
    upper_log10: float = option(2.0, low=-20.0, high=20.0)
    fit_damping: bool = False
    damping_scale_max: float = option(20.0, low=0.0, low_open=True)
    fit_release_offset: bool = False
    max_release_offset_s: float = option(0.01, low=0.0, high=1.0, low_open=True)
    max_iter: int = option(50, low=1)
    tol: float = option(1e-6, low=0.0, high=1.0, low_open=True)
    start: str = option("observed", choices=STARTS)
    start_window_s: float = option(0.05, low=0.0, high=1.0, low_open=True)
    max_release_angle_deg: float = option(30.0, low=0.0, high=90.0, low_open=True)
    drive: str = option("auto", choices=DRIVES)
    encoder_csv: str = ""
    study_laws: tuple[str, ...] = option(
        ("eq12", "consistent", "kelvin-voigt", "off"), choices=lambda: DAMPING_LAWS, unique=True
    )
    study_holdout_s: float = option(0.3, low=0.0, low_open=True)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        require(bool(self.orders), "fit.orders", "expected at least one order")
        require(bool(self.study_laws), "fit.study_laws", "expected at least one damping law")
        require(bool(self.grid_log10), "fit.grid_log10", "expected at least one grid value")
        require(
            self.lower_log10 < self.upper_log10,
            "fit.lower_log10",
            f"expected less than fit.upper_log10 ({self.upper_log10:g}), got {self.lower_log10!r}",
        )
        outside = [v for v in self.grid_log10 if not self.lower_log10 <= v <= self.upper_log10]
        require(
            not outside,
            "fit.grid_log10",
            f"expected values within [fit.lower_log10, fit.upper_log10] = "
            f"[{self.lower_log10:g}, {self.upper_log10:g}], got {list(self.grid_log10)!r}",
        )


@dataclass(frozen=True)
class HubParams:
    """The motor's hub a driven whip is clamped in, seen in the footage (:mod:`pipeline.hub`).

    A rigid disc about the pivot with a dark arm (a stripe of tape) painted from its centre to its
    rim on the side opposite the whip's root; its angle is the drive's (``[fit] drive = "hub"``).

    Attributes
    ----------
    radius_m : float
        The hub's radius in the swing plane, metres; 0: no hub (its drive cannot be measured).
    arm_width_m : float
        The arm's width across, metres (its length is the radius); below the radius.
    """

    SECTION: ClassVar[str] = "hub"

    radius_m: float = option(0.0, low=0.0, high=10.0)
    arm_width_m: float = option(0.0, low=0.0, high=10.0)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        require(
            (self.radius_m > 0) == (self.arm_width_m > 0),
            f"{self.SECTION}.arm_width_m",
            f"expected both radius_m and arm_width_m (or neither), got radius_m = {self.radius_m:g}, "
            f"arm_width_m = {self.arm_width_m:g}",
        )
        require(
            self.arm_width_m < self.radius_m or self.radius_m == 0,
            f"{self.SECTION}.arm_width_m",
            f"expected an arm narrower than the hub's radius ({self.radius_m:g} m), got {self.arm_width_m!r}",
        )

    @property
    def given(self) -> bool:
        """Whether the hub's geometry is given (it can then be measured)."""
        return self.radius_m > 0


# ---------------------------------------------------------------- footage and result gates


@dataclass(frozen=True)
class VideoParams:
    """What the user knows about the footage that its file may not say.

    Attributes
    ----------
    fps : float
        The frame rate the video was filmed at, frames per second; 0 takes the
        container's. Phone slow motion often declares its playback rate
        (e.g. 30 fps for 240 fps footage), which puts every time off by that factor.
    exposure_s : float
        Shutter time of each frame, seconds; 0 when unknown. With it, tracking
        reports how far the tip moves during one exposure (the motion blur)
        beside the smear it measures; phone slow motion is often 1/fps.
    """

    SECTION: ClassVar[str] = "video"

    fps: float = option(0.0, low=0.0, high=100_000.0)
    exposure_s: float = option(0.0, low=0.0, high=1.0)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)


@dataclass(frozen=True)
class GateParams:
    """Thresholds of the footage checks and result gates (their reasons are in the README).

    Attributes
    ----------
    min_fall_frames : float
        Footage with fewer frames than this in the whip's first 2 cm of fall
        (the drop the release is fitted on) is refused: the release cannot be found.
    comfortable_fall_frames : float
        Below this many, a warning: the release is found to only a fraction of the fall.
    max_tip_step_of_length : float
        Footage in which the tip, at a rigid whip's peak speed sqrt(3 g L),
        moves more than this share of L between frames is refused.
    min_share_ok : float
        Share of the frames after release tracked whole (quality ok).
    gravity_ratio : (low, high)
        The whip's initial fall acceleration over g on the video's clock; outside
        it, the clock (frame rate) is wrong.
    max_rms_of_length : float
        Fitted RMS station error over L (the paper's best model averages 5.25 % of L).
    max_phase_rms_of_length : float
        RMS over L in any tenth of the fit window: above it, the model misses that part of the swing.
    max_interval_log10 : float
        Full width of the 95 % interval of log10 K_theta, decades.
    """

    SECTION: ClassVar[str] = "gates"

    min_fall_frames: float = option(4.0, low=3.0, high=1000.0)
    comfortable_fall_frames: float = option(12.0, low=3.0, high=1000.0)
    max_tip_step_of_length: float = option(0.1, low=0.0, high=1.0, low_open=True)
    min_share_ok: float = option(0.8, low=0.0, high=1.0)
    gravity_ratio: tuple[float, float] = option((0.4, 2.5), low=0.01, high=100.0, increasing=True)
    max_rms_of_length: float = option(0.05, low=0.0, high=1.0, low_open=True)
    max_phase_rms_of_length: float = option(0.1, low=0.0, high=1.0, low_open=True)
    max_interval_log10: float = option(1.0, low=0.0, low_open=True)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)
        require(
            self.min_fall_frames <= self.comfortable_fall_frames,
            f"{self.SECTION}.comfortable_fall_frames",
            f"expected at least min_fall_frames ({self.min_fall_frames:g}), "
            f"got {self.comfortable_fall_frames!r}",
        )


# ---------------------------------------------------------------- the recording


@dataclass(frozen=True)
class RecordingParams:
    """What the rerun recording shows beyond the video, the stations, the models and the errors.

    Attributes
    ----------
    mask : bool
        Overlay the tracker's segmentation mask on the video. Tracking does not
        store it, so the recording job segments every frame again (about as
        long as tracking in one process); the recording grows by a few kB a frame.
    """

    SECTION: ClassVar[str] = "recording"

    mask: bool = False

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)


# ---------------------------------------------------------------- execution


@dataclass(frozen=True)
class ExecutionParams:
    """How work is spread over processes. Not part of any result's cache key: see the README.

    Attributes
    ----------
    workers : int
        Processes for tracking ranges of frames and for the orders of a sweep
        (1: everything in this process).
    chunk_frames : int
        Shortest range of frames a tracking worker takes.
    min_frames_per_worker : int
        Below this many frames per worker, one process tracks the whole
        video: a worker takes about a second to start, which short videos do
        not repay.
    """

    SECTION: ClassVar[str] = "execution"

    workers: int = option(2, low=1, high=1024)
    chunk_frames: int = option(32, low=1)
    min_frames_per_worker: int = option(250, low=0)

    def __post_init__(self) -> None:
        check_options(self, self.SECTION)


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration, one section per record."""

    whip: WhipSpec = field(default_factory=WhipSpec)
    simulation: SimulationParams = field(default_factory=SimulationParams)
    calibrate: CalibrationParams = field(default_factory=CalibrationParams)
    track: TrackParams = field(default_factory=TrackParams)
    fit: FitParams = field(default_factory=FitParams)
    hub: HubParams = field(default_factory=HubParams)
    video: VideoParams = field(default_factory=VideoParams)
    gates: GateParams = field(default_factory=GateParams)
    recording: RecordingParams = field(default_factory=RecordingParams)
    execution: ExecutionParams = field(default_factory=ExecutionParams)

    def __post_init__(self) -> None:
        # Checked only with a driven base: a free base's config may keep a drive it does not use.
        driven = self.simulation.base == "driven"
        require(
            not (driven and self.fit.drive == "encoder" and not self.fit.encoder_csv),
            "fit.encoder_csv",
            'expected the encoder\'s CSV with fit.drive = "encoder" and a driven base, got none; give it, '
            'or choose fit.drive = "hub" or "stations"',
        )
        require(
            not (driven and self.fit.drive == "hub" and not self.hub.given),
            "hub.radius_m",
            'expected the hub\'s geometry with fit.drive = "hub" and a driven base: set [hub] radius_m and '
            'arm_width_m (metres), or choose fit.drive = "encoder" or "stations"',
        )

    def drive_source(self) -> str:
        """Where a driven base's angle comes from ("encoder", "hub", "stations"; "" for a free base)."""
        if self.simulation.base != "driven":
            return ""
        if self.fit.drive != "auto":
            return self.fit.drive
        return "encoder" if self.fit.encoder_csv else "hub" if self.hub.given else "stations"

    def results_key_parts(self) -> dict[str, Any]:
        """The sections that shape results, for cache keys (execution is left out: see the README)."""
        mapping = config_to_mapping(self)
        mapping.pop("execution")
        return mapping


def config_from_mapping(mapping: dict[str, Any]) -> Config:
    """Build a :class:`Config` from a parsed TOML mapping.

    Parameters
    ----------
    mapping : dict
        The parsed document; missing sections and keys take their defaults.

    Raises
    ------
    ConfigError
        On an unknown section or key, a value of the wrong type, or a value
        out of range; the message names the key.
    """
    if not isinstance(mapping, dict):
        raise ConfigError(f"expected a TOML table at the top level, got {type(mapping).__name__}")
    known = {item.name for item in dataclasses.fields(Config)}
    unknown = sorted(set(mapping) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section; valid sections are {', '.join(sorted(known))}")
    hints = typing.get_type_hints(Config)
    sections = {name: record_from_mapping(hints[name], value, name) for name, value in mapping.items()}
    return Config(**sections)


def config_from_toml(text: str) -> Config:
    """Parse TOML text into a :class:`Config` (see :func:`config_from_mapping`)."""
    try:
        mapping = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"not valid TOML: {error}") from error
    return config_from_mapping(mapping)


def config_to_mapping(config: Any) -> dict[str, Any]:
    """A configuration (or one of its records) as plain data, for manifests and round trips."""
    return dataclasses.asdict(config)
