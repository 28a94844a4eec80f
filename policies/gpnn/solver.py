"""The public solver object: :class:`GPNNSolver` (settings, ``prepare`` and one-shot ``solve``)."""

from __future__ import annotations

from .prepare import PreparedQP
from .results import GPNNConfig, GPNNResult

__all__ = ["GPNNSolver"]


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
