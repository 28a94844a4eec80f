"""The smoothed-corner polyline X_r0 and its first three sigma derivatives, as one compiled
loop (numba): the one home of the ramp formulas of :mod:`.baseline` (module docstring there).

``X(s) = P_0 + V_0 (s - s_0) + sum_k dV_k g_k(s - s_k)`` with the ramp ``g(x) = w R(x/w + 1/2)``,
``R(t) = t^6 - 3 t^5 + 5 t^4 / 2`` on [0, 1], 0 before and ``x`` after, so
``X' = V_0 + sum_k dV_k g'_k``, ``X'' = sum_k dV_k g''_k``, ``X''' = sum_k dV_k g'''_k``. Corners
whose window lies ahead of ``s`` contribute exactly nothing and are skipped; padded corners of a
stacked batch (knot at ``1e18``) are such corners.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["polyline_terms", "ramp_point"]


def polyline_terms(sigma, s0, p0, v0, corners, widths, dv):
    """X_r0, X', X'', X''' of E smoothed polylines at their own sigmas.

    Parameters
    ----------
    sigma : ndarray (E, ...)
        Path parameters; row e is evaluated on polyline e.
    s0 : ndarray (E,)
        First knot of each polyline.
    p0, v0 : ndarray (E, 2)
        First vertex (m) and first segment's sigma-velocity (m per unit sigma).
    corners, widths : ndarray (E, C)
        Interior knots and their window widths (sigma units).
    dv : ndarray (E, C, 2)
        Velocity change at each corner.

    Returns
    -------
    x0, x1, x2, x3 : ndarray (E, ..., 2)
    """
    s = np.asarray(sigma, dtype=np.float64)
    E = s.shape[0]
    flat = np.ascontiguousarray(s.reshape(E, -1))
    out = np.empty((4,) + flat.shape + (2,))
    _kernel(flat, np.ascontiguousarray(s0, np.float64), np.ascontiguousarray(p0, np.float64),
            np.ascontiguousarray(v0, np.float64), np.ascontiguousarray(corners, np.float64),
            np.ascontiguousarray(widths, np.float64), np.ascontiguousarray(dv, np.float64), out)
    out = out.reshape((4,) + s.shape + (2,))
    return out[0], out[1], out[2], out[3]


@numba.njit(nogil=True, inline="always")
def ramp_point(x, e, s0, p0, v0, cs, w, dv):  # pragma: no cover - compiled
    """X_r0, X', X'', X''' (8 scalars: x, y of each) of stacked polyline ``e`` at sigma ``x``."""
    a0 = p0[e, 0] + (x - s0[e]) * v0[e, 0]
    a1 = p0[e, 1] + (x - s0[e]) * v0[e, 1]
    b0, b1 = v0[e, 0], v0[e, 1]
    c0 = c1 = d0 = d1 = 0.0
    for k in range(cs.shape[1]):
        wk = w[e, k]
        u = x - cs[e, k]
        t = u / wk + 0.5
        if t <= 0.0:
            continue  # the window lies ahead: g = g' = g'' = g''' = 0
        if t >= 1.0:
            g, g1, g2, g3 = u, 1.0, 0.0, 0.0
        else:
            t2 = t * t
            g = wk * (t2 * t2) * (t2 - 3.0 * t + 2.5)
            g1 = t2 * t * (t * (6.0 * t - 15.0) + 10.0)
            g2 = 30.0 * t2 * (t - 1.0) * (t - 1.0) / wk
            g3 = 60.0 * t * (2.0 * t - 1.0) * (t - 1.0) / (wk * wk)
        dx, dy = dv[e, k, 0], dv[e, k, 1]
        a0 += g * dx
        a1 += g * dy
        b0 += g1 * dx
        b1 += g1 * dy
        c0 += g2 * dx
        c1 += g2 * dy
        d0 += g3 * dx
        d1 += g3 * dy
    return a0, a1, b0, b1, c0, c1, d0, d1


@numba.njit(nogil=True)
def _kernel(s, s0, p0, v0, cs, w, dv, out):  # pragma: no cover - compiled
    E, m = s.shape
    for e in range(E):
        for j in range(m):
            a0, a1, b0, b1, c0, c1, d0, d1 = ramp_point(s[e, j], e, s0, p0, v0, cs, w, dv)
            out[0, e, j, 0], out[0, e, j, 1] = a0, a1
            out[1, e, j, 0], out[1, e, j, 1] = b0, b1
            out[2, e, j, 0], out[2, e, j, 1] = c0, c1
            out[3, e, j, 0], out[3, e, j, 1] = d0, d1
