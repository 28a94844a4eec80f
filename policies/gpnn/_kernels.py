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
def _recover(k, r, rl, c, Y, ks, d, W, Linv, z, u, y):
    """Problem ``k`` with scaled dual ``Y[ks]`` (factor rows ``r`` of ``W``, ``d`` and ``rl`` of
    ``Linv``): ``z = Ws' Y - L^-1 c_k``, ``u_k = L^-T z`` and the dual ``y_k = D Y``."""
    mc, nu = W.shape[1], W.shape[2]
    kc = k if c.shape[0] > 1 else 0
    for a in range(nu):
        zc = 0.0
        for b in range(nu):
            zc += Linv[rl, a, b] * c[kc, b]
        wy = 0.0
        for i in range(mc):
            wy += W[r, i, a] * Y[ks, i]
        z[a] = wy - zc
    for a in range(nu):
        acc = 0.0
        for b in range(nu):
            acc += Linv[rl, b, a] * z[b]
        u[k, a] = acc
    for i in range(mc):
        y[k, i] = Y[ks, i] * d[r, i]


@numba.njit(nogil=True)
def start(rows, c, l, h, y0, d, dinv, W, Linv, tol2):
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
    W : ndarray (b or 1, mc, nu)
        ``Ws = D A L^-T``.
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
    mc, nu = W.shape[1], W.shape[2]
    Y = np.empty((n, mc))
    u = np.empty((n, nu))
    y = np.empty((n, mc))
    res = np.empty(n)
    todo = np.empty(n, dtype=np.bool_)
    z = np.empty(nu)
    Yk = np.empty((1, mc))
    for k in range(n):
        r = rows[k] if W.shape[0] > 1 else 0
        rl = r if Linv.shape[0] > 1 else 0
        ky = k if y0.shape[0] > 1 else 0
        kl = k if l.shape[0] > 1 else 0
        kh = k if h.shape[0] > 1 else 0
        for i in range(mc):
            Yk[0, i] = y0[ky, i] * dinv[r, i]
        _recover(k, r, rl, c, Yk, 0, d, W, Linv, z, u, y)
        emax = 0.0
        esq = 0.0
        for i in range(mc):
            f = 0.0
            for a in range(nu):
                f += W[r, i, a] * z[a]
            t = f - Yk[0, i]
            lo = l[kl, i] * d[r, i]
            hi = h[kh, i] * d[r, i]
            e = f - min(max(t, lo), hi)
            emax = max(emax, abs(e))
            esq += e * e
        res[k] = emax
        todo[k] = esq > tol2
        if todo[k]:
            for i in range(mc):
                Y[k, i] = Yk[0, i]
    return Y, u, y, res, todo


@numba.njit(nogil=True)
def primal(rows, c, Y, d, W, Linv):
    """The primal points ``u`` (n, nu) and original-unit duals ``y`` (n, mc) of scaled duals
    ``Y`` (n, mc); ``rows``, ``c``, ``d``, ``W``, ``Linv`` as in :func:`start`."""
    n = rows.shape[0]
    mc, nu = W.shape[1], W.shape[2]
    u = np.empty((n, nu))
    y = np.empty((n, mc))
    z = np.empty(nu)
    for k in range(n):
        r = rows[k] if W.shape[0] > 1 else 0
        rl = r if Linv.shape[0] > 1 else 0
        _recover(k, r, rl, c, Y, k, d, W, Linv, z, u, y)
    return u, y
