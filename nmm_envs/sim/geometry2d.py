"""Planar collision geometry (oriented rectangles, capsules): contacts and clearances.

The ideal backend (:mod:`nmm_envs.sim.ideal_world`) has no physics engine, so its contact
read-out comes from these exact planar tests:

* :func:`rect_gap` / :func:`rects_overlap`: separating-axis gap and test of two oriented
  rectangles (the bases' footprints, the object, the obstacles; the procedural generator's
  clearances);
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

import numpy as np

from .robot import RobotParams

__all__ = [
    "base_footprint",
    "capsules_overlap_rects",
    "point_rect_distance",
    "rect_corners",
    "rect_gap",
    "rects_overlap",
    "segment_rect_distance",
]

_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def _axes(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit x and y axes, shape (..., 2), of frames rotated by ``yaw`` (...,)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def _to_local(points: np.ndarray, center: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World points (..., 2) expressed in the frame at ``center`` rotated by ``yaw``."""
    rel = np.asarray(points, dtype=float) - center
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * rel[..., 0] + s * rel[..., 1]
    y = -s * rel[..., 0] + c * rel[..., 1]
    return np.stack([x, y], axis=-1)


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


def rect_gap(center1, yaw1, half1, center2, yaw2, half2) -> np.ndarray:
    """Separating-axis gap (m) between oriented rectangles, broadcast over leading axes.

    The largest, over the four edge normals (two per rectangle), of the distance between the
    rectangles' projections: > 0 disjoint (and at least that far apart), < 0 overlapping
    (by at most that depth along the best axis), 0 touching.

    Parameters
    ----------
    center1, center2 : array (..., 2)
        Centres, m.
    yaw1, yaw2 : array (...,)
        Orientations, rad.
    half1, half2 : array (..., 2)
        Half sizes (hx, hy), m.
    """
    d = np.asarray(center2, float) - np.asarray(center1, float)
    h1, h2 = np.asarray(half1, float), np.asarray(half2, float)
    axes = [a for y in (yaw1, yaw2) for a in _axes(np.asarray(y, float))]
    gaps = []
    for a in axes:
        p = [np.abs(a[..., 0] * v[..., 0] + a[..., 1] * v[..., 1]) for v in (d, *axes)]
        gaps.append(p[0] - h1[..., 0] * p[1] - h1[..., 1] * p[2] - h2[..., 0] * p[3]
                    - h2[..., 1] * p[4])
    return np.max(gaps, axis=0)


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


def _point_box_distance_local(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance (>= 0) from local points (..., 2) to the axis-aligned box [-half, half]."""
    q = np.maximum(np.abs(p) - half, 0.0)
    return np.hypot(q[..., 0], q[..., 1])


def point_rect_distance(points, center, half, yaw) -> np.ndarray:
    """Euclidean distance (m, >= 0; zero inside) from points (..., 2) to oriented rectangles."""
    local = _to_local(points, np.asarray(center, dtype=float), np.asarray(yaw, dtype=float))
    return _point_box_distance_local(local, np.asarray(half, dtype=float))


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments a-b (broadcast, trailing axis 2)."""
    ab = b - a
    ap = p - a
    den = ab[..., 0] ** 2 + ab[..., 1] ** 2
    num = ap[..., 0] * ab[..., 0] + ap[..., 1] * ab[..., 1]
    num, den = np.broadcast_arrays(num, den)
    t = np.clip(np.divide(num, den, out=np.zeros(num.shape), where=den > 0), 0.0, 1.0)
    diff = ap - t[..., None] * ab
    return np.hypot(diff[..., 0], diff[..., 1])


def segment_rect_distance(start, end, center, half, yaw) -> np.ndarray:
    """Exact distance (m, >= 0) between segments and oriented rectangles.

    Zero when they intersect (separating-axis test on the rectangle's two axes and the
    segment's normal); otherwise the smallest of the segment endpoints' distances to the
    rectangle and the rectangle corners' distances to the segment (for two disjoint convex sets
    in the plane the closest pair always involves a vertex of one of them). A zero-length
    segment is a point.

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
    center = np.asarray(center, dtype=float)
    half = np.asarray(half, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    a = _to_local(start, center, yaw)
    b = _to_local(end, center, yaw)
    a, b = np.broadcast_arrays(a, b)
    half_b = np.broadcast_to(half, a.shape)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    on_axes = np.all((lo <= half_b) & (hi >= -half_b), axis=-1)
    nx, ny = a[..., 1] - b[..., 1], b[..., 0] - a[..., 0]  # normal to the segment (unnormalised)
    reach = half_b[..., 0] * np.abs(nx) + half_b[..., 1] * np.abs(ny)
    on_normal = np.abs(nx * a[..., 0] + ny * a[..., 1]) <= reach
    hit = on_axes & on_normal
    d_end = np.minimum(_point_box_distance_local(a, half_b), _point_box_distance_local(b, half_b))
    corners = _SIGNS * half_b[..., None, :]  # (..., 4, 2)
    d_corner = _point_segment_distance(corners, a[..., None, :], b[..., None, :]).min(axis=-1)
    return np.where(hit, 0.0, np.minimum(d_end, d_corner))


def capsules_overlap_rects(start, end, radius, center, half, yaw) -> np.ndarray:
    """Whether capsules (segments of radius ``radius``, m) overlap oriented rectangles.

    Overlap means ``segment_rect_distance < radius``. A disc is a capsule with
    ``start == end``. Shapes broadcast as in :func:`segment_rect_distance`; ``radius`` (...,).
    """
    return segment_rect_distance(start, end, center, half, yaw) < np.asarray(radius, dtype=float)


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
