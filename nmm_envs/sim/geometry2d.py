"""Planar collision geometry (oriented rectangles, capsules): contacts and clearances.

The ideal backend (:mod:`nmm_envs.sim.ideal_world`) has no physics engine, so its contact
read-out comes from these exact planar tests:

* :func:`rect_gap` / :func:`rects_overlap`: separating-axis gap and test of two oriented
  rectangles (the bases' footprints, the object, the obstacles; the procedural generator's
  clearances), and :func:`rect_gaps`, every rectangle of one set to every one of another;
* :func:`capsules_overlap_rects`: whether a capsule (a segment swept by a disc: an arm link, or
  the EE sphere as a zero-length segment) overlaps an oriented rectangle, from the exact
  segment-to-rectangle distance;
* :func:`base_footprint`: the rectangle, in the base frame, that covers a robot's chassis,
  wheels and caster.

Conventions
-----------
Lengths in metres, angles in radians, world frame x/y. A rectangle is ``(center, half, yaw)``:
centre (2,), half sizes (hx, hy) along its own axes (> 0), and the angle from the world x axis
to its x axis (counter-clockwise positive). All functions broadcast over leading axes: every
argument may carry any leading shape as long as they broadcast against each other (points and
centres have a trailing axis of length 2, yaw and radii none). Touching (zero distance) is
*not* an overlap, as in :mod:`nmm_envs.task.geometry`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .robot import RobotParams

__all__ = [
    "base_footprint",
    "capsules_overlap_rects",
    "point_rect_distance",
    "rect_corners",
    "rect_gap",
    "rect_gaps",
    "rects_overlap",
    "segment_rect_distance",
]

_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def rect_corners(center, half, yaw) -> np.ndarray:
    """Corners of oriented rectangles, shape (..., 4, 2), counter-clockwise from (+hx, +hy).

    Parameters
    ----------
    center : array (..., 2)
        Centres, m.
    half : array (..., 2)
        Half sizes along the rectangles' own axes, m.
    yaw : array (...,)
        Orientations, rad.
    """
    center = np.asarray(center, dtype=float)
    half = np.asarray(half, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    local = _SIGNS * half[..., None, :]
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return center[..., None, :] + np.stack([x, y], axis=-1)


def _points(arr, lead: tuple) -> np.ndarray:
    """Points (..., 2) broadcast to ``lead + (2,)``, as a C-contiguous (M, 2)."""
    a = np.broadcast_to(np.asarray(arr, dtype=float), lead + (2,))
    return np.ascontiguousarray(a).reshape(-1, 2)


def _values(arr, lead: tuple) -> np.ndarray:
    """Values (...,) broadcast to ``lead``, as a C-contiguous (M,)."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(arr, dtype=float), lead)).reshape(-1)


def _lead(points=(), values=()) -> tuple:
    """The broadcast leading shape of point arrays (..., 2) and value arrays (...)."""
    return np.broadcast_shapes(*(np.shape(p)[:-1] for p in points),
                               *(np.shape(v) for v in values))


def _result(out: np.ndarray, lead: tuple):
    out = out.reshape(lead)
    return out[()] if out.ndim == 0 else out


def rect_gap(center1, yaw1, half1, center2, yaw2, half2) -> np.ndarray:
    """Separating-axis gap (m) between oriented rectangles, broadcast over leading axes.

    The largest, over the four edge normals (two per rectangle), of the distance between the
    rectangles' projections: > 0 disjoint (and at least that far apart), < 0 overlapping
    (by at most that depth along the best axis), 0 touching. Computed by :func:`rect_gap_one`.

    Parameters
    ----------
    center1, center2 : array (..., 2)
        Centres, m.
    yaw1, yaw2 : array (...,)
        Orientations, rad.
    half1, half2 : array (..., 2)
        Half sizes (hx, hy), m.
    """
    lead = _lead((center1, half1, center2, half2), (yaw1, yaw2))
    out = np.empty(math.prod(lead))
    _rect_gap_kernel(_points(center1, lead), _values(yaw1, lead), _points(half1, lead),
                     _points(center2, lead), _values(yaw2, lead), _points(half2, lead), out)
    return _result(out, lead)


def rect_gaps(center1, yaw1, half1, center2, yaw2, half2) -> np.ndarray:
    """The :func:`rect_gap` of every rectangle of a set to every one of another, (..., K).

    Equal to ``rect_gap(center1[..., None, :], yaw1[..., None], half1[..., None, :], center2,
    yaw2, half2)`` (the same arithmetic per pair), without broadcasting every argument to
    (..., K) first.

    Parameters
    ----------
    center1, yaw1, half1 : array (..., 2), (...,), (..., 2)
        The first set (any leading shape; ``half1`` may be one (2,) for all), m, rad, m.
    center2, yaw2, half2 : array (K, 2), (K,), (K, 2)
        The second set.
    """
    c1 = np.asarray(center1, dtype=float)
    lead = c1.shape[:-1]
    c2 = np.ascontiguousarray(center2, dtype=float).reshape(-1, 2)
    K = c2.shape[0]
    out = np.empty((math.prod(lead), K))
    _rect_gaps_kernel(_points(c1, lead), _values(yaw1, lead), _points(half1, lead), c2,
                      _values(yaw2, (K,)), _points(half2, (K,)), out)
    return out.reshape(lead + (K,))


def rects_overlap(center1, half1, yaw1, center2, half2, yaw2) -> np.ndarray:
    """Separating-axis test of oriented rectangles: :func:`rect_gap` ``< 0``.

    Two rectangles overlap unless their projections onto one of the four edge normals (two
    per rectangle) are disjoint. Touching rectangles do not overlap.

    Parameters
    ----------
    center1, center2 : array (..., 2)
        Centres, m.
    half1, half2 : array (..., 2)
        Half sizes (hx, hy), m.
    yaw1, yaw2 : array (...,)
        Orientations, rad.

    Returns
    -------
    ndarray of bool, shape (...)
        The broadcast shape of the inputs (without the trailing 2).
    """
    return rect_gap(center1, yaw1, half1, center2, yaw2, half2) < 0.0


def point_rect_distance(points, center, half, yaw) -> np.ndarray:
    """Euclidean distance (m, >= 0; zero inside) from points (..., 2) to oriented rectangles."""
    lead = _lead((points, center, half), (yaw,))
    out = np.empty(math.prod(lead))
    _point_rect_kernel(_points(points, lead), _points(center, lead), _points(half, lead),
                       _values(yaw, lead), out)
    return _result(out, lead)


def segment_rect_distance(start, end, center, half, yaw) -> np.ndarray:
    """Exact distance (m, >= 0) between segments and oriented rectangles.

    Zero when they intersect (separating-axis test on the rectangle's two axes and the
    segment's normal); otherwise the smallest of the segment endpoints' distances to the
    rectangle and the rectangle corners' distances to the segment (for two disjoint convex sets
    in the plane the closest pair always involves a vertex of one of them). A zero-length
    segment is a point. Computed by :func:`segment_rect_distance_one`.

    Parameters
    ----------
    start, end : array (..., 2)
        Segment endpoints, m.
    center, half, yaw
        Rectangles as in :func:`rects_overlap`.

    Returns
    -------
    ndarray, shape (...)
    """
    lead = _lead((start, end, center, half), (yaw,))
    out = np.empty(math.prod(lead))
    _segment_rect_kernel(_points(start, lead), _points(end, lead), _points(center, lead),
                         _points(half, lead), _values(yaw, lead), out)
    return _result(out, lead)


def capsules_overlap_rects(start, end, radius, center, half, yaw) -> np.ndarray:
    """Whether capsules (segments of radius ``radius``, m) overlap oriented rectangles.

    Overlap means ``segment_rect_distance < radius``. A disc is a capsule with
    ``start == end``. Shapes broadcast as in :func:`segment_rect_distance`; ``radius`` (...,).
    """
    return segment_rect_distance(start, end, center, half, yaw) < np.asarray(radius, dtype=float)


# -- the compiled single-shape routines (the one home of the formulas) -----------------------
@numba.njit(nogil=True)
def rect_gap_one(c1x, c1y, cos1, sin1, h1x, h1y, c2x, c2y, cos2, sin2, h2x, h2y
                 ):  # pragma: no cover - compiled
    """:func:`rect_gap` of two rectangles given by centre, ``cos``/``sin`` of the yaw and half
    sizes (m): the largest over the four edge normals ``a`` of
    ``|a.d| - h1x |a.x1| - h1y |a.y1| - h2x |a.x2| - h2y |a.y2|`` (``d = c2 - c1``; x, y the
    rectangles' unit axes)."""
    dx, dy = c2x - c1x, c2y - c1y
    gap = -math.inf
    for m in range(4):
        if m == 0:
            ax, ay = cos1, sin1
        elif m == 1:
            ax, ay = -sin1, cos1
        elif m == 2:
            ax, ay = cos2, sin2
        else:
            ax, ay = -sin2, cos2
        g = (abs(ax * dx + ay * dy) - h1x * abs(ax * cos1 + ay * sin1)
             - h1y * abs(ax * -sin1 + ay * cos1) - h2x * abs(ax * cos2 + ay * sin2)
             - h2y * abs(ax * -sin2 + ay * cos2))
        if g > gap or g != g:  # NaN propagates, as in np.max
            gap = g
    return gap


@numba.njit(nogil=True)
def _point_box_distance(px, py, hx, hy):  # pragma: no cover - compiled
    """Distance (>= 0) from the local point (px, py) to the box [-h, h]."""
    return math.hypot(max(abs(px) - hx, 0.0), max(abs(py) - hy, 0.0))


@numba.njit(nogil=True)
def _point_segment_distance(px, py, ax, ay, bx, by):  # pragma: no cover - compiled
    """Distance from the point p to the segment a-b."""
    abx, aby = bx - ax, by - ay
    apx, apy = px - ax, py - ay
    den = abx * abx + aby * aby
    t = (apx * abx + apy * aby) / den if den > 0 else 0.0
    t = min(max(t, 0.0), 1.0)
    return math.hypot(apx - t * abx, apy - t * aby)


@numba.njit(nogil=True)
def segment_rect_distance_one(sx, sy, ex, ey, cx, cy, cos, sin, hx, hy
                              ):  # pragma: no cover - compiled
    """:func:`segment_rect_distance` of the segment s-e and the rectangle given by centre,
    ``cos``/``sin`` of its yaw and half sizes (m)."""
    rx, ry = sx - cx, sy - cy
    ax, ay = cos * rx + sin * ry, -sin * rx + cos * ry  # the segment in the rectangle's frame
    rx, ry = ex - cx, ey - cy
    bx, by = cos * rx + sin * ry, -sin * rx + cos * ry
    on_axes = (min(ax, bx) <= hx and max(ax, bx) >= -hx
               and min(ay, by) <= hy and max(ay, by) >= -hy)
    nx, ny = ay - by, bx - ax  # normal to the segment (unnormalised)
    if on_axes and abs(nx * ax + ny * ay) <= hx * abs(nx) + hy * abs(ny):
        return 0.0
    dist = min(_point_box_distance(ax, ay, hx, hy), _point_box_distance(bx, by, hx, hy))
    for k in range(4):  # the corners, counter-clockwise from (+hx, +hy)
        qx = hx if k == 0 or k == 3 else -hx
        qy = hy if k < 2 else -hy
        dist = min(dist, _point_segment_distance(qx, qy, ax, ay, bx, by))
    return dist


@numba.njit(nogil=True)
def _rect_gap_kernel(c1, y1, h1, c2, y2, h2, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        out[m] = rect_gap_one(c1[m, 0], c1[m, 1], math.cos(y1[m]), math.sin(y1[m]), h1[m, 0],
                              h1[m, 1], c2[m, 0], c2[m, 1], math.cos(y2[m]), math.sin(y2[m]),
                              h2[m, 0], h2[m, 1])


@numba.njit(nogil=True)
def _rect_gaps_kernel(c1, y1, h1, c2, y2, h2, out):  # pragma: no cover - compiled
    K = c2.shape[0]
    cos2, sin2 = np.empty(K), np.empty(K)
    for j in range(K):
        cos2[j], sin2[j] = math.cos(y2[j]), math.sin(y2[j])
    for m in range(c1.shape[0]):
        cos1, sin1 = math.cos(y1[m]), math.sin(y1[m])
        for j in range(K):
            out[m, j] = rect_gap_one(c1[m, 0], c1[m, 1], cos1, sin1, h1[m, 0], h1[m, 1],
                                     c2[j, 0], c2[j, 1], cos2[j], sin2[j], h2[j, 0], h2[j, 1])


@numba.njit(nogil=True)
def _point_rect_kernel(p, c, h, yaw, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        cs, sn = math.cos(yaw[m]), math.sin(yaw[m])
        rx, ry = p[m, 0] - c[m, 0], p[m, 1] - c[m, 1]
        out[m] = _point_box_distance(cs * rx + sn * ry, -sn * rx + cs * ry, h[m, 0], h[m, 1])


@numba.njit(nogil=True)
def _segment_rect_kernel(s, e, c, h, yaw, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        out[m] = segment_rect_distance_one(s[m, 0], s[m, 1], e[m, 0], e[m, 1], c[m, 0], c[m, 1],
                                           math.cos(yaw[m]), math.sin(yaw[m]), h[m, 0], h[m, 1])


def base_footprint(robot: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Rectangle covering a robot's chassis, wheels and caster, in the base frame.

    The base frame has its origin at the axle centre, x forward. The chassis box spans
    ``chassis_com_x +- chassis_half_extents[0]`` by ``+- chassis_half_extents[1]``; each wheel
    spans ``+- wheel_radius`` along x and ``+-half_track +- wheel_width / 2`` along y; the
    caster spans ``caster_x +- caster_radius``.

    Returns
    -------
    center : ndarray (2,)
        Rectangle centre in the base frame, m (on the x axis).
    half : ndarray (2,)
        Half sizes, m.
    """
    hx, hy, _ = robot.chassis_half_extents
    r = robot.wheel_radius
    x_lo = min(robot.chassis_com_x - hx, -r, robot.caster_x - robot.caster_radius)
    x_hi = max(robot.chassis_com_x + hx, r, robot.caster_x + robot.caster_radius)
    y_hi = max(hy, robot.half_track + robot.wheel_width / 2, robot.caster_radius)
    return np.array([(x_lo + x_hi) / 2, 0.0]), np.array([(x_hi - x_lo) / 2, y_hi])
