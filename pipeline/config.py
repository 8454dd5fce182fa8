"""Frozen parameter records and their TOML loading.

Every option of every stage lives in one of these records. They are built
from a parsed TOML mapping by :func:`config_from_mapping`, which rejects
unknown keys and wrong types with a message naming the key, so a typo in a
``whip.toml`` never passes silently.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, get_args, get_origin

from pipeline.errors import PipelineError

DampingModel = Literal["eq12", "consistent", "off"]
"""Hysteresis damping variants (NOTES.md 5).

``eq12``
    The paper's Eq. 12 as printed: c_eq = eta * sqrt(K * m_i), in SI units.
``consistent``
    The dimensionally consistent variant c_eq = eta * sqrt(K * I_C).
``off``
    No damping.
"""


class ConfigError(PipelineError, ValueError):
    """A configuration value is missing, unknown or of the wrong type."""


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: expected a finite positive number, got {value!r}")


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
    """

    length_m: float = 1.0
    radius_m: float = 0.005
    mass_kg: float = 0.15
    youngs_modulus_pa: float = 0.0229e9
    gravity_m_s2: float = 9.81

    def __post_init__(self) -> None:
        for item in dataclasses.fields(self):
            _check_positive(f"whip.{item.name}", getattr(self, item.name))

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
        """Ashby's loss coefficient eta = 4e-2 / E with E in GPa (paper, before Eq. 12)."""
        return 4e-2 / (self.youngs_modulus_pa / 1e9)


@dataclass(frozen=True)
class SimulationParams:
    """Options of the PRBM simulator.

    Attributes
    ----------
    damping : {"eq12", "consistent", "off"}
        Which hysteresis damping law to use (see :data:`DampingModel`).
    rtol, atol : float
        Relative and absolute tolerances of CVODES (BDF). The state is link
        angles (rad) and rates (rad/s); ``atol`` applies to both.
    max_num_steps : int
        CVODES step budget between two output times.
    """

    damping: DampingModel = "eq12"
    rtol: float = 1e-6
    atol: float = 1e-6
    max_num_steps: int = 100_000

    def __post_init__(self) -> None:
        if self.damping not in get_args(DampingModel):
            raise ConfigError(
                f"simulation.damping: expected one of {get_args(DampingModel)}, got {self.damping!r}"
            )
        _check_positive("simulation.rtol", self.rtol)
        _check_positive("simulation.atol", self.atol)
        if self.max_num_steps < 1:
            raise ConfigError(
                f"simulation.max_num_steps: expected a positive integer, got {self.max_num_steps!r}"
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

    background_frames: int = 31
    low_factor: float = 5.0
    high_factor: float = 12.0
    min_contrast: float = 10.0
    wide_factor: float = 2.5
    pivot_radius_px: float = 15.0
    relative_low: float = 0.3

    def __post_init__(self) -> None:
        if not (self.background_frames >= 3 and 0 < self.low_factor <= self.high_factor):
            raise ConfigError(
                "track.segment: expected background_frames >= 3 and 0 < low_factor <= high_factor"
            )
        if not (self.wide_factor > 1.0 and self.pivot_radius_px > 0 and self.min_contrast >= 0):
            raise ConfigError(
                "track.segment: expected wide_factor > 1, pivot_radius_px > 0, min_contrast >= 0"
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

    trim_widths: float = 1.5
    tangent_widths: float = 4.0
    max_extension_widths: float = 5.0
    ridge_half_widths: float = 1.2
    sample_step_px: float = 2.0
    knot_spacing_widths: float = 3.0


@dataclass(frozen=True)
class StationParams:
    """How stations are placed and frames judged.

    Attributes
    ----------
    length_tolerance : (low, high)
        Measured length as a fraction of nominal L that counts as the whole
        whip (issue 5: 97-102 %).
    """

    length_tolerance: tuple[float, float] = (0.97, 1.02)


@dataclass(frozen=True)
class TrackParams:
    """Every tracking setting, by stage.

    Attributes
    ----------
    workers : int
        Processes tracking ranges of frames in parallel (1: in this process).
    chunk_frames : int
        Shortest range a worker tracks; in one process, frames per batch.
    min_frames_per_worker : int
        Below this many frames per worker, one process tracks the whole
        video: a worker takes about a second to start, which short videos do
        not repay.
    """

    segment: SegmentParams = field(default_factory=SegmentParams)
    skeleton: SkeletonParams = field(default_factory=SkeletonParams)
    stations: StationParams = field(default_factory=StationParams)
    workers: int = 2
    chunk_frames: int = 32
    min_frames_per_worker: int = 250

    def __post_init__(self) -> None:
        if self.workers < 1 or self.chunk_frames < 1 or self.min_frames_per_worker < 0:
            raise ConfigError(
                "track.workers and track.chunk_frames: expected positive integers; "
                "track.min_frames_per_worker: expected an integer >= 0"
            )


# ---------------------------------------------------------------- fitting

PAPER_ORDERS = (1, 4, 9, 19, 29, 39, 49, 59, 69, 79, 89, 99)  # Tab. 2


@dataclass(frozen=True)
class FitParams:
    """How K_theta is fitted (NOTES.md 10).

    Attributes
    ----------
    orders : tuple of int
        PRBM orders to fit (``PAPER_ORDERS`` reproduces Tab. 2).
    window_s : float
        Observations from release to this time are fitted.
    grid_log10 : tuple of float
        Decade grid of log10 K_theta evaluated first (the paper's method and
        Figs. 6-7); IPOPT refines from its best point.
    lower_log10, upper_log10 : float
        Bounds on log10 K_theta.
    fit_damping : bool
        Also fit the damping scale (bounds 0..damping_scale_max).
    damping_scale_max : float
    fit_release_offset : bool
        Also fit a shift of the tracked release time, within +-max_release_offset_s.
    max_release_offset_s : float
    max_iter : int
        IPOPT iteration limit.
    tol : float
        IPOPT convergence tolerance.
    workers : int
        Processes for an order sweep.
    """

    orders: tuple[int, ...] = (1, 4, 9, 19)
    window_s: float = 1.0
    grid_log10: tuple[float, ...] = (-7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0)
    lower_log10: float = -8.0
    upper_log10: float = 2.0
    fit_damping: bool = False
    damping_scale_max: float = 20.0
    fit_release_offset: bool = False
    max_release_offset_s: float = 0.01
    max_iter: int = 50
    tol: float = 1e-6
    workers: int = 2

    def __post_init__(self) -> None:
        if not self.orders or any(not 1 <= order <= 199 for order in self.orders):
            raise ConfigError(f"fit.orders: expected orders between 1 and 199, got {list(self.orders)}")
        _check_positive("fit.window_s", self.window_s)
        if not self.grid_log10:
            raise ConfigError("fit.grid_log10: expected at least one grid value")
        if self.max_iter < 1 or self.workers < 1:
            raise ConfigError("fit.max_iter and fit.workers: expected positive integers")


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration, one section per record."""

    whip: WhipSpec = field(default_factory=WhipSpec)
    simulation: SimulationParams = field(default_factory=SimulationParams)
    track: TrackParams = field(default_factory=TrackParams)
    fit: FitParams = field(default_factory=FitParams)


def _type_matches(value: Any, annotation: Any) -> bool:
    origin = get_origin(annotation)
    if origin is Literal:
        return value in get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_type_matches(value, arg) for arg in get_args(annotation))
    if origin is tuple and get_args(annotation)[-1] is Ellipsis:
        item = get_args(annotation)[0]
        return isinstance(value, list | tuple) and all(_type_matches(v, item) for v in value)
    if origin is tuple:
        items = get_args(annotation)
        return (
            isinstance(value, list | tuple)
            and len(value) == len(items)
            and all(_type_matches(v, a) for v, a in zip(value, items, strict=True))
        )
    if annotation is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is type(None):
        return value is None
    if isinstance(annotation, type):
        return isinstance(value, annotation)
    raise TypeError(f"unsupported annotation {annotation!r}")  # a programming error


def _record_from_mapping(cls: type, mapping: Any, section: str) -> Any:
    if not isinstance(mapping, dict):
        raise ConfigError(f"{section}: expected a table, got {type(mapping).__name__}")
    hints = typing.get_type_hints(cls)
    known = {item.name for item in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - known)
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}: unknown key; valid keys are {', '.join(sorted(known))}")
    values = {}
    for name, value in mapping.items():
        annotation = hints[name]
        if dataclasses.is_dataclass(annotation):
            values[name] = _record_from_mapping(annotation, value, f"{section}.{name}" if section else name)
            continue
        if not _type_matches(value, annotation):
            expected = getattr(annotation, "__name__", str(annotation))
            raise ConfigError(
                f"{section}.{name}: expected {expected}, got {value!r} ({type(value).__name__})"
            )
        values[name] = _coerce(value, annotation)
    return cls(**values)


def _coerce(value: Any, annotation: Any) -> Any:
    """TOML integers where floats are meant become floats; TOML arrays become tuples."""
    if annotation is float:
        return float(value)
    if get_origin(annotation) is tuple and get_args(annotation)[-1] is Ellipsis:
        return tuple(_coerce(v, get_args(annotation)[0]) for v in value)
    if get_origin(annotation) is tuple:
        return tuple(_coerce(v, a) for v, a in zip(value, get_args(annotation), strict=True))
    return value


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
    sections = {name: _record_from_mapping(hints[name], value, name) for name, value in mapping.items()}
    return Config(**sections)


def config_from_toml(text: str) -> Config:
    """Parse TOML text into a :class:`Config` (see :func:`config_from_mapping`)."""
    try:
        mapping = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"not valid TOML: {error}") from error
    return config_from_mapping(mapping)


def config_to_mapping(config: Config) -> dict[str, Any]:
    """The configuration as plain data, for manifests and round trips."""
    return dataclasses.asdict(config)
