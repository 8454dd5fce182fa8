"""Whip scenes rendered through a known camera (ground truth for tracking's and the pipeline's tests).

Rendering maps every output (sub-)pixel through the inverse camera to the
swing plane (undistort, cast the ray, intersect), so lens distortion and
perspective are exact rather than drawn approximately in the image. A whip
video is a rod of the spec's diameter over a textured, unevenly lit,
cluttered background (or a photograph), with the pivot hardware (a hub, and a
driven base's arm), a support under the tip that is removed at release,
motion blur over the exposure, sensor noise and brightness flicker.
Everything is deterministic from a seed; writing the frames to disk is the
jobs' work. Calibration boards are rendered by :mod:`pipeline.board_scenes`.
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from pipeline.board_scenes import SceneError, rotation_from_euler
from pipeline.boards import BoardSpec
from pipeline.camera import (
    Anchor,
    CameraModel,
    PlanePose,
    board_anchor,
    pixel_to_world,
    world_to_pixel,
)
from pipeline.config import WhipSpec
from pipeline.records import StationTracks, default_station_s_m
from pipeline.reference import ReferenceMotion, stations_from_nodes
from pipeline.tables import station_table

# ---------------------------------------------------------------- whip scenes


# A large plane board keeps the pixel-to-plane map accurate over the whole
# 2 m swing region (see tests/unit/test_calibrate.py).
SCENE_BOARD = BoardSpec("chessboard", 11, 7, 0.1, pivot_board_m=(0.5, -0.1))
SCENE_FOCAL_PX_PER_WIDTH = 1000.0 / 1280.0
SCENE_DISTORTION = np.array([-0.18, 0.07, 0.0008, -0.0004, 0.0])


def scene_camera(*, image_size: tuple[int, int] = (1280, 720), distance_m: float = 2.1) -> CameraModel:
    """The truth camera of the synthetic scenes: a mildly distorted lens facing the swing plane.

    Parameters
    ----------
    image_size : (width, height), pixels
    distance_m : float
        Camera-to-plane distance; 2.1 m frames the whole swing (x in [-1, 1] m,
        y in [-1.05, 0] m) at 1280x720; about 1.5 m lets the tip leave the frame.
    """
    width, height = image_size
    focal = SCENE_FOCAL_PX_PER_WIDTH * width
    matrix = np.array(
        [[focal, 0.0, width / 2 + 5.0], [0.0, focal * 1.003, height / 2 + 2.0], [0.0, 0.0, 1.0]]
    )
    rotation = rotation_from_euler(0.05, -0.08, 0.0)
    # Keep the pivot at the same place in the image whatever the distance.
    translation = np.array([-0.5, -0.45, 2.6]) * distance_m / 2.6
    plane = PlanePose(rotation=rotation, translation_m=translation, plane_rms_px=0.0)
    return CameraModel(
        image_size=(width, height),
        camera_matrix=matrix,
        distortion=SCENE_DISTORTION,
        rms_px=0.0,
        board=SCENE_BOARD,
        plane=plane,
    )


def scene_anchor(camera: CameraModel) -> Anchor:
    """The truth anchor of a scene camera: the pivot where its board says, x to the image's right."""
    anchor = board_anchor(camera)
    if anchor is None:
        raise SceneError("the scene camera's board gives no pivot")
    return anchor


WALL_PHOTOS = ("brick", "grass", "gravel", "coffee", "astronaut", "rocket", "chelsea", "camera")
"""Photographs shipped with scikit-image that can be the wall behind the whip (``SceneParams.wall``)."""
WALLS = ("smooth", *WALL_PHOTOS)
# The smear of a long exposure is sampled at most this far apart at the fastest node: coverage ramps one
# pixel wide (the box filter of the rod's edge) shifted by one pixel sum to a constant, so the smear has
# no ripple between sub-samples.
SMEAR_STEP_PX = 1.0
MAX_BLUR_SAMPLES = 256


@dataclass(frozen=True)
class SceneParams:
    """How a whip video looks.

    Attributes
    ----------
    fps : float
        Frames per second.
    still_frames : int
        Frames before release (the tip rests on a support).
    release_phase : float
        Release instant after the start of frame ``still_frames``'s interval,
        as a fraction of a frame (0..1): truth is not frame-aligned.
    exposure_s : float
        Shutter time; motion blur integrates over it (centred on each frame's time).
    blur_samples : int
        Fewest whip positions averaged over the exposure; more are taken
        where the whip moves farther than SMEAR_STEP_PX between them, so a
        long exposure gives a continuous smear.
    noise_sigma : float
        Gaussian sensor noise, grey levels (0..255).
    flicker : float
        Standard deviation of the per-frame brightness gain (relative).
    whip_bgr : (3,) int
        Colour of the whip, BGR 0..255.
    occluder_s : (start, end) or None
        Seconds after release during which a pole sweeps across the image.
    hub_radius_m : float
        Radius of a disc (a bearing housing or clamp) in front of the pivot
        that hides the whip's base, metres; 0 for none (the bare bolt, behind the whip).
    hub_bgr : (3,) int
        Colour of the hub, BGR.
    hub_arm_m : float
        Width of a dark arm painted on the hub from its centre to its rim, opposite the
        whip's root, that turns with a driven base (:func:`render_whip_video`'s ``hub_angle``),
        metres; 0 for none. The footage's measure of the drive (:mod:`pipeline.hub`).
    wall : str
        "smooth" (lit noise with shelves, boxes and cables) or one of
        :data:`WALL_PHOTOS`: a scikit-image photograph tiled over the wall.
    wall_range : (low, high)
        Grey levels the photograph is mapped into (so the whip contrasts with
        it, lighter or darker); the smooth wall ignores it.
    wall_scale : float
        Magnification of the photograph before it is tiled.
    band_m : (low, high) or None
        Heights (world y, metres) between which a horizontal band of the wall
        is painted nearly the whip's own colour (as seen, after the lighting):
        the whip hanging across it all but vanishes there (a photograph's
        face or a mount's edge of the whip's colour). None for no band.
    band_mix : float
        How far (0..1) the band's colour is moved from the wall's to the whip's.
    seed : int
    """

    fps: float = 240.0
    still_frames: int = 12
    release_phase: float = 0.4
    exposure_s: float = 1.0 / 1000.0
    blur_samples: int = 6
    noise_sigma: float = 2.0
    flicker: float = 0.015
    whip_bgr: tuple[int, int, int] = (40, 70, 205)
    occluder_s: tuple[float, float] | None = None
    hub_radius_m: float = 0.0
    hub_bgr: tuple[int, int, int] = (150, 150, 155)
    hub_arm_m: float = 0.0
    wall: str = "smooth"
    wall_range: tuple[float, float] = (90.0, 235.0)
    wall_scale: float = 1.0
    band_m: tuple[float, float] | None = None
    band_mix: float = 0.9
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.fps > 0 and self.still_frames >= 1 and 0.0 <= self.release_phase < 1.0):
            raise SceneError("scene: expected fps > 0, still_frames >= 1 and 0 <= release_phase < 1")
        if not (0.0 < self.exposure_s <= 1.0 / self.fps and self.blur_samples >= 1):
            raise SceneError("scene: expected 0 < exposure_s <= 1/fps and blur_samples >= 1")
        if self.wall not in WALLS:
            raise SceneError(f"scene: wall must be one of {', '.join(WALLS)}, got {self.wall!r}")
        low, high = self.wall_range
        if not (0.0 <= low < high <= 255.0 and self.wall_scale > 0 and self.hub_radius_m >= 0):
            raise SceneError(
                "scene: expected 0 <= wall_range low < high <= 255, wall_scale > 0, hub_radius_m >= 0"
            )
        if not (0.0 <= self.hub_arm_m < self.hub_radius_m or self.hub_arm_m == 0.0):
            raise SceneError("scene: expected 0 <= hub_arm_m < hub_radius_m (the arm is painted on the hub)")
        if self.band_m is not None and not (self.band_m[0] < self.band_m[1] and 0.0 <= self.band_mix <= 1.0):
            raise SceneError("scene: expected band_m = (low, high) with low < high, and 0 <= band_mix <= 1")


def frame_times_s(params: SceneParams, duration_s: float) -> np.ndarray:
    """Exposure-centre time of every frame, seconds from release, (F,) float64."""
    count = params.still_frames + int(np.floor(duration_s * params.fps))
    return (np.arange(count) - params.still_frames - params.release_phase + 0.5) / params.fps


def release_frame(params: SceneParams) -> int:
    """Index of the first frame whose exposure centre is at or after release."""
    return params.still_frames + (1 if params.release_phase > 0.5 else 0)


def _plane_map(camera: CameraModel, anchor: Anchor) -> np.ndarray:
    """Every pixel's point in the swing plane, (H, W, 2) metres (NaN off the plane), read-only.

    Remembered for the last few cameras (by their pickled bytes, a few kilobytes): undistorting every
    pixel costs about a second, and a study or a test renders many videos through one camera.
    """
    key = hashlib.sha256(pickle.dumps((camera, anchor))).hexdigest()
    found = _PLANE_MAPS.get(key)
    if found is None:
        width, height = camera.image_size
        rows, columns = np.mgrid[0:height, 0:width]
        pixels = np.c_[columns.ravel(), rows.ravel()].astype(np.float64)
        found = pixel_to_world(camera, anchor, pixels).reshape(height, width, 2)
        found.setflags(write=False)
        if len(_PLANE_MAPS) >= PLANE_MAPS_KEPT:
            _PLANE_MAPS.pop(next(iter(_PLANE_MAPS)))  # the oldest
        _PLANE_MAPS[key] = found
    return found


PLANE_MAPS_KEPT = 4  # 15 MB each at 1280x720
_PLANE_MAPS: dict[str, np.ndarray] = {}


class _Scene:
    """Per-pixel plane coordinates, the static background and the hub, computed once."""

    def __init__(
        self,
        camera: CameraModel,
        anchor: Anchor,
        spec: WhipSpec,
        params: SceneParams,
        rng: np.random.Generator,
    ):
        self.world_m = _plane_map(camera, anchor)
        self.anchor = anchor
        step = np.linalg.norm(np.diff(self.world_m, axis=1), axis=-1)
        self.pixel_m = float(np.nanmedian(step))
        self.camera, self.spec, self.params = camera, spec, params
        self.background = _background(self.world_m, spec, params, rng)
        self.support = _support_mask(self.world_m, spec)
        self.hub = _hub_coverage(self.world_m, params.hub_radius_m, self.pixel_m)

    def blur_offsets_s(self, motion: ReferenceMotion, t_s: float) -> np.ndarray:
        """Sub-sample times (B,) about ``t_s``, seconds: at least ``blur_samples``, and dense enough
        that no node moves more than SMEAR_STEP_PX between two of them."""
        params = self.params
        coarse = (np.linspace(-0.5, 0.5, 2 * params.blur_samples + 1)) * params.exposure_s
        nodes = whip_positions(motion, t_s + coarse)
        travel_px = np.linalg.norm(np.diff(nodes, axis=0), axis=-1).sum(axis=0).max() / self.pixel_m
        count = int(np.clip(np.ceil(travel_px / SMEAR_STEP_PX), params.blur_samples, MAX_BLUR_SAMPLES))
        return ((np.arange(count) + 0.5) / count - 0.5) * params.exposure_s

    def whip_coverage(self, nodes_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels the whip covers, averaged over blur samples ``nodes_m`` (B, M, 2).

        Returns
        -------
        rows, columns : (P,) int
        coverage : (P,) float32, 0..1
        """
        height, width = self.world_m.shape[:2]
        radius_px = self.spec.radius_m / self.pixel_m
        rounded = self.spec.tip_shape == "rounded"
        thickness = int(2 * radius_px + 8)
        pixels = [world_to_pixel(self.camera, self.anchor, nodes) for nodes in nodes_m]
        finite = np.concatenate([p[np.all(np.isfinite(p), axis=1)] for p in pixels])
        if finite.size == 0:
            return np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32)
        # Work in the box around every sub-sample's whip, one band of candidate pixels per sub-sample.
        x0, y0 = np.maximum(np.floor(finite.min(axis=0)).astype(int) - thickness, 0)
        x1, y1 = np.minimum(np.ceil(finite.max(axis=0)).astype(int) + thickness + 1, (width, height))
        total = np.zeros((y1 - y0, x1 - x0), np.float32)
        band = np.zeros_like(total, dtype=np.uint8)
        for nodes, nodes_px in zip(nodes_m, pixels, strict=True):
            band[:] = 0
            keep = np.all(np.isfinite(nodes_px), axis=1)
            shifted = np.round((nodes_px[keep] - (x0, y0)) * 4).astype(np.int32)
            cv2.polylines(band, [shifted], False, 1, thickness=thickness, shift=2)
            rows, columns = np.nonzero(band)
            points = self.world_m[rows + y0, columns + x0]
            inside = np.all(np.isfinite(points), axis=1)
            rows, columns, points = rows[inside], columns[inside], points[inside]
            distance = _distance_to_polyline(points, nodes, rounded_end=rounded)
            # Box-filter coverage of a pixel by the rod's edge, to first order.
            total[rows, columns] += np.clip((self.spec.radius_m - distance) / self.pixel_m + 0.5, 0.0, 1.0)
        rows, columns = np.nonzero(total)
        return rows + y0, columns + x0, (total[rows, columns] / len(nodes_m)).astype(np.float32)


def _distance_to_polyline(points: np.ndarray, nodes: np.ndarray, *, rounded_end: bool = False) -> np.ndarray:
    """Distance (P,) from points (P, 2) to the polyline through nodes (M, 2).

    Exact: the nearest point of the polyline lies on a segment next to one of
    the few nodes nearest the point, so only those segments are measured.
    The base is cut flat: nothing lies beyond the first node; so is the tip
    unless ``rounded_end``, where beyond the last node the distance is to
    that node (a hemispherical cap).
    """
    nearest = min(4, len(nodes))
    _, node_index = cKDTree(nodes).query(points, k=nearest)
    node_index = node_index.reshape(len(points), nearest)
    segment = np.concatenate([node_index - 1, node_index], axis=1).clip(0, len(nodes) - 2)
    # Each segment's direction and squared length once, gathered per candidate; x and y apart, the
    # same floating-point operations in the same order as summing the last axis (bit for bit), without
    # (P, 8, 2) temporaries: the renderer's largest cost.
    directions = nodes[1:] - nodes[:-1]
    lengths2 = np.maximum(directions[:, 0] ** 2 + directions[:, 1] ** 2, 1e-18)
    start, length2 = nodes[segment], lengths2[segment]
    dx, dy = directions[segment, 0], directions[segment, 1]
    rx, ry = points[:, None, 0] - start[..., 0], points[:, None, 1] - start[..., 1]
    along_raw = (rx * dx + ry * dy) / length2
    along = np.clip(along_raw, 0.0, 1.0)
    ox, oy = rx - along * dx, ry - along * dy
    squared = ox * ox + oy * oy
    beyond = (segment == 0) & (along_raw < 0.0)
    if not rounded_end:
        beyond |= (segment == len(nodes) - 2) & (along_raw > 1.0)
    squared[beyond] = np.inf
    return np.sqrt(np.min(squared, axis=1))


def _smooth_noise(shape: tuple[int, int], sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    field = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma_px)
    return (field - field.mean()) / (field.std() + 1e-12)


def _background(
    world_m: np.ndarray, spec: WhipSpec, params: SceneParams, rng: np.random.Generator
) -> np.ndarray:
    """The wall (smooth or a photograph) with the pivot bracket, unevenly lit, (H, W, 3) float 0..255."""
    height, width = world_m.shape[:2]
    if params.wall == "smooth":
        image = _smooth_wall((height, width), rng)
    else:
        image = _photo_wall(params.wall, (height, width), params.wall_range, params.wall_scale, rng)
    x_m, y_m = world_m[..., 0], world_m[..., 1]
    with np.errstate(invalid="ignore"):
        bracket = (np.abs(x_m) < 0.04) & (y_m > -0.05) & (y_m < 0.12)
        bolt = x_m**2 + y_m**2 < (1.6 * spec.radius_m) ** 2
    image[bracket] = (95.0, 95.0, 100.0)
    image[bolt] = (55.0, 55.0, 60.0)
    # Uneven light: brighter at one corner, a soft vignette.
    rows, columns = np.mgrid[0:height, 0:width]
    gradient = 0.75 + 0.35 * (columns / width) * (1.0 - 0.5 * rows / height)
    vignette = 1.0 - 0.25 * (((columns - width / 2) / width) ** 2 + ((rows - height / 2) / height) ** 2)
    lit = image * (gradient * vignette)[..., None]
    if params.band_m is not None:  # painted after the light: as seen, it is nearly the whip's colour
        with np.errstate(invalid="ignore"):
            band = (y_m >= params.band_m[0]) & (y_m <= params.band_m[1])
        lit[band] += params.band_mix * (np.array(params.whip_bgr, np.float64) - lit[band])
    return lit.astype(np.float32)


def _smooth_wall(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Textured wall with clutter: shelves, boxes and cables in muted colours, (H, W, 3) float."""
    height, width = shape
    wall = 175.0 + 12.0 * _smooth_noise(shape, 30.0, rng) + 5.0 * _smooth_noise(shape, 1.5, rng)
    image = np.repeat(wall[..., None], 3, axis=2) * np.array([1.0, 0.97, 0.93])
    for _ in range(7):
        x0, y0 = rng.uniform(0, width), rng.uniform(0, height)
        w, h = rng.uniform(30, 160), rng.uniform(20, 120)
        colour = rng.uniform(60, 220, 3)
        cv2.rectangle(image, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), colour.tolist(), -1)
    for _ in range(3):
        points = np.cumsum(rng.normal(0, 25, (12, 2)), axis=0) + rng.uniform([0, 0], [width, height])
        cv2.polylines(image, [points.astype(np.int32)], False, rng.uniform(40, 120, 3).tolist(), 2)
    return image


def _photo_wall(
    name: str, shape: tuple[int, int], grey_range: tuple[float, float], scale: float, rng: np.random.Generator
) -> np.ndarray:
    """A scikit-image photograph, magnified by ``scale``, tinted if grey, its levels mapped into
    ``grey_range`` and tiled (mirrored, from a random offset) over the image, (H, W, 3) float."""
    import skimage.data

    photo = np.asarray(getattr(skimage.data, name)(), np.float32)
    if photo.ndim == 2:
        photo = photo[..., None] * rng.uniform(0.85, 1.0, 3).astype(np.float32)
    photo = photo[..., :3][..., ::-1]  # RGB -> BGR
    photo = np.asarray(cv2.resize(photo, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC), np.float32)
    low, high = grey_range
    span = max(float(photo.max() - photo.min()), 1.0)
    photo = low + (high - low) * (photo - photo.min()) / span
    height, width = shape
    rows = int(np.ceil((height + photo.shape[0]) / photo.shape[0]))
    columns = int(np.ceil((width + photo.shape[1]) / photo.shape[1]))
    flipped = [[photo[:: (-1) ** r, :: (-1) ** c] for c in range(columns)] for r in range(rows)]
    tiled = np.vstack([np.hstack(row) for row in flipped])
    y, x = rng.integers(0, photo.shape[0]), rng.integers(0, photo.shape[1])
    return np.ascontiguousarray(tiled[y : y + height, x : x + width], dtype=np.float64)


def _hub_coverage(
    world_m: np.ndarray, radius_m: float, pixel_m: float
) -> tuple[tuple[slice, slice], np.ndarray] | None:
    """Where a disc of ``radius_m`` centred on the pivot covers the image: the (rows, columns) box
    and its coverage there, (h, w, 1) float32 0..1; None without a hub."""
    if radius_m <= 0:
        return None
    with np.errstate(invalid="ignore"):
        distance = np.nan_to_num(np.hypot(world_m[..., 0], world_m[..., 1]), nan=np.inf)
    coverage = np.clip((radius_m - distance) / pixel_m + 0.5, 0.0, 1.0).astype(np.float32)
    rows, columns = np.nonzero(coverage)
    if rows.size == 0:
        return None
    box = (slice(rows.min(), rows.max() + 1), slice(columns.min(), columns.max() + 1))
    return box, coverage[box][..., None]


def _support_mask(world_m: np.ndarray, spec: WhipSpec) -> np.ndarray:
    """The post under the tip before release, (H, W) bool."""
    x_m, y_m = world_m[..., 0], world_m[..., 1]
    with np.errstate(invalid="ignore"):
        return (np.abs(x_m - (spec.length_m - 0.03)) < 0.025) & (y_m < -spec.radius_m) & (y_m > -0.3)


def _occluder_mask(shape: tuple[int, int], fraction: float) -> np.ndarray:
    """A pole, 28 px wide, sweeping right to left as ``fraction`` goes 0..1, (H, W) bool."""
    height, width = shape
    centre = width * (1.1 - 1.2 * fraction)
    columns = np.arange(width)[None, :] - (centre + 0.15 * (np.arange(height)[:, None] - height / 2))
    return np.broadcast_to(np.abs(columns) < 14, shape)


def whip_positions(motion: ReferenceMotion, t_s: np.ndarray) -> np.ndarray:
    """Reference centreline at times ``t_s``, (len(t_s), M, 2); clamped (at rest before release)."""
    t_clamped = np.clip(t_s, motion.t_s[0], motion.t_s[-1])
    index = np.clip(np.searchsorted(motion.t_s, t_clamped, side="right") - 1, 0, motion.t_s.size - 2)
    weight = (t_clamped - motion.t_s[index]) / (motion.t_s[index + 1] - motion.t_s[index])
    return (
        motion.nodes_m[index] * (1 - weight)[:, None, None]
        + motion.nodes_m[index + 1] * weight[:, None, None]
    )


HUB_ARM_SHADE = 0.35
"""The hub's arm is painted this fraction of the hub's brightness: dark against it, as a stripe of tape."""


def _arm_coverage(scene: _Scene, angle_rad: float) -> np.ndarray | None:
    """Coverage (h, w, 1) of the hub's arm in the hub's box, pointing at ``angle_rad`` + pi (world)."""
    if scene.hub is None or scene.params.hub_arm_m <= 0:
        return None
    box, hub = scene.hub
    world = scene.world_m[box]
    tail = angle_rad + np.pi
    along = world[..., 0] * np.cos(tail) + world[..., 1] * np.sin(tail)
    across = -world[..., 0] * np.sin(tail) + world[..., 1] * np.cos(tail)
    half = 0.5 * scene.params.hub_arm_m
    # Box-filtered edges one pixel wide (as the whip's), on the pivot's side clipped at the centre.
    side = np.clip((half - np.abs(across)) / scene.pixel_m + 0.5, 0.0, 1.0)
    ahead = np.clip(along / scene.pixel_m + 0.5, 0.0, 1.0)
    return np.nan_to_num(side * ahead)[..., None].astype(np.float32) * hub


def render_whip_video(
    camera: CameraModel,
    spec: WhipSpec,
    motion: ReferenceMotion,
    params: SceneParams,
    duration_s: float,
    *,
    anchor: Anchor | None = None,
    hub_angle: Callable[[float], float] | None = None,
) -> Iterator[np.ndarray]:
    """Frames (H, W, 3) uint8 BGR of the whip released at t = 0, one per :func:`frame_times_s`.

    A generator: frames are made one at a time, so memory stays flat. The
    whip hangs from ``anchor`` (default: the scene's, :func:`scene_anchor`).
    ``hub_angle(t_s)``: a driven base's angle (radians, world), which the hub's
    arm (``params.hub_arm_m``) turns with; default the angle of the whip's root.
    """
    if motion.t_s[-1] < duration_s - 1e-9:
        raise SceneError(
            f"the reference covers {motion.t_s[-1]:.3f} s; the video asks for {duration_s:.3f} s"
        )
    rng = np.random.default_rng(params.seed)
    scene = _Scene(camera, anchor or scene_anchor(camera), spec, params, rng)
    whip_colour = np.array(params.whip_bgr, np.float32)
    hub_colour = np.array(params.hub_bgr, np.float32)
    for t_s in frame_times_s(params, duration_s):
        offsets = scene.blur_offsets_s(motion, t_s)
        rows, columns, coverage = scene.whip_coverage(whip_positions(motion, t_s + offsets))
        image = scene.background.copy()
        if t_s < 0:
            image[scene.support] = (120.0, 135.0, 150.0)
        alpha = coverage[:, None]
        image[rows, columns] = image[rows, columns] * (1 - alpha) + whip_colour * alpha
        if scene.hub is not None:  # in front of the whip: it hides the base
            box, hub = scene.hub
            image[box] += hub * (hub_colour - image[box])
            arm = _arm_coverage(scene, _root_angle(motion, t_s) if hub_angle is None else hub_angle(t_s))
            if arm is not None:
                image[box] += arm * (HUB_ARM_SHADE * hub_colour - image[box])
        occluded = _occluder_at(params, t_s, image.shape[:2])
        if occluded is not None:
            image[occluded] = (70.0, 60.0, 55.0)
        image *= np.float32(1.0 + params.flicker * rng.standard_normal())
        image += np.float32(params.noise_sigma) * rng.standard_normal(image.shape, dtype=np.float32)
        yield np.clip(image + 0.5, 0, 255).astype(np.uint8)


def _root_angle(motion: ReferenceMotion, t_s: float) -> float:
    """The angle of the whip's first segment at ``t_s`` (the clamp's, for a driven rod), radians."""
    nodes = whip_positions(motion, np.array([t_s]))[0]
    step = nodes[1] - nodes[0]
    return float(np.arctan2(step[1], step[0]))


def _occluder_at(params: SceneParams, t_s: float, shape: tuple[int, int]) -> np.ndarray | None:
    if params.occluder_s is None:
        return None
    start, end = params.occluder_s
    if not start <= t_s <= end:
        return None
    return _occluder_mask(shape, (t_s - start) / (end - start))


def truth_tracks(
    camera: CameraModel,
    spec: WhipSpec,
    motion: ReferenceMotion,
    params: SceneParams,
    duration_s: float,
    *,
    anchor: Anchor | None = None,
) -> StationTracks:
    """Ground truth of a rendered video: the 11 stations of every frame, visible or not.

    ``valid`` marks the stations that are visible: inside the image and not
    behind the occluder.
    """
    anchor = anchor or scene_anchor(camera)
    t_s = frame_times_s(params, duration_s)
    station_s_m = default_station_s_m(spec.length_m)
    staged = replace(motion, nodes_m=whip_positions(motion, t_s), t_s=t_s, energy_j=np.full(t_s.size, np.nan))
    world = stations_from_nodes(staged, station_s_m)
    pixels = world_to_pixel(camera, anchor, world.reshape(-1, 2)).reshape(world.shape)
    width, height = camera.image_size
    visible = (
        (pixels[..., 0] >= 0)
        & (pixels[..., 0] <= width - 1)
        & (pixels[..., 1] >= 0)
        & (pixels[..., 1] <= height - 1)
    )
    for frame, time in enumerate(t_s):
        occluder = _occluder_at(params, time, (height, width))
        if occluder is not None:
            inside = visible[frame]
            columns = np.round(pixels[frame, inside, 0]).astype(int)
            rows = np.round(pixels[frame, inside, 1]).astype(int)
            visible[frame, np.flatnonzero(inside)] = ~occluder[rows, columns]
    return StationTracks(
        t_s=t_s,
        station_s_m=station_s_m,
        stations_m=world,
        valid=visible,
        frame=np.arange(t_s.size),
        stations_px=pixels,
    )


def truth_table(
    camera: CameraModel,
    spec: WhipSpec,
    motion: ReferenceMotion,
    params: SceneParams,
    duration_s: float,
    *,
    anchor: Anchor | None = None,
) -> pd.DataFrame:
    """:func:`truth_tracks` as the station table (``valid`` = visible)."""
    return station_table(truth_tracks(camera, spec, motion, params, duration_s, anchor=anchor))
