"""Problem preparation and validation: :class:`PreparedQP` and the input checks.

:class:`PreparedQP` factorises ``B`` once, scales the constraint rows to ``diag(Q) = 1``, builds
the dual matrices ``Q = A_s B^-1 A_s'``, the rank-``nu`` factors of the fast exit and the
projector on ``null(A_s')`` (infeasibility certificates), and caches the pseudo-inverses of the
clamping patterns met by the active-set steps. :meth:`PreparedQP.solve` validates ``c, l, h``
and a warm start, evaluates the exact residual at the start point for the whole batch (one
compiled loop, :mod:`policies.gpnn._kernels`) and hands the problems that are not yet solved
to :func:`~policies.gpnn.integrate.integrate`.
"""

from __future__ import annotations

import math

import numpy as np

from ._linalg import _cholesky, _pinv_sym, _rowmat
from .integrate import integrate
from .results import _STATUS_NAMES, SOLVED, GPNNConfig, GPNNResult

__all__ = ["PreparedQP"]

_CACHE_SIZE = 4096  # pseudo-inverses cached per clamping pattern (shared B, A only)


def _as_float(name: str, x, ndims: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim not in ndims:
        want = " or ".join(str(n) for n in ndims)
        raise ValueError(f"{name} must have {want} dimensions, got shape {arr.shape}")
    return arr


def _check_finite(name: str, arr: np.ndarray) -> None:
    # a sum is finite when every entry is (one fast reduction); when it is not, an entry is not
    # finite or the sum overflowed, which the exact test tells apart
    if not math.isfinite(np.add.reduce(arr, axis=None)) and not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")


def _batch_of(name: str, arr: np.ndarray, base_ndim: int, batch: int | None) -> int | None:
    """Merge the batch size of ``arr`` (None if unbatched) into ``batch``."""
    if arr.ndim == base_ndim:
        return batch
    b = arr.shape[0]
    if batch is not None and b != batch:
        raise ValueError(f"batch size mismatch: {name} has batch {b}, expected {batch}")
    return b


def _check_bounds(l: np.ndarray, h: np.ndarray) -> None:
    # l <= h rules out NaN; then "l < inf and h > -inf everywhere" is one reduction each
    if (
        np.logical_and.reduce(l <= h, axis=None)
        and (l.size == 0 or np.maximum.reduce(l, axis=None) < np.inf)
        and (h.size == 0 or np.minimum.reduce(h, axis=None) > -np.inf)
    ):
        return
    if np.isnan(l).any():
        raise ValueError("l contains NaN")
    if np.isnan(h).any():
        raise ValueError("h contains NaN")
    if (l == np.inf).any():
        raise ValueError("l contains +inf (a lower bound must be finite or -inf)")
    if (h == -np.inf).any():
        raise ValueError("h contains -inf (an upper bound must be finite or +inf)")
    bad = np.argwhere(np.broadcast_to(l > h, np.broadcast_shapes(l.shape, h.shape)))[0]
    raise ValueError(f"l > h at index {tuple(int(i) for i in bad)}")


class PreparedQP:
    """QP data that stay fixed between solves (``B`` and ``A``), factorised and scaled once.

    Create it with :meth:`GPNNSolver.prepare`. ``B`` and ``A`` may be shared by all problems
    (2-D) or stacked per problem (3-D, leading batch axis ``b``).

    Attributes
    ----------
    nu, mc : int
        Number of variables and of constraint rows.
    batch : int or None
        Batch size fixed by ``B``/``A`` (None when both are 2-D).
    config : GPNNConfig
        Settings used by :meth:`solve`.
    """

    def __init__(self, B, A, config: GPNNConfig) -> None:
        B = _as_float("B", B, (2, 3))
        A = _as_float("A", A, (2, 3))
        _check_finite("B", B)
        _check_finite("A", A)
        if B.shape[-1] != B.shape[-2]:
            raise ValueError(f"B must be square, got shape {B.shape}")
        nu = B.shape[-1]
        if nu == 0:
            raise ValueError("the QP has no variables (nu = 0)")
        if A.shape[-1] != nu:
            raise ValueError(f"A must have nu = {nu} columns (B is {nu}x{nu}), got {A.shape}")
        batch = _batch_of("B", B, 2, None)
        batch = _batch_of("A", A, 2, batch)
        self.config = config
        self.nu = nu
        self.mc = A.shape[-2]
        self.batch = batch

        L = _cholesky(B)
        Linv = np.linalg.solve(L, np.broadcast_to(np.eye(nu), L.shape))
        W = A @ np.swapaxes(Linv, -1, -2)  # A L^-T, (.., mc, nu)
        diag = np.einsum("...ij,...ij->...i", W, W)  # diag(A B^-1 A')
        tiny = 1e-14 * np.maximum(np.max(diag, axis=-1, keepdims=True, initial=0.0), 1e-300)
        zero_row = diag <= tiny  # rows of A that are (numerically) zero
        d = 1.0 / np.sqrt(np.where(zero_row, 1.0, diag))
        Ws = d[..., :, None] * W  # scaled A L^-T
        Q = Ws @ np.swapaxes(Ws, -1, -2)
        Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
        G = Ws @ Linv  # D A B^-1, (.., mc, nu)

        self._d = d  # row scaling: A_s = diag(d) A
        self._dinv = 1.0 / d
        self._zero_row = zero_row if zero_row.any() else None
        self._Q = Q
        self._QQ2 = np.concatenate([Q, Q @ Q], axis=-1) if config.direction == "gpnn" else None
        self._W = Ws
        # orthogonal projector on null(A_s') = null(Ws'), for infeasibility certificates
        U, sv, _ = np.linalg.svd(Ws, full_matrices=False)
        rank = sv > 1e-12 * np.max(sv, axis=-1, keepdims=True, initial=1e-300)
        Ur = U * rank[..., None, :]
        self._Z = np.eye(self.mc) - Ur @ np.swapaxes(Ur, -1, -2)
        self._mGT = -np.swapaxes(G, -1, -2)  # q = c @ _mGT
        self._cache: dict[bytes, tuple] = {}
        self._stacked = Q.ndim == 3
        # the rank-nu factors of Q = Ws Ws' read by the compiled start and primal (_kernels),
        # one leading row when shared: d, 1/d, Ws', L^-1
        mc = self.mc
        self._factors = (
            np.ascontiguousarray(d.reshape(-1, mc)),
            np.ascontiguousarray(self._dinv.reshape(-1, mc)),
            np.ascontiguousarray(np.swapaxes(Ws.reshape(-1, mc, nu), -1, -2)),
            np.ascontiguousarray(Linv.reshape(-1, nu, nu)),
        )
        self._no_dual = np.zeros((1, mc))
        # a gathered preparation (take) keeps these arrays and the rows of its problems
        self._rows: np.ndarray | None = None
        self._tol2 = config.tol * config.tol

    # ----------------------------------------------------------------------------------------
    def take(self, index) -> PreparedQP:
        """The prepared problems ``index`` of a stacked preparation (no refactorisation, no copy).

        For callers whose batch holds a few distinct ``B`` matrices many times (e.g. the MPC of
        many envs): prepare the distinct ones once, stacked, then ``take`` the problems' rows.
        The result equals ``prepare(B[index], A)``; it shares this preparation's arrays and
        keeps the rows ``index`` (the problems of a sub-batch that must be integrated are
        gathered then, only they).

        Parameters
        ----------
        index : array_like of int, shape (b,)
            Rows of this preparation's batch, repeats allowed.

        Returns
        -------
        PreparedQP
            Stacked, with batch ``b``.
        """
        if not self._stacked:
            raise ValueError("take needs a stacked preparation (B or A with a batch axis)")
        idx = np.asarray(index)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise TypeError(f"index must be a 1-D integer array, got {idx.dtype} {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= self.batch):
            raise ValueError(f"index must lie in [0, {self.batch}), got [{idx.min()}, {idx.max()}]")
        new = object.__new__(PreparedQP)
        new.__dict__.update(self.__dict__)
        idx = idx.astype(np.intp, copy=False)
        new._rows = idx if self._rows is None else self._rows[idx]
        zero = None if self._zero_row is None else self._zero_row[idx]
        new._zero_row = zero if zero is not None and zero.any() else None
        new._cache = {}
        new.batch = int(idx.size)
        return new

    # ----------------------------------------------------------------------------------------
    def _pattern(self, act_row: np.ndarray, key: bytes | None = None) -> tuple:
        """Cached ``(idx, pinv(Q_AA), null projector or None, Q_AA)`` of a clamping pattern."""
        if key is None:
            key = np.packbits(act_row).tobytes()
        entry = self._cache.get(key)
        if entry is None:
            idx = np.flatnonzero(act_row)
            Qa = self._Q[np.ix_(idx, idx)]
            if idx.size:
                P, N = _pinv_sym(Qa, self.config.implicit_rcond)
            else:
                P, N = None, None
            entry = (idx, P, N, Qa)
            if len(self._cache) >= _CACHE_SIZE:
                self._cache.clear()
            self._cache[key] = entry
        return entry

    # ----------------------------------------------------------------------------------------
    def solve(self, c, l, h, y0=None, *, check: bool = True) -> GPNNResult:
        """Solve ``min 1/2 u'Bu + c'u  s.t.  l <= A u <= h`` for the prepared ``B``, ``A``.

        Parameters
        ----------
        c : array_like, shape (nu,) or (b, nu)
            Linear cost.
        l, h : array_like, shape (mc,) or (b, mc)
            Lower and upper bounds on ``A u`` (``l`` may be ``-inf``, ``h`` may be ``+inf``).
        y0 : array_like, shape (mc,) or (b, mc), optional
            Dual warm start (``y`` of a previous result); zeros if omitted.
        check : bool, keyword-only
            Validate the inputs (default). ``check=False`` is the trusted path of a caller that
            builds its inputs itself (e.g. the MPC): it skips the shape, finiteness and bound
            checks, and returns exactly what the checked path returns for valid inputs; invalid
            inputs then give undefined results instead of a ``ValueError``.

        Returns
        -------
        GPNNResult
            Batched if any input (here or in :meth:`GPNNSolver.prepare`) has a batch axis.
        """
        if check:
            c, l, h, y0, batch = self._checked(c, l, h, y0)
        else:
            c = np.asarray(c, dtype=float)
            l = np.asarray(l, dtype=float)
            h = np.asarray(h, dtype=float)
            batch = self.batch
            for x in (c, l, h):
                if x.ndim == 2:
                    batch = x.shape[0]
            if y0 is not None:
                y0 = np.asarray(y0, dtype=float)
                if y0.ndim == 2:
                    batch = y0.shape[0]
        return self._solve(c, l, h, y0, batch)

    def _checked(self, c, l, h, y0):
        """Validated float inputs and the batch size (None: unbatched)."""
        nu, mc = self.nu, self.mc
        c = _as_float("c", c, (1, 2))
        l = _as_float("l", l, (1, 2))
        h = _as_float("h", h, (1, 2))
        if c.shape[-1] != nu:
            raise ValueError(f"c must have length nu = {nu}, got shape {c.shape}")
        if l.shape[-1] != mc:
            raise ValueError(f"l must have length mc = {mc}, got shape {l.shape}")
        if h.shape[-1] != mc:
            raise ValueError(f"h must have length mc = {mc}, got shape {h.shape}")
        batch = _batch_of("c", c, 1, self.batch)
        batch = _batch_of("l", l, 1, batch)
        batch = _batch_of("h", h, 1, batch)
        if y0 is not None:
            y0 = _as_float("y0", y0, (1, 2))
            if y0.shape[-1] != mc:
                raise ValueError(f"y0 must have length mc = {mc}, got shape {y0.shape}")
            batch = _batch_of("y0", y0, 1, batch)
            _check_finite("y0", y0)
        _check_finite("c", c)
        _check_bounds(l, h)
        return c, l, h, y0, batch

    def _solve(self, c, l, h, y0, batch) -> GPNNResult:
        """The solve on (trusted) float inputs; ``batch`` None for an unbatched call.

        The exact residual at the start point is computed for all problems with the factored
        products (``Q y + q = Ws z``, ``z = Ws' y - L^-1 c``; :func:`._kernels.start`); the
        problems that already meet the tolerance are done (0 iterations: in closed-loop MPC
        nearly all of them) and only the others are integrated, as a sub-batch. The primal is
        ``u = L^-T z``.
        """
        from . import _kernels  # numba: imported and compiled on the first solve

        mc = self.mc
        n = 1 if batch is None else batch
        c2, l2, h2 = (np.ascontiguousarray(x.reshape(-1, x.shape[-1])) for x in (c, l, h))
        y2 = self._no_dual if y0 is None else np.ascontiguousarray(np.reshape(y0, (-1, mc)))
        rows = np.arange(n) if self._rows is None else self._rows
        # (0) exact residual at the start point, for everybody
        # (the zero-row test needs the whole integration: every problem is left then)
        tol2 = self._tol2 if self._zero_row is None else -1.0
        Y, u, y, res, todo = _kernels.start(rows, c2, l2, h2, y2, *self._factors, tol2)
        iters = np.zeros(n, dtype=np.int64)
        code = np.zeros(n, dtype=np.int64)
        sub = np.flatnonzero(todo) if np.logical_or.reduce(todo) else None
        if sub is not None:
            self._integrate_sub(sub, rows, c2, l2, h2, Y, u, y, y0 is not None, res, iters, code)
        status = np.full(n, SOLVED, _STATUS_NAMES.dtype) if sub is None else _STATUS_NAMES[code]
        if batch is None:
            return GPNNResult(u[0], y[0], float(res[0]), int(iters[0]), str(status[0]))
        return GPNNResult(u, y, res, iters, status)

    def _integrate_sub(self, sub, rows, c2, l2, h2, Y, u, y, warm, res, iters, code) -> None:
        """Integrate the problems ``sub`` (indices into the batch of ``n``, factor rows
        ``rows``); writes their ``Y``, ``u``, ``y``, ``res``, ``iters`` and ``code`` in place."""
        from . import _kernels

        mc = self.mc
        n = Y.shape[0]
        whole = sub.size == n
        r = rows[sub]
        mats = (self._Q, self._QQ2, self._W, self._Z)
        mGT = self._mGT
        if self._stacked and not (whole and self._rows is None):
            mats = tuple(None if M is None else M[r] for M in mats)
            mGT = mGT[r]
        c_s = c2 if c2.shape[0] == 1 else c2[sub]
        q = _rowmat(c_s, mGT)
        if q.shape[0] != sub.size:
            q = np.repeat(q, sub.size, axis=0)
        d = self._d if self._d.ndim == 1 else self._d[r]
        ls = np.broadcast_to((l2 if l2.shape[0] == 1 else l2[sub]) * d, (sub.size, mc))
        hs = np.broadcast_to((h2 if h2.shape[0] == 1 else h2[sub]) * d, (sub.size, mc))
        Ys = Y if whole else Y[sub]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            Ys, res_s, it_s, code_s = integrate(self, mats, q, ls, hs, Ys, warm)
        Ys = np.ascontiguousarray(Ys)
        u_s, y_s = _kernels.primal(r, c_s, Ys, self._factors[0], *self._factors[2:])
        Y[sub] = Ys
        u[sub] = u_s
        y[sub] = y_s
        res[sub] = res_s
        iters[sub] = it_s
        code[sub] = code_s
