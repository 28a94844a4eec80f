"""The integration of the scaled dual network: rounds of checks, jumps and PC steps.

The paper's network (Xia & Wang's general projection neural network, package docstring) is
integrated here by explicit projection-contraction (PC) steps along its own field, or along the
field preconditioned by ``I + Q`` (:func:`_pc_block`): that part *is* the network, discretised.
Added machinery around it: the exact residual check that retires converged problems, the
Farkas-type infeasibility certificate (:func:`_infeasible`), and the implicit active-set jumps of
:mod:`policies.gpnn.active_set` (:func:`_jump_round`), which are accepted only when they land
on a solution and so can only end an integration early, never change its PC path.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ._linalg import _residual, _rowmat, _sumsq
from .active_set import jump_and_check
from .results import _S_INFEASIBLE, _S_MAX_ITER, _S_SOLVED

if TYPE_CHECKING:  # pragma: no cover - annotations only
    from .prepare import PreparedQP

__all__ = ["integrate"]

_MIN_COMPACT = 16  # compact the working arrays only for at least this many problems
_ACT_MARGIN = 1e-12  # relative margin beyond a bound for a row to count as clamped in a jump

# working arrays with one row per live problem (compacted together)
_ROWS = ("orig", "Y", "q", "ls", "hs", "it", "radius", "Y_prev", "lse", "hse")
_RESIDUAL = ("F", "T", "E", "ee")
_MATS = ("Q", "Wm", "Zm", "QQ2")


class _Work:
    """The state of one integration: working arrays (rows: problems still integrated, in
    ``orig`` order) and the output arrays (rows: all ``n`` problems)."""

    def __init__(self, prep: PreparedQP, mats, q, ls, hs, Y):
        cfg = prep.config
        self.prep, self.cfg = prep, cfg
        n, self.mc = Y.shape
        self.tol2 = cfg.tol * cfg.tol
        self.gain2 = cfg.implicit_max_gain**2
        self.Q, self.QQ2, self.Wm, self.Zm = mats  # shared (2-D) or stacked (3-D)
        self.shared = self.Q.ndim == 2
        self.q, self.ls, self.hs, self.Y = q, ls, hs, Y
        self.lse = self.hse = self.radius = self.Y_prev = None
        self.F = self.T = self.E = self.ee = None
        self.orig = np.arange(n)  # working index -> output index
        self.live = np.ones(n, dtype=bool)
        self.it = np.zeros(n, dtype=np.int64)
        self.out_Y = np.empty_like(Y)
        self.out_res = np.zeros(n)
        self.out_it = np.zeros(n, dtype=np.int64)
        self.out_code = np.full(n, _S_MAX_ITER, dtype=np.int64)

    def residual(self) -> None:
        """Exact ``F = Q y + q``, ``T = F - y``, ``E = e(y)`` and ``ee = |E|^2`` at ``Y``."""
        F = _rowmat(self.Y, self.Q)
        F += self.q
        T = F - self.Y
        self.F, self.T = F, T
        self.E = F - np.minimum(np.maximum(T, self.ls), self.hs)
        self.ee = _sumsq(self.E)

    def margins(self) -> None:
        """Bounds moved out by the clamping margin of the jumps (computed once)."""
        if self.lse is None:
            self.lse = self.ls - _ACT_MARGIN * (1.0 + np.abs(self.ls))
            self.hse = self.hs + _ACT_MARGIN * (1.0 + np.abs(self.hs))

    def compact(self, with_residual: bool) -> None:
        """Drop the finished rows when at most half are live (and there are enough rows)."""
        live = self.live
        if not 2 * int(np.count_nonzero(live)) <= live.size >= _MIN_COMPACT:
            return
        keep = np.flatnonzero(live)
        names = _ROWS + (_RESIDUAL if with_residual else ()) + (() if self.shared else _MATS)
        for name in names:
            a = getattr(self, name)
            if a is not None:
                setattr(self, name, a[keep])
        self.live = np.ones(keep.size, dtype=bool)

    def record(self, mask, Ysrc, Esrc, code) -> None:
        """Store the rows ``mask`` of ``Ysrc``/``Esrc`` as finished with status ``code``."""
        self.record_rows(np.flatnonzero(mask), Ysrc[mask], Esrc[mask], code)

    def record_rows(self, idx, Yrows, Erows, code) -> None:
        """Store finished rows given by working indices ``idx``."""
        o = self.orig[idx]
        self.out_Y[o] = Yrows
        self.out_res[o] = np.abs(Erows).max(axis=1, initial=0.0)
        self.out_it[o] = self.it[idx]
        self.out_code[o] = code

    def retire(self, mask, code) -> None:
        """Record the live rows ``mask`` at the current point and take them out."""
        mask = mask & self.live
        if mask.any():
            self.record(mask, self.Y, self.E, code)
            self.live &= ~mask


def integrate(prep: PreparedQP, mats, q, ls, hs, Y, warm: bool):
    """Integrate the scaled dual network for ``n`` problems. Returns ``(Y, res, iters, code)``.

    ``q, ls, hs, Y`` are (n, mc) scaled data and start point; ``res`` is the infinity-norm
    scaled residual, ``iters`` the steps taken and ``code`` an index into the status names.

    The work is organised in rounds. A round (1) recomputes ``Q y + q`` and the residual exactly
    and retires converged problems, (2) tests the infeasibility certificate on the change of
    ``y`` over the previous round, (3) tries implicit jumps and (4) takes up to
    ``implicit_every`` PC steps on the problems whose jump was rejected.
    """
    w = _Work(prep, mats, q, ls, hs, Y)
    implicit = w.cfg.implicit
    n = Y.shape[0]
    # (0) fast path: the start point, then one jump for everybody
    w.residual()
    conv0 = w.ee <= w.tol2
    pre = None
    if prep._zero_row is None:
        if conv0.all():
            zero = np.zeros(n, np.int64)
            return Y, np.abs(w.E).max(axis=1, initial=0.0), zero, zero
        if implicit:
            w.margins()
            pre = jump_and_check(prep, w.Q, w.Y, w.T, q, ls, hs, w.lse, w.hse, w.gain2, w.ee)
            YN, _, _, EN, eN, valid = pre
            if (conv0 | (valid & (eN <= w.tol2))).all():
                if conv0.any():
                    YN = np.where(conv0[:, None], Y, YN)
                    EN = np.where(conv0[:, None], w.E, EN)
                res = np.abs(EN).max(axis=1, initial=0.0)
                return YN, res, (~conv0).astype(np.int64), np.zeros(n, np.int64)
    else:
        # rows of A that are zero: 0 must lie in [l, h], otherwise the QP is trivially infeasible
        bad = (prep._zero_row & ((ls > 0) | (hs < 0))).any(axis=1)
        if bad.any():
            w.out_Y[bad] = Y[bad]
            w.out_code[bad] = _S_INFEASIBLE
            w.live &= ~bad

    first = True
    while w.live.any():
        polish = _check_round(w, first)
        if not w.live.any():
            break
        if w.Y_prev is not None:
            infeas = _infeasible(w) & w.live
            if polish is not None:
                infeas &= ~polish
            w.retire(infeas, _S_INFEASIBLE)
            if not w.live.any():
                break
        w.Y_prev = w.Y.copy()
        if implicit:
            _jump_round(w, polish, first and warm, pre)
            pre = None
            if not w.live.any():
                break
            w.compact(with_residual=True)  # the jumps finished most problems
        first = False
        _pc_block(w)
    return w.out_Y, w.out_res, w.out_it, w.out_code


def _check_round(w: _Work, first: bool):
    """Step (1) of a round: exact residual, retire converged and exhausted problems.

    Returns the ``polish`` mask (points reached by PC steps that get one cleaning jump; None in
    the first round or without implicit steps).
    """
    if not first:
        w.compact(with_residual=False)
        w.residual()
    conv = w.live & (w.ee <= w.tol2)
    polish = None
    if w.cfg.implicit and not first:
        polish = conv  # points reached by PC steps get one cleaning jump
        conv = np.zeros_like(conv)
    w.retire(conv, _S_SOLVED)
    if not first:
        out = w.it >= int(w.cfg.max_iter)
        if polish is not None:
            out &= ~polish
        w.retire(out, _S_MAX_ITER)
    return polish


def _infeasible(w: _Work) -> np.ndarray:
    """Step (2): Farkas-type infeasibility certificate from the dual and its change over the
    round (bool per working row)."""
    ls, hs = w.ls, w.hs
    if w.radius is None:
        fin_l = np.where(np.isfinite(ls), np.abs(ls), 0.0).max(axis=1)
        fin_h = np.where(np.isfinite(hs), np.abs(hs), 0.0).max(axis=1)
        w.radius = 1.0 + np.maximum(fin_l, fin_h) + np.abs(w.q).max(axis=1)
        w.radius /= w.cfg.infeasibility_tol
    infeas = np.zeros_like(w.live)
    for D in (w.Y - w.Y_prev, w.Y):
        # candidate direction projected on null(A'); it must not point out through an
        # infinite bound
        D = _rowmat(D, w.Zm)
        D[((D > 0) & (ls == -np.inf)) | ((D < 0) & (hs == np.inf))] = 0.0
        terms = np.where(D > 0, -D * ls, np.where(D < 0, -D * hs, 0.0))
        sigma = terms.sum(axis=1)
        roundoff = 1e-12 * np.abs(terms).sum(axis=1)
        ad = np.sqrt(_sumsq(_rowmat(D, w.Wm)))
        infeas |= (sigma < -roundoff) & (-sigma > w.radius * ad)
    return infeas


def _jump_round(w: _Work, polish, retry_cold: bool, pre) -> None:
    """Step (3): up to ``implicit_chain`` chained jumps for every live problem.

    A jump is kept only if it lands on a solution (a cleaning jump of a point reached by PC
    steps: if it is not worse). With ``retry_cold`` (first round of a warm start) the problems
    whose chain failed are tried once more from ``y = 0``. ``pre`` is the fast path's first
    jump (rows: all problems) or None.
    """
    w.margins()
    live = w.live
    ref2 = np.full(live.size, w.tol2) if polish is None else np.where(polish, w.ee, w.tol2)
    solved = np.zeros_like(live)
    for attempt in range(2 if retry_cold else 1):
        if attempt == 0:
            ci = np.flatnonzero(live)
            whole = ci.size == live.size
            start = (w.Y, w.T, w.ee) if whole else (w.Y[ci], w.T[ci], w.ee[ci])
            first = None if pre is None else (pre if whole else tuple(x[ci] for x in pre))
        else:
            ci = np.flatnonzero(live & ~solved)
            if ci.size == 0:
                break
            whole, first = False, None
            Tc = w.q[ci]  # at y = 0: T = Q y + q - y = q
            eec = _sumsq(Tc - np.minimum(np.maximum(Tc, w.ls[ci]), w.hs[ci]))
            start = (np.zeros((ci.size, w.mc)), Tc, eec)
        _chain(w, ci, whole, start, ref2, polish, first, solved)
    if polish is not None and polish.any():
        rest = polish & ~solved
        if rest.any():
            w.record(rest, w.Y, w.E, _S_SOLVED)  # the cleaning jump was worse
        w.live &= ~polish
    w.live &= ~solved


def _chain(w: _Work, ci, whole: bool, start, ref2, polish, first, solved) -> None:
    """Chained jumps of the working rows ``ci`` from ``start = (Y, T, ee)``; marks ``solved``.

    ``first`` is a precomputed first jump of these rows (or None).
    """
    Yc, Tc, eec = start
    sel = (w.q, w.ls, w.hs, w.lse, w.hse, ref2)
    qc, lsc, hsc, lsec, hsec, refc = sel if whole else (x[ci] for x in sel)
    Qc = w.Q if (w.shared or whole) else w.Q[ci]
    polc = None if polish is None else (polish if whole else polish[ci])
    for step in range(int(w.cfg.implicit_chain)):
        if first is not None and step == 0:
            YN, _, TN, EN, eN, valid = first
        else:
            YN, _, TN, EN, eN, valid = jump_and_check(
                w.prep, Qc, Yc, Tc, qc, lsc, hsc, lsec, hsec, w.gain2, eec
            )
        w.it[ci] += 1
        ok = valid & (eN <= refc)
        if ok.any():
            w.record_rows(ci[ok], YN[ok], EN[ok], _S_SOLVED)
            solved[ci[ok]] = True
        more = valid & ~ok
        if polc is not None:
            more &= ~polc  # a cleaning jump is tried once
        if not more.any():
            break
        if not more.all():
            ci = ci[more]
            YN, TN, eN = YN[more], TN[more], eN[more]
            qc, lsc, hsc, lsec, hsec, refc = (x[more] for x in (qc, lsc, hsc, lsec, hsec, refc))
            if not w.shared:
                Qc = Qc[more]
            if polc is not None:
                polc = polc[more]
        Yc, Tc, eec = YN, TN, eN


def _pc_block(w: _Work) -> None:
    """Step (4): up to ``implicit_every`` projection-contraction steps of the network on the
    live rows (the network's own direction ``(I + Q) e`` or its preconditioned form ``e``)."""
    cfg = w.cfg
    gamma, max_iter, mc = cfg.relaxation, int(cfg.max_iter), w.mc
    precond = cfg.direction == "preconditioned"
    act = w.live & (w.ee > w.tol2) & (w.it < max_iter)
    Y, F, E, ee = w.Y, w.F, w.E, w.ee
    for _ in range(int(cfg.implicit_every)):
        if not act.any():
            break
        if precond:
            QE = _rowmat(E, w.Q)
            alpha = np.where(act, gamma * ee / (ee + np.einsum("ij,ij->i", E, QE)), 0.0)
            Y -= alpha[:, None] * E
        else:
            QE2 = _rowmat(E, w.QQ2)
            QE = QE2[:, :mc]
            G = E + QE
            alpha = np.where(act, gamma * ee / _sumsq(G), 0.0)
            Y -= alpha[:, None] * G
            QE += QE2[:, mc:]
        F -= alpha[:, None] * QE
        w.it += act
        E = _residual(Y, F, w.ls, w.hs)
        ee = _sumsq(E)
        act &= (ee > w.tol2) & (w.it < max_iter)
    w.E, w.ee = E, ee
