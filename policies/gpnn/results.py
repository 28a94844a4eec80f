"""Settings, status codes and results of the GPNN solver, and the KKT check of a solution.

Nothing here integrates: :class:`GPNNConfig` validates the settings, :class:`GPNNResult` is
what a solve returns and :func:`kkt_residual` measures any primal-dual pair independently of
how it was obtained (the tests use it on GPNN, DAQP and quadprog answers alike).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GPNNConfig", "GPNNResult", "KKTResidual", "kkt_residual"]

SOLVED = "solved"
MAX_ITER = "max_iter"
INFEASIBLE = "infeasible"
_STATUS_NAMES = np.array([SOLVED, MAX_ITER, INFEASIBLE])
_S_SOLVED, _S_MAX_ITER, _S_INFEASIBLE = 0, 1, 2
_DIRECTIONS = ("preconditioned", "gpnn")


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
