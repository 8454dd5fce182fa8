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

from dataclasses import dataclass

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
    """Arc lengths of the stations s_k = k L / (count - 1), metres (NOTES.md 7)."""
    return np.linspace(0.0, length_m, count)


@dataclass(frozen=True, eq=False)
class SimResult:
    """A simulated PRBM motion.

    Attributes
    ----------
    t_s : (T,) float64
        Sample times, seconds from release, strictly increasing.
    angles_rad : (T, n) float64
        Absolute link angles from the world x axis, n = order + 1 links.
    rates_rad_s : (T, n) float64
        Absolute angular rates of the links.
    station_s_m : (S,) float64
        Arc length of each station from the pivot, metres.
    stations_m : (T, S, 2) float64
        Station positions (x, y) in the world frame, metres.
    order : int
        PRBM order N (N springs, N + 1 links).
    k_theta : float
        Stiffness coefficient K_theta of Eq. 3.
    damping_scale : float
        Multiplier applied to the damping law's coefficient.
    """

    t_s: np.ndarray
    angles_rad: np.ndarray
    rates_rad_s: np.ndarray
    station_s_m: np.ndarray
    stations_m: np.ndarray
    order: int
    k_theta: float
    damping_scale: float

    def __post_init__(self) -> None:
        n_links = self.order + 1
        t_s = frozen_array("t_s", self.t_s, (None,))
        if t_s.size and np.any(np.diff(t_s) <= 0):
            raise RecordError("t_s: expected strictly increasing times")
        n_t = t_s.size
        station_s_m = frozen_array("station_s_m", self.station_s_m, (None,))
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "station_s_m", station_s_m)
        object.__setattr__(self, "angles_rad", frozen_array("angles_rad", self.angles_rad, (n_t, n_links)))
        object.__setattr__(self, "rates_rad_s", frozen_array("rates_rad_s", self.rates_rad_s, (n_t, n_links)))
        object.__setattr__(
            self, "stations_m", frozen_array("stations_m", self.stations_m, (n_t, station_s_m.size, 2))
        )
        if not (np.isfinite(self.k_theta) and self.k_theta > 0):
            raise RecordError(f"k_theta: expected a finite positive number, got {self.k_theta!r}")
        if not (np.isfinite(self.damping_scale) and self.damping_scale >= 0):
            raise RecordError(f"damping_scale: expected a finite number >= 0, got {self.damping_scale!r}")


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
        """Released from horizontal at rest (NOTES.md 6): all angles and rates zero."""
        return cls(np.zeros(n_links), np.zeros(n_links))


@dataclass(frozen=True, eq=False)
class ObservedStations:
    """Tracked station positions after release: what the fit and the metrics compare with.

    Attributes
    ----------
    t_s : (T,) float64
        Seconds from release, strictly increasing, >= 0.
    stations_m : (T, S, 2) float64
        World positions, metres; NaN where the station was not validly seen.
    station_s_m : (S,) float64
        Arc length of each station, metres.
    """

    t_s: np.ndarray
    stations_m: np.ndarray
    station_s_m: np.ndarray

    def __post_init__(self) -> None:
        t_s = frozen_array("t_s", self.t_s, (None,))
        if t_s.size == 0 or t_s[0] < 0 or np.any(np.diff(t_s) <= 0):
            raise RecordError("t_s: expected at least one time, strictly increasing from >= 0 s")
        station_s_m = frozen_array("station_s_m", self.station_s_m, (None,))
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "station_s_m", station_s_m)
        object.__setattr__(
            self,
            "stations_m",
            frozen_array("stations_m", self.stations_m, (t_s.size, station_s_m.size, 2), allow_nan=True),
        )

    @property
    def valid(self) -> np.ndarray:
        """(T, S) bool: stations with an observation."""
        return np.all(np.isfinite(self.stations_m), axis=2)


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
        return (*self.luma.shape, 3)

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
