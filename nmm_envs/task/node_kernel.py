"""The node formulas of eq. 23 as one compiled loop (numba), behind :func:`compose_nodes`.

Given the baseline at each node's sigma and the scaled offsets ``Y l``, ``Ydot l`` and
``Yddot l`` (the formation transform applied; :mod:`.virtual_structure` documents the
formulas), every node's position, velocity, acceleration and ``dGamma/dsigma`` are computed in
one pass over nodes instead of some thirty array operations.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["node_formulas", "node_point", "preview_nodes"]


def node_formulas(phi, dphi, ddphi, pos, d1, d2, yl, ydl, yddl, sd, sdd):
    """Eq. 23's node quantities, broadcast over leading axes.

    Parameters
    ----------
    phi, dphi, ddphi : array (...,)
        Baseline tangent angle (rad) and its sigma derivatives at each node.
    pos, d1, d2 : array (..., 2)
        Baseline point X_r0 (m) and its first two sigma derivatives.
    yl, ydl, yddl : array (..., 2)
        ``Y l``, ``Ydot l`` (m/s), ``Yddot l`` (m/s^2): the offsets with the formation scale,
        its rate and its acceleration applied (before the rotation).
    sd, sdd : array (...,)
        Path-parameter rate (1/s) and its derivative (1/s^2).

    Returns
    -------
    pos, vel, acc, dgds : ndarray (..., 2)
        Node position (m), velocity (m/s), acceleration (m/s^2) and ``dGamma/dsigma``.
    """
    # zero inputs (no formation rate or acceleration, no sigma_ddot: the common case) are not
    # broadcast to full arrays: the kernel skips them
    zero = [not np.any(a) for a in (ydl, yddl, sdd)]
    shape = np.broadcast_shapes(np.shape(phi), np.shape(dphi), np.shape(ddphi),
                                np.shape(pos)[:-1], np.shape(d1)[:-1], np.shape(d2)[:-1],
                                np.shape(yl)[:-1], np.shape(ydl)[:-1], np.shape(yddl)[:-1],
                                np.shape(sd), np.shape(sdd))
    m = int(np.prod(shape))

    def flat(a, vec, skip=False):
        if skip:
            return np.zeros((1, 2) if vec else (1,))
        full = shape + (2,) if vec else shape
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float64), full)).reshape(
            (m, 2) if vec else (m,))

    out = np.empty((4, m, 2))
    _kernel(flat(phi, False), flat(dphi, False), flat(ddphi, False), flat(pos, True),
            flat(d1, True), flat(d2, True), flat(yl, True), flat(ydl, True, zero[0]),
            flat(yddl, True, zero[1]), flat(sd, False), flat(sdd, False, zero[2]),
            not zero[0], not zero[1], not zero[2], out)
    out = out.reshape((4,) + shape + (2,))
    return out[0], out[1], out[2], out[3]


@numba.njit(nogil=True, inline="always")
def node_point(c, s, p1, p2, v, a, ylx, yly, ydlx, ydly, yddlx, yddly, x0x, x0y, x1x, x1y, x2x,
               x2y):  # pragma: no cover - compiled
    """One node of eq. 23: position, velocity, acceleration, dGamma/dsigma (8 scalars) from
    cos/sin of phi, phi', phi'', sigma_dot, sigma_ddot, Y l, Ydot l, Yddot l, X_r0, X', X''."""
    # q = R Y l, qd = R Ydot l, qdd = R Yddot l
    qx = c * ylx - s * yly
    qy = s * ylx + c * yly
    qdx = c * ydlx - s * ydly
    qdy = s * ydlx + c * ydly
    qddx = c * yddlx - s * yddly
    qddy = s * yddlx + c * yddly
    gx = x1x + p1 * -qy  # dGamma/dsigma = X' + phi' S q
    gy = x1y + p1 * qx
    k = 2.0 * p1 * v
    return (x0x + qx, x0y + qy, gx * v + qdx, gy * v + qdy,
            ((x2x + p2 * -qy) - p1 * p1 * qx) * (v * v) + gx * a + qddx + k * -qdy,
            ((x2y + p2 * qx) - p1 * p1 * qy) * (v * v) + gy * a + qddy + k * qdx, gx, gy)


@numba.njit(nogil=True)
def _kernel(phi, dphi, ddphi, pos, d1, d2, yl, ydl, yddl, sd, sdd, moving, accel, varying, out
            ):  # pragma: no cover - compiled
    # moving / accel / varying False: ydl / yddl / sdd are zero (passed as (1, ...) dummies)
    for i in range(phi.shape[0]):
        a = sdd[i] if varying else 0.0
        ydx, ydy = (ydl[i, 0], ydl[i, 1]) if moving else (0.0, 0.0)
        yddx, yddy = (yddl[i, 0], yddl[i, 1]) if accel else (0.0, 0.0)
        r = node_point(np.cos(phi[i]), np.sin(phi[i]), dphi[i], ddphi[i], sd[i], a, yl[i, 0],
                       yl[i, 1], ydx, ydy, yddx, yddy, pos[i, 0], pos[i, 1], d1[i, 0], d1[i, 1],
                       d2[i, 0], d2[i, 1])
        for q in range(4):
            out[q, i, 0], out[q, i, 1] = r[2 * q], r[2 * q + 1]


def preview_nodes(b, ee_off, base_off, rate, v_s, end, scales, scale_rates):
    """The EE and base nodes of a batch's references now and H steps ahead, in one pass.

    Parameters
    ----------
    b : BaselineState
        The baseline at the nodes' sigmas, leading shape (R, 2, H + 1, n): structure (EE,
        base), step k + j, node.
    ee_off, base_off : ndarray (R, n, 2)
        Node offsets of the two structures, m.
    rate : ndarray (R, 2, n)
        sigma_dot of the current step's nodes (1/s); the preview rows use ``v_s`` (R,) below
        ``end`` (R,) and 0 from there on.
    scales, scale_rates : ndarray (R, H + 1)
        The base formation's uniform scale and its rate (1/s) at each step; the EE structure
        is rigid (scale 1, rate 0). sigma_ddot and Yddot are 0.

    Returns
    -------
    ndarray (4, R, 2, H + 1, n, 2)
        Position (m), velocity (m/s), acceleration (m/s^2) and dGamma/dsigma of every node.
    """
    f = np.ascontiguousarray
    out = np.empty((4,) + b.phi.shape + (2,))
    _preview(f(b.sigma), f(b.phi), f(b.dphi), f(b.ddphi), f(b.pos), f(b.d1), f(b.d2),
             f(ee_off, np.float64), f(base_off, np.float64), f(rate, np.float64),
             f(v_s, np.float64), f(end, np.float64), f(scales, np.float64),
             f(scale_rates, np.float64), out)
    return out


@numba.njit(nogil=True)
def _preview(sig, phi, dphi, ddphi, pos, d1, d2, ee_off, base_off, rate, v_s, end, scales,
             srates, out):  # pragma: no cover - compiled
    R, _, M, n = phi.shape
    ang = c = s = 0.0
    for r in range(R):
        for st in range(2):
            for j in range(M):
                y, yd = (1.0, 0.0) if st == 0 else (scales[r, j], srates[r, j])
                off = ee_off if st == 0 else base_off
                for i in range(n):
                    if j == 0:
                        v = rate[r, st, i]
                    else:
                        v = v_s[r] if sig[r, st, j, i] < end[r] else 0.0
                    lx, ly = off[r, i, 0], off[r, i, 1]
                    if i == 0 or phi[r, st, j, i] != ang:
                        ang = phi[r, st, j, i]
                        c, s = math.cos(ang), math.sin(ang)
                    q = node_point(c, s, dphi[r, st, j, i],
                                   ddphi[r, st, j, i], v, 0.0, y * lx, y * ly, yd * lx, yd * ly,
                                   0.0, 0.0, pos[r, st, j, i, 0], pos[r, st, j, i, 1],
                                   d1[r, st, j, i, 0], d1[r, st, j, i, 1], d2[r, st, j, i, 0],
                                   d2[r, st, j, i, 1])
                    for k in range(4):
                        out[k, r, st, j, i, 0] = q[2 * k]
                        out[k, r, st, j, i, 1] = q[2 * k + 1]
