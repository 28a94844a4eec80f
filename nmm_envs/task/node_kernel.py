"""The node formulas of eq. 23 as one compiled loop (numba), behind :func:`compose_nodes`.

Given the baseline at each node's sigma and the scaled offsets ``Y l``, ``Ydot l`` and
``Yddot l`` (the formation transform applied; :mod:`.virtual_structure` documents the
formulas), every node's position, velocity, acceleration and ``dGamma/dsigma`` are computed in
one pass over nodes instead of some thirty array operations.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["node_formulas"]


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


@numba.njit(nogil=True)
def _kernel(phi, dphi, ddphi, pos, d1, d2, yl, ydl, yddl, sd, sdd, moving, accel, varying, out
            ):  # pragma: no cover - compiled
    # moving / accel / varying False: ydl / yddl / sdd are zero (passed as (1, ...) dummies)
    for i in range(phi.shape[0]):
        c, s = np.cos(phi[i]), np.sin(phi[i])
        p1, p2, v = dphi[i], ddphi[i], sd[i]
        a = sdd[i] if varying else 0.0
        # q = R Y l, qd = R Ydot l, qdd = R Yddot l
        qx = c * yl[i, 0] - s * yl[i, 1]
        qy = s * yl[i, 0] + c * yl[i, 1]
        qdx = qdy = qddx = qddy = 0.0
        if moving:
            qdx = c * ydl[i, 0] - s * ydl[i, 1]
            qdy = s * ydl[i, 0] + c * ydl[i, 1]
        if accel:
            qddx = c * yddl[i, 0] - s * yddl[i, 1]
            qddy = s * yddl[i, 0] + c * yddl[i, 1]
        gx = d1[i, 0] + p1 * -qy  # dGamma/dsigma = X' + phi' S q
        gy = d1[i, 1] + p1 * qx
        out[0, i, 0] = pos[i, 0] + qx
        out[0, i, 1] = pos[i, 1] + qy
        out[1, i, 0] = gx * v + qdx
        out[1, i, 1] = gy * v + qdy
        k = 2.0 * p1 * v
        out[2, i, 0] = ((d2[i, 0] + p2 * -qy) - p1 * p1 * qx) * (v * v) + gx * a + qddx + k * -qdy
        out[2, i, 1] = ((d2[i, 1] + p2 * qx) - p1 * p1 * qy) * (v * v) + gy * a + qddy + k * qdx
        out[3, i, 0] = gx
        out[3, i, 1] = gy
