"""Camera maths: the camera model, pixel <-> swing-plane mapping, camera.json.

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
    Origin at the pivot O, in the swing plane, metres; x along the board's
    rows (horizontal) pointing to the image's right, y up (the in-plane
    direction that points up the image). The tracking stage may mirror x so
    that it points towards the side the whip starts on.

``pixel_to_world`` undistorts (iterated to a 1e-12 px reprojection
change), casts the ray and intersects it with the plane;
``world_to_pixel`` projects with the full distortion model. The two are
inverses of each other to far below a micrometre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import cv2
import numpy as np

from pipeline.errors import PipelineError
from pipeline.records import frozen_array

SCHEMA = "whip-pipeline/camera"
SCHEMA_VERSION = 1

PatternKind = Literal["chessboard", "circles-asymmetric"]
PivotSource = Literal["board", "track"]

# Iterate the undistortion to convergence (OpenCV's default stops after 5 iterations).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


class CameraError(PipelineError):
    """A camera model is missing, malformed or unusable for the request."""


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes
    ----------
    pattern : {"chessboard", "circles-asymmetric"}
    columns, rows : int
        Inner corners (chessboard) or circles (asymmetric grid) per row and
        per column, as OpenCV's ``patternSize = (columns, rows)``.
    square_m : float
        Chessboard square side; for the asymmetric grid, OpenCV's spacing
        unit (circle centres in one row are ``2 * square_m`` apart, rows are
        ``square_m`` apart), metres.
    pivot_board_m : (2,) tuple of float, optional
        The pivot O in the plane board's frame, metres.
    """

    pattern: PatternKind
    columns: int
    rows: int
    square_m: float
    pivot_board_m: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.pattern not in ("chessboard", "circles-asymmetric"):
            raise CameraError(f"pattern: expected 'chessboard' or 'circles-asymmetric', got {self.pattern!r}")
        for name in ("columns", "rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 2:
                raise CameraError(f"{name}: expected an integer >= 2, got {value!r}")
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            raise CameraError(f"square size: expected a positive length, got {self.square_m!r}")
        if self.pivot_board_m is not None:
            pivot = tuple(float(v) for v in self.pivot_board_m)
            if len(pivot) != 2 or not all(math.isfinite(v) for v in pivot):
                raise CameraError(f"pivot: expected two finite numbers, got {self.pivot_board_m!r}")
            object.__setattr__(self, "pivot_board_m", pivot)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's ``(points per row, points per column)``."""
        return (self.columns, self.rows)

    def object_points_m(self) -> np.ndarray:
        """(rows * columns, 3) float32 board points in OpenCV's detection order, metres."""
        row, column = np.mgrid[0 : self.rows, 0 : self.columns]
        if self.pattern == "chessboard":
            x, y = column * self.square_m, row * self.square_m
        else:
            x, y = (2 * column + row % 2) * self.square_m, row * self.square_m
        points = np.zeros((self.rows * self.columns, 3), np.float32)
        points[:, 0], points[:, 1] = x.ravel(), y.ravel()
        return points


@dataclass(frozen=True, eq=False)
class PlanePose:
    """Pose of the swing plane and the world frame in it.

    Attributes
    ----------
    rotation : (3, 3) float64
        Board-to-camera rotation R (X_cam = R X_board + t).
    translation_m : (3,) float64
        Board-to-camera translation t, metres.
    world_axes_board : (2, 2) float64
        Rows are the world x and y unit vectors in board (x, y) coordinates.
    pivot_board_m : (2,) float64 or None
        World origin in board coordinates; None until the pivot is known.
    pivot_source : {"board", "track"}
        Where the pivot came from: ``board.toml`` or the tracking stage.
    plane_rms_px : float
        Reprojection RMS of the plane view, pixels.
    """

    rotation: np.ndarray
    translation_m: np.ndarray
    world_axes_board: np.ndarray
    pivot_board_m: np.ndarray | None
    pivot_source: PivotSource
    plane_rms_px: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", frozen_array("rotation", self.rotation, (3, 3)))
        object.__setattr__(self, "translation_m", frozen_array("translation_m", self.translation_m, (3,)))
        object.__setattr__(
            self, "world_axes_board", frozen_array("world_axes_board", self.world_axes_board, (2, 2))
        )
        if self.pivot_board_m is not None:
            object.__setattr__(self, "pivot_board_m", frozen_array("pivot_board_m", self.pivot_board_m, (2,)))
        if self.pivot_source not in ("board", "track"):
            raise CameraError(f"pivot_source: expected 'board' or 'track', got {self.pivot_source!r}")


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics, lens distortion and (optionally) the swing plane.

    Attributes
    ----------
    image_size : (width, height) tuple of int, pixels
    camera_matrix : (3, 3) float64
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
    distortion : (5,) float64
        k1, k2, p1, p2, k3 (OpenCV's model).
    rms_px : float
        Overall reprojection RMS of the intrinsic calibration, pixels.
    per_view_rms_px : dict of str to float
    views_used : tuple of str
    views_rejected : tuple of (str, str)
        File name and the reason it was rejected.
    board : BoardSpec
    plane : PlanePose or None
        None when no plane view was given: intrinsics only.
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

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_matrix", frozen_array("camera_matrix", self.camera_matrix, (3, 3)))
        object.__setattr__(self, "distortion", frozen_array("distortion", self.distortion, (5,)))
        width, height = (int(v) for v in self.image_size)
        if width < 1 or height < 1:
            raise CameraError(f"image_size: expected positive width and height, got {self.image_size!r}")
        object.__setattr__(self, "image_size", (width, height))

    def require_plane(self) -> PlanePose:
        """The plane pose, or a clear error saying which photo to add."""
        if self.plane is None:
            raise CameraError(
                "the camera model has intrinsics only: add plane.png (one photo of the board lying flat "
                "in the swing plane, rows horizontal) to the calibration folder and run whip calibrate again"
            )
        return self.plane

    def require_pivot(self) -> tuple[PlanePose, np.ndarray]:
        plane = self.require_plane()
        if plane.pivot_board_m is None:
            raise CameraError(
                "the pivot O is not known yet: give pivot_mm in board.toml or locate it by tracking"
            )
        return plane, plane.pivot_board_m

    def with_pivot(self, pivot_board_m: np.ndarray, source: PivotSource) -> CameraModel:
        """A copy whose world origin is ``pivot_board_m`` (board frame, metres)."""
        plane = replace(
            self.require_plane(), pivot_board_m=np.asarray(pivot_board_m, float), pivot_source=source
        )
        return replace(self, plane=plane)

    def with_mirrored_x(self) -> CameraModel:
        """A copy whose world x axis points the other way (y stays up)."""
        plane = self.require_plane()
        axes = plane.world_axes_board.copy()
        axes[0] *= -1
        return replace(self, plane=replace(plane, world_axes_board=axes))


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
    normal = plane.rotation[:, 2]
    along = rays @ normal
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = (normal @ plane.translation_m) / np.where(np.abs(along) > 1e-12, along, np.nan)
    scale[~(scale > 0)] = np.nan
    points_board = (rays * scale[:, None] - plane.translation_m) @ plane.rotation
    return points_board[:, :2]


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


def board_to_world(camera: CameraModel, board_m: np.ndarray) -> np.ndarray:
    """Board (M, 2) metres to world (M, 2) metres (origin O, x horizontal, y up)."""
    plane, pivot = camera.require_pivot()
    return (_as_points(board_m, "board_m") - pivot) @ plane.world_axes_board.T


def world_to_board(camera: CameraModel, world_m: np.ndarray) -> np.ndarray:
    """World (M, 2) metres to board (M, 2) metres."""
    plane, pivot = camera.require_pivot()
    return _as_points(world_m, "world_m") @ plane.world_axes_board + pivot


def pixel_to_world(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """Image pixels (M, 2) to world metres (M, 2) in the swing plane."""
    return board_to_world(camera, pixel_to_board(camera, pixels))


def world_to_pixel(camera: CameraModel, world_m: np.ndarray) -> np.ndarray:
    """World metres (M, 2) in the swing plane to image pixels (M, 2)."""
    return board_to_pixel(camera, world_to_board(camera, world_m))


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


def camera_to_json(camera: CameraModel) -> dict[str, Any]:
    """The versioned ``camera.json`` document of a camera model."""
    board = camera.board
    document: dict[str, Any] = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "image_size": list(camera.image_size),
        "camera_matrix": camera.camera_matrix.tolist(),
        "distortion": dict(zip(("k1", "k2", "p1", "p2", "k3"), camera.distortion.tolist(), strict=True)),
        "rms_px": camera.rms_px,
        "per_view_rms_px": dict(camera.per_view_rms_px),
        "views_used": list(camera.views_used),
        "views_rejected": [{"name": name, "reason": reason} for name, reason in camera.views_rejected],
        "board": {
            "pattern": board.pattern,
            "columns": board.columns,
            "rows": board.rows,
            "square_m": board.square_m,
            "pivot_board_m": None if board.pivot_board_m is None else list(board.pivot_board_m),
        },
        "plane": None,
        "plane_note": "no plane view: intrinsics only; add plane.png to map pixels to the swing plane",
    }
    if camera.plane is not None:
        plane = camera.plane
        document.pop("plane_note")
        pivot_px = None
        pixel_size = None
        if plane.pivot_board_m is not None:
            pivot_px = board_to_pixel(camera, plane.pivot_board_m.reshape(1, 2))[0].tolist()
            pixel_size = pixel_size_m(camera, np.asarray(pivot_px))
        document["plane"] = {
            "rotation": plane.rotation.tolist(),
            "translation_m": plane.translation_m.tolist(),
            "world_x_in_board": plane.world_axes_board[0].tolist(),
            "world_y_in_board": plane.world_axes_board[1].tolist(),
            "pivot_board_m": None if plane.pivot_board_m is None else plane.pivot_board_m.tolist(),
            "pivot_source": plane.pivot_source,
            "pivot_px": pivot_px,
            "pixel_size_at_pivot_m": pixel_size,
            "plane_rms_px": plane.plane_rms_px,
        }
    return document


def _get(document: dict, key: str, kind: type | tuple[type, ...], where: str = "") -> Any:
    if not isinstance(document, dict) or key not in document:
        raise CameraError(f"camera.json: missing key {where}{key}")
    value = document[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise CameraError(f"camera.json: {where}{key} has the wrong type ({type(value).__name__})")
    return value


def camera_from_json(document: Any) -> CameraModel:
    """Rebuild a camera model from ``camera.json``, checking the schema.

    Raises
    ------
    CameraError
        Naming the first key that is missing or malformed.
    """
    if not isinstance(document, dict) or document.get("schema") != SCHEMA:
        raise CameraError(f"camera.json: not a whip-pipeline camera model (expected schema {SCHEMA!r})")
    if document.get("version") != SCHEMA_VERSION:
        raise CameraError(
            f"camera.json: schema version {document.get('version')!r} is not supported "
            f"(expected {SCHEMA_VERSION}); recalibrate with this version of whip"
        )
    try:
        board_doc = _get(document, "board", dict)
        pivot = board_doc.get("pivot_board_m")
        board = BoardSpec(
            pattern=_get(board_doc, "pattern", str, "board."),
            columns=_get(board_doc, "columns", int, "board."),
            rows=_get(board_doc, "rows", int, "board."),
            square_m=float(_get(board_doc, "square_m", (int, float), "board.")),
            pivot_board_m=None if pivot is None else tuple(pivot),
        )
        distortion_doc = _get(document, "distortion", dict)
        distortion = [
            float(_get(distortion_doc, k, (int, float), "distortion."))
            for k in ("k1", "k2", "p1", "p2", "k3")
        ]
        plane_doc = document.get("plane")
        plane = None
        if plane_doc is not None:
            pivot_plane = plane_doc.get("pivot_board_m")
            plane = PlanePose(
                rotation=np.array(_get(plane_doc, "rotation", list, "plane."), float),
                translation_m=np.array(_get(plane_doc, "translation_m", list, "plane."), float),
                world_axes_board=np.array(
                    [
                        _get(plane_doc, "world_x_in_board", list, "plane."),
                        _get(plane_doc, "world_y_in_board", list, "plane."),
                    ],
                    float,
                ),
                pivot_board_m=None if pivot_plane is None else np.array(pivot_plane, float),
                pivot_source=_get(plane_doc, "pivot_source", str, "plane."),
                plane_rms_px=float(_get(plane_doc, "plane_rms_px", (int, float), "plane.")),
            )
        return CameraModel(
            image_size=tuple(_get(document, "image_size", list)),
            camera_matrix=np.array(_get(document, "camera_matrix", list), float),
            distortion=np.array(distortion),
            rms_px=float(_get(document, "rms_px", (int, float))),
            board=board,
            per_view_rms_px={str(k): float(v) for k, v in _get(document, "per_view_rms_px", dict).items()},
            views_used=tuple(_get(document, "views_used", list)),
            views_rejected=tuple((r["name"], r["reason"]) for r in _get(document, "views_rejected", list)),
            plane=plane,
        )
    except (ValueError, TypeError, KeyError) as error:
        raise CameraError(f"camera.json: malformed value ({error})") from error
