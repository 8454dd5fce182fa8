"""Frozen records passed between stages, with their units and conventions.

Conventions (DESIGN.md)
-----------------------
World frame
    Origin at the pivot O, x horizontal towards the side the whip starts on,
    y up, metres, in the swing plane.
Angles
    Radians; absolute link angles measured from the world x axis,
    counter-clockwise positive.
Time
    Seconds from release (t = 0 at release).
"""

from __future__ import annotations

import math
import typing
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import cv2
import numpy as np

from pipeline.errors import PipelineError


class RecordError(PipelineError, ValueError):
    """A record was built from arrays of the wrong shape, dtype or value."""


def frozen_array(
    name: str, value: object, shape: tuple[int | None, ...], *, allow_nan: bool = False
) -> np.ndarray:
    """Return ``value`` as a read-only float64 array of the given shape.

    Parameters
    ----------
    name : str
        Field name, used in error messages.
    value : array_like
        The data.
    shape : tuple of int or None
        Expected shape; ``None`` matches any length on that axis.
    allow_nan : bool
        Whether NaN marks missing values (infinities are never allowed).

    Raises
    ------
    RecordError
        If the shape does not match or a value is not finite.
    """
    array = np.array(value, dtype=np.float64, copy=True)
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        expected = "(" + ", ".join("*" if n is None else str(n) for n in shape) + ")"
        raise RecordError(f"{name}: expected shape {expected}, got {array.shape}")
    bad = np.isinf(array) if allow_nan else ~np.isfinite(array)
    if bad.any():
        raise RecordError(f"{name}: expected finite values, found {int(bad.sum())} that are not")
    array.flags.writeable = False
    return array


def default_station_s_m(length_m: float, count: int = 11) -> np.ndarray:
    """Arc lengths of the stations s_k = k L / (count - 1), metres: the base, 9 interior points, the tip."""
    return np.linspace(0.0, length_m, count)


@dataclass(frozen=True, eq=False)
class StationTracks:
    """Positions of the arc-length stations over time: tracked, simulated or rendered truth.

    Observed and simulated motion are this one record, so every metric compares
    like with like for any PRBM order. Only ``t_s``, ``station_s_m`` and
    ``stations_m`` are required; a tracked video also carries its frames,
    pixels, per-frame quality and measured length.

    Attributes
    ----------
    t_s : (T,) float64
        Seconds from release (negative before it), strictly increasing.
    station_s_m : (S,) float64
        Arc length of each station from the pivot, metres, non-decreasing.
    stations_m : (T, S, 2) float64
        World positions (x, y), metres; NaN where not seen.
    valid : (T, S) bool
        Stations that count as observations (seen, in a usable frame); by
        default every finite station. Never True where ``stations_m`` is NaN.
    frame : (T,) int64 or None
        Video frame index of each time.
    stations_px : (T, S, 2) float64 or None
        Image positions, pixels; NaN where not seen.
    quality : (T,) str or None
        Per-frame quality flag (``pipeline.stations.QUALITIES``).
    length_m : (T,) float64 or None
        Measured length of the seen centreline, metres (NaN if not found).
    """

    t_s: np.ndarray
    station_s_m: np.ndarray
    stations_m: np.ndarray
    # None asks for the default (every finite station); __post_init__ always stores an array.
    valid: np.ndarray = None  # type: ignore[assignment]
    frame: np.ndarray | None = None
    stations_px: np.ndarray | None = None
    quality: np.ndarray | None = None
    length_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        t_s = frozen_array("t_s", self.t_s, (None,))
        if np.any(np.diff(t_s) <= 0):
            raise RecordError("t_s: expected strictly increasing times")
        station_s_m = frozen_array("station_s_m", self.station_s_m, (None,))
        if station_s_m.size == 0 or station_s_m[0] < 0 or np.any(np.diff(station_s_m) < 0):
            raise RecordError("station_s_m: expected at least one arc length, non-decreasing from >= 0 m")
        n_t, n_s = t_s.size, station_s_m.size
        stations_m = frozen_array("stations_m", self.stations_m, (n_t, n_s, 2), allow_nan=True)
        seen = np.all(np.isfinite(stations_m), axis=2)
        valid = seen if self.valid is None else frozen_flags("valid", self.valid, (n_t, n_s))
        if np.any(valid & ~seen):
            raise RecordError("valid: a station marked valid has no position (NaN in stations_m)")
        for name, value in (("t_s", t_s), ("station_s_m", station_s_m), ("stations_m", stations_m)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "valid", frozen_flags("valid", valid, (n_t, n_s)))
        if self.frame is not None:
            object.__setattr__(self, "frame", frozen_integers("frame", self.frame, (n_t,)))
        if self.stations_px is not None:
            object.__setattr__(
                self,
                "stations_px",
                frozen_array("stations_px", self.stations_px, (n_t, n_s, 2), allow_nan=True),
            )
        if self.quality is not None:
            quality = np.array(self.quality, dtype=object)
            if quality.shape != (n_t,) or not all(isinstance(q, str) for q in quality):
                raise RecordError(f"quality: expected {n_t} strings, got shape {quality.shape}")
            quality.flags.writeable = False
            object.__setattr__(self, "quality", quality)
        if self.length_m is not None:
            object.__setattr__(
                self, "length_m", frozen_array("length_m", self.length_m, (n_t,), allow_nan=True)
            )

    @property
    def n_times(self) -> int:
        """T, the number of times."""
        return int(self.t_s.size)

    @property
    def n_stations(self) -> int:
        """S, the number of stations."""
        return int(self.station_s_m.size)

    @property
    def observed_m(self) -> np.ndarray:
        """(T, S, 2) float64: positions of the valid stations, NaN elsewhere."""
        return np.where(self.valid[..., None], self.stations_m, np.nan)

    def select(self, keep: np.ndarray) -> StationTracks:
        """The times where ``keep`` (T,) bool is True, with everything that goes with them."""
        keep = np.asarray(keep, bool)

        def part(value):
            return None if value is None else value[keep]

        return StationTracks(
            t_s=self.t_s[keep],
            station_s_m=self.station_s_m,
            stations_m=self.stations_m[keep],
            valid=self.valid[keep],
            frame=part(self.frame),
            stations_px=part(self.stations_px),
            quality=part(self.quality),
            length_m=part(self.length_m),
        )

    def observations(self) -> StationTracks:
        """Only what counts as observed: invalid stations set to NaN (frames and pixels kept)."""
        observed = self.observed_m
        return replace(self, stations_m=observed, valid=np.all(np.isfinite(observed), axis=2))


def frozen_flags(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a read-only bool array of ``shape``, or a RecordError naming ``name``."""
    array = np.array(value, copy=True)
    if array.shape != shape or array.dtype != bool:
        raise RecordError(f"{name}: expected a bool array of shape {shape}, got {array.dtype} {array.shape}")
    array.flags.writeable = False
    return array


def frozen_integers(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a read-only int64 array of ``shape``, or a RecordError naming ``name``."""
    array = np.array(value, copy=True)
    if array.shape != shape or not np.issubdtype(array.dtype, np.integer):
        raise RecordError(f"{name}: expected integers of shape {shape}, got {array.dtype} {array.shape}")
    array = array.astype(np.int64)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class SimResult:
    """A simulated PRBM motion: its stations (the same record as tracked motion) and its state.

    Attributes
    ----------
    stations : StationTracks
        The stations at the sample times, seconds from release.
    angles_rad : (T, n) float64
        Absolute link angles from the world x axis, n = order + 1 links.
    rates_rad_s : (T, n) float64
        Absolute angular rates of the links.
    order : int
        PRBM order N (N springs, N + 1 links).
    k_theta : float
        Stiffness coefficient K_theta of Eq. 3.
    damping_scale : float
        Multiplier applied to the damping law's coefficient.
    """

    stations: StationTracks
    angles_rad: np.ndarray
    rates_rad_s: np.ndarray
    order: int
    k_theta: float
    damping_scale: float

    def __post_init__(self) -> None:
        shape = (self.stations.n_times, self.order + 1)
        object.__setattr__(self, "angles_rad", frozen_array("angles_rad", self.angles_rad, shape))
        object.__setattr__(self, "rates_rad_s", frozen_array("rates_rad_s", self.rates_rad_s, shape))
        if not np.all(np.isfinite(self.stations.stations_m)):
            raise RecordError("stations_m: expected finite simulated positions")
        if not (np.isfinite(self.k_theta) and self.k_theta > 0):
            raise RecordError(f"k_theta: expected a finite positive number, got {self.k_theta!r}")
        if not (np.isfinite(self.damping_scale) and self.damping_scale >= 0):
            raise RecordError(f"damping_scale: expected a finite number >= 0, got {self.damping_scale!r}")

    @property
    def t_s(self) -> np.ndarray:
        """(T,) float64 sample times, seconds from release."""
        return self.stations.t_s

    @property
    def station_s_m(self) -> np.ndarray:
        """(S,) float64 station arc lengths, metres."""
        return self.stations.station_s_m

    @property
    def stations_m(self) -> np.ndarray:
        """(T, S, 2) float64 station positions, metres, world frame."""
        return self.stations.stations_m


@dataclass(frozen=True, eq=False)
class InitialState:
    """Initial absolute link angles and rates of a PRBM.

    Attributes
    ----------
    angles_rad : (n,) float64
        Absolute link angles from the world x axis (0 = straight along +x).
    rates_rad_s : (n,) float64
        Absolute angular rates.
    """

    angles_rad: np.ndarray
    rates_rad_s: np.ndarray

    def __post_init__(self) -> None:
        angles = frozen_array("angles_rad", self.angles_rad, (None,))
        if angles.size < 2:
            raise RecordError(f"angles_rad: expected at least 2 links, got {angles.size}")
        object.__setattr__(self, "angles_rad", angles)
        object.__setattr__(self, "rates_rad_s", frozen_array("rates_rad_s", self.rates_rad_s, angles.shape))

    @classmethod
    def at_rest_horizontal(cls, n_links: int) -> InitialState:
        """The paper's release: straight along +x, at rest (all angles and rates zero)."""
        return cls(np.zeros(n_links), np.zeros(n_links))


@dataclass(frozen=True, eq=False)
class BaseDrive:
    """The prescribed angle of a driven whip's base link over time.

    The samples are taken to be smooth (a measured angle is smoothed before it
    is stored here): the simulator interpolates them with a cubic spline and
    differentiates it for the base link's rate and acceleration.

    Attributes
    ----------
    t_s : (K,) float64
        Seconds from release, strictly increasing, K >= 4.
    angle_rad : (K,) float64
        Absolute angle of the base link from the world x axis, counter-clockwise positive.
    source : str
        Where the angle came from ("footage", "encoder <file>", "reference"...).
    sigma_rad : float or None
        The angle's standard uncertainty, radians (None: not estimated).
    pivot_sigma_rad : float or None
        The pivot's share of ``sigma_rad`` (a hub's arm measured about an uncertain centre), radians
        (None: not estimated, or not part of the source's uncertainty).
    """

    t_s: np.ndarray
    angle_rad: np.ndarray
    source: str = "given"
    sigma_rad: float | None = None
    pivot_sigma_rad: float | None = None

    def __post_init__(self) -> None:
        t_s = frozen_array("t_s", self.t_s, (None,))
        if t_s.size < 4 or np.any(np.diff(t_s) <= 0):
            raise RecordError(f"t_s: expected at least 4 strictly increasing times, got {t_s.size}")
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "angle_rad", frozen_array("angle_rad", self.angle_rad, t_s.shape))
        if self.sigma_rad is not None and not (math.isfinite(self.sigma_rad) and self.sigma_rad >= 0):
            raise RecordError(f"sigma_rad: expected a finite angle >= 0 or None, got {self.sigma_rad!r}")


@dataclass(frozen=True, eq=False)
class Segmentation:
    """The whip in one frame, cropped to its bounding box (plus a margin).

    Attributes
    ----------
    mask : (h, w) bool
        The component attached to the pivot, in the crop.
    contrast : (h, w) float32
        Colour difference to the background in the crop, grey levels, zero
        where wide (non-whip) foreground was cut away.
    offset_px : (2,) int
        Image (x, y) of the crop's top-left pixel.
    touches_wide : bool
        Whether the whip's component borders a cut-away wide region (an
        occluder or a support).
    threshold : float
        The low threshold used, grey levels.
    image_size : (width, height)
        Size of the whole frame.
    """

    mask: np.ndarray
    contrast: np.ndarray
    offset_px: np.ndarray
    touches_wide: bool
    threshold: float
    image_size: tuple[int, int]


# ---------------------------------------------------------------- fits

FIT_SCHEMA = "whip-pipeline/fit"
FIT_SCHEMA_VERSION = 2
"""Version 2 added the damping law, its interval and correlation, the start, the base, the held-out
error and notes; version 1 documents are still read (those fields take the values a version-1 fit had)."""

STUDY_SCHEMA = "whip-pipeline/damping-study"
STUDY_SCHEMA_VERSION = 1

_VERSION_1_DEFAULTS: dict[str, Any] = {
    # What a version-1 fit was: the damping law was not recorded, its scale never had an interval,
    # the model started ideally with a free base, and no held-out error was computed.
    "damping": "",
    "damping_interval": [math.nan, math.nan],
    "damping_identifiable": True,
    "correlation": math.nan,
    "start": "ideal",
    "release_angle_rad": 0.0,
    "base": "free",
    "holdout_rms_m": math.nan,
    "notes": [],
}


@dataclass(frozen=True)
class GridPoint:
    """The objective at one point of the decade grid (damping scale 1, no offset).

    Attributes
    ----------
    log10_k_theta : float
    objective : float
        f = 1/(2n) sum |d|^2 / L^2 (inf where the simulation failed).
    rms_m : float
        RMS station distance, metres.
    mean_average_percent : float
        Time mean of the average relative error, % of L.
    station_mean_percent : tuple of float
        Mean error of each station over time, % of L (Figs. 6-7).
    """

    log10_k_theta: float
    objective: float
    rms_m: float
    mean_average_percent: float
    station_mean_percent: tuple[float, ...]


@dataclass(frozen=True)
class FitResult:
    """One order's fit; travels to and from ``fits/N{N}.json`` with its type (:meth:`from_json`).

    Attributes
    ----------
    order : int
    k_theta : float
        Fitted stiffness coefficient of Eq. 3.
    log10_k_theta : float
    interval_log10 : (low, high)
        95 % Gauss-Newton interval of log10 K_theta.
    k_n_m_per_rad : float
        The joint stiffness K of Eq. 3 at the fitted K_theta, N m/rad.
    damping_scale : float
    release_offset_s : float
    objective : float
    rms_m : float
    mean_average_percent, max_maximum_percent : float
        Time mean of the average and largest station error, % of L.
    sum_of_squares : float
        Tab. 2's sum of squared average errors at the paper's instants.
    stations_used, frames_used : int
    status : str
        IPOPT's return status.
    success : bool
    iterations : int
    wall_s : float
    grid_best_log10 : float
        Best point of the decade grid.
    grid : tuple of GridPoint
    model_stations_m : (T, S, 2) float64 or None
        The model's stations at the fit window's times; not part of the JSON.
    damping : str
        The damping law ("" in a version-1 document, which did not record it).
    damping_interval : (low, high)
        95 % interval of the damping scale: (NaN, NaN) when it was not fitted, (-inf, inf) when the
        data do not inform it.
    damping_identifiable : bool
        False when the damping was fitted but the objective is flat along it (then flagged).
    correlation : float
        Correlation of log10 K_theta and the damping scale in the fit (NaN when not fitted).
    start : {"observed", "ideal", "fitted"}
        The initial state the model had (an observed start that fell back is "ideal", with a note).
    release_angle_rad : float
        The base link's angle at t = 0 (fitted for start "fitted", measured for "observed").
    base : {"free", "driven"}
    drive_source : str
        Where a driven base's angle came from (the encoder's file, the hub's arm in the footage, the
        stations); "" for a free base, or when not recorded (an older document).
    holdout_rms_m : float
        RMS station distance over the end of the window of the same fit made without it (NaN when
        not computed: only the damping study does).
    notes : tuple of str
        What the user should know about this fit (a fallback, an unidentifiable damping).
    """

    order: int
    k_theta: float
    log10_k_theta: float
    interval_log10: tuple[float, float]
    k_n_m_per_rad: float
    damping_scale: float
    release_offset_s: float
    objective: float
    rms_m: float
    mean_average_percent: float
    max_maximum_percent: float
    sum_of_squares: float
    stations_used: int
    frames_used: int
    status: str
    success: bool
    iterations: int
    wall_s: float
    grid_best_log10: float
    grid: tuple[GridPoint, ...] = field(default=())
    model_stations_m: np.ndarray | None = field(default=None, repr=False, compare=False)
    damping: str = ""
    damping_interval: tuple[float, float] = (math.nan, math.nan)
    damping_identifiable: bool = True
    correlation: float = math.nan
    start: str = "ideal"
    release_angle_rad: float = 0.0
    base: str = "free"
    holdout_rms_m: float = math.nan
    notes: tuple[str, ...] = ()
    drive_source: str = ""

    def to_json(self) -> dict[str, Any]:
        """Plain data for ``fits/N{N}.json``, with the schema and its version."""
        data = asdict(self)
        data.pop("model_stations_m")
        return {"schema": FIT_SCHEMA, "version": FIT_SCHEMA_VERSION, **data}

    @classmethod
    def from_json(cls, document: Any, *, source: str = "fit") -> FitResult:
        """Rebuild a fit from :meth:`to_json`'s document.

        Raises
        ------
        RecordError
            Naming ``source`` and the missing or malformed key, or an unknown schema version.
        """
        if not isinstance(document, dict) or document.get("schema") != FIT_SCHEMA:
            raise RecordError(f"{source}: not a whip-pipeline fit (expected schema {FIT_SCHEMA!r})")
        version = document.get("version")
        if version == 1:
            document = {**_VERSION_1_DEFAULTS, **document}
        elif version != FIT_SCHEMA_VERSION:
            raise RecordError(
                f"{source}: fit schema version {version!r} is not supported "
                f"(expected 1 or {FIT_SCHEMA_VERSION}); re-run whip fit"
            )
        # Added within version 2: a document written before it reads as not recorded.
        document = {"drive_source": "", **document}
        values = _typed_fields(cls, document, source, skip={"model_stations_m", "grid"})
        grid = document.get("grid", [])
        if not isinstance(grid, list):
            raise RecordError(f"{source}: grid: expected a list, got {type(grid).__name__}")
        points = tuple(
            GridPoint(**_typed_fields(GridPoint, point, f"{source}: grid[{index}]", skip=set()))
            for index, point in enumerate(grid)
        )
        return cls(**values, grid=points)


@dataclass(frozen=True)
class DampingStudy:
    """Every order fitted under every damping law on the same observations; ``study/damping.json``.

    Attributes
    ----------
    laws : tuple of str
        The damping laws compared, in the order asked for.
    orders : tuple of int
    fits : tuple of FitResult
        One per law and order (``fit.damping`` and ``fit.order`` say which), each with its held-out RMS.
    window_s : float
        The fit window.
    holdout_s : float
        The end of the window each held-out fit did not see.
    tracks_sha256 : str
        The tracks the study was fitted to (a report shows the study only beside the same tracks).
    """

    laws: tuple[str, ...]
    orders: tuple[int, ...]
    fits: tuple[FitResult, ...]
    window_s: float
    holdout_s: float
    tracks_sha256: str = ""

    def of(self, law: str) -> list[FitResult]:
        """The fits under ``law``, by order."""
        return sorted((fit for fit in self.fits if fit.damping == law), key=lambda fit: fit.order)

    def holdout_rms_m(self, law: str) -> float:
        """Mean held-out RMS of ``law``'s converged fits over the orders (NaN when there is none)."""
        values = [
            fit.holdout_rms_m for fit in self.of(law) if fit.success and math.isfinite(fit.holdout_rms_m)
        ]
        return float(np.mean(values)) if values else math.nan

    @property
    def preferred_law(self) -> str:
        """The law whose fits predict the held-out end of the window best ("" when none could be scored).

        Held-out error rather than an information criterion: the residuals of a video are correlated in
        time, so the number of independent observations AIC or BIC would charge parameters against is
        unknown, while a prediction of frames the fit did not see needs no such count and charges a law
        for freedom it does not need (a fitted damping that only fits noise predicts worse).
        """
        scored = {law: self.holdout_rms_m(law) for law in self.laws}
        scored = {law: value for law, value in scored.items() if math.isfinite(value)}
        return min(scored, key=lambda law: scored[law]) if scored else ""

    def to_json(self) -> dict[str, Any]:
        """Plain data for ``study/damping.json``, with the schema and its version."""
        return {
            "schema": STUDY_SCHEMA,
            "version": STUDY_SCHEMA_VERSION,
            "laws": list(self.laws),
            "orders": list(self.orders),
            "window_s": self.window_s,
            "holdout_s": self.holdout_s,
            "tracks_sha256": self.tracks_sha256,
            "fits": [fit.to_json() for fit in self.fits],
        }

    @classmethod
    def from_json(cls, document: Any, *, source: str = "study") -> DampingStudy:
        """Rebuild a study from :meth:`to_json`'s document.

        Raises
        ------
        RecordError
            Naming ``source`` and what is missing or malformed.
        """
        if not isinstance(document, dict) or document.get("schema") != STUDY_SCHEMA:
            raise RecordError(
                f"{source}: not a whip-pipeline damping study (expected schema {STUDY_SCHEMA!r})"
            )
        if document.get("version") != STUDY_SCHEMA_VERSION:
            raise RecordError(
                f"{source}: study schema version {document.get('version')!r} is not supported "
                f"(expected {STUDY_SCHEMA_VERSION}); re-run whip process --study damping"
            )
        fits = document.get("fits")
        if not isinstance(fits, list):
            raise RecordError(f"{source}: fits: expected a list")
        try:
            return cls(
                laws=tuple(str(law) for law in document["laws"]),
                orders=tuple(int(order) for order in document["orders"]),
                fits=tuple(
                    FitResult.from_json(fit, source=f"{source}: fits[{index}]")
                    for index, fit in enumerate(fits)
                ),
                window_s=float(document["window_s"]),
                holdout_s=float(document["holdout_s"]),
                tracks_sha256=str(document.get("tracks_sha256", "")),
            )
        except KeyError as missing:
            raise RecordError(f"{source}: missing key {missing}") from None


def _typed_fields(cls: type, document: Any, source: str, skip: set[str]) -> dict[str, Any]:
    """The fields of dataclass ``cls`` read from ``document``, each checked against its annotation."""
    if not isinstance(document, dict):
        raise RecordError(f"{source}: expected an object, got {type(document).__name__}")
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for item in fields(cls):
        if item.name in skip:
            continue
        if item.name not in document:
            raise RecordError(f"{source}: missing key {item.name!r}")
        value, annotation = document[item.name], hints[item.name]
        try:
            values[item.name] = _typed(value, annotation)
        except (TypeError, ValueError):
            raise RecordError(f"{source}: {item.name}: expected {annotation}, got {value!r}") from None
    return values


def _typed(value: Any, annotation: Any) -> Any:
    origin = typing.get_origin(annotation)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise TypeError
        items = typing.get_args(annotation)
        if items[-1] is Ellipsis:
            return tuple(_typed(v, items[0]) for v in value)
        if len(items) != len(value):
            raise ValueError
        return tuple(_typed(v, a) for v, a in zip(value, items, strict=True))
    if annotation is float:
        if value is None:  # JSON has no NaN or infinity: an unknown value is written as null
            return float("nan")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError
        return float(value)
    if annotation is int or annotation is bool or annotation is str:
        if type(value) is not annotation:
            raise TypeError
        return value
    raise TypeError(f"unsupported annotation {annotation!r}")


@dataclass(frozen=True, eq=False)
class PlanarFrame:
    """A decoded 4:2:0 video frame kept as its three planes, converted to BGR only where looked at.

    Converting a whole 1280x720 frame to BGR costs about as much as decoding
    it, and tracking looks at a window around the whip; any window's pixels
    equal those of the whole frame's conversion (each pixel depends only on
    its own luma and its 2x2 block's chroma).

    Attributes
    ----------
    luma : (H, W) uint8
        Y, limited range; H and W even.
    chroma_blue, chroma_red : (H / 2, W / 2) uint8
        Cb (U) and Cr (V).
    """

    luma: np.ndarray
    chroma_blue: np.ndarray
    chroma_red: np.ndarray

    def __post_init__(self) -> None:
        height, width = self.luma.shape
        half = (height // 2, width // 2)
        if height % 2 or width % 2 or self.chroma_blue.shape != half or self.chroma_red.shape != half:
            raise RecordError(
                f"PlanarFrame: expected even luma (H, W) and chroma (H/2, W/2), got {self.luma.shape}, "
                f"{self.chroma_blue.shape}, {self.chroma_red.shape}"
            )

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, 3), as the BGR array would be."""
        height, width = self.luma.shape
        return (height, width, 3)

    def bgr(self, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """BGR pixels (h, w, 3) uint8 of ``window`` = (x0, y0, x1, y1), or of the whole frame (BT.601)."""
        height, width = self.luma.shape
        x0, y0, x1, y1 = window if window is not None else (0, 0, width, height)
        # Whole chroma blocks: start on even pixels, end on even pixels (the size is even).
        even_x0, even_y0 = x0 - x0 % 2, y0 - y0 % 2
        even_x1, even_y1 = x1 + x1 % 2, y1 + y1 % 2
        rows, columns = even_y1 - even_y0, even_x1 - even_x0
        # cv2 wants I420 as one (3 rows / 2, columns) image: Y, then U and V each packed row after row.
        packed = np.empty((rows * 3 // 2, columns), np.uint8)
        packed[:rows] = self.luma[even_y0:even_y1, even_x0:even_x1]
        chroma = packed[rows:].reshape(2, -1)
        block = np.s_[even_y0 // 2 : even_y1 // 2, even_x0 // 2 : even_x1 // 2]
        chroma[0] = self.chroma_blue[block].ravel()
        chroma[1] = self.chroma_red[block].ravel()
        converted = cv2.cvtColor(packed, cv2.COLOR_YUV2BGR_I420)
        return converted[y0 - even_y0 : y1 - even_y0, x0 - even_x0 : x1 - even_x0]


def bgr_pixels(
    frame: np.ndarray | PlanarFrame, window: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """The (h, w, 3) or (h, w) uint8 pixels of ``window`` = (x0, y0, x1, y1) (or all) of a frame.

    ``frame`` is an image array or a :class:`PlanarFrame`; an array's window is a view.
    """
    if isinstance(frame, PlanarFrame):
        return frame.bgr(window)
    if window is None:
        return frame
    x0, y0, x1, y1 = window
    return frame[y0:y1, x0:x1]
