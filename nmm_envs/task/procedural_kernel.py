"""Compiled rejection tests of the procedural sampler (:mod:`.procedural`), decided early.

The sampler rejects a candidate formation or obstacle when a least distance over many
points falls below a margin. These loops compute the same values, point by point, with the
same scalar formulas (:func:`~nmm_envs.task.geometry.box_distance`,
:func:`~nmm_envs.sim.geometry2d.rect_gap_one`), and stop at the first point that decides;
points that a bound shows to be far clear of a box are not evaluated. Every decision is
exactly the one the minima over all points give, so the sampler draws the same scenarios.
"""

from __future__ import annotations

import math

import numba

from ..sim.geometry2d import rect_gap_one
from .geometry import box_distance

__all__ = ["arms_apart", "gaps_at_least", "obstacle_fits", "rects_clear"]

_SLACK = 1e-9  # m: a bound must clear the margin by this much (rounding is ~1e-15 m)
_SQRT_HALF = math.sqrt(0.5)


@numba.njit(nogil=True)
def arms_apart(ee, base, t, limit):  # pragma: no cover - compiled
    """Whether the arm segments ``ee_i base_i`` (n, 2 each) of every pair i < j are at least
    ``limit`` (m) apart by the sampled distance: the least over the points ``p + t_k (q - p)``
    (``t`` (m,)) of both segments (the sampler's approximation of the segments' distance)."""
    n, m = ee.shape[0], t.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(m):
                ax = ee[i, 0] + t[k] * (base[i, 0] - ee[i, 0])
                ay = ee[i, 1] + t[k] * (base[i, 1] - ee[i, 1])
                for q in range(m):
                    dx = ax - (ee[j, 0] + t[q] * (base[j, 0] - ee[j, 0]))
                    dy = ay - (ee[j, 1] + t[q] * (base[j, 1] - ee[j, 1]))
                    if math.sqrt(dx * dx + dy * dy) < limit:
                        return False
    return True


@numba.njit(nogil=True)
def _point_below(p, box, limit):  # pragma: no cover - compiled
    """Whether a point of ``p`` (P, 2) lies at a signed distance < ``limit`` (m) from the box
    ``(cx, cy, hx, hy, yaw)``."""
    cx, cy, hx, hy, yaw = box
    r = math.hypot(hx, hy)
    for k in range(p.shape[0]):
        d = math.hypot(p[k, 0] - cx, p[k, 1] - cy)
        if d > r and d - r > limit + _SLACK:
            continue  # outside the circumcircle: the distance is at least d - r
        if box_distance(p[k, 0], p[k, 1], cx, cy, hx, hy, yaw) < limit:
            return True
    return False


@numba.njit(nogil=True)
def _gap_below(c, y, h, box, limit, inclusive):  # pragma: no cover - compiled
    """Whether a rectangle (centres ``c`` (P, 2), yaws ``y`` (P,), half sizes ``h`` (2,)) has
    a gap to the box ``(cx, cy, hx, hy, yaw)`` below ``limit`` (m; ``inclusive``: or equal)."""
    cx, cy, hx, hy, yaw = box
    cos2, sin2 = math.cos(yaw), math.sin(yaw)
    reach = math.hypot(h[0], h[1]) + math.hypot(hx, hy)
    for k in range(c.shape[0]):
        # the gap is at least |d| / sqrt 2 - r1 - r2: one of a rectangle's two normals has
        # |d.a| >= |d| / sqrt 2, and a projection's half width is at most the circumradius
        if _SQRT_HALF * math.hypot(cx - c[k, 0], cy - c[k, 1]) - reach > limit + _SLACK:
            continue
        g = rect_gap_one(c[k, 0], c[k, 1], math.cos(y[k]), math.sin(y[k]), h[0], h[1], cx, cy,
                         cos2, sin2, hx, hy)
        if g < limit or (inclusive and g == limit):
            return True
    return False


@numba.njit(nogil=True)
def obstacle_fits(box, path, ee, obj_c, obj_y, obj_h, shrunk_node, shrunk_c, shrunk_y,
                  full_c, full_y, foot_h, margins):  # pragma: no cover - compiled
    """Whether a candidate box ``(cx, cy, hx, hy, yaw)`` passes the sampler's clearance tests
    over a sweep of the path (points flattened to (P, 2), yaws (P,)).

    ``margins`` = (path, ee, clear, node, touch), m: the baseline points ``path`` and the EE
    nodes ``ee`` keep a signed distance >= path / ee, the object boxes (``obj_*``) and the
    shrunk base footprints (``shrunk_c``, ``shrunk_y``, half sizes ``foot_h``) a gap >=
    clear, the shrunk base nodes a signed distance >= node; and some unshrunk footprint
    (``full_*``) penetrates the box by at least touch (a gap <= -touch). The tests of
    ``clearance._measure``'s minima.
    """
    m_path, m_ee, m_clear, m_node, m_touch = margins
    if _point_below(path, box, m_path) or _point_below(ee, box, m_ee):
        return False
    if _point_below(shrunk_node, box, m_node):
        return False
    if _gap_below(obj_c, obj_y, obj_h, box, m_clear, False):
        return False
    if _gap_below(shrunk_c, shrunk_y, foot_h, box, m_clear, False):
        return False
    return _gap_below(full_c, full_y, foot_h, box, -m_touch, True)


@numba.njit(nogil=True)
def rects_clear(c, y, h, centres, yaw, half):  # pragma: no cover - compiled
    """Whether every rectangle (centres ``c`` (P, 2), yaws ``y`` (P,), half sizes ``h`` (2,))
    has a gap > 0 to every box (``centres`` (K, 2), ``yaw`` (K,), ``half`` (K, 2)): the
    arguments of :func:`~nmm_envs.sim.geometry2d.rect_gaps`, in its order."""
    for j in range(centres.shape[0]):
        box = (centres[j, 0], centres[j, 1], half[j, 0], half[j, 1], yaw[j])
        if _gap_below(c, y, h, box, 0.0, True):
            return False
    return True


@numba.njit(nogil=True)
def gaps_at_least(box, others, limit):  # pragma: no cover - compiled
    """Whether the box ``(cx, cy, hx, hy, yaw)`` has a gap >= ``limit`` (m) to every one of
    ``others`` (K, 5), the gap :func:`~nmm_envs.sim.geometry2d.rect_gap` gives."""
    cx, cy, hx, hy, yaw = box
    c1, s1 = math.cos(yaw), math.sin(yaw)
    for j in range(others.shape[0]):
        o = others[j]
        if rect_gap_one(cx, cy, c1, s1, hx, hy, o[0], o[1], math.cos(o[4]), math.sin(o[4]), o[2],
                        o[3]) < limit:
            return False
    return True
