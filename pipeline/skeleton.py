"""From the whip's mask to a sub-pixel centreline of its visible part, from its base to the tip.

Skeletonise (scikit-image), take the path from the skeleton pixel nearest
the pivot to the farthest one (spurs ignored), trim its forked ends, fit a
smoothing spline and pull it onto the contrast ridge across the whip, which
is where the centreline is to a fraction of a pixel, then extend it along the
end tangent to where the whip's contrast falls to half (raw skeletons stop
half a width short of the tip). The centreline does not pass through the
pivot: a hub, a clamp or the background's own share of the whip may hide
the base, and the tracker joins the two.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline
from scipy.linalg.lapack import dpbtrf, dpbtrs
from skimage.morphology import skeletonize

try:  # make_lsq_spline's own kernel for method="norm-eq" (see _lsq_spline)
    from scipy.interpolate._dierckx import _norm_eq_lsq
except ImportError:  # a scipy that moved it: make_lsq_spline itself is called
    _norm_eq_lsq = None
try:  # BSpline.__call__'s own kernel (see _Curve)
    from scipy.interpolate._dierckx import evaluate_spline as _evaluate_spline
except ImportError:  # a scipy that moved it: BSpline itself is called
    _evaluate_spline = None

from pipeline.config import SkeletonParams
from pipeline.numerics import arc_length, median, quantile
from pipeline.records import Segmentation
from pipeline.track_kernels import (
    distinct_arc,
    farthest_path,
    first_below,
    ridge_centroids,
    sharp_turn,
    skeleton_graph,
)

# A straight tip extension whose cross profiles all centre within this of the line needs no second pass.
STRAIGHT_TIP_PX = 0.25
# Spacing of the output centreline: chords this short on a bend of radius R differ from the curve by
# 4 / (8 R) px (0.02 px for R = 25 px) and are shorter than the arc by 4 / (24 R^2) (0.03 %), and every
# point is later mapped through the camera model.
OUTPUT_SPACING_PX = 2.0
# The skeleton is found on the mask max-pooled by whole factors that keep the whip at least this wide:
# the path only seeds the ridge search, which recovers the centre to a fraction of a pixel, and thinning
# costs grow with the box's area times the whip's width.
POOLED_WIDTH_PX = 2.0
# Cross profiles are sampled (bilinearly) this densely: their centroid moves by under 0.01 px from 4 a pixel.
PROFILE_SAMPLES_PER_PX = 2
# A profile still above half its peak at both ends of the usual window crosses a smear (motion blur over
# more than the whip's width): it is sampled again this many whip widths either side, which holds the
# smear of a tip moving at 7.5 m/s over 1/120 s (6 widths of a 10 mm whip) with room to spare.
SMEAR_HALF_WIDTHS = 8.0
# Across a smear, the centroid is taken over the run of the profile above this share of its peak: the
# smear of a whip moving steadily is a symmetric trapezoid, whose centre is its centroid above any level,
# and the level keeps the noise of a wide window (and whatever lies beside the smear) out.
SMEAR_LEVEL = 0.25
# A tip smeared wider than this many whip widths is not followed round a curl: the smear's centre is
# too uncertain across it to tell a curl from compression blocks, and the straight extension is kept.
SMEAR_NO_CURL_WIDTHS = 2.0
# A free end carries no bending moment, so the whip's curvature falls to zero at its tip: its last
# FREE_END_WIDTHS whip widths bend no more than the whip just before them does. The centreline's end is
# checked against the continuation of the FREE_END_FIT_WIDTHS before them (their curvature held, an
# upper bound); one farther off than FREE_END_SLACK_WIDTHS followed something that is not the whip (a
# compression lump, or the faint and lopsided end of a smear that compression has eaten into), so where
# the tip is cannot be told. The slack is half a width: a sharp whip's ridge is precise to a tenth of a
# pixel, and a free end that really turned by half its width over its last two widths would be bent
# at a radius of four widths, which no free end is.
FREE_END_WIDTHS = 2.0
FREE_END_FIT_WIDTHS = 4.0
FREE_END_SLACK_WIDTHS = 0.5
# A skeleton path turning by more than this within two whip widths has left the whip for a spur: the
# rendered Cosserat rod never turns by more than 7 degrees over that length, and a rod bent so tightly
# would be strained by a quarter of its radius over its width.
SPUR_TURN_RAD = np.radians(60.0)
SPUR_TURN_WIDTHS = 2.0
SPUR_ATTEMPTS = 4
# The way round a spur must reach this share of the way into it (the whip beyond the spur's root is at
# least as long as the spur, less the few widths by which a skeleton falls short of the whip's end).
SPUR_ALTERNATIVE_SHARE = 0.9
# The 8-neighbourhood (row, column steps) and the length of each step, pixels.
_NEIGHBOURS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
_NEIGHBOUR_PX = np.array([np.hypot(dr, dc) for dr, dc in _NEIGHBOURS])


@dataclass(frozen=True)
class Centreline:
    """The whip's centreline in one image.

    Attributes
    ----------
    points_px : (P, 2) float64
        Points OUTPUT_SPACING_PX apart from the visible part's base end to the tip, (x, y) pixels.
    tip_at_border : bool
        The centreline ends at the image border (the tip may be out of view).
    tip_width_px : float
        Width of the whip across itself over its last two widths: the whip's
        own (nominal) width when sharp, and where motion blurs it over more
        than about two widths, the smear's, measured above a quarter of its
        peak (b + w / 2 for a blur b of a whip w wide).
    tip_strays : bool
        The centreline's end leaves the continuation of the whip before it
        (:func:`end_strays`): the tip's position is ambiguous.
    tip_span_px : float
        How far across the whip's end its contrast stays above SMEAR_LEVEL of
        its peak, measured on a window SMEAR_HALF_WIDTHS whip widths either
        side whether or not the ridge search saw a smear (:func:`end_run`),
        pixels; NaN if not measured.
    tip_offset_px : float
        How far the centreline's end lies across from the centre of that
        run, pixels (NaN if not measured): the whip at mid-exposure is the
        smear's centre, so a tip off it sits towards one end of the smear.
    """

    points_px: np.ndarray
    tip_at_border: bool
    tip_width_px: float
    tip_strays: bool = False
    tip_span_px: float = float("nan")
    tip_offset_px: float = float("nan")


def pivot_path(
    mask: np.ndarray, pivot_px: np.ndarray, *, pool: int = 1, turn_px: float | None = None
) -> np.ndarray | None:
    """Skeleton path from the pixel nearest the pivot to the farthest skeleton pixel.

    Parameters
    ----------
    mask : (H, W) bool
    pivot_px : (2,) float64
        (x, y) pixels in the mask.
    pool : int
        Skeletonise the mask max-pooled over ``pool`` x ``pool`` blocks (a
        connected mask stays connected); the path is mapped back to the
        blocks' centres, so it is on a grid ``pool`` pixels apart.
    turn_px : float, optional
        A path that turns by more than SPUR_TURN_RAD within this arc length
        (pixels) has run into a spur (a blob of noise or clutter beside the
        whip: no whip bends so tightly); the farthest path that does not is
        taken instead, if there is one.

    Returns
    -------
    (P, 2) float64 (x, y) pixels, or None if the skeleton is empty.
    """
    if pool > 1:
        block_centre = (pool - 1) / 2.0
        pooled_turn = None if turn_px is None else turn_px / pool
        path = pivot_path(
            _max_pooled(mask, pool), (np.asarray(pivot_px, float) - block_centre) / pool, turn_px=pooled_turn
        )
        return None if path is None else path * pool + block_centre
    rows, columns, graph = _skeleton_graph(skeletonize(mask))
    if rows.size < 2:
        return None
    start = int(np.argmin((columns - pivot_px[0]) ** 2 + (rows - pivot_px[1]) ** 2))
    points = np.column_stack([columns, rows]).astype(np.float64)
    nodes = _farthest(graph, start)
    farthest = points[nodes]
    if turn_px is None:
        return farthest
    length = arc_length(farthest)[-1]
    for _ in range(SPUR_ATTEMPTS):
        path = points[nodes]
        sharp = _sharp_turn(path, turn_px)
        if sharp is None:
            # A spur is short beside the whip: the way round it reaches about as far as the way into it
            # did; a way much shorter means the turn was the whip's own (or a smear's fork).
            return path if arc_length(path)[-1] >= SPUR_ALTERNATIVE_SHARE * length else farthest
        # The turn is detected up to turn_px before the fork: cut the spur off that far past it.
        s = arc_length(path)
        cut = int(np.searchsorted(s, s[sharp] + turn_px))
        graph = _without(graph, nodes[cut:])
        nodes = _farthest(graph, start)
    return farthest


class _Graph(NamedTuple):
    """A skeleton's 8-neighbour graph: CSR arrays, each edge listed both ways, and the nodes taken out.

    Attributes
    ----------
    data : (E,) float64
        Edge lengths, px.
    indices : (E,) int32
    indptr : (N + 1,) int32
    gone : (N,) bool
        Nodes whose edges are all taken out (a spur cut off, :func:`_without`).
    """

    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray
    gone: np.ndarray


def _skeleton_graph(skeleton: np.ndarray) -> tuple[np.ndarray, np.ndarray, _Graph]:
    """The skeleton's (H, W) bool pixels (N,) rows and (N,) columns in row-major order, and their
    8-neighbour graph, each edge listed both ways, weights in px.

    Built in CSR order directly (a row per pixel, its neighbours in a fixed order) in one compiled pass
    (:func:`pipeline.track_kernels.skeleton_graph`), and searched as it is, without a sparse matrix
    (whose construction and checks, and the search's own, cost three times the search).
    """
    rows, columns, weights, neighbours, indptr = skeleton_graph(skeleton, _NEIGHBOUR_PX)
    return rows, columns, _Graph(weights, neighbours, indptr, np.zeros(rows.size, bool))


def _farthest(graph: _Graph, start: int) -> np.ndarray:
    """Node numbers of the shortest path from ``start`` to the node farthest from it along the graph
    (:func:`pipeline.track_kernels.farthest_path`: scipy's Dijkstra search, ties resolved as there)."""
    return farthest_path(graph.data, graph.indices, graph.indptr, graph.gone, start)


def _sharp_turn(path: np.ndarray, turn_px: float) -> int | None:
    """Index of the first point where the path (P, 2) turns by more than SPUR_TURN_RAD between the
    ``turn_px`` before and after it, away from its ends (their forks), or None (one compiled pass,
    :func:`pipeline.track_kernels.sharp_turn`)."""
    found = sharp_turn(np.asarray(path, np.float64), float(turn_px), float(np.cos(SPUR_TURN_RAD)))
    return None if found < 0 else found


def _without(graph: _Graph, nodes: np.ndarray) -> _Graph:
    """The graph with every edge of ``nodes`` removed (both ways)."""
    gone = graph.gone.copy()
    gone[nodes] = True
    return graph._replace(gone=gone)


def _max_pooled(mask: np.ndarray, pool: int) -> np.ndarray:
    """(ceil(H / pool), ceil(W / pool)) bool: whether each pool x pool block of ``mask`` holds a pixel."""
    height, width = -(-mask.shape[0] // pool), -(-mask.shape[1] // pool)
    padded = np.zeros((height * pool, width * pool), np.float32)
    padded[: mask.shape[0], : mask.shape[1]] = mask
    # With a whole factor, INTER_AREA is each block's mean: positive where any pixel of the block is set.
    return cv2.resize(padded, (width, height), interpolation=cv2.INTER_AREA) > 0


def _sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at (x, y) points (M, 2); 0 outside."""
    return _sample_xy(image, points[:, 0:1], points[:, 1:2]).ravel()


def _sample_xy(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at points of coordinates ``x`` and ``y`` (M, K); 0 outside, (M, K)."""
    map_x, map_y = x.astype(np.float32), y.astype(np.float32)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _trim(path: np.ndarray, width_px: float, params: SkeletonParams) -> np.ndarray:
    """The skeleton path without its forked first and last ``trim_widths`` whip widths.

    Never more than a quarter of the path from either end.
    """
    length = arc_length(path)
    cut = min(params.trim_widths * width_px, 0.25 * length[-1])
    return path[(length >= cut) & (length <= length[-1] - cut)]


def _extend_to_tip(
    spline,
    total_px: float,
    segmentation: Segmentation,
    width_px: float,
    params: SkeletonParams,
    *,
    beyond_px: float = 0.0,
) -> tuple[np.ndarray, bool]:
    """From the spline's end, march along its end tangent to where the contrast falls to half.

    ``beyond_px`` more than ``max_extension_widths`` may be marched (the
    spline was cut back by that much). Returns the tip (crop pixels) and
    whether it is at the image border.
    """
    contrast, offset = segmentation.contrast, segmentation.offset_px.astype(np.float64)
    start = spline(total_px)
    # A secant over two widths: steadier than the derivative at a spline's free end.
    direction = start - spline(max(0.0, total_px - 2.0 * width_px))
    direction = direction / np.linalg.norm(direction)
    tail_u = np.linspace(max(0.0, total_px - params.tangent_widths * width_px), total_px, 9)
    # Half the whip's contrast near the tip (not along the whole whip: the
    # background behind the tip may differ from that behind the rest).
    level = 0.5 * quantile(_sample(contrast, spline(tail_u).T), 0.5)
    steps = np.arange(0.0, params.max_extension_widths * width_px + beyond_px, 0.25)
    width, height = segmentation.image_size
    # The march in one compiled pass, sampling only up to where the contrast first falls below the level.
    first, before, at, inside = first_below(
        np.asarray(contrast, np.float32), start, direction, steps, float(level), offset, width, height
    )
    if first < 0:
        return start + steps[-1] * direction, False
    if first == 0:
        return start, False
    # Interpolate the half-level crossing between the last sample above and the first below (in float32,
    # the samples' type, as numpy computed it from the remapped values).
    before, at = np.float32(before), np.float32(at)
    gap = before - at
    fraction = (before - level) / (1e-9 if gap < 1e-9 else gap)  # max(gap, 1e-9), NaN kept as max keeps it
    ray_before, ray_at = start + steps[first - 1] * direction, start + steps[first] * direction
    end = ray_before + fraction * (ray_at - ray_before)
    end_image = end + offset
    at_border = not inside or bool(
        end_image[0] < 1.5 or end_image[1] < 1.5 or end_image[0] > width - 2.5 or end_image[1] > height - 2.5
    )
    return end, at_border


def _spline(
    points: np.ndarray, spacing_px: float, *, hold_end: bool = False, spread_px: np.ndarray | None = None
):
    """Least-squares cubic spline through ``points`` with knots every ``spacing_px`` of arc length.

    Fixed knots make this one linear solve (FITPACK's smoothing splines
    search for knots and cost ten times more). The last point is held when
    ``hold_end`` (a tip found on the ridge). With ``spread_px`` (P,), the
    whip's width across at each point, knots are no closer than that width:
    motion blur smears the whip over it, so no finer detail of its shape is
    in the image, and the knots average the smear's noisier centres over it.

    Returns
    -------
    curve : callable
        ``curve(u, nu=0)`` -> (2,) or (2, M) points (or derivatives) at arc lengths ``u``.
    total : float
        Arc length of the data polyline, pixels.
    """
    # Repeated points dropped (arc lengths and steps in one compiled pass); none to drop in most calls.
    length, unique = distinct_arc(np.asarray(points, np.float64), 1e-6)
    repeated = not unique.all()
    if repeated:
        points, length = points[unique], length[unique]
    total = float(length[-1])
    weights = np.ones(len(points))
    if hold_end:
        weights[-1] = 100.0
    degree = 3 if len(points) >= 8 else 1
    if spread_px is None:
        inner = np.linspace(0.0, total, max(int(total // spacing_px), 1) + 1)[1:-1]
    else:
        spread_px = np.asarray(spread_px, float)
        inner = _spread_knots(length, spread_px[unique] if repeated else spread_px, spacing_px, total)
    knots = np.concatenate((np.zeros(degree + 1), inner, np.full(degree + 1, total)))
    try:
        spline = _lsq_spline(length, points, knots, degree, weights)
    except (ValueError, np.linalg.LinAlgError):
        knots = np.concatenate((np.zeros(degree + 1), np.full(degree + 1, total)))
        spline = _lsq_spline(length, points, knots, degree, weights)
    return _Curve(spline), total


class _Curve:
    """A spline of the plane (a BSpline of (n, 2) coefficients) as the centreline uses it:
    ``curve(u, nu=0)`` -> (2,) or (2, M) points (or derivatives) at arc lengths ``u`` (a number or (M,)).

    Evaluated by BSpline.__call__'s own kernel directly, without its checks and conversions, which cost
    as much as the evaluation of the few dozen points asked for (a frame evaluates some ten curves):
    the same kernel on the same arrays, so the same points; BSpline itself where the kernel is not found
    or does not give its points (checked once per process, :func:`_evaluation_agrees`).
    """

    __slots__ = ("_coefficients", "_degree", "_direct", "_knots", "_spline")

    def __init__(self, spline: BSpline, *, direct: bool | None = None) -> None:
        self._spline = spline
        self._knots = np.ascontiguousarray(spline.t, np.float64)
        self._coefficients = np.ascontiguousarray(spline.c.reshape(spline.c.shape[0], -1), np.float64)
        self._degree = int(spline.k)
        # Extrapolated as every spline here is (BSpline's default); any other is evaluated by BSpline.
        self._direct = spline.extrapolate is True and (_evaluation_agrees() if direct is None else direct)

    def __call__(self, u, nu: int = 0) -> np.ndarray:
        if not self._direct:
            return self._spline(u, nu).T
        at = np.asarray(u)
        out = _evaluate_spline(  # as BSpline.__call__ calls it (extrapolating, the BSpline's default)
            self._knots,
            self._coefficients,
            self._degree,
            np.ascontiguousarray(at.ravel(), np.float64),
            nu,
            True,
        )
        return out.reshape((*at.shape, 2)).T


@lru_cache(maxsize=1)
def _evaluation_agrees() -> bool:
    """Whether :class:`_Curve`'s direct evaluation gives BSpline's points and derivatives to the bit on
    a small spline (checked once per process: a private kernel may change its arguments in another
    scipy)."""
    if _evaluate_spline is None:
        return False
    knots = np.concatenate((np.zeros(4), [5.0, 10.0, 15.0], np.full(4, 20.0)))
    spline = BSpline(knots, np.column_stack([np.sin(np.arange(7.0)), np.cos(np.arange(7.0))]), 3)
    curve = _Curve(spline, direct=True)
    try:
        return all(
            np.array_equal(curve(u, nu), spline(u, nu).T)
            for u in (7.5, np.linspace(-1.0, 21.0, 23))
            for nu in (0, 1)
        )
    except (TypeError, ValueError):
        return False


def _spread_knots(length: np.ndarray, spread_px: np.ndarray, spacing_px: float, total: float) -> np.ndarray:
    """Inner knots from 0 to ``total``, each at least ``spacing_px`` and the local spread past the last."""
    if float(spread_px.max()) <= spacing_px:  # sharp throughout: evenly spaced, as without a spread
        return np.linspace(0.0, total, max(int(total // spacing_px), 1) + 1)[1:-1]
    knots, at = [], 0.0
    while True:
        at += max(spacing_px, float(np.interp(at, length, spread_px)))
        if at >= total - 0.5 * spacing_px:
            break
        knots.append(at)
    return np.asarray(knots)


def _lsq_spline(length, points, knots, degree, weights, *, direct: bool = False):
    """The least-squares spline of degree ``degree`` with ``knots`` through ``points`` (P, 2) at
    ``length`` (P,), strictly increasing, within the knots' span; ``weights`` (P,): a BSpline.

    The banded normal equations: about three times faster than the default QR and, with knots a few
    pixels apart on points half a pixel apart, as well conditioned (same spline to 1e-12 px). The
    same spline as ``make_lsq_spline(..., method="norm-eq")`` to the bit, by the same steps (its
    normal-equation kernel, then LAPACK's banded Cholesky factorisation and solve, as
    ``cholesky_banded`` and ``cho_solve_banded`` call them), without its input checks and array
    conversions, which cost three times the solve itself (0.11 against 0.04 ms a call, three calls
    a frame): the callers' lengths are strictly increasing (repeated points dropped) and span the
    knots by construction. Raises LinAlgError, as ``cholesky_banded`` does, when the normal matrix is
    not positive definite (too few points between some knots). make_lsq_spline itself is called
    where the kernel is not found or does not give its spline (checked once per process,
    :func:`_kernel_agrees`); ``direct`` skips that check (for the check itself).
    """
    if (
        not (direct or _kernel_agrees())
        or length.size < degree + 1
        or not knots[degree] <= length[0] <= length[-1] <= knots[-degree - 1]
    ):
        # make_lsq_spline as before (it raises the errors the callers expect).
        return make_lsq_spline(
            length, points, knots, k=degree, w=weights, method="norm-eq", check_finite=False
        )
    count = knots.size - degree - 1
    normal = np.zeros((degree + 1, count), order="F")
    rhs = np.zeros((count, points.shape[1]))
    _norm_eq_lsq(length, knots, degree, np.ascontiguousarray(points), weights, normal.T, rhs)
    factor, info = dpbtrf(normal, lower=1, overwrite_ab=1)
    if info > 0:
        raise np.linalg.LinAlgError(f"{info}-th leading minor not positive definite")
    coefficients, info = dpbtrs(factor, rhs, lower=1, overwrite_b=1)
    if info != 0:
        raise ValueError(f"illegal value in {-info}-th argument of internal pbtrs")
    return BSpline.construct_fast(knots, np.ascontiguousarray(coefficients), degree)


@lru_cache(maxsize=1)
def _kernel_agrees() -> bool:
    """Whether :func:`_lsq_spline`'s direct path gives make_lsq_spline's spline to the bit on a small fit
    (checked once per process, at the first spline: a private kernel may change its arguments in another
    scipy)."""
    if _norm_eq_lsq is None:
        return False
    length = np.linspace(0.0, 20.0, 41)
    points = np.column_stack([np.sin(length / 5.0), np.cos(length / 7.0)])
    knots = np.concatenate((np.zeros(4), [5.0, 10.0, 15.0], np.full(4, 20.0)))
    weights = np.ones(length.size)
    expected = make_lsq_spline(length, points, knots, k=3, w=weights, method="norm-eq", check_finite=False)
    try:
        found = _lsq_spline(length, points, knots, 3, weights, direct=True)
    except (TypeError, ValueError, np.linalg.LinAlgError):
        return False
    return bool(np.array_equal(found.c, expected.c))


def _onto_ridge(spline, total_px: float, contrast: np.ndarray, width_px: float, params: SkeletonParams):
    """Points (M, 2) moved across the whip onto the contrast-weighted centre of each cross profile, and
    the whip's width across each (M,), or None."""
    u = np.arange(0.0, total_px, params.sample_step_px)
    if u.size < 2:
        return None
    centre = spline(u).T
    tangent = spline(u, 1).T
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    shift, spread = _ridge_shift(centre, normal, contrast, width_px, params)
    return centre + shift[:, None] * normal, spread


def _ridge_shift(
    centre: np.ndarray, normal: np.ndarray, contrast: np.ndarray, width_px: float, params: SkeletonParams
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (M,) along unit normals (M, 2) from points (M, 2) to their profiles' centroid,
    and how wide (M,) the whip is across there, pixels.

    Where the whip is smeared wider than the profile (motion blur), the
    profile is taken again SMEAR_HALF_WIDTHS either side and centred on its
    run above SMEAR_LEVEL of its peak: the whip's position at mid-exposure;
    its width is then that run's, else the whip's own.
    """
    # One compiled pass over the profiles: sampled as cv2.remap samples them, their centroids summed in
    # numpy's order (the float32 contrast of a Segmentation).
    shift, smeared = ridge_centroids(
        np.asarray(centre, np.float64),
        np.asarray(normal, np.float64),
        np.asarray(contrast, np.float32),
        _offsets(params.ridge_half_widths * width_px),
    )
    spread = np.full(len(centre), float(width_px))
    if smeared.any():
        shift[smeared], spread[smeared] = _smear_centres(centre[smeared], normal[smeared], contrast, width_px)
    return shift, spread


def _profiles(
    centre: np.ndarray, normal: np.ndarray, contrast: np.ndarray, half_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (K,) and contrast profiles (M, K) along the normals through each point, +-``half_px``."""
    offsets = _offsets(half_px)
    # x and y apart: each its own contiguous (M, K) map, the same sums as of (M, K, 2) points.
    x = centre[:, 0:1] + offsets[None, :] * normal[:, 0:1]
    y = centre[:, 1:2] + offsets[None, :] * normal[:, 1:2]
    return offsets, _sample_xy(contrast, x, y)


@lru_cache(maxsize=16)
def _offsets(half_px: float) -> np.ndarray:
    """Offsets (K,) across the whip, pixels, from ``-half_px`` to ``half_px`` at PROFILE_SAMPLES_PER_PX a
    pixel; cached: a video asks for the same few (its whip's width times a constant) at every frame."""
    offsets = np.linspace(-half_px, half_px, 2 * int(np.ceil(PROFILE_SAMPLES_PER_PX * half_px)) + 1)
    offsets.flags.writeable = False  # shared by every call
    return offsets


def _runs(profile: np.ndarray, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each profile's (M, K) contiguous run above ``level`` (M,) around its peak, as a (M, K) bool mask,
    and the peak's index (M,)."""
    peak = profile.argmax(axis=1)
    above = profile > level[:, None]
    index = np.arange(profile.shape[1])[None, :]
    # The run is bounded by the nearest sample below the level on either side of the peak.
    below = ~above
    left = np.where(below & (index < peak[:, None]), index, -1).max(axis=1)
    right = np.where(below & (index > peak[:, None]), index, profile.shape[1]).min(axis=1)
    return (index > left[:, None]) & (index < right[:, None]), peak


def _smear_centres(
    centre: np.ndarray, normal: np.ndarray, contrast: np.ndarray, width_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Signed offsets (M,) along the normals to the centre of a smear across the whip, and its width (M,)."""
    offsets, profile = _profiles(centre, normal, contrast, SMEAR_HALF_WIDTHS * width_px)
    level = SMEAR_LEVEL * profile.max(axis=1)
    run, _ = _runs(profile, level)
    weight = np.where(run, profile - level[:, None], 0.0)
    total = weight.sum(axis=1)
    shift = np.where(total > 0, (weight * offsets).sum(axis=1) / np.maximum(total, 1e-9), 0.0)
    return shift, np.maximum(run.sum(axis=1) * (offsets[1] - offsets[0]), width_px)


def contrast_along(segmentation: Segmentation, points_px: np.ndarray) -> np.ndarray:
    """The segmentation's contrast (M,) at image points (M, 2), bilinear; 0 outside its crop."""
    return _sample(segmentation.contrast, np.asarray(points_px, float) - segmentation.offset_px)


def _extension_on_ridge(
    start: np.ndarray, tip: np.ndarray, contrast: np.ndarray, width_px: float, params: SkeletonParams
) -> bool:
    """Whether the straight extension from ``start`` to ``tip`` lies on the contrast ridge.

    Cross profiles every sample step, stopping half a width short of the tip
    (where the profile fades), must all centre within STRAIGHT_TIP_PX of the
    line; then a second pass would change nothing.
    """
    direction = tip - start
    length = float(np.hypot(*direction))
    usable = length - 0.5 * width_px
    if usable <= 0:
        return True
    direction = direction / length
    along = np.arange(0.0, usable, params.sample_step_px)
    centre = start + along[:, None] * direction
    normal = np.broadcast_to(np.array([-direction[1], direction[0]]), centre.shape)
    return bool(
        np.all(np.abs(_ridge_shift(centre, normal, contrast, width_px, params)[0]) <= STRAIGHT_TIP_PX)
    )


def end_strays(points_px: np.ndarray, width_px: float) -> bool:
    """Whether a centreline's end strays from the continuation of the whip before it.

    A quadratic (its curvature held) is fitted by least squares to the
    centreline (P, 2) over the FREE_END_FIT_WIDTHS whip widths before its
    last FREE_END_WIDTHS, and continued to the end's foot on it; the end
    strays when it lies more than FREE_END_SLACK_WIDTHS across from that
    point. False when the centreline is too short to tell.
    """
    s = arc_length(points_px)
    cut_px = s[-1] - FREE_END_WIDTHS * width_px
    inside = (s >= cut_px - FREE_END_FIT_WIDTHS * width_px) & (s <= cut_px)
    if s[0] > cut_px - FREE_END_FIT_WIDTHS * width_px or inside.sum() < 4:
        return False
    u = s[inside] - cut_px
    design = np.column_stack([np.ones_like(u), u, 0.5 * u**2])
    (point, velocity, bend), *_ = np.linalg.lstsq(design, points_px[inside], rcond=None)
    tangent = velocity / max(float(np.hypot(*velocity)), 1e-12)
    normal = np.array([-tangent[1], tangent[0]])
    along = float((points_px[-1] - point) @ tangent)
    if along <= 0.0:
        return True  # the end turned back on the whip
    continued = point + along * tangent + 0.5 * along**2 * float(bend @ normal) * normal
    return abs(float((points_px[-1] - continued) @ normal)) > FREE_END_SLACK_WIDTHS * width_px


# The run across the whip's end is measured over this stretch before the visible end, in whip widths:
# from half a width back (nearer, the profile fades with the end itself) to two and a half (the last two
# widths, as the ridge's spread is taken).
END_RUN_WIDTHS = (0.5, 2.5)


def end_run(
    points_px: np.ndarray, contrast: np.ndarray, width_px: float, step_px: float
) -> tuple[float, float]:
    """The run across the whip's end above SMEAR_LEVEL of its peak: its width, and how far the
    centreline lies across from its centre (signed, along the normal), pixels; medians over the cross
    profiles every ``step_px`` of the END_RUN_WIDTHS stretch of the centreline (P, 2) (crop pixels) of
    ``contrast``; NaN, NaN when the centreline is too short.

    Unlike the ridge search's spread, this does not wait for a profile to be above half its peak at
    both ends of the usual window: a centreline lying off a smear's centre (its mask lopsided, as a
    faint smear's is on a textured wall) has only one end of that window inside the smear.
    """
    s = arc_length(points_px)
    back = s[-1] - np.arange(END_RUN_WIDTHS[0] * width_px, END_RUN_WIDTHS[1] * width_px, step_px)
    back = back[back > 0.0]
    if back.size == 0:
        return float("nan"), float("nan")
    centre = np.column_stack([np.interp(back, s, points_px[:, axis]) for axis in range(2)])
    ahead = np.column_stack([np.interp(back + step_px, s, points_px[:, axis]) for axis in range(2)])
    tangent = ahead - centre
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    offsets, profile = _profiles(centre, normal, contrast, SMEAR_HALF_WIDTHS * width_px)
    run, _ = _runs(profile, SMEAR_LEVEL * profile.max(axis=1))
    spacing = offsets[1] - offsets[0]
    first = np.argmax(run, axis=1)
    last = run.shape[1] - 1 - np.argmax(run[:, ::-1], axis=1)
    span = (last - first + 1) * spacing
    middle = 0.5 * (offsets[first] + offsets[last])
    return median(span), median(-middle)


def _second_pass(points: np.ndarray, segmentation: Segmentation, width_px: float, params: SkeletonParams):
    """Pull the first tip's straight extension onto the ridge too, and extend again.

    The first tip came from a straight extension past the trimmed fork; a
    curled tip leaves that line, so the whole path (with the tip) is pulled
    onto the ridge again and extended from half a width before the tip.

    Returns (spline, total, tip, at_border, the whip's width across at each ridge point), or None
    when no ridge is left.
    """
    spline, total = _spline(points, params.knot_spacing_widths * width_px, hold_end=True)
    found = _onto_ridge(spline, max(total - 0.5 * width_px, 1.0), segmentation.contrast, width_px, params)
    if found is None:
        return None
    ridge, spread = found
    spline, total = _spline(ridge, params.knot_spacing_widths * width_px, spread_px=spread)
    tip, at_border = _extend_to_tip(spline, total, segmentation, width_px, params)
    return spline, total, tip, at_border, spread


def _end_spread(spread_px: np.ndarray, step_px: float, width_px: float) -> float:
    """The whip's width across over its last two widths of ridge points (median), pixels."""
    last = max(1, int(np.ceil(2.0 * width_px / step_px)))
    return median(spread_px[-last:])


def centreline(
    segmentation: Segmentation,
    pivot_px: np.ndarray,
    width_px: float,
    params: SkeletonParams,
    *,
    tip_run: bool = True,
) -> Centreline | None:
    """Sub-pixel centreline of the whip's visible part, from its end nearest the pivot to the tip.

    Parameters
    ----------
    segmentation : Segmentation
        The whip's component and contrast, cropped (:func:`pipeline.segment.segment_frame`).
    pivot_px : (2,) float64
        Image pixels (x, y): which end of the whip is its base.
    width_px : float
        Apparent whip diameter, pixels.
    params : SkeletonParams
    tip_run : bool
        Measure the run across the whip's end (:func:`end_run`); False leaves
        ``tip_span_px`` and ``tip_offset_px`` NaN (only a known exposure uses them).

    Returns
    -------
    Centreline, or None when the mask has no usable skeleton.
    """
    offset = segmentation.offset_px.astype(np.float64)
    contrast = segmentation.contrast
    pivot_px = np.asarray(pivot_px, float) - offset
    path = pivot_path(
        segmentation.mask,
        pivot_px,
        pool=max(1, int(width_px // POOLED_WIDTH_PX)),
        turn_px=SPUR_TURN_WIDTHS * width_px,
    )
    if path is None or arc_length(path)[-1] < 4 * width_px:
        return None
    spline, total = _spline(_trim(path, width_px, params), 2.0 * params.knot_spacing_widths * width_px)
    found = _onto_ridge(spline, total, contrast, width_px, params)
    if found is None:
        return None
    ridge, spread = found
    spline, total = _spline(ridge, params.knot_spacing_widths * width_px, spread_px=spread)
    tip, at_border = _extend_to_tip(spline, total, segmentation, width_px, params)
    tip_spread_px = _end_spread(spread, params.sample_step_px, width_px)
    smeared = tip_spread_px > SMEAR_NO_CURL_WIDTHS * width_px
    if smeared:
        # A free end has no bending moment, so the whip is straight near its tip; smeared, the shape of
        # its last smear width is the least certain of all: extend straight over it instead, unless that
        # moves the tip by more than half the smear (the straight line left the whip: it curls there).
        shorter = total - tip_spread_px
        if shorter > 0.5 * total:
            straight, straight_at_border = _extend_to_tip(
                spline, shorter, segmentation, width_px, params, beyond_px=tip_spread_px
            )
            if np.hypot(*(straight - tip)) <= 0.5 * tip_spread_px:
                total, tip, at_border = shorter, straight, straight_at_border
    if not smeared and not _extension_on_ridge(spline(total), tip, contrast, width_px, params):
        second = _second_pass(np.vstack([ridge, tip]), segmentation, width_px, params)
        if second is None:
            return None
        spline, total, tip, at_border, spread = second
        tip_spread_px = _end_spread(spread, params.sample_step_px, width_px)
    # The tip lies on the curve's end tangent, so the straight extension continues it smoothly.
    curve = spline(np.linspace(0.0, total, max(int(np.ceil(total / OUTPUT_SPACING_PX)), 2) + 1)).T
    extension = tip - curve[-1]
    steps = max(int(np.ceil(np.hypot(*extension) / OUTPUT_SPACING_PX)), 1)
    tail = curve[-1] + np.linspace(0.0, 1.0, steps + 1)[1:, None] * extension
    points_px = np.vstack([curve, tail]) + offset
    span_px, offset_px = float("nan"), float("nan")
    if tip_run:
        span_px, offset_px = end_run(points_px - offset, contrast, width_px, params.sample_step_px)
    return Centreline(
        points_px=points_px,
        tip_at_border=at_border,
        tip_width_px=tip_spread_px,
        # A tip smeared wide was extended straight already, from the smear's centre before it.
        tip_strays=not smeared and end_strays(points_px, width_px),
        tip_span_px=span_px,
        tip_offset_px=offset_px,
    )
