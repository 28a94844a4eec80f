r"""Batched general projection neural network (GPNN) solver for strictly convex QPs.

Problem
-------
We solve, possibly for a whole batch of problems at once,

    min_u  1/2 u'Bu + c'u   s.t.   l <= A u <= h,

with ``B`` (nu x nu) symmetric positive definite and ``A`` (mc x nu). Box constraints on ``u``
are rows of ``A`` equal to unit vectors, equality constraints rows with ``l_i = h_i``. ``l`` may
hold ``-inf`` and ``h`` may hold ``+inf`` (one-sided rows); everything else must be finite.

Sign convention of the dual
---------------------------
Let ``C = [l, h]`` and ``y = y_l - y_h`` be the multiplier of the lower bounds minus the
multiplier of the upper bounds (both non-negative). The KKT conditions read

* stationarity ``B u + c = A' y``, i.e. ``u = B^-1 (A' y - c)``;
* ``-y`` lies in the normal cone of ``C`` at ``s = A u``, i.e. the projection equation
  ``A u = P_C(A u - y)``: ``y_i > 0`` only where ``(A u)_i = l_i``, ``y_i < 0`` only where
  ``(A u)_i = h_i``.

With stationarity, ``A u = Q y + q`` where ``Q = A B^-1 A'`` (positive semidefinite) and
``q = -A B^-1 c``, so the dual ``y`` solves ``e(y) = 0`` with the projection residual

    e(y) = (Q y + q) - P_C(Q y + q - y).

This is the general variational inequality "find y with G(y) = Q y + q in C and
y'(s - G(y)) >= 0 for all s in C" of Xia & Wang (IEEE TNN 15(2), 2004) with F(y) = y, and their
general projection neural network (GPNN) for it is the dual network

    dy/dt = lambda (I + Q) { P_C(Q y + q - y) - (Q y + q) } = -lambda (I + Q) e(y),

whose equilibria are exactly the KKT points above.

Key inequality (why everything below converges)
-----------------------------------------------
For any solution ``y*`` and any ``y`` (``d = y - y*``), the projection inequality at
``s = G(y*)`` plus the VI at ``s = P_C(G(y) - y)`` give ``(e - d)'(e - Q d) <= 0``, i.e.

    d' (I + Q) e(y)  >=  ||e(y)||^2 + d'Q d  >=  ||e(y)||^2.                          (*)

Hence ``V = ||y - y*||^2`` decreases along the network (``dV/dt <= -2 lambda ||e||^2``), and so
does ``V_M = ||y - y*||^2_M`` with ``M = I + Q`` along the preconditioned network
``dy/dt = -lambda M^-1 (I + Q) e = -lambda e`` (``dV_M/dt = -2 lambda d'(I+Q)e``).

Discretisation 1: projection-contraction (PC) steps
---------------------------------------------------
Explicit Euler steps of the network with the adaptive step of He's projection-contraction
method. With a metric ``M`` (SPD) and the network direction ``g = (I + Q) e``:

    y+ = y - gamma rho M^-1 g,     rho = ||e||^2 / (g' M^-1 g),

and (*) gives the Fejer decrease

    ||y+ - y*||_M^2  <=  ||y - y*||_M^2 - gamma (2 - gamma) ||e||^4 / (g' M^-1 g),

with ``g'M^-1 g <= c ||e||^2``. For any relaxation ``gamma`` in (0, 2) the iterates stay
bounded, ``sum ||e||^2 < inf``, ``e -> 0`` and ``y`` converges to a solution; ``gamma = 1``
maximises the guaranteed decrease, over-relaxation (default 1.8) takes longer steps along the
same direction and, inside (0, 2), keeps the decrease; in practice it needs fewer steps.

* ``direction="gpnn"``: ``M = I`` -- He's step along the GPNN field itself, ``y+ = y - gamma
  rho (I+Q) e`` with ``rho = ||e||^2 / ||(I+Q)e||^2``.
* ``direction="preconditioned"`` (default): ``M = I + Q`` -- the GPNN field preconditioned by
  its own matrix, ``y+ = y - gamma rho e`` with ``rho = ||e||^2 / (e'(I+Q)e)``. It is cheaper
  (one product ``Q e`` per step instead of ``[Q, Q^2] e``) and on random MPC-shaped QPs (N 1-5,
  M 3-10, tol 1e-9, cold start, no implicit steps) it needed a median of 9 steps instead of 79
  (90th percentile 56 instead of 320).

Before iterating every constraint row is scaled to ``diag(Q) = 1`` (row ``i`` of ``A``, ``l``,
``h`` divided by ``sqrt(Q_ii)``, the dual multiplied by it), which equalises the rows' time
constants. ``Q y`` is carried along incrementally and recomputed exactly at each round.

Discretisation 2: implicit steps (on by default)
------------------------------------------------
The vector field is piecewise affine: on the region where the rows
``act = {i : (Q y + q - y)_i not in (l_i, h_i)}`` are clamped, ``e`` is affine with generalised
Jacobian ``J`` (row ``Q_i`` on clamped rows, unit row elsewhere). The linearly implicit (Rosenbrock)
Euler step ``y+ = y - (I/h + lambda (I+Q) J)^-1 lambda (I+Q) e`` tends to ``y - J^-1 e`` as
``h -> inf``: it jumps to the equilibrium of the current affine piece, ``y+_i = 0`` on free rows
and ``Q_AA y+_A = b_A - q_A`` on the clamped rows (``b`` the clamping bound) -- a
semismooth-Newton / primal-dual active-set step. When ``Q_AA`` is singular (MPC rows are often
dependent, e.g. a predicted state that only depends on inputs whose box rows are clamped) we take
the limit of the proximal implicit step (the solution nearest to ``y_A``, via the pseudo-inverse
with relative cut-off ``implicit_rcond``); if the clamped rows are then inconsistent, ``y_A``
is moved along the inconsistency (a null direction of ``Q_AA``, which leaves ``Q y`` unchanged)
until the first multiplier of a satisfied row reaches zero, which frees that row for the next
jump (the ratio test of a dual active-set method). For shared ``B, A`` the pseudo-inverses are
cached per clamping pattern, so consecutive MPC steps with the same active set reuse them.

A jump is *accepted* only if it lands on a solution, i.e. its exact residual meets the stopping
test, and ``||y+ - y|| <= implicit_max_gain ||e(y)||``. From the current point up to
``implicit_chain`` jumps are chained (a primal-dual active-set iteration); if none is accepted,
all are discarded and the integration goes on with ``implicit_every`` PC steps from the
unchanged point before the next attempt (a warm start whose first chain fails is also tried once
from ``y = 0``). The PC trajectory is therefore never altered by a jump, and convergence is the
PC method's: the jumps can only end the integration early, and they do so as soon as the
active set is identified -- in closed loop usually by the first jump from the warm start, and
after a few PC steps otherwise. (Accepting jumps that merely decrease the residual was tried:
on degenerate QPs they can land on points with huge multipliers, far from the solution in the
Fejer metric, and PC then crawls; accepting only solutions was faster on the test sets and
never worse than plain PC.) A point reached by PC steps gets one final jump ("polish") that
sets the multipliers of free rows exactly to zero; it is kept if its residual is not larger.

Stopping, warm start, infeasibility
-----------------------------------
A QP is "solved" when the 2-norm of the scaled projection residual, with an exactly recomputed
``Q y + q``, is ``<= tol``; the reported ``residual`` is its infinity norm (scaled units: row
``i`` measured in the ``B^-1`` norm of row ``i`` of ``A``). Any dual ``y`` in original units (as
returned in :attr:`GPNNResult.y`) can warm start the integration.

If ``{u : l <= A u <= h}`` is empty the dual diverges along a direction ``d`` with ``A'd = 0``
and ``sigma(d) = sum_i max(-d_i l_i, -d_i h_i) < 0`` (Farkas: ``-d'A u = 0 > sigma(d) >= -d's``
for every ``s`` in ``C``). After each round the dual ``y`` and its change over the round are
projected on ``null(A')`` (entries pointing out through an infinite bound are zeroed) and
tested: if ``sigma(d) < 0``, every feasible ``u`` has ``||u||_B >= -sigma(d) / ||L^-1 A'd||``
(``B = L L'``); the QP is reported "infeasible" when that radius exceeds
``(1 + max |bound| + ||q||_inf) / infeasibility_tol`` (scaled units), i.e. no point of
reasonable size can be feasible. For a feasible QP ``sigma(d) >= 0`` for every ``d`` in
``null(A')``, so only rounding can trigger it. A QP is never reported "solved" unless its
residual is below ``tol``.

Batching
--------
Every array may carry one leading batch axis ``b``; the problems of one call share ``nu`` and
``mc``. They are integrated together with stacked numpy products, each at its own pace
(finished ones are frozen, the working arrays compacted once half are done, jumps chained only
for the problems that need them), and the answers equal those of one-at-a-time solves (the
clamping test uses a relative margin of 1e-12 so that rounding differences between batched and
single products do not change the path). In MPC ``B`` and ``A`` are constant while ``c, l, h``
change: :meth:`GPNNSolver.prepare` factorises ``B`` and builds the scaled ``Q`` once and
:meth:`PreparedQP.solve` only integrates.

Performance notes
-----------------
A solve first evaluates the exact residual at the start point for the whole batch with the
rank-``nu`` factors of ``Q`` (``Q y + q = Ws z``, ``z = Ws' y - L^-1 c``, ``u = L^-T z``, with
``Ws = D A L^-T``), which costs ``O(mc nu)`` per problem instead of ``O(mc^2)``; problems that
already meet the tolerance (a warm start in closed loop, nearly always) are done with 0
iterations, and only the others are integrated, as a sub-batch. ``solve(..., check=False)``
skips the input validation for trusted callers and returns exactly the checked path's result.
Everything is numpy: a call costs ~20 microseconds of interpreter overhead whatever the
batch size, so the solver pays off for batches (``benchmarks/bench_gpnn.py`` compares it with
DAQP, quadprog and OSQP). The stacked products are small; threaded BLAS makes them slower and
erratic on a busy machine, so run with ``OPENBLAS_NUM_THREADS=1`` (the benchmark sets it). With
``implicit=False`` the result is the plain PC integration: KKT complementarity is then only of
the order ``|y| tol`` (no cleaning jump).

Example
-------
>>> solver = GPNNSolver(tol=1e-9)
>>> prepared = solver.prepare(B, A)              # once
>>> res = prepared.solve(c, l, h, y0=y_prev)      # every control step
>>> u, y_prev = res.u, res.y
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "GPNNConfig",
    "GPNNResult",
    "GPNNSolver",
    "KKTResidual",
    "PreparedQP",
    "kkt_residual",
]

SOLVED = "solved"
MAX_ITER = "max_iter"
INFEASIBLE = "infeasible"
_STATUS_NAMES = np.array([SOLVED, MAX_ITER, INFEASIBLE])
_S_SOLVED, _S_MAX_ITER, _S_INFEASIBLE = 0, 1, 2
_DIRECTIONS = ("preconditioned", "gpnn")

_MIN_COMPACT = 16  # compact the working arrays only for at least this many problems
_CACHE_SIZE = 4096  # pseudo-inverses cached per clamping pattern (shared B, A only)
_SLIDE_TOL = 1e-9  # relative inconsistency of a singular piece that triggers a ratio step
_ACT_MARGIN = 1e-12  # relative margin beyond a bound for a row to count as clamped in a jump
_EINSUM_MIN = 64  # stacked factored products: einsum from this many problems on, else matmul


# --------------------------------------------------------------------------------------------
# configuration and results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GPNNConfig:
    """Settings of the GPNN integration (see the module docstring).

    Attributes
    ----------
    tol : float
        Stop when the 2-norm of the scaled projection residual ``e(y)`` is ``<= tol``.
    max_iter : int
        Maximum number of integration steps (PC steps plus implicit jumps) per QP.
    relaxation : float
        Relaxation factor ``gamma`` of the projection-contraction step, in (0, 2).
    direction : str
        PC step: ``"preconditioned"`` (``y -= gamma rho e``, metric ``I + Q``) or ``"gpnn"``
        (``y -= gamma rho (I + Q) e``, He's original step).
    implicit : bool
        Try implicit jumps (``h -> inf`` linearly implicit Euler steps).
    implicit_every : int
        PC steps per round: between two implicit attempts and between residual checks.
    implicit_chain : int
        Jumps that may be chained in one attempt before it is given up.
    implicit_rcond : float
        Relative cut-off of the eigenvalues of ``Q_AA`` in the pseudo-inverse, in [0, 1).
    implicit_max_gain : float
        Reject jumps longer than this many times the current residual.
    infeasibility_tol : float
        Relative tolerance of the infeasibility certificate, > 0.
    """

    tol: float = 1e-9
    max_iter: int = 10_000
    relaxation: float = 1.8
    direction: str = "preconditioned"
    implicit: bool = True
    implicit_every: int = 5
    implicit_chain: int = 3
    implicit_rcond: float = 1e-10
    implicit_max_gain: float = 1e6
    infeasibility_tol: float = 1e-6

    def __post_init__(self) -> None:
        def positive_int(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")

        if not (np.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"tol must be a positive finite number, got {self.tol!r}")
        positive_int("max_iter")
        positive_int("implicit_every")
        positive_int("implicit_chain")
        if not 0.0 < self.relaxation < 2.0:
            raise ValueError(f"relaxation must lie in (0, 2), got {self.relaxation!r}")
        if self.direction not in _DIRECTIONS:
            raise ValueError(f"direction must be one of {_DIRECTIONS}, got {self.direction!r}")
        if not 0.0 <= self.implicit_rcond < 1.0:
            raise ValueError(f"implicit_rcond must lie in [0, 1), got {self.implicit_rcond!r}")
        if not (np.isfinite(self.implicit_max_gain) and self.implicit_max_gain > 0):
            raise ValueError(
                f"implicit_max_gain must be positive and finite, got {self.implicit_max_gain!r}"
            )
        if not (np.isfinite(self.infeasibility_tol) and self.infeasibility_tol > 0):
            raise ValueError(
                f"infeasibility_tol must be positive and finite, got {self.infeasibility_tol!r}"
            )


@dataclass(frozen=True)
class GPNNResult:
    """Outcome of a GPNN solve.

    Shapes are for a batch of ``b`` problems; an unbatched solve drops the batch axis (``u``
    is ``(nu,)``, ``y`` ``(mc,)``, ``residual`` a float, ``iterations`` an int, ``status`` a
    str).

    Attributes
    ----------
    u : ndarray, shape (b, nu)
        Primal solution ``B^-1 (A' y - c)``.
    y : ndarray, shape (b, mc)
        Dual ``y = y_lower - y_upper`` (``B u + c = A' y``) in original units; pass it as
        ``y0`` to warm start the next solve.
    residual : ndarray, shape (b,)
        Infinity norm of the scaled projection residual ``e(y)`` at the returned point.
    iterations : ndarray of int, shape (b,)
        Integration steps taken (PC steps plus implicit jumps tried).
    status : ndarray of str, shape (b,)
        ``"solved"``, ``"max_iter"`` or ``"infeasible"``.
    """

    u: np.ndarray
    y: np.ndarray
    residual: float | np.ndarray
    iterations: int | np.ndarray
    status: str | np.ndarray

    @property
    def solved(self) -> bool | np.ndarray:
        """``status == "solved"`` (bool, or bool array of shape (b,))."""
        return self.status == SOLVED


@dataclass(frozen=True)
class KKTResidual:
    """Infinity-norm KKT residuals of a primal-dual pair (floats, or arrays of shape (b,)).

    Attributes
    ----------
    stationarity : float or ndarray
        ``||B u + c - A' y||_inf``.
    primal : float or ndarray
        ``||max(l - A u, A u - h, 0)||_inf``.
    complementarity : float or ndarray
        ``max_i max(y_i^+ (A u - l)_i, y_i^- (h - A u)_i)`` (absolute values); infinite when
        a multiplier is non-zero on an infinite bound (a sign error).
    """

    stationarity: float | np.ndarray
    primal: float | np.ndarray
    complementarity: float | np.ndarray

    @property
    def max(self) -> float | np.ndarray:
        """Largest of the three residuals."""
        return np.maximum(np.maximum(self.stationarity, self.primal), self.complementarity)


# --------------------------------------------------------------------------------------------
# validation and small helpers
# --------------------------------------------------------------------------------------------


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


def _cholesky(B: np.ndarray) -> np.ndarray:
    scale = np.max(np.abs(B), axis=(-2, -1), keepdims=True)
    if not np.all(np.abs(B - np.swapaxes(B, -1, -2)) <= 1e-9 * np.maximum(scale, 1e-300)):
        raise ValueError("B is not symmetric")
    Bs = 0.5 * (B + np.swapaxes(B, -1, -2))
    try:
        return np.linalg.cholesky(Bs)
    except np.linalg.LinAlgError:
        if Bs.ndim == 3:
            for k in range(Bs.shape[0]):
                try:
                    np.linalg.cholesky(Bs[k])
                except np.linalg.LinAlgError:
                    raise ValueError(
                        f"B is not positive definite (Cholesky failed for batch item {k})"
                    ) from None
        raise ValueError("B is not positive definite (Cholesky failed)") from None


def _rowmat(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Row-wise product ``X[k] @ M`` (M shared, 2-D) or ``X[k] @ M[k]`` (M stacked, 3-D)."""
    if M.ndim == 2:
        return X @ M
    return np.matmul(X[:, None, :], M)[:, 0, :]


def _residual(Y: np.ndarray, F: np.ndarray, ls: np.ndarray, hs: np.ndarray) -> np.ndarray:
    """Projection residual ``e = F - P_[ls, hs](F - Y)`` (row-wise)."""
    T = F - Y
    np.maximum(T, ls, out=T)
    np.minimum(T, hs, out=T)
    np.subtract(F, T, out=T)
    return T


def _take(keep: np.ndarray, *arrays):
    """``a[keep]`` for each array (None stays None)."""
    return tuple(None if a is None else a[keep] for a in arrays)


def _sumsq(X: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", X, X)


def _product(M: np.ndarray) -> tuple:
    """Row-wise product ``X -> X @ M`` (``M`` (in, out) or stacked (b, in, out)) prepared for
    :func:`_prod`: a gemm when shared; when stacked the einsum layout whose innermost loop runs
    over the longer of the two axes (C-contiguous), which is several times faster for the thin
    ``nu x mc`` factors than matmul or the other layout."""
    if M.ndim == 2:
        return np.ascontiguousarray(M), 0
    if M.shape[-2] >= M.shape[-1]:  # contract along the contiguous last axis
        return np.ascontiguousarray(np.swapaxes(M, -1, -2)), 1
    return np.ascontiguousarray(M), 2


def _prod(X: np.ndarray, P: tuple) -> np.ndarray:
    """Row-wise ``X[k] @ M`` (or ``X[k] @ M[k]``) for ``P = _product(M)``; ``X`` may have one
    row (broadcast)."""
    M, mode = P
    if mode == 0:
        return X @ M
    if M.shape[0] < _EINSUM_MIN:  # few problems: matmul has less call overhead
        if mode == 1:
            return np.matmul(M, X[:, :, None])[:, :, 0]
        return np.matmul(X[:, None, :], M)[:, 0, :]
    if mode == 1:
        return np.einsum("nji,ni->nj", M, X)
    return np.einsum("ni,nij->nj", X, M)


def _take_product(P: tuple, idx: np.ndarray) -> tuple:
    return P if P[1] == 0 else (P[0][idx], P[1])


def _absmax_rows(E: np.ndarray) -> np.ndarray:
    """``np.abs(E).max(axis=1)`` (0 for no columns); for many rows one column at a time,
    which is several times faster than numpy's reduction along a short axis (same values)."""
    n, m = E.shape
    if n < 256 or m < 2:
        return np.abs(E).max(axis=1, initial=0.0)
    A = np.abs(E)
    out = A[:, 0].copy()
    for j in range(1, m):
        np.maximum(out, A[:, j], out=out)
    return out


def _pinv_sym(M: np.ndarray, rcond: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Pseudo-inverse of a symmetric PSD matrix and the projector on its null space (or None)."""
    w, V = np.linalg.eigh(M)
    keep = w > rcond * max(float(w[-1]), 1.0)
    Vk = V[:, keep]
    P = (Vk / w[keep]) @ Vk.T
    if keep.all():
        return P, None
    Vn = V[:, ~keep]
    return P, Vn @ Vn.T


# --------------------------------------------------------------------------------------------
# prepared problem
# --------------------------------------------------------------------------------------------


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
        Binv = np.swapaxes(Linv, -1, -2) @ Linv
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
        self._G = G
        self._mGT = -np.swapaxes(G, -1, -2)  # q = c @ _mGT
        self._Binv = Binv
        self._cache: dict[bytes, tuple] = {}
        # factored products of the fast exit (rank-nu form of Q = Ws Ws'): with
        # z = Ws' y - L^-1 c (nu per problem), Q y + q = Ws z and u = L^-T z
        self._stacked = Q.ndim == 3
        self._P_yz = _product(Ws)  # y -> Ws' y
        self._P_cz = _product(np.swapaxes(Linv, -1, -2))  # c -> L^-1 c
        self._P_zf = _product(np.swapaxes(Ws, -1, -2))  # z -> Ws z
        self._P_zu = _product(Linv)  # z -> L^-T z
        self._tol2 = config.tol * config.tol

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
        products (``Q y + q = Ws z``, ``z = Ws' y - L^-1 c``); the problems that already meet
        the tolerance are done (0 iterations: in closed-loop MPC nearly all of them) and only
        the others are integrated, as a sub-batch. Their primal is ``u = L^-T z``.
        """
        mc = self.mc
        n = 1 if batch is None else batch
        c2 = c if c.ndim == 2 else c[None]
        d = self._d
        ls = l * d
        hs = h * d
        if y0 is None:
            Y = np.zeros((n, mc))
        else:
            Y = y0 * self._dinv
            if Y.ndim == 1 or Y.shape[0] != n:
                Y = np.repeat(np.reshape(Y, (-1, mc)), n, axis=0)

        # (0) exact residual at the start point, for everybody
        zc = _prod(c2, self._P_cz)  # L^-1 c, (n or 1, nu)
        z = _prod(Y, self._P_yz)  # Ws' y
        z -= zc
        F = _prod(z, self._P_zf)  # Q y + q
        E = F - Y
        np.maximum(E, ls, out=E)
        np.minimum(E, hs, out=E)
        np.subtract(F, E, out=E)
        res = _absmax_rows(E)
        iters = np.zeros(n, dtype=np.int64)
        code = np.zeros(n, dtype=np.int64)
        if self._zero_row is None:
            todo = _sumsq(E) > self._tol2
            sub = np.flatnonzero(todo) if np.logical_or.reduce(todo) else None
        else:
            sub = np.arange(n)  # the zero-row test needs the whole integration
        if sub is not None:
            self._integrate_sub(sub, n, c2, ls, hs, Y, z, zc, y0 is not None, res, iters, code)

        u = _prod(z, self._P_zu)  # L^-T z
        y = Y * d
        status = np.full(n, SOLVED, _STATUS_NAMES.dtype) if sub is None else _STATUS_NAMES[code]
        if batch is None:
            return GPNNResult(u[0], y[0], float(res[0]), int(iters[0]), str(status[0]))
        return GPNNResult(u, y, res, iters, status)

    def _integrate_sub(self, sub, n, c2, ls, hs, Y, z, zc, warm, res, iters, code) -> None:
        """Integrate the problems ``sub`` (indices into the batch of ``n``); writes their
        ``Y``, ``z``, ``res``, ``iters`` and ``code`` in place."""
        mc = self.mc
        mats = (self._Q, self._QQ2, self._W, self._Z)
        mGT = self._mGT
        whole = sub.size == n
        if not whole:
            if self._stacked:
                mats = tuple(None if M is None else M[sub] for M in mats)
                mGT = mGT[sub]
            if c2.shape[0] != 1:
                c2 = c2[sub]
        q = _rowmat(c2, mGT)
        if q.shape[0] != sub.size:
            q = np.repeat(q, sub.size, axis=0)
        ls = ls[sub] if ls.ndim == 2 else np.broadcast_to(ls, (sub.size, mc))
        hs = hs[sub] if hs.ndim == 2 else np.broadcast_to(hs, (sub.size, mc))
        Ys = Y if whole else Y[sub]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            Ys, res_s, it_s, code_s = _integrate(self, mats, q, ls, hs, Ys, warm)
            P_yz = self._P_yz if whole else _take_product(self._P_yz, sub)
            zs = _prod(Ys, P_yz)
            zs -= zc if zc.shape[0] == 1 else zc[sub]
        Y[sub] = Ys
        z[sub] = zs
        res[sub] = res_s
        iters[sub] = it_s
        code[sub] = code_s


# --------------------------------------------------------------------------------------------
# implicit jumps
# --------------------------------------------------------------------------------------------


def _jump_and_check(prep: PreparedQP, Q, Y, T, q, ls, hs, lse, hse, gain2, ee):
    """An active-set jump from ``Y`` and its projection residual at the landing point.

    Returns the landing dual ``YN``, ``FN = Q YN + q``, ``TN = FN - YN``, the residual ``EN`` and
    its squared norm ``eN``, and ``valid``: a jump much longer than the current residual
    (``|YN - Y|^2 > gain2 * ee``) comes from a (nearly) singular piece and is not trusted.
    """
    YN = _jump(prep, Q, Y, T, q, ls, hs, lse, hse)
    FN = _rowmat(YN, Q)
    FN += q
    TN = FN - YN
    EN = FN - np.minimum(np.maximum(TN, ls), hs)
    return YN, FN, TN, EN, _sumsq(EN), _sumsq(YN - Y) <= gain2 * ee


def _jump(prep: PreparedQP, Q, Y, T, q, ls, hs, lse, hse) -> np.ndarray:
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
        if N_g is not None:
            sing = sing_g[inv]
            Np, Qap = N_g[inv[sing]], Qa_g[inv[sing]]
    else:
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
        N_g = Np if sing.any() else None
        Np, Qap = Np[sing], M[sing]
    if N_g is not None:
        Yp = np.zeros((n, kmax))
        Yp[r_i, slot] = Y[r_i, c_i]
        lo_p = np.zeros((n, kmax), dtype=bool)
        lo_p[r_i, slot] = lo[r_i, c_i]
        ss = sol[sing] + np.einsum("nij,nj->ni", Np, Yp[sing])
        res = Rp[sing] - np.einsum("nij,nj->ni", Qap, ss)
        sol[sing] = _slide(ss, Rp[sing], res, lo_p[sing])
    YN[r_i, c_i] = sol[r_i, slot]
    return YN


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


# --------------------------------------------------------------------------------------------
# the integration
# --------------------------------------------------------------------------------------------


def _integrate(prep: PreparedQP, mats, q, ls, hs, Y, warm: bool):
    """Integrate the scaled dual network for ``n`` problems. Returns ``(Y, res, iters, code)``.

    ``q, ls, hs, Y`` are (n, mc) scaled data and start point; ``res`` is the infinity-norm
    scaled residual, ``iters`` the steps taken and ``code`` an index into ``_STATUS_NAMES``.

    The work is organised in rounds. A round (1) recomputes ``Q y + q`` and the residual exactly
    and retires converged problems, (2) tests the infeasibility certificate on the change of
    ``y`` over the previous round, (3) tries implicit jumps and (4) takes up to
    ``implicit_every`` PC steps on the problems whose jump was rejected.
    """
    cfg = prep.config
    n, mc = Y.shape
    tol2 = cfg.tol * cfg.tol
    gamma = cfg.relaxation
    max_iter = int(cfg.max_iter)
    m_pc = int(cfg.implicit_every)
    implicit = cfg.implicit
    n_chain = int(cfg.implicit_chain)
    gain2 = cfg.implicit_max_gain**2
    precond = cfg.direction == "preconditioned"

    Q, QQ2, Wm, Zm = mats  # shared (2-D) or stacked with the batch of ``Y`` (3-D)
    shared = Q.ndim == 2

    # (0) fast path: the start point, then one jump for everybody
    F = _rowmat(Y, Q)
    F += q
    T = F - Y
    E = F - np.minimum(np.maximum(T, ls), hs)
    ee = _sumsq(E)
    conv0 = ee <= tol2
    pre = None
    lse = hse = None
    if prep._zero_row is None:
        if conv0.all():
            zero = np.zeros(n, np.int64)
            return Y, np.abs(E).max(axis=1, initial=0.0), zero, zero
        if implicit:
            lse = ls - _ACT_MARGIN * (1.0 + np.abs(ls))
            hse = hs + _ACT_MARGIN * (1.0 + np.abs(hs))
            YN, FN, TN, EN, eN, valid = _jump_and_check(
                prep, Q, Y, T, q, ls, hs, lse, hse, gain2, ee
            )
            done = conv0 | (valid & (eN <= tol2))
            if done.all():
                if conv0.any():
                    YN = np.where(conv0[:, None], Y, YN)
                    EN = np.where(conv0[:, None], E, EN)
                res = np.abs(EN).max(axis=1, initial=0.0)
                return YN, res, (~conv0).astype(np.int64), np.zeros(n, np.int64)
            pre = (YN, FN, TN, EN, eN, valid)

    out_Y = np.empty_like(Y)
    out_res = np.zeros(n)
    out_it = np.zeros(n, dtype=np.int64)
    out_code = np.full(n, _S_MAX_ITER, dtype=np.int64)
    orig = np.arange(n)  # working index -> output index
    live = np.ones(n, dtype=bool)
    it = np.zeros(n, dtype=np.int64)

    def record(mask, Ysrc, Esrc, code):
        o = orig[mask]
        out_Y[o] = Ysrc[mask]
        out_res[o] = np.abs(Esrc[mask]).max(axis=1, initial=0.0)
        out_it[o] = it[mask]
        out_code[o] = code

    def record_rows(idx, Yrows, Erows, code):
        o = orig[idx]
        out_Y[o] = Yrows
        out_res[o] = np.abs(Erows).max(axis=1, initial=0.0)
        out_it[o] = it[idx]
        out_code[o] = code

    # rows of A that are zero: 0 must lie in [l, h], otherwise the QP is trivially infeasible
    if prep._zero_row is not None:
        bad = (prep._zero_row & ((ls > 0) | (hs < 0))).any(axis=1)
        if bad.any():
            out_Y[bad] = Y[bad]
            out_code[bad] = _S_INFEASIBLE
            live &= ~bad

    Y_prev = None
    radius = None
    first = True

    while live.any():
        # compact the working arrays when at most half of them are still live
        if not first and 2 * int(np.count_nonzero(live)) <= live.size >= _MIN_COMPACT:
            keep = np.flatnonzero(live)
            orig, Y, q, ls, hs, it, radius, Y_prev, lse, hse = _take(
                keep, orig, Y, q, ls, hs, it, radius, Y_prev, lse, hse
            )
            if not shared:
                Q, Wm, Zm, QQ2 = _take(keep, Q, Wm, Zm, QQ2)
            live = np.ones(keep.size, dtype=bool)

        # (1) exact residual at the current point (round 1: from the fast path)
        if not first:
            F = _rowmat(Y, Q)
            F += q
            T = F - Y
            E = F - np.minimum(np.maximum(T, ls), hs)
            ee = _sumsq(E)
        conv = live & (ee <= tol2)
        polish = None
        if implicit and not first:
            polish = conv  # points reached by PC steps get one cleaning jump
            conv = np.zeros_like(conv)
        if conv.any():
            record(conv, Y, E, _S_SOLVED)
            live &= ~conv
        if not first:
            out = live & (it >= max_iter)
            if polish is not None:
                out &= ~polish
            if out.any():
                record(out, Y, E, _S_MAX_ITER)
                live &= ~out
        if not live.any():
            break

        # (2) Farkas-type infeasibility certificate from the dual and its change over the round
        if Y_prev is not None:
            if radius is None:
                fin_l = np.where(np.isfinite(ls), np.abs(ls), 0.0).max(axis=1)
                fin_h = np.where(np.isfinite(hs), np.abs(hs), 0.0).max(axis=1)
                radius = 1.0 + np.maximum(fin_l, fin_h) + np.abs(q).max(axis=1)
                radius /= cfg.infeasibility_tol
            infeas = np.zeros_like(live)
            for D in (Y - Y_prev, Y):
                # candidate direction projected on null(A'); it must not point out through an
                # infinite bound
                D = _rowmat(D, Zm)
                D[((D > 0) & (ls == -np.inf)) | ((D < 0) & (hs == np.inf))] = 0.0
                terms = np.where(D > 0, -D * ls, np.where(D < 0, -D * hs, 0.0))
                sigma = terms.sum(axis=1)
                roundoff = 1e-12 * np.abs(terms).sum(axis=1)
                ad = np.sqrt(_sumsq(_rowmat(D, Wm)))
                infeas |= (sigma < -roundoff) & (-sigma > radius * ad)
            infeas &= live
            if polish is not None:
                infeas &= ~polish
            if infeas.any():
                record(infeas, Y, E, _S_INFEASIBLE)
                live &= ~infeas
                if not live.any():
                    break
        Y_prev = Y.copy()

        pc = live
        if implicit:
            # (3) up to ``implicit_chain`` chained implicit jumps to the equilibrium of the
            # current affine piece; a jump is kept only if it lands on a solution (a cleaning
            # jump of a point reached by PC steps: if it is not worse)
            if lse is None:
                lse = ls - _ACT_MARGIN * (1.0 + np.abs(ls))
                hse = hs + _ACT_MARGIN * (1.0 + np.abs(hs))
            ref2 = np.full(live.size, tol2) if polish is None else np.where(polish, ee, tol2)
            solved = np.zeros_like(live)
            for attempt in range(2 if (first and warm) else 1):
                # the chain runs on the subset ``ci`` of problems still jumping; a warm start
                # whose chain fails is retried once from the cold start y = 0
                if attempt == 0:
                    ci = np.flatnonzero(live)
                    whole = ci.size == live.size
                    Yc, Tc, eec = (Y, T, ee) if whole else (Y[ci], T[ci], ee[ci])
                else:
                    ci = np.flatnonzero(live & ~solved)
                    if ci.size == 0:
                        break
                    whole = False
                    Yc, Tc = np.zeros((ci.size, mc)), q[ci]  # at y = 0: T = Q y + q - y = q
                    eec = _sumsq(Tc - np.minimum(np.maximum(Tc, ls[ci]), hs[ci]))
                qc, lsc, hsc, lsec, hsec, refc = (
                    (q, ls, hs, lse, hse, ref2)
                    if whole
                    else (q[ci], ls[ci], hs[ci], lse[ci], hse[ci], ref2[ci])
                )
                Qc = Q if (shared or whole) else Q[ci]
                polc = None if polish is None else (polish if whole else polish[ci])
                for step in range(n_chain):
                    if pre is not None and step == 0 and attempt == 0:
                        # the first jump was computed by the fast path
                        YN, FN, TN, EN, eN, valid = pre if whole else (x[ci] for x in pre)
                        pre = None
                    else:
                        YN, FN, TN, EN, eN, valid = _jump_and_check(
                            prep, Qc, Yc, Tc, qc, lsc, hsc, lsec, hsec, gain2, eec
                        )
                    it[ci] += 1
                    ok = valid & (eN <= refc)
                    if ok.any():
                        record_rows(ci[ok], YN[ok], EN[ok], _S_SOLVED)
                        solved[ci[ok]] = True
                    more = valid & ~ok
                    if polc is not None:
                        more &= ~polc  # a cleaning jump is tried once
                    if not more.any():
                        break
                    if not more.all():
                        ci = ci[more]
                        YN, TN, eN = YN[more], TN[more], eN[more]
                        qc, lsc, hsc, lsec, hsec, refc = (
                            x[more] for x in (qc, lsc, hsc, lsec, hsec, refc)
                        )
                        if not shared:
                            Qc = Qc[more]
                        if polc is not None:
                            polc = polc[more]
                    Yc, Tc, eec = YN, TN, eN
            if polish is not None and polish.any():
                rest = polish & ~solved
                if rest.any():
                    record(rest, Y, E, _S_SOLVED)  # the cleaning jump was worse
                live &= ~polish
            live &= ~solved
            if not live.any():
                break
            if 2 * int(np.count_nonzero(live)) <= live.size >= _MIN_COMPACT:
                # the jumps finished most problems: compact before the PC block
                keep = np.flatnonzero(live)
                orig, Y, q, ls, hs, it, radius, Y_prev, lse, hse, F, E, ee = _take(
                    keep, orig, Y, q, ls, hs, it, radius, Y_prev, lse, hse, F, E, ee
                )
                if not shared:
                    Q, Wm, Zm, QQ2 = _take(keep, Q, Wm, Zm, QQ2)
                live = np.ones(keep.size, dtype=bool)
            pc = live
        first = False

        # (4) a block of projection-contraction steps on the rows in ``pc``
        act = pc & (ee > tol2) & (it < max_iter)
        for _ in range(m_pc):
            if not act.any():
                break
            if precond:
                QE = _rowmat(E, Q)
                alpha = np.where(act, gamma * ee / (ee + np.einsum("ij,ij->i", E, QE)), 0.0)
                Y -= alpha[:, None] * E
            else:
                QE2 = _rowmat(E, QQ2)
                QE = QE2[:, :mc]
                G = E + QE
                alpha = np.where(act, gamma * ee / _sumsq(G), 0.0)
                Y -= alpha[:, None] * G
                QE += QE2[:, mc:]
            F -= alpha[:, None] * QE
            it += act
            E = _residual(Y, F, ls, hs)
            ee = _sumsq(E)
            act &= (ee > tol2) & (it < max_iter)

    return out_Y, out_res, out_it, out_code


# --------------------------------------------------------------------------------------------
# public solver
# --------------------------------------------------------------------------------------------


class GPNNSolver:
    """General projection neural network QP solver (see the module docstring).

    Parameters
    ----------
    tol, max_iter, relaxation, direction, implicit, implicit_every, implicit_chain,
    implicit_rcond, implicit_max_gain, infeasibility_tol
        See :class:`GPNNConfig`. Unknown keywords raise ``TypeError``; invalid values
        ``ValueError``.
    """

    def __init__(
        self,
        *,
        tol: float = 1e-9,
        max_iter: int = 10_000,
        relaxation: float = 1.8,
        direction: str = "preconditioned",
        implicit: bool = True,
        implicit_every: int = 5,
        implicit_chain: int = 3,
        implicit_rcond: float = 1e-10,
        implicit_max_gain: float = 1e6,
        infeasibility_tol: float = 1e-6,
    ) -> None:
        self.config = GPNNConfig(
            tol=tol,
            max_iter=max_iter,
            relaxation=relaxation,
            direction=direction,
            implicit=implicit,
            implicit_every=implicit_every,
            implicit_chain=implicit_chain,
            implicit_rcond=implicit_rcond,
            implicit_max_gain=implicit_max_gain,
            infeasibility_tol=infeasibility_tol,
        )

    def prepare(self, B, A) -> PreparedQP:
        """Factorise ``B`` and build the scaled dual matrices once.

        Parameters
        ----------
        B : array_like, shape (nu, nu) or (b, nu, nu)
            Symmetric positive definite Hessian.
        A : array_like, shape (mc, nu) or (b, mc, nu)
            Constraint matrix.

        Returns
        -------
        PreparedQP
            Call :meth:`PreparedQP.solve` with ``c, l, h`` (and a warm start).
        """
        return PreparedQP(B, A, self.config)

    def solve(self, B, c, A, l, h, y0=None) -> GPNNResult:
        """One-shot solve of ``min 1/2 u'Bu + c'u  s.t.  l <= A u <= h``.

        Parameters
        ----------
        B : array_like, shape (nu, nu) or (b, nu, nu)
        c : array_like, shape (nu,) or (b, nu)
        A : array_like, shape (mc, nu) or (b, mc, nu)
        l, h : array_like, shape (mc,) or (b, mc)
        y0 : array_like, shape (mc,) or (b, mc), optional
            Dual warm start (``y`` of a previous result).

        Returns
        -------
        GPNNResult
        """
        return self.prepare(B, A).solve(c, l, h, y0)


def kkt_residual(B, c, A, l, h, u, y) -> KKTResidual:
    """KKT residuals of ``(u, y)`` for ``min 1/2 u'Bu + c'u  s.t.  l <= A u <= h``.

    Parameters
    ----------
    B : array_like, shape (nu, nu) or (b, nu, nu)
    c : array_like, shape (nu,) or (b, nu)
    A : array_like, shape (mc, nu) or (b, mc, nu)
    l, h : array_like, shape (mc,) or (b, mc)
    u : array_like, shape (nu,) or (b, nu)
    y : array_like, shape (mc,) or (b, mc)
        Dual with the convention ``B u + c = A' y`` (``y > 0`` on active lower bounds).

    Returns
    -------
    KKTResidual
        Floats if nothing is batched, else arrays of shape (b,).
    """
    B, c, A, l, h, u, y = (np.asarray(x, dtype=float) for x in (B, c, A, l, h, u, y))
    Au = np.einsum("...ij,...j->...i", A, u)
    stat = np.einsum("...ij,...j->...i", B, u) + c - np.einsum("...ij,...i->...j", A, y)
    stat = np.abs(stat).max(axis=-1)
    prim = np.maximum(np.maximum(l - Au, Au - h), 0.0).max(axis=-1)
    with np.errstate(invalid="ignore"):
        yp, ym = np.maximum(y, 0.0), np.maximum(-y, 0.0)
        comp_l = np.where(yp > 0, yp * (Au - l), 0.0)
        comp_h = np.where(ym > 0, ym * (h - Au), 0.0)
    comp = np.maximum(np.abs(comp_l), np.abs(comp_h)).max(axis=-1)
    if np.ndim(stat) == 0:
        return KKTResidual(float(stat), float(prim), float(comp))
    return KKTResidual(stat, prim, comp)
