"""Camera maths: the camera model, the whip's anchor, pixel <-> swing-plane mapping, their JSON.

Frames
------
Image
    OpenCV pixel coordinates: x right, y down, origin at the centre of the
    top-left pixel.
Board
    The calibration board lying in the swing plane (``plane.png``): origin at
    its first inner corner (or circle), x along its rows, y along its
    columns, z = 0 on the board, metres.
World
    Given by an :class:`Anchor`, the whip's own record beside the camera:
    origin at the pivot O, in the swing plane, metres; x along the board's
    rows (horizontal), y up (the in-plane direction that points up the
    image); x points towards the side the whip starts on (tracking settles it).

``pixel_to_world`` undistorts (iterated to a 1e-12 px reprojection
change), casts the ray and intersects it with the plane;
``world_to_pixel`` projects with the full distortion model. The two are
inverses of each other to far below a micrometre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal, get_args

import cv2
import numpy as np

from pipeline.boards import BoardError, BoardSpec
from pipeline.config import DISTORTION_MODELS, ConfigError, distortion_model_for
from pipeline.errors import PipelineError
from pipeline.records import RecordError, frozen_array

SCHEMA = "whip-pipeline/camera"
SCHEMA_VERSION = 3  # 3: distortion of any OpenCV length with its model, uncertainties, coverage
READABLE_VERSIONS = (2, 3)  # 2: five coefficients, no uncertainties (read as k1k2p1p2k3)
ANCHOR_SCHEMA = "whip-pipeline/anchor"
ANCHOR_SCHEMA_VERSION = 1

AnchorSource = Literal["board", "silhouette", "motion"]

# Iterate the undistortion to convergence (OpenCV's default stops after 5 iterations).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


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
class PlanePose:
    """Pose of the swing plane: the board lying in it, as the camera sees it.

    Attributes
    ----------
    rotation : (3, 3) float64
        Board-to-camera rotation R (X_cam = R X_board + t).
    translation_m : (3,) float64
        Board-to-camera translation t, metres.
    plane_rms_px : float
        Reprojection RMS of the plane view, pixels.
    uncertainty : PlaneUncertainty or None
        The mapping's uncertainty over the swing area (None: not estimated).
    """

    rotation: np.ndarray
    translation_m: np.ndarray
    plane_rms_px: float
    uncertainty: PlaneUncertainty | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", frozen_array("rotation", self.rotation, (3, 3)))
        object.__setattr__(self, "translation_m", frozen_array("translation_m", self.translation_m, (3,)))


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


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics, lens distortion and (optionally) the swing plane.

    Attributes
    ----------
    image_size : (width, height) tuple of int, pixels
    camera_matrix : (3, 3) float64
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
    distortion : (n,) float64
        OpenCV's coefficients k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4]]]:
        n = 4, 5, 8 or 12, as ``distortion_model`` says.
    rms_px : float
        Overall reprojection RMS of the intrinsic calibration, pixels.
    board : BoardSpec
    per_view_rms_px : dict of str to float
    views_used : tuple of str
    views_rejected : tuple of (str, str)
        File name and the reason it was rejected.
    plane : PlanePose or None
        None when no plane view was given: intrinsics only.
    distortion_model : str
        A key of :data:`pipeline.config.DISTORTION_MODELS`; "" infers it from
        the number of coefficients.
    uncertainty : IntrinsicsUncertainty or None
        Standard deviations of the intrinsics (None: not estimated, e.g. a truth camera).
    model_selection : ModelSelection or None
        The held-out comparison that chose the distortion model.
    coverage : Coverage or None
        Where corners were seen, and the residuals there.
    """

    image_size: tuple[int, int]
    camera_matrix: np.ndarray
    distortion: np.ndarray
    rms_px: float
    board: BoardSpec
    per_view_rms_px: dict[str, float] = field(default_factory=dict)
    views_used: tuple[str, ...] = ()
    views_rejected: tuple[tuple[str, str], ...] = ()
    plane: PlanePose | None = None
    distortion_model: str = ""
    uncertainty: IntrinsicsUncertainty | None = None
    model_selection: ModelSelection | None = None
    coverage: Coverage | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_matrix", frozen_array("camera_matrix", self.camera_matrix, (3, 3)))
        distortion = frozen_array("distortion", np.ravel(self.distortion), (None,))
        object.__setattr__(self, "distortion", distortion)
        try:
            model = (
                DISTORTION_MODELS[self.distortion_model]
                if self.distortion_model
                else distortion_model_for(len(distortion))
            )
        except (KeyError, ConfigError):
            raise CameraError(
                f"distortion: {len(distortion)} coefficients with model {self.distortion_model!r}; expected "
                + ", ".join(f"{m.name} ({len(m.coefficients)})" for m in DISTORTION_MODELS.values())
            ) from None
        if len(model.coefficients) != len(distortion):
            raise CameraError(
                f"distortion: model {model.name} has {len(model.coefficients)} coefficients, "
                f"got {len(distortion)}"
            )
        object.__setattr__(self, "distortion_model", model.name)
        if self.uncertainty is not None and len(self.uncertainty.sigma_distortion) != len(distortion):
            raise CameraError("uncertainty: expected one standard deviation per distortion coefficient")
        width, height = (int(v) for v in self.image_size)
        if width < 1 or height < 1:
            raise CameraError(f"image_size: expected positive width and height, got {self.image_size!r}")
        object.__setattr__(self, "image_size", (width, height))

    @property
    def distortion_names(self) -> tuple[str, ...]:
        """The names of ``distortion``'s coefficients, in order."""
        return DISTORTION_MODELS[self.distortion_model].coefficients

    def require_plane(self) -> PlanePose:
        """The plane pose, or a clear error saying which photo to add."""
        if self.plane is None:
            raise CameraError(
                "the camera model has intrinsics only: add plane.png (one photo of the board lying flat "
                "in the swing plane, rows horizontal) to the calibration folder and run whip calibrate again"
            )
        return self.plane


@dataclass(frozen=True, eq=False)
class Anchor:
    """The whip's world frame in the swing plane: where its pivot is and which way x points.

    It belongs to the whip, not to the camera: tracking can estimate it, and two
    whips in one video would have two anchors and one camera.

    Attributes
    ----------
    pivot_board_m : (2,) float64
        The pivot O (the world origin) in the plane board's frame, metres.
    world_axes_board : (2, 2) float64
        Rows are the world x and y unit vectors in board (x, y) coordinates;
        y points up, x towards the side the whip starts on.
    source : {"board", "silhouette", "motion"}
        Where the pivot came from: ``pivot_mm`` in board.toml, the whip's
        visible fixed end, or its centre of rotation.
    pivot_sigma_px : float or None
        Standard uncertainty of the pivot in the image, pixels (None: not estimated).
    """

    pivot_board_m: np.ndarray
    world_axes_board: np.ndarray
    source: AnchorSource
    pivot_sigma_px: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "pivot_board_m", frozen_array("pivot_board_m", self.pivot_board_m, (2,)))
        object.__setattr__(
            self, "world_axes_board", frozen_array("world_axes_board", self.world_axes_board, (2, 2))
        )
        if self.source not in get_args(AnchorSource):
            raise CameraError(f"anchor source: expected one of {get_args(AnchorSource)}, got {self.source!r}")

    def mirrored(self) -> Anchor:
        """The same anchor with world x pointing the other way (y stays up)."""
        axes = self.world_axes_board.copy()
        axes[0] *= -1
        return replace(self, world_axes_board=axes)


def anchor_at(camera: CameraModel, pivot_board_m: np.ndarray, source: AnchorSource, **extra: Any) -> Anchor:
    """The anchor with its pivot at ``pivot_board_m`` (board frame, metres), x to the image's right, y up."""
    plane = camera.require_plane()
    pivot = np.asarray(pivot_board_m, float)
    axes = world_axes_from_pose(plane.rotation, plane.translation_m, camera.camera_matrix, pivot)
    return Anchor(pivot_board_m=pivot, world_axes_board=axes, source=source, **extra)


def board_anchor(camera: CameraModel) -> Anchor | None:
    """The anchor board.toml gives (its ``pivot_mm``), or None when it gives no pivot."""
    if camera.board.pivot_board_m is None:
        return None
    return anchor_at(camera, np.asarray(camera.board.pivot_board_m), "board")


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise CameraError(f"{name}: expected an (M, 2) array, got shape {array.shape}")
    return array


def pixel_rays(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """Undistorted viewing rays (x, y, 1) in the camera frame for image pixels.

    Parameters
    ----------
    pixels : (M, 2) float64
        Image points, pixels; NaN rows give NaN rays.

    Returns
    -------
    (M, 3) float64
    """
    pixels = _as_points(pixels, "pixels")
    rays = np.full((len(pixels), 3), np.nan)
    valid = np.all(np.isfinite(pixels), axis=1)
    if valid.any():
        normalised = cv2.undistortPoints(
            pixels[valid].reshape(-1, 1, 2),
            camera.camera_matrix,
            camera.distortion,
            criteria=_UNDISTORT_CRITERIA,
        ).reshape(-1, 2)
        rays[valid] = np.c_[normalised, np.ones(len(normalised))]
    return rays


def rays_to_board(plane: PlanePose, rays: np.ndarray) -> np.ndarray:
    """Intersect camera rays (M, 3) with the board plane; board (x, y) metres (M, 2).

    Rays parallel to the plane or meeting it behind the camera give NaN.
    """
    rotation, translation = plane.rotation, plane.translation_m
    x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
    # Column by column rather than matrix products: a (M, 3) @ (3, 3) product goes through BLAS, whose
    # threads spin against other processes on a shared machine (ten times slower on 2 busy cores).
    along = x * rotation[0, 2] + y * rotation[1, 2] + z * rotation[2, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = float(rotation[:, 2] @ translation) / np.where(np.abs(along) > 1e-12, along, np.nan)
    scale[~(scale > 0)] = np.nan
    cx, cy, cz = x * scale - translation[0], y * scale - translation[1], z * scale - translation[2]
    board_x = cx * rotation[0, 0] + cy * rotation[1, 0] + cz * rotation[2, 0]
    board_y = cx * rotation[0, 1] + cy * rotation[1, 1] + cz * rotation[2, 1]
    return np.stack([board_x, board_y], axis=1)


def pixel_to_board(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """Map image pixels (M, 2) to board-plane coordinates (M, 2), metres.

    Undistort, cast the ray, intersect with the plane of ``camera.plane``;
    NaN pixels, and rays that miss the plane, give NaN.
    """
    return rays_to_board(camera.require_plane(), pixel_rays(camera, pixels))


def board_to_pixel(camera: CameraModel, board_m: np.ndarray) -> np.ndarray:
    """Project board-plane points (M, 2), metres, to pixels (M, 2); NaN stays NaN."""
    plane = camera.require_plane()
    board_m = _as_points(board_m, "board_m")
    out = np.full(board_m.shape, np.nan)
    valid = np.all(np.isfinite(board_m), axis=1)
    if valid.any():
        points = np.c_[board_m[valid], np.zeros(int(valid.sum()))]
        rvec, _ = cv2.Rodrigues(plane.rotation)
        projected, _ = cv2.projectPoints(
            points, rvec, plane.translation_m, camera.camera_matrix, camera.distortion
        )
        out[valid] = projected.reshape(-1, 2)
    return out


def board_to_world(anchor: Anchor, board_m: np.ndarray) -> np.ndarray:
    """Board (M, 2) metres to world (M, 2) metres (origin O, x towards the whip's side, y up)."""
    return (_as_points(board_m, "board_m") - anchor.pivot_board_m) @ anchor.world_axes_board.T


def world_to_board(anchor: Anchor, world_m: np.ndarray) -> np.ndarray:
    """World (M, 2) metres to board (M, 2) metres."""
    return _as_points(world_m, "world_m") @ anchor.world_axes_board + anchor.pivot_board_m


def pixel_to_world(camera: CameraModel, anchor: Anchor, pixels: np.ndarray) -> np.ndarray:
    """Image pixels (M, 2) to world metres (M, 2) in the swing plane."""
    return board_to_world(anchor, pixel_to_board(camera, pixels))


def world_to_pixel(camera: CameraModel, anchor: Anchor, world_m: np.ndarray) -> np.ndarray:
    """World metres (M, 2) in the swing plane to image pixels (M, 2)."""
    return board_to_pixel(camera, world_to_board(anchor, world_m))


def pivot_pixel(camera: CameraModel, anchor: Anchor) -> np.ndarray:
    """(2,) float64: the pivot O in the image, pixels."""
    return board_to_pixel(camera, anchor.pivot_board_m.reshape(1, 2))[0]


def pixel_size_m(camera: CameraModel, pixel: np.ndarray) -> float:
    """Metric size of one pixel at ``pixel`` (geometric mean of its two sides), metres."""
    centre = np.asarray(pixel, float).reshape(1, 2)
    corners = pixel_to_board(camera, centre + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    along_x = np.linalg.norm(corners[1] - corners[0])
    along_y = np.linalg.norm(corners[2] - corners[0])
    return float(math.sqrt(along_x * along_y))


def world_axes_from_pose(
    rotation: np.ndarray, translation_m: np.ndarray, camera_matrix: np.ndarray, origin_board_m: np.ndarray
) -> np.ndarray:
    """World x (board rows, to the image's right) and y (up the image) in board coordinates.

    The board's rows are horizontal; the sign of each axis is chosen from how
    it looks in the image at ``origin_board_m``, so "up" is up the image.
    (Which side the whip starts on is settled later: ``with_mirrored_x``.)
    """
    origin_cam = rotation @ np.r_[origin_board_m, 0.0] + np.asarray(translation_m, float).ravel()
    axes = np.eye(2)
    for index in range(2):
        direction_cam = rotation @ np.r_[axes[index], 0.0]
        # Image-plane direction of a small step along the axis (pinhole, first order).
        du = camera_matrix[0, 0] * (direction_cam[0] * origin_cam[2] - origin_cam[0] * direction_cam[2])
        dv = camera_matrix[1, 1] * (direction_cam[1] * origin_cam[2] - origin_cam[1] * direction_cam[2])
        if index == 0 and du < 0:
            axes[0] *= -1
        if index == 1 and dv > 0:  # image y grows downwards; world y must go up the image
            axes[1] *= -1
    return axes


# ---------------------------------------------------------------- camera.json


def _board_to_json(board: BoardSpec) -> dict[str, Any]:
    document: dict[str, Any] = {
        "pattern": board.pattern,
        "columns": board.columns,
        "rows": board.rows,
        "square_m": board.square_m,
        "pivot_board_m": None if board.pivot_board_m is None else list(board.pivot_board_m),
    }
    if board.dictionary is not None:
        document |= {"dictionary": board.dictionary, "marker_m": board.marker_m}
    return document


def _nan_to_none(array: np.ndarray) -> Any:
    """A nested list with NaN written as null (JSON has no NaN)."""
    values = np.asarray(array, dtype=object)
    values[np.isnan(np.asarray(array, float))] = None
    return values.tolist()


def _none_to_nan(value: Any) -> np.ndarray:
    return np.array(value, dtype=object).astype(float)  # None -> nan


def _uncertainty_to_json(camera: CameraModel) -> dict[str, Any] | None:
    u = camera.uncertainty
    if u is None:
        return None
    return {
        "sigma_px": dict(zip(("fx", "fy", "cx", "cy"), u.sigma_matrix_px.tolist(), strict=True)),
        "sigma_distortion": dict(zip(camera.distortion_names, u.sigma_distortion.tolist(), strict=True)),
        "noise_px": u.noise_px,
        "correlation": u.correlation.tolist(),
        "note": "standard deviations (1 sigma); the toolbox and whip calibrate print 3 sigma",
    }


def _selection_to_json(selection: ModelSelection | None) -> dict[str, Any] | None:
    if selection is None:
        return None
    return {
        "chosen": selection.chosen,
        "held_out_rms_px": dict(selection.held_out_rms_px),
        "training_rms_px": dict(selection.training_rms_px),
        "standard_error_px2": dict(selection.standard_error_px2),
        "folds": selection.folds,
        "reason": selection.reason,
    }


def _coverage_to_json(coverage: Coverage | None) -> dict[str, Any] | None:
    if coverage is None:
        return None
    return {
        "cell_px": coverage.cell_px,
        "counts": coverage.counts.tolist(),
        "views": coverage.views.tolist(),
        "mean_residual_px": _nan_to_none(np.round(coverage.mean_residual_px, 5)),
        "rms_residual_px": _nan_to_none(np.round(coverage.rms_residual_px, 5)),
    }


def _plane_to_json(plane: PlanePose) -> dict[str, Any]:
    document: dict[str, Any] = {
        "rotation": plane.rotation.tolist(),
        "translation_m": plane.translation_m.tolist(),
        "plane_rms_px": plane.plane_rms_px,
    }
    u = plane.uncertainty
    if u is not None:
        document["uncertainty"] = {
            "region": u.region,
            "radius_m": u.radius_m,
            "max_mm": u.max_mm,
            "median_mm": u.median_mm,
            "tip_mm": None if not math.isfinite(u.tip_mm) else u.tip_mm,
            "region_px": np.round(u.region_px, 2).tolist(),
            "note": "standard uncertainty (1 sigma) of a pixel mapped to the plane, millimetres",
        }
    return document


def camera_to_json(camera: CameraModel) -> dict[str, Any]:
    """The versioned ``camera.json`` document of a camera model."""
    document: dict[str, Any] = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "image_size": list(camera.image_size),
        "camera_matrix": camera.camera_matrix.tolist(),
        "distortion_model": camera.distortion_model,
        "distortion": dict(zip(camera.distortion_names, camera.distortion.tolist(), strict=True)),
        "rms_px": camera.rms_px,
        "per_view_rms_px": dict(camera.per_view_rms_px),
        "views_used": list(camera.views_used),
        "views_rejected": [{"name": name, "reason": reason} for name, reason in camera.views_rejected],
        "uncertainty": _uncertainty_to_json(camera),
        "model_selection": _selection_to_json(camera.model_selection),
        "coverage": _coverage_to_json(camera.coverage),
        "board": _board_to_json(camera.board),
        "plane": None,
        "plane_note": "no plane view: intrinsics only; add plane.png to map pixels to the swing plane",
    }
    if camera.plane is not None:
        document.pop("plane_note")
        document["plane"] = _plane_to_json(camera.plane)
    return document


def _get(
    document: dict, key: str, kind: type | tuple[type, ...], where: str = "", what: str = "camera.json"
) -> Any:
    if not isinstance(document, dict) or key not in document:
        raise CameraError(f"{what}: missing key {where}{key}")
    value = document[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise CameraError(f"{what}: {where}{key} has the wrong type ({type(value).__name__})")
    return value


def _check_schema(document: Any, schema: str, versions: tuple[int, ...], what: str, fix: str) -> None:
    if not isinstance(document, dict) or document.get("schema") != schema:
        raise CameraError(f"{what}: not a whip-pipeline document of this kind (expected schema {schema!r})")
    if document.get("version") not in versions:
        expected = " or ".join(str(v) for v in versions)
        raise CameraError(
            f"{what}: schema version {document.get('version')!r} is not supported "
            f"(expected {expected}); {fix}"
        )


def _board_from_json(board_doc: dict) -> BoardSpec:
    pivot = board_doc.get("pivot_board_m")
    marker = board_doc.get("marker_m")
    return BoardSpec(
        pattern=_get(board_doc, "pattern", str, "board."),
        columns=_get(board_doc, "columns", int, "board."),
        rows=_get(board_doc, "rows", int, "board."),
        square_m=float(_get(board_doc, "square_m", (int, float), "board.")),
        pivot_board_m=None if pivot is None else tuple(pivot),
        dictionary=board_doc.get("dictionary"),
        marker_m=None if marker is None else float(marker),
    )


def _distortion_from_json(document: dict) -> tuple[str, list[float]]:
    distortion_doc = _get(document, "distortion", dict)
    if document.get("version") == 2:
        model = DISTORTION_MODELS["k1k2p1p2k3"]
    else:
        name = _get(document, "distortion_model", str)
        if name not in DISTORTION_MODELS:
            raise CameraError(
                f"camera.json: distortion_model: expected one of {', '.join(DISTORTION_MODELS)}, got {name!r}"
            )
        model = DISTORTION_MODELS[name]
    values = [float(_get(distortion_doc, k, (int, float), "distortion.")) for k in model.coefficients]
    return model.name, values


def _uncertainty_from_json(doc: dict | None, names: tuple[str, ...]) -> IntrinsicsUncertainty | None:
    if doc is None:
        return None
    sigma = _get(doc, "sigma_px", dict, "uncertainty.")
    sigma_distortion = _get(doc, "sigma_distortion", dict, "uncertainty.")
    return IntrinsicsUncertainty(
        sigma_matrix_px=np.array([float(sigma[k]) for k in ("fx", "fy", "cx", "cy")]),
        sigma_distortion=np.array([float(sigma_distortion[k]) for k in names]),
        noise_px=float(_get(doc, "noise_px", (int, float), "uncertainty.")),
        correlation=np.array(_get(doc, "correlation", list, "uncertainty."), float),
    )


def _selection_from_json(doc: dict | None) -> ModelSelection | None:
    if doc is None:
        return None
    return ModelSelection(
        chosen=_get(doc, "chosen", str, "model_selection."),
        held_out_rms_px={str(k): float(v) for k, v in _get(doc, "held_out_rms_px", dict).items()},
        training_rms_px={str(k): float(v) for k, v in _get(doc, "training_rms_px", dict).items()},
        standard_error_px2={str(k): float(v) for k, v in _get(doc, "standard_error_px2", dict).items()},
        folds=int(_get(doc, "folds", int, "model_selection.")),
        reason=str(doc.get("reason", "")),
    )


def _coverage_from_json(doc: dict | None) -> Coverage | None:
    if doc is None:
        return None
    return Coverage(
        cell_px=float(_get(doc, "cell_px", (int, float), "coverage.")),
        counts=np.array(_get(doc, "counts", list, "coverage."), np.int64),
        mean_residual_px=_none_to_nan(_get(doc, "mean_residual_px", list, "coverage.")),
        rms_residual_px=_none_to_nan(_get(doc, "rms_residual_px", list, "coverage.")),
        views=np.array(_get(doc, "views", list, "coverage."), np.int64),
    )


def _plane_from_json(plane_doc: dict | None) -> PlanePose | None:
    if plane_doc is None:
        return None
    u = plane_doc.get("uncertainty")
    uncertainty = None
    if u is not None:
        tip = u.get("tip_mm")
        uncertainty = PlaneUncertainty(
            region=str(_get(u, "region", str, "plane.uncertainty.")),
            radius_m=float(_get(u, "radius_m", (int, float), "plane.uncertainty.")),
            max_mm=float(_get(u, "max_mm", (int, float), "plane.uncertainty.")),
            median_mm=float(_get(u, "median_mm", (int, float), "plane.uncertainty.")),
            tip_mm=math.nan if tip is None else float(tip),
            region_px=np.array(_get(u, "region_px", list, "plane.uncertainty."), float).reshape(-1, 2),
        )
    return PlanePose(
        rotation=np.array(_get(plane_doc, "rotation", list, "plane."), float),
        translation_m=np.array(_get(plane_doc, "translation_m", list, "plane."), float),
        plane_rms_px=float(_get(plane_doc, "plane_rms_px", (int, float), "plane.")),
        uncertainty=uncertainty,
    )


def camera_from_json(document: Any) -> CameraModel:
    """Rebuild a camera model from ``camera.json`` (schema version 3, or 2), checking the schema.

    Raises
    ------
    CameraError
        Naming the first key that is missing or malformed.
    """
    _check_schema(document, SCHEMA, READABLE_VERSIONS, "camera.json", "recalibrate with this version of whip")
    try:
        board = _board_from_json(_get(document, "board", dict))
        model, distortion = _distortion_from_json(document)
        names = DISTORTION_MODELS[model].coefficients
        return CameraModel(
            image_size=tuple(_get(document, "image_size", list)),
            camera_matrix=np.array(_get(document, "camera_matrix", list), float),
            distortion=np.array(distortion),
            rms_px=float(_get(document, "rms_px", (int, float))),
            board=board,
            per_view_rms_px={str(k): float(v) for k, v in _get(document, "per_view_rms_px", dict).items()},
            views_used=tuple(_get(document, "views_used", list)),
            views_rejected=tuple((r["name"], r["reason"]) for r in _get(document, "views_rejected", list)),
            plane=_plane_from_json(document.get("plane")),
            distortion_model=model,
            uncertainty=_uncertainty_from_json(document.get("uncertainty"), names),
            model_selection=_selection_from_json(document.get("model_selection")),
            coverage=_coverage_from_json(document.get("coverage")),
        )
    except (ValueError, TypeError, KeyError, BoardError, RecordError) as error:
        raise CameraError(f"camera.json: malformed value ({error})") from error


# ---------------------------------------------------------------- anchor.json


def anchor_to_json(anchor: Anchor, camera: CameraModel) -> dict[str, Any]:
    """The versioned ``anchor.json`` document, with the pivot's pixel and the pixel size there."""
    pivot_px = pivot_pixel(camera, anchor)
    sigma_px = anchor.pivot_sigma_px
    pixel_m = pixel_size_m(camera, pivot_px)
    return {
        "schema": ANCHOR_SCHEMA,
        "version": ANCHOR_SCHEMA_VERSION,
        "pivot_board_m": anchor.pivot_board_m.tolist(),
        "world_x_in_board": anchor.world_axes_board[0].tolist(),
        "world_y_in_board": anchor.world_axes_board[1].tolist(),
        "source": anchor.source,
        "pivot_px": pivot_px.tolist(),
        "pivot_sigma_px": sigma_px,
        "pivot_sigma_mm": None if sigma_px is None else 1000.0 * sigma_px * pixel_m,
        "pixel_size_at_pivot_m": pixel_m,
    }


def anchor_from_json(document: Any) -> Anchor:
    """Rebuild an anchor from ``anchor.json``.

    Raises
    ------
    CameraError
        Naming the first key that is missing or malformed.
    """
    what = "anchor.json"
    _check_schema(document, ANCHOR_SCHEMA, (ANCHOR_SCHEMA_VERSION,), what, "re-run whip track")
    sigma = document.get("pivot_sigma_px")
    try:
        return Anchor(
            pivot_board_m=np.array(_get(document, "pivot_board_m", list, what=what), float),
            world_axes_board=np.array(
                [
                    _get(document, "world_x_in_board", list, what=what),
                    _get(document, "world_y_in_board", list, what=what),
                ],
                float,
            ),
            source=_get(document, "source", str, what=what),
            pivot_sigma_px=None if sigma is None else float(sigma),
        )
    except (ValueError, TypeError) as error:
        raise CameraError(f"{what}: malformed value ({error})") from error
