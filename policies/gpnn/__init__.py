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
``Ws = D A L^-T``), which costs ``O(mc nu)`` per problem instead of ``O(mc^2)``, in one
compiled loop (numba; :mod:`policies.gpnn._kernels`, compiled on the first solve); problems that
already meet the tolerance (a warm start in closed loop, nearly always) are done with 0
iterations, and only the others are integrated, as a sub-batch. A gathered preparation
(:meth:`PreparedQP.take`) reads the factors of its distinct problems through a row index and
gathers the integration's matrices for that sub-batch only. ``solve(..., check=False)``
skips the input validation for trusted callers and returns exactly the checked path's result.
The integration is numpy: a call costs ~20 microseconds of interpreter overhead whatever the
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

Package layout (which part is the paper's network)
--------------------------------------------------
* :mod:`policies.gpnn.integrate` -- the network itself: the dual GPNN field ``-(I + Q) e(y)``
  integrated by He's projection-contraction steps (``_pc_block``; explicit Euler steps with an
  adaptive step length, "Discretisation 1"). Also the round structure around it, which is
  added machinery: the exact residual check and retirement of converged problems, the
  infeasibility certificate, the compaction of the batch.
* :mod:`policies.gpnn.active_set` -- added machinery, not in Xia & Wang: the implicit
  (``h -> inf``) steps, i.e. active-set jumps to the equilibrium of the current affine piece
  ("Discretisation 2"); accepted only when they land on a solution.
* :mod:`policies.gpnn.prepare` -- problem preparation and validation: the Cholesky factor of
  ``B``, the row scaling to ``diag(Q) = 1``, ``Q``, ``q``, the factors of the fast exit, the
  null-space projector of the certificate, the per-pattern pseudo-inverse cache, and the input
  checks of :meth:`PreparedQP.solve`; :mod:`policies.gpnn._kernels` its compiled loops (the
  residual at the start point, the primal).
* :mod:`policies.gpnn.results` -- :class:`GPNNConfig`, :class:`GPNNResult`,
  :class:`KKTResidual` and :func:`kkt_residual` (an independent check of any answer).
* :mod:`policies.gpnn.solver` -- :class:`GPNNSolver`.
"""

from .prepare import PreparedQP
from .results import (
    INFEASIBLE,
    MAX_ITER,
    SOLVED,
    GPNNConfig,
    GPNNResult,
    KKTResidual,
    kkt_residual,
)
from .solver import GPNNSolver

__all__ = [
    "GPNNConfig",
    "GPNNResult",
    "GPNNSolver",
    "INFEASIBLE",
    "KKTResidual",
    "MAX_ITER",
    "PreparedQP",
    "SOLVED",
    "kkt_residual",
]
