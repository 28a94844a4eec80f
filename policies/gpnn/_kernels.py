r"""Compiled row loops of a solve: the exact residual at the start point and the primal.

Both work with the rank-``nu`` factors of ``Q = Ws Ws'`` (``Ws = D A L^-T``, ``B = L L'``, ``D``
the row scaling): with ``z = Ws' y - L^-1 c``, ``Q y + q = Ws z`` and ``u = L^-T z`` (``O(mc
nu)`` per problem instead of ``O(mc^2)``). The per-problem factors are read through a row
index into a preparation's arrays, so the problems of a gathered preparation
(:meth:`~policies.gpnn.PreparedQP.take`) share the rows of the distinct ones. An array with
one row (leading axis of length 1) is shared by all problems.

:mod:`policies.gpnn.prepare` imports this module on its first solve (``numba`` is imported
then, and each kernel is compiled on its first call; nothing is cached on disk).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["primal", "start"]


@numba.njit(nogil=True)
def _recover(k, r, rl, c, Y, ks, d, Wt, Linv, z, u, y):
    """Problem ``k`` with scaled dual ``Y[ks]`` (factor rows ``r`` of ``Wt``, ``d`` and ``rl``
    of ``Linv``): ``z = Ws' Y - L^-1 c_k``, ``u_k = L^-T z`` and the dual ``y_k = D Y``."""
    nu, mc = Wt.shape[1], Wt.shape[2]
    kc = k if c.shape[0] > 1 else 0
    for a in range(nu):
        zc = 0.0
        for b in range(nu):
            zc += Linv[rl, a, b] * c[kc, b]
        wy = 0.0
        for i in range(mc):
            wy += Wt[r, a, i] * Y[ks, i]
        z[a] = wy - zc
    for a in range(nu):
        acc = 0.0
        for b in range(nu):
            acc += Linv[rl, b, a] * z[b]
        u[k, a] = acc
    for i in range(mc):
        y[k, i] = Y[ks, i] * d[r, i]


@numba.njit(nogil=True)
def start(rows, c, l, h, y0, d, dinv, Wt, Linv, tol2):
    """The start points' primal points, duals and exact projection residuals.

    Parameters
    ----------
    rows : ndarray (n,) of int
        Factor row of each problem (ignored for shared factors).
    c : ndarray (n or 1, nu)
        Linear costs.
    l, h : ndarray (n or 1, mc)
        Bounds on ``A u`` (unscaled).
    y0 : ndarray (n or 1, mc)
        Dual start points, original units (zeros for a cold start).
    d, dinv : ndarray (b or 1, mc)
        Row scaling ``D`` and its inverse.
    Wt : ndarray (b or 1, nu, mc)
        ``Ws' = L^-1 A' D`` (the rows of ``Ws = D A L^-T`` along the last axis).
    Linv : ndarray (b or 1, nu, nu)
        ``L^-1``.
    tol2 : float
        Squared tolerance of the scaled residual's 2-norm (negative: every problem is left).

    Returns
    -------
    Y : ndarray (n, mc)
        Scaled start points ``D^-1 y0``, written only in the rows of ``todo``.
    u : ndarray (n, nu)
        The start points' primal points ``B^-1 (A' y0 - c)``.
    y : ndarray (n, mc)
        ``D Y`` (the dual in original units).
    res : ndarray (n,)
        Infinity norm of the scaled residual ``e(Y) = F - P_[Dl, Dh](F - Y)``, ``F = Q Y +
        q``.
    todo : ndarray (n,) of bool
        ``|e(Y)|^2 > tol2``: the problems left to integrate.
    """
    n = rows.shape[0]
    nu, mc = Wt.shape[1], Wt.shape[2]
    Y = np.empty((n, mc))
    u = np.empty((n, nu))
    y = np.empty((n, mc))
    res = np.empty(n)
    todo = np.empty(n, dtype=np.bool_)
    z = np.empty(nu)
    Yk = np.empty((1, mc))
    F = np.empty(mc)
    for k in range(n):
        r = rows[k] if Wt.shape[0] > 1 else 0
        rl = r if Linv.shape[0] > 1 else 0
        ky = k if y0.shape[0] > 1 else 0
        kl = k if l.shape[0] > 1 else 0
        kh = k if h.shape[0] > 1 else 0
        for i in range(mc):
            Yk[0, i] = y0[ky, i] * dinv[r, i]
        _recover(k, r, rl, c, Yk, 0, d, Wt, Linv, z, u, y)
        # F = Ws z = Q Y + q, then e = F - P(F - Y), in loops along the rows
        for i in range(mc):
            F[i] = 0.0
        for a in range(nu):
            za = z[a]
            for i in range(mc):
                F[i] += Wt[r, a, i] * za
        emax = 0.0
        esq = 0.0
        for i in range(mc):
            e = F[i] - min(max(F[i] - Yk[0, i], l[kl, i] * d[r, i]), h[kh, i] * d[r, i])
            emax = max(emax, abs(e))
            esq += e * e
        res[k] = emax
        todo[k] = esq > tol2
        if todo[k]:
            for i in range(mc):
                Y[k, i] = Yk[0, i]
    return Y, u, y, res, todo


@numba.njit(nogil=True)
def primal(rows, c, Y, d, Wt, Linv):
    """The primal points ``u`` (n, nu) and original-unit duals ``y`` (n, mc) of scaled duals
    ``Y`` (n, mc); ``rows``, ``c``, ``d``, ``Wt``, ``Linv`` as in :func:`start`."""
    n = rows.shape[0]
    nu, mc = Wt.shape[1], Wt.shape[2]
    u = np.empty((n, nu))
    y = np.empty((n, mc))
    z = np.empty(nu)
    for k in range(n):
        r = rows[k] if Wt.shape[0] > 1 else 0
        rl = r if Linv.shape[0] > 1 else 0
        _recover(k, r, rl, c, Y, k, d, Wt, Linv, z, u, y)
    return u, y
