"""How well a calibration knows itself: the intrinsics' and the plane mapping's uncertainty, how the
distortion model was chosen, and where in the image the views' corners were seen (records; the
camera model in :mod:`pipeline.camera` carries them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import PipelineError
from pipeline.records import frozen_array


class CameraError(PipelineError):
    """A camera model is missing, malformed or unusable for the request."""


@dataclass(frozen=True, eq=False)
class PlaneUncertainty:
    """How well the pixel -> plane mapping is known over a region of the swing plane.

    The standard uncertainty of a board point mapped from a pixel, propagated
    from the intrinsics' covariance (through the plane pose solved with them)
    and from the plane view's corner noise; "radial" is sqrt of the trace of
    the point's 2x2 covariance.

    Attributes
    ----------
    region : str
        What was evaluated: ``"swing area"`` (the half-disc of the whip's
        length below the pivot, within the image) or ``"plane board"`` (the
        board in plane.png, when no pivot is known).
    radius_m : float
        The whip's length used for the swing area, metres (0 for the plane board).
    max_mm, median_mm : float
        Largest and median radial standard uncertainty over the region, millimetres.
    tip_mm : float
        Largest over the tip's path when the whip is straight (the arc of
        radius ``radius_m``), millimetres (NaN for the plane board).
    region_px : (K, 2) float64
        The region's outline in the image, pixels (for the report's figure).
    """

    region: str
    radius_m: float
    max_mm: float
    median_mm: float
    tip_mm: float
    region_px: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "region_px", frozen_array("region_px", self.region_px, (None, 2)))


@dataclass(frozen=True, eq=False)
class IntrinsicsUncertainty:
    """Standard deviations of the intrinsics, as the Matlab toolbox and ``calibrateCameraExtended`` give them.

    Attributes
    ----------
    sigma_matrix_px : (4,) float64
        Standard deviations of fx, fy, cx, cy, pixels.
    sigma_distortion : (n,) float64
        Of each distortion coefficient (the camera's model's, in its order).
    noise_px : float
        Standard deviation of one corner coordinate, estimated from the residuals, pixels.
    correlation : (4 + n, 4 + n) float64
        Correlation matrix of (fx, fy, cx, cy, distortion...).
    """

    sigma_matrix_px: np.ndarray
    sigma_distortion: np.ndarray
    noise_px: float
    correlation: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "sigma_matrix_px", frozen_array("sigma_matrix_px", self.sigma_matrix_px, (4,))
        )
        object.__setattr__(
            self, "sigma_distortion", frozen_array("sigma_distortion", self.sigma_distortion, (None,))
        )
        size = 4 + len(self.sigma_distortion)
        object.__setattr__(self, "correlation", frozen_array("correlation", self.correlation, (size, size)))

    def covariance(self) -> np.ndarray:
        """(4 + n, 4 + n) covariance of (fx, fy, cx, cy, distortion...)."""
        sigma = np.r_[self.sigma_matrix_px, self.sigma_distortion]
        return self.correlation * np.outer(sigma, sigma)


@dataclass(frozen=True, eq=False)
class ModelSelection:
    """How the distortion model was chosen: held-out reprojection error of each candidate.

    Attributes
    ----------
    chosen : str
        A key of :data:`pipeline.config.DISTORTION_MODELS`.
    held_out_rms_px : dict of str to float
        Each candidate's reprojection RMS on views it was not fitted to, pixels.
    training_rms_px : dict of str to float
        Each candidate's RMS fitted to all views, pixels.
    standard_error_px2 : dict of str to float
        Standard error of each candidate's held-out mean square minus the best's, over views, px^2.
    folds : int
        Folds over views (as many as views: leave-one-view-out).
    reason : str
        One sentence: why this model.
    """

    chosen: str
    held_out_rms_px: dict[str, float]
    training_rms_px: dict[str, float]
    standard_error_px2: dict[str, float]
    folds: int
    reason: str


@dataclass(frozen=True, eq=False)
class Coverage:
    """Where in the image the views' corners were seen, and their residuals there.

    Square cells of ``cell_px`` pixels tile the image from its top-left corner.

    Attributes
    ----------
    cell_px : float
        Side of a cell, pixels.
    counts : (R, C) int64
        Corners seen in each cell, over all views used.
    mean_residual_px : (R, C, 2) float64
        Mean residual vector (projected - detected) in each cell, pixels; NaN where empty.
    rms_residual_px : (R, C) float64
        RMS residual length in each cell, pixels; NaN where empty.
    views : (R, C) int64
        Views whose corners' convex hull contains the cell's centre: where
        the distortion is interpolated between corners (> 0) rather than
        extrapolated (0).
    """

    cell_px: float
    counts: np.ndarray
    mean_residual_px: np.ndarray
    rms_residual_px: np.ndarray
    views: np.ndarray

    def __post_init__(self) -> None:
        for name in ("counts", "views"):
            grid = np.array(getattr(self, name), dtype=np.int64)
            if grid.ndim != 2 or (grid < 0).any():
                raise CameraError(f"coverage {name}: expected a 2-D grid of counts, got shape {grid.shape}")
            grid.setflags(write=False)
            object.__setattr__(self, name, grid)
        if self.views.shape != self.counts.shape:
            raise CameraError("coverage: views and counts must be grids of one shape")
        rows, columns = self.counts.shape
        object.__setattr__(
            self,
            "mean_residual_px",
            frozen_array("mean_residual_px", self.mean_residual_px, (rows, columns, 2), allow_nan=True),
        )
        object.__setattr__(
            self,
            "rms_residual_px",
            frozen_array("rms_residual_px", self.rms_residual_px, (rows, columns), allow_nan=True),
        )

    def covered(self, pixels: np.ndarray) -> np.ndarray:
        """(M,) bool: whether each pixel (M, 2) lies in a cell where corners were seen."""
        pixels = np.asarray(pixels, float).reshape(-1, 2)
        column = np.floor((pixels[:, 0] + 0.5) / self.cell_px).astype(np.int64)
        row = np.floor((pixels[:, 1] + 0.5) / self.cell_px).astype(np.int64)
        rows, columns = self.counts.shape
        inside = (row >= 0) & (row < rows) & (column >= 0) & (column < columns)
        out = np.zeros(len(pixels), bool)
        out[inside] = self.views[row[inside], column[inside]] > 0
        return out
