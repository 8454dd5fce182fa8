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
from pipeline.errors import PipelineError
from pipeline.records import frozen_array

SCHEMA = "whip-pipeline/camera"
SCHEMA_VERSION = 2  # 2: the world frame (pivot, x direction) moved to anchor.json
ANCHOR_SCHEMA = "whip-pipeline/anchor"
ANCHOR_SCHEMA_VERSION = 1

AnchorSource = Literal["board", "silhouette", "motion"]

# Iterate the undistortion to convergence (OpenCV's default stops after 5 iterations).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


class CameraError(PipelineError):
    """A camera model is missing, malformed or unusable for the request."""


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
    """

    rotation: np.ndarray
    translation_m: np.ndarray
    plane_rms_px: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", frozen_array("rotation", self.rotation, (3, 3)))
        object.__setattr__(self, "translation_m", frozen_array("translation_m", self.translation_m, (3,)))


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
    board : BoardSpec
    per_view_rms_px : dict of str to float
    views_used : tuple of str
    views_rejected : tuple of (str, str)
        File name and the reason it was rejected.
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
        document.pop("plane_note")
        document["plane"] = {
            "rotation": camera.plane.rotation.tolist(),
            "translation_m": camera.plane.translation_m.tolist(),
            "plane_rms_px": camera.plane.plane_rms_px,
        }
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


def _check_schema(document: Any, schema: str, version: int, what: str, fix: str) -> None:
    if not isinstance(document, dict) or document.get("schema") != schema:
        raise CameraError(f"{what}: not a whip-pipeline document of this kind (expected schema {schema!r})")
    if document.get("version") != version:
        raise CameraError(
            f"{what}: schema version {document.get('version')!r} is not supported (expected {version}); {fix}"
        )


def camera_from_json(document: Any) -> CameraModel:
    """Rebuild a camera model from ``camera.json``, checking the schema.

    Raises
    ------
    CameraError
        Naming the first key that is missing or malformed.
    """
    _check_schema(document, SCHEMA, SCHEMA_VERSION, "camera.json", "recalibrate with this version of whip")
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
            plane = PlanePose(
                rotation=np.array(_get(plane_doc, "rotation", list, "plane."), float),
                translation_m=np.array(_get(plane_doc, "translation_m", list, "plane."), float),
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
    except (ValueError, TypeError, KeyError, BoardError) as error:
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
    _check_schema(document, ANCHOR_SCHEMA, ANCHOR_SCHEMA_VERSION, what, "re-run whip track")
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
