r"""Constant algebra of the distributed MPC (paper eqs. 28, 32, 33, Lemma 1, Theorem 1).

Everything here is built once per controller; nothing depends on the observations, except
:class:`TangentTerms`, a cache of the terms that depend on the rounded baseline tangent
(``z``, ``Pi``, the QP Hessians and their prepared GPNN form). :class:`MPCDesign` holds the
constant part shared by every local MPC.

Model (eq. 28)
--------------
Per agent and per space the output (EE, or base look-ahead point) is a planar double
integrator sampled with period ``T`` (s) under a zero-order hold:

    x(k+1) = h x(k) + p u(k),   h = [[I, T I], [0, I]],   p = [[T^2/2 I], [T I]],

with ``x = [X, X_dot]`` (m, m/s) and ``u`` the commanded acceleration (m/s^2). The reference is
a node trajectory ``x_r``; the error state ``l = x - x_r`` obeys the same recursion plus the
(previewed) reference increments, which the prediction carries in a free response.

Prediction (eq. 32)
-------------------
Stacking ``l_bar = [l(k+1); ...; l(k+M)]`` (4M) and ``u_bar = [u(k); ...; u(k+N-1)]`` (2N),
with the inputs after the control horizon held at the last one (``u(k+m) = u(k+N-1)`` for
``m >= N``),

    l_bar = S_x x(k) + S_u u_bar - D_r(k+1),

``S_x = [h; h^2; ...; h^M]`` (4M x 4) and ``S_u`` (4M x 2N) block lower triangular; column
block ``N-1`` collects every held copy of the last input.

Path parameter (eq. 33, under the env's law)
--------------------------------------------
The env advances ``sigma(k+1) = sigma(k) + clip(T v_s - gamma Z dl(k))`` with ``dl = node -
robot = -l`` and ``Z = [w_pos t', w_vel t']`` (t the unit baseline tangent). Linearised and
unclipped, ``sigma(k+j+1) = sigma(k+j) + T v_s + gamma z' l(k+j)`` with ``z = Z'`` (4,). So

    sigma(k+j) = sigma(k) + j T v_s + gamma z' l(k) + gamma z' sum_{m=1}^{j-1} l(k+m),

i.e. ``sigma_bar = [sigma(k+1) .. sigma(k+J)] = s_0 + S_l l_bar`` with ``S_l`` (J x 4M)
strictly block lower triangular with blocks ``gamma z'`` (:func:`path_parameter_matrix`).
``J = M`` rows enter the cost; one more row (``J = M + 1``) gives the sequence an agent sends to
its neighbours (the receiver, one step later, needs ``sigma(k+2) .. sigma(k+M+1)``).

Terminal weight (Lemma 1, Theorem 1)
------------------------------------
``kappa`` is the discrete LQR gain of ``(h, p, Q, R)`` (``u = kappa l``; from the stabilising
solution ``P`` of the discrete algebraic Riccati equation). ``Q_M`` solves the Lyapunov equation
of the closed loop ``A_k = h + p kappa`` with a margin ``eps > 0``:

    A_k' Q_M A_k - Q_M + (1 + eps) (Q + kappa' R kappa) = 0,

so that (its solution is ``(1 + eps) P``)

    F = Q_M - Q - kappa' R kappa - A_k' Q_M A_k = eps (Q + kappa' R kappa)  > 0,

which is Lemma 1's decrease ``|A_k l|^2_QM - |l|^2_QM <= -|l|^2_Q - |kappa l|^2_R`` with slack
``|l|^2_F``. Theorem 1's synchronisation bound (eq. 43) for a team of ``L`` robots is
``sqrt(lambda_min(F) / ((L - 1) lambda_max(Q_M)))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = [
    "MPCDesign",
    "TangentTerms",
    "TerminalWeight",
    "double_integrator",
    "error_bounds",
    "path_parameter_matrix",
    "prediction_matrices",
    "terminal_weight",
    "weight",
]

_NX = 4  # error state [pos x, pos y, vel x, vel y]
_PREP_CACHE = 8  # gathered batched GPNN problems kept (per tuple of Hessian rows)
_SPACE = np.arange(2)  # the space axis (task, null) of a (..., 2) array of tangent keys


def double_integrator(T: float, dim: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 28: ``h`` (2 dim x 2 dim) and ``p`` (2 dim x dim) of a sampled double integrator.

    Parameters
    ----------
    T : float
        Sampling period, s (> 0).
    dim : int
        Spatial dimension (2 for the plane).
    """
    if not (np.isfinite(T) and T > 0):
        raise ValueError(f"T must be positive and finite, got {T!r}")
    eye = np.eye(dim)
    zero = np.zeros((dim, dim))
    h = np.block([[eye, T * eye], [zero, eye]])
    p = np.vstack([0.5 * T * T * eye, T * eye])
    return h, p


def prediction_matrices(h: np.ndarray, p: np.ndarray, M: int, N: int):
    """Eq. 32: ``S_x`` (nx M x nx) and ``S_u`` (nx M x nu N), inputs held after ``N``.

    Parameters
    ----------
    h : ndarray (nx, nx)
    p : ndarray (nx, nu)
    M : int
        Prediction horizon, steps (>= 1).
    N : int
        Control horizon, steps (1 <= N <= M).

    Returns
    -------
    S_x, S_u : ndarray
        Row block ``j`` (0-based) predicts ``x(k+j+1)``.
    """
    if not (int(M) == M >= 1 and int(N) == N and 1 <= N <= M):
        raise ValueError(f"need integers 1 <= N <= M, got M={M!r}, N={N!r}")
    M, N = int(M), int(N)
    nx, nu = p.shape
    S_x = np.zeros((nx * M, nx))
    S_u = np.zeros((nx * M, nu * N))
    power = np.eye(nx)
    G = np.zeros((nx, nu * N))  # x(k+j+1) = h^{j+1} x(k) + G u_bar
    for j in range(M):
        G = h @ G
        b = min(j, N - 1)
        G[:, nu * b : nu * (b + 1)] += p
        power = h @ power
        S_x[nx * j : nx * (j + 1)] = power
        S_u[nx * j : nx * (j + 1)] = G
    return S_x, S_u


def path_parameter_matrix(z: np.ndarray, M: int, rows: int) -> np.ndarray:
    """Eq. 33: ``S_l`` (rows x nx M), ``sigma(k+j) - s_0(j) = sum_{m=1}^{j-1} z' l(k+m)``.

    Parameters
    ----------
    z : ndarray (..., nx)
        ``gamma Z'`` per problem (sigma per unit error; a leading axis stacks problems).
    M : int
        Prediction horizon (``l_bar`` holds ``l(k+1) .. l(k+M)``).
    rows : int
        Number of predicted path parameters ``sigma(k+1) .. sigma(k+rows)`` (<= M + 1).

    Returns
    -------
    ndarray (..., rows, nx M)
    """
    z = np.asarray(z, dtype=float)
    nx = z.shape[-1]
    if not 1 <= rows <= M + 1:
        raise ValueError(f"rows must lie in [1, M + 1], got {rows}")
    mask = np.tril(np.ones((rows, M)), -1)  # row j (sigma(k+j+1)) uses l(k+1) .. l(k+j)
    out = mask[..., :, :, None] * z[..., None, None, :]
    return out.reshape(z.shape[:-1] + (rows, M * nx))


@dataclass(frozen=True)
class TerminalWeight:
    """Lemma 1's terminal ingredients for one space (see the module docstring).

    Attributes
    ----------
    kappa : ndarray (nu, nx)
        LQR feedback gain, ``u = kappa l`` (m/s^2 per unit error).
    Q_M : ndarray (nx, nx)
        Terminal weight.
    F : ndarray (nx, nx)
        ``Q_M - Q - kappa' R kappa - (h + p kappa)' Q_M (h + p kappa)`` (positive definite).
    P : ndarray (nx, nx)
        Stabilising solution of the discrete algebraic Riccati equation.
    closed_loop : ndarray (nx, nx)
        ``h + p kappa``.
    margin : float
        The ``eps`` of the Lyapunov right-hand side.
    """

    kappa: np.ndarray
    Q_M: np.ndarray
    F: np.ndarray
    P: np.ndarray
    closed_loop: np.ndarray
    margin: float

    @property
    def lambda_min_F(self) -> float:
        """Smallest eigenvalue of F."""
        return float(np.linalg.eigvalsh(self.F)[0])

    @property
    def lambda_max_QM(self) -> float:
        """Largest eigenvalue of Q_M."""
        return float(np.linalg.eigvalsh(self.Q_M)[-1])

    def sync_bound(self, n_robots: int) -> float:
        """Eq. 43: ``sqrt(lambda_min(F) / ((L - 1) lambda_max(Q_M)))`` (inf for one robot)."""
        if n_robots <= 1:
            return float("inf")
        return float(np.sqrt(self.lambda_min_F / ((n_robots - 1) * self.lambda_max_QM)))

    def input_admissible_level(self, u_max: float) -> float:
        """Largest ``alpha`` with ``|kappa l|_inf <= u_max`` on ``{l : l' Q_M l <= alpha}``."""
        rows = np.einsum("ij,jk,ik->i", self.kappa, np.linalg.inv(self.Q_M), self.kappa)
        return float(u_max**2 / rows.max())


def terminal_weight(h, p, Q, R, margin: float = 0.1) -> TerminalWeight:
    """Lemma 1: LQR gain and the Lyapunov terminal weight with margin ``eps`` (> 0).

    Parameters
    ----------
    h, p : ndarray
        Eq. 28 matrices (nx x nx, nx x nu).
    Q : ndarray (nx, nx)
        Stage weight of the error state (positive definite).
    R : ndarray (nu, nu)
        Input weight (positive definite).
    margin : float
        ``eps``: the Lyapunov right-hand side is ``(1 + eps)(Q + kappa' R kappa)``.

    Returns
    -------
    TerminalWeight
    """
    if not (np.isfinite(margin) and margin > 0):
        raise ValueError(f"margin must be positive and finite, got {margin!r}")
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    for name, W in (("Q", Q), ("R", R)):
        if not np.allclose(W, W.T) or np.linalg.eigvalsh(W)[0] <= 0:
            raise ValueError(f"{name} must be symmetric positive definite")
    P = scipy.linalg.solve_discrete_are(h, p, Q, R)
    kappa = -np.linalg.solve(R + p.T @ P @ p, p.T @ P @ h)
    Ak = h + p @ kappa
    stage = Q + kappa.T @ R @ kappa
    Q_M = scipy.linalg.solve_discrete_lyapunov(Ak.T, (1.0 + margin) * stage)
    Q_M = 0.5 * (Q_M + Q_M.T)
    F = Q_M - stage - Ak.T @ Q_M @ Ak
    F = 0.5 * (F + F.T)
    return TerminalWeight(kappa, Q_M, F, P, Ak, float(margin))


class MPCDesign:
    """The constant part of every local MPC (shared by all agents: identical robots).

    Parameters
    ----------
    T : float
        Sampling period, s.
    M, N : int
        Prediction and control horizons, steps.
    Q : sequence of two (4, 4) arrays
        Stage weights of the error state, task and null space.
    R : sequence of two (2, 2) arrays
        Input weights.
    u_max : float
        Input bound, m/s^2 (eq. 35).
    error_bounds : ndarray (4,) or None
        Bounds on ``|l|`` componentwise ``[pos, pos, vel, vel]`` (m, m/s), eq. 36; None: none.
    terminal_margin : float
        ``eps`` of Lemma 1's Lyapunov equation.

    Attributes
    ----------
    h, p : ndarray
        Eq. 28.
    S_x, S_u : ndarray (4M, 4), (4M, 2N)
        Eq. 32.
    terminal : tuple of two TerminalWeight
        Per space.
    Qbar, Rbar : ndarray (2, 4M, 4M), (2, 2N, 2N)
    A : ndarray (mc, 2N)
        ``[I; S_u]`` (or ``I`` without error bounds), constant.
    lower, upper : ndarray (mc,)
        Bounds on ``A u`` before the free response is subtracted from the state rows.
    """

    def __init__(self, T, M, N, Q, R, u_max, error_bounds, terminal_margin):
        self.T, self.M, self.N = float(T), int(M), int(N)
        self.nu = 2 * self.N
        self.h, self.p = double_integrator(self.T)
        self.S_x, self.S_u = prediction_matrices(self.h, self.p, self.M, self.N)
        self.S_xv = self.S_x[:, 2:]  # relative coordinates: x(k) = [0, 0, v]
        self.Q = np.stack([np.asarray(q, dtype=float) for q in Q])
        self.R = np.stack([np.asarray(r, dtype=float) for r in R])
        self.terminal: tuple[TerminalWeight, ...] = tuple(
            terminal_weight(self.h, self.p, self.Q[s], self.R[s], terminal_margin) for s in (0, 1)
        )
        M, nu = self.M, self.nu
        self.Qbar = np.zeros((2, _NX * M, _NX * M))
        for s in (0, 1):
            for j in range(M):
                w = self.terminal[s].Q_M if j == M - 1 else self.Q[s]
                self.Qbar[s, _NX * j : _NX * (j + 1), _NX * j : _NX * (j + 1)] = w
        self.Rbar = np.stack([np.kron(np.eye(self.N), self.R[s]) for s in (0, 1)])
        self.SuQ = np.einsum("ij,sik->sjk", self.S_u, self.Qbar)  # S_u' Qbar, (2, nu, 4M)
        self.SuQ2 = 2.0 * self.SuQ
        self.H0 = 2.0 * (self.SuQ @ self.S_u + self.Rbar)  # (2, nu, nu)
        self.u_max = float(u_max)
        self.has_state_bounds = error_bounds is not None
        ub = np.full(nu, self.u_max)
        if self.has_state_bounds:
            xb = np.tile(np.asarray(error_bounds, dtype=float), M)
            self.A = np.vstack([np.eye(nu), self.S_u])
            self.upper = np.concatenate([ub, xb])
        else:
            self.A = np.eye(nu)
            self.upper = ub
        self.lower = -self.upper
        self.mc = self.A.shape[0]
        self.steps = self.T * np.arange(1, M + 2)  # T j, j = 1 .. M + 1 (times v_s later)


class TangentTerms:
    """Cached tangent terms (per space and rounded tangent) and the library of distinct QP
    Hessians (per space, rounded tangent and neighbour count), prepared once for the GPNN.

    Attributes
    ----------
    z : ndarray (rows, 4)
        ``gamma [w_pos t', w_vel t']`` per tangent row (sigma per unit error).
    pi : ndarray (rows, M + 1, nu)
        ``Pi = S_l S_u`` per tangent row (eq. 33).
    B : ndarray (hessians, nu, nu)
        Distinct Hessians met so far.
    """

    def __init__(self, design, gamma, w_pos, w_vel, W, tangent_tol, n_robots, solver):
        self.d = design
        self.gamma, self.w_pos, self.w_vel = float(gamma), float(w_pos), float(w_vel)
        self.W, self.tangent_tol, self.n = float(W), float(tangent_tol), int(n_robots)
        self.solver = solver
        M, nu = design.M, design.nu
        # lookup tables, -1 where not built yet: tangent row of (space, key - _k0) and Hessian
        # row of (tangent row, neighbour count)
        self._k0 = 0
        self._t_lut = np.full((2, 0), -1, dtype=np.intp)
        self._b_lut = np.full((0, self.n + 1), -1, dtype=np.intp)
        self.space = np.zeros(0, dtype=np.intp)
        self.z = np.zeros((0, _NX))
        self.pi = np.zeros((0, M + 1, nu))
        self.B = np.zeros((0, nu, nu))
        self._lib = None
        self._gathered: dict[bytes, object] = {}

    def tangent_rows(self, keys: np.ndarray) -> np.ndarray:
        """Rows of :attr:`z` / :attr:`pi` for rounded tangent indices ``keys`` (..., 2)."""
        lo, hi = int(keys.min()), int(keys.max())
        k0, span = self._k0, self._t_lut.shape[1]
        if span == 0 or lo < k0 or hi >= k0 + span:  # widen the table
            start, end = (lo, hi + 1) if span == 0 else (min(lo, k0), max(hi + 1, k0 + span))
            lut = np.full((2, end - start), -1, dtype=np.intp)
            lut[:, k0 - start : k0 - start + span] = self._t_lut
            self._k0, self._t_lut = start, lut
        col = keys - self._k0
        rows = self._t_lut[_SPACE, col]
        if rows.min() < 0:
            miss = rows < 0
            pairs = np.stack([np.broadcast_to(_SPACE, keys.shape)[miss], col[miss]], -1)
            for s, k in np.unique(pairs, axis=0).tolist():
                self._t_lut[s, k] = self._tangent_row(s, k + self._k0)
            rows = self._t_lut[_SPACE, col]
        return rows

    def _tangent_row(self, s: int, k: int) -> int:
        phi = k * self.tangent_tol
        t = np.array([np.cos(phi), np.sin(phi)])
        z = self.gamma * np.concatenate([self.w_pos * t, self.w_vel * t])
        pi = path_parameter_matrix(z, self.d.M, self.d.M + 1) @ self.d.S_u
        row = len(self.space)
        self.space = np.append(self.space, s)
        self.z = np.concatenate([self.z, z[None]])
        self.pi = np.concatenate([self.pi, pi[None]])
        self._b_lut = np.concatenate([self._b_lut, np.full((1, self.n + 1), -1, np.intp)])
        return row

    def hessian_rows(self, trows: np.ndarray, deg: np.ndarray) -> np.ndarray:
        """Rows of :attr:`B` for tangent rows ``trows`` (E, n, 2) and neighbour counts (n,)."""
        deg = deg[None, :, None]
        rows = self._b_lut[trows, deg]
        if rows.min() < 0:
            miss = rows < 0
            pairs = np.stack([trows[miss], np.broadcast_to(deg, trows.shape)[miss]], -1)
            for t, k in np.unique(pairs, axis=0).tolist():
                self._b_lut[t, k] = self._hessian_row(t, k)
            rows = self._b_lut[trows, deg]
        return rows

    def _hessian_row(self, trow: int, deg: int) -> int:
        d, M = self.d, self.d.M
        pi = self.pi[trow, :M]
        piT = np.ascontiguousarray(pi.T)
        B = d.H0[self.space[trow]] + 2.0 * self.W * deg * (piT @ pi)
        row = len(self.B)
        self.B = np.concatenate([self.B, 0.5 * (B + B.T)[None]])
        self._lib = None
        self._gathered = {}
        return row

    def prepared(self, brows: np.ndarray):
        """The batched GPNN problem of Hessian rows ``brows`` (K,) and whether it is new."""
        key = brows.tobytes()
        prep = self._gathered.get(key)
        if prep is not None:
            return prep, False
        if self._lib is None:
            self._lib = self.solver.prepare(self.B, self.d.A)
        prep = self._lib.take(brows)
        if len(self._gathered) >= _PREP_CACHE:
            self._gathered.clear()
        self._gathered[key] = prep
        return prep, True


def error_bounds(position, velocity) -> np.ndarray | None:
    """Eq. 36's bounds ``[pos, pos, vel, vel]`` (m, m/s), or None for neither."""
    if (position is None) != (velocity is None):
        raise ValueError("give both error bounds or neither")
    if position is None:
        return None
    for b in (position, velocity):
        if not (np.isfinite(b) and b > 0):
            raise ValueError(f"error bounds must be positive and finite, got {b!r}")
    return np.array([position, position, velocity, velocity], dtype=float)


def weight(w, size: int) -> np.ndarray:
    """A scalar ``w`` as ``w I``, or a validated symmetric positive definite matrix."""
    arr = np.asarray(w, dtype=float)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    if arr.shape != (size, size) or not np.all(np.isfinite(arr)):
        raise ValueError(f"weight must be a scalar or a ({size}, {size}) array, got {arr.shape}")
    if not np.allclose(arr, arr.T) or np.linalg.eigvalsh(arr)[0] <= 0:
        raise ValueError("weights must be symmetric positive definite")
    return arr
