"""The implicit steps (added machinery, not the paper's network): active-set jumps.

The GPNN vector field is piecewise affine. The limit ``h -> inf`` of a linearly implicit Euler
step of the network jumps to the equilibrium of the current affine piece: a semismooth-Newton
/ primal-dual active-set step (package docstring, "Discretisation 2"). :func:`jump` computes
those equilibria for a batch of problems, :func:`jump_and_check` adds the projection residual
at the landing point and the trust test on the jump's length. The integration
(:mod:`policies.gpnn.integrate`) accepts a jump only if it lands on a solution.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ._linalg import _pinv_sym, _rowmat, _sumsq

if TYPE_CHECKING:  # pragma: no cover - annotations only
    from .prepare import PreparedQP

__all__ = ["jump", "jump_and_check"]

_SLIDE_TOL = 1e-9  # relative inconsistency of a singular piece that triggers a ratio step


def jump_and_check(prep: PreparedQP, Q, Y, T, q, ls, hs, lse, hse, gain2, ee):
    """An active-set jump from ``Y`` and its projection residual at the landing point.

    Returns the landing dual ``YN``, ``FN = Q YN + q``, ``TN = FN - YN``, the residual ``EN`` and
    its squared norm ``eN``, and ``valid``: a jump much longer than the current residual
    (``|YN - Y|^2 > gain2 * ee``) comes from a (nearly) singular piece and is not trusted.
    """
    YN = jump(prep, Q, Y, T, q, ls, hs, lse, hse)
    FN = _rowmat(YN, Q)
    FN += q
    TN = FN - YN
    EN = FN - np.minimum(np.maximum(TN, ls), hs)
    return YN, FN, TN, EN, _sumsq(EN), _sumsq(YN - Y) <= gain2 * ee


def jump(prep: PreparedQP, Q, Y, T, q, ls, hs, lse, hse) -> np.ndarray:
    """Equilibria of the current affine pieces of the network (rows: problems).

    ``T = Q y + q - y``. Row ``i`` of a problem is clamped where ``T_i`` lies beyond ``lse_i``
    or ``hse_i`` (the bounds moved out by a rounding margin, so that weakly active rows are
    classified the same way whatever the batch). Clamped rows get ``y_A = pinv(Q_AA) r_A``
    plus, for a singular ``Q_AA``, the null-space part of the current ``y_A`` and a ratio step
    (:func:`_slide`); free rows get ``y = 0``. ``Q`` is shared (2-D; pseudo-inverses cached per
    clamping pattern) or per problem (3-D).
    """
    n, mc = Y.shape
    lo = T < lse
    act = lo | (T > hse)
    YN = np.zeros_like(Y)
    k = act.sum(axis=1)
    kmax = int(k.max())
    if kmax == 0:
        return YN
    R = np.where(lo, ls, hs)
    R -= q
    if n == 1 or (Q.ndim == 2 and (act == act[0]).all()):
        # one clamping pattern for all problems
        idx, P, N, Qa = prep._pattern(act[0]) if Q.ndim == 2 else _pattern_of(Q[0], act[0], prep)
        if idx.size == 0:
            return YN
        Ra = R[:, idx]
        sol = Ra @ P
        if N is not None:
            sol += Y[:, idx] @ N
            sol = _slide(sol, Ra, Ra - sol @ Qa, lo[:, idx])
        YN[:, idx] = sol
        return YN

    # padded per-problem systems: slot j of problem i holds its j-th clamped row
    r_i, c_i = np.nonzero(act)
    slot = np.arange(r_i.size) - (np.cumsum(k) - k)[r_i]
    Rp = np.zeros((n, kmax))
    Rp[r_i, slot] = R[r_i, c_i]
    if Q.ndim == 2:
        sol, sing, Np, Qap = _solve_grouped(prep, act, Rp, kmax)
    else:
        sol, sing, Np, Qap = _solve_stacked(prep, Q, act, Rp, r_i, c_i, slot, kmax)
    if sing is not None:
        Yp = np.zeros((n, kmax))
        Yp[r_i, slot] = Y[r_i, c_i]
        lo_p = np.zeros((n, kmax), dtype=bool)
        lo_p[r_i, slot] = lo[r_i, c_i]
        ss = sol[sing] + np.einsum("nij,nj->ni", Np, Yp[sing])
        res = Rp[sing] - np.einsum("nij,nj->ni", Qap, ss)
        sol[sing] = _slide(ss, Rp[sing], res, lo_p[sing])
    YN[r_i, c_i] = sol[r_i, slot]
    return YN


def _solve_grouped(prep: PreparedQP, act, Rp, kmax):
    """Padded clamped-row solutions for a shared ``Q``, one cached pseudo-inverse per pattern.

    Returns ``(sol (n, kmax), sing, Np, Qap)``: ``sing`` (bool (n,)) marks the problems whose
    ``Q_AA`` is singular, ``Np``/``Qap`` their padded null projectors and ``Q_AA`` (``sing`` is
    None when no pattern is singular).
    """
    n = act.shape[0]
    packed = np.packbits(act, axis=1)
    if n <= 64:
        groups: dict[bytes, int] = {}
        keys = [r.tobytes() for r in packed]
        inv = np.array([groups.setdefault(key, len(groups)) for key in keys])
        first = np.zeros(len(groups), dtype=np.intp)
        first[inv[::-1]] = np.arange(n - 1, -1, -1)
        ukeys = list(groups)
    else:
        packed = np.ascontiguousarray(packed)
        kv = packed.view(np.dtype((np.void, packed.shape[1]))).ravel()
        _, first, inv = np.unique(kv, return_index=True, return_inverse=True)
        ukeys = [packed[f].tobytes() for f in first]
    n_pat = first.size
    P_g = np.zeros((n_pat, kmax, kmax))
    N_g = Qa_g = None
    sing_g = np.zeros(n_pat, dtype=bool)
    for g in range(n_pat):
        _, P, N, Qa = prep._pattern(act[first[g]], ukeys[g])
        kg = P.shape[0] if P is not None else 0
        if kg:
            P_g[g, :kg, :kg] = P
        if N is not None:
            if N_g is None:
                N_g = np.zeros((n_pat, kmax, kmax))
                Qa_g = np.zeros((n_pat, kmax, kmax))
            N_g[g, :kg, :kg] = N
            Qa_g[g, :kg, :kg] = Qa
            sing_g[g] = True
    inv = inv.reshape(-1)
    sol = np.einsum("nij,nj->ni", P_g[inv], Rp)
    if N_g is None:
        return sol, None, None, None
    sing = sing_g[inv]
    return sol, sing, N_g[inv[sing]], Qa_g[inv[sing]]


def _solve_stacked(prep: PreparedQP, Q, act, Rp, r_i, c_i, slot, kmax):
    """Padded clamped-row solutions for per-problem ``Q`` (3-D): batched eigendecompositions.

    Returns ``(sol, sing, Np, Qap)`` as :func:`_solve_grouped`.
    """
    n = act.shape[0]
    idx = np.zeros((n, kmax), dtype=np.intp)
    idx[r_i, slot] = c_i
    valid = np.zeros((n, kmax), dtype=bool)
    valid[r_i, slot] = True
    M = Q[np.arange(n)[:, None, None], idx[:, :, None], idx[:, None, :]]
    M[~(valid[:, :, None] & valid[:, None, :])] = 0.0
    w, V = np.linalg.eigh(M)
    thr = prep.config.implicit_rcond * np.maximum(w[:, -1:], 1.0)
    keep = w > thr
    wi = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    P_r = np.einsum("nij,nj,nkj->nik", V, wi, V)
    sol = np.einsum("nij,nj->ni", P_r, Rp)
    # null space of Q_AA: the zero eigenspace of M restricted to the valid slots (the
    # padding rows and columns of M are zero, so they only add unit vectors to it)
    Vn = V * ~keep[:, None, :]
    Np = np.einsum("nij,nkj->nik", Vn, Vn)
    Np *= valid[:, :, None] & valid[:, None, :]
    sing = (Np != 0).any(axis=(1, 2))
    if not sing.any():
        return sol, None, None, None
    return sol, sing, Np[sing], M[sing]


def _pattern_of(Qk: np.ndarray, act_row: np.ndarray, prep: PreparedQP) -> tuple:
    """Uncached ``(idx, pinv(Q_AA), null projector or None, Q_AA)`` for one problem's ``Q``."""
    idx = np.flatnonzero(act_row)
    Qa = Qk[np.ix_(idx, idx)]
    if not idx.size:
        return idx, None, None, Qa
    P, N = _pinv_sym(Qa, prep.config.implicit_rcond)
    return idx, P, N, Qa


def _slide(sol, Ra, res, loA):
    """Ratio step along the inconsistency of a singular piece (rows: problems).

    For a singular ``Q_AA`` the least-squares ``sol`` leaves ``res = r_A - Q_AA sol`` in the null
    space of ``Q_AA``; moving ``y_A`` along it leaves ``Q y`` unchanged. It raises the
    multipliers of the violated rows and lowers the others; we move until the first multiplier of
    a satisfied row reaches zero, which frees that row in the next jump (the choice a dual
    active-set method would make). Rows with a consistent system are returned unchanged.
    """
    s = np.where(loA, 1.0, -1.0)
    sr = s * res
    z = s * sol
    t = np.where((sr < 0) & (z > 0), z / -sr, np.inf)
    j = np.argmin(t, axis=1)
    rows = np.arange(t.shape[0])
    tmin = t[rows, j]
    big = np.abs(res).max(axis=1) > _SLIDE_TOL * (1.0 + np.abs(Ra).max(axis=1))
    move = big & np.isfinite(tmin)
    if not move.any():
        return sol
    sol = sol + np.where(move, tmin, 0.0)[:, None] * res
    sol[rows[move], j[move]] = 0.0
    return sol
