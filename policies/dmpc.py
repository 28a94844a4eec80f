r"""The paper's GPNN-based distributed MPC (sections IV-V, eqs. 28-38, 42-43) as a policy.

Structure
---------
Every agent ``i`` runs one :class:`LocalMPC` that owns two local MPCs, one per space (task
space: the EE; null space: the base look-ahead point), handled as a stacked pair. A local
controller reads **only its own observation row** and the :class:`Message` objects its graph
neighbours sent at the previous control step (Jacobi-style exchange: each agent's predicted
path-parameter sequences). :class:`DistributedMPC` (the :class:`~policies.base.Policy`) only
routes the messages along ``scenario.adjacency`` and batches the 2n QPs of a step into one
solver call; it never mixes agents' data otherwise.

Local problem (per agent, per space)
------------------------------------
Error state ``l = x - x_r`` (``x = [X, X_dot]`` of the EE or base point, ``x_r`` its node),
double integrator of eq. 28 with ``T = scenario.control_period``, prediction horizon ``M``,
control horizon ``N`` (inputs after ``N`` held at the last one), decision ``u_bar`` (2N,
m/s^2). With the observation's reference preview ``D_r`` (the nodes at ``k+1 .. k+M`` as the
env previews them, i.e. advancing at ``v_s``), eq. 32 gives ``l_bar = l_free + S_u u_bar``.
The path parameter is predicted with the env's own law (eq. 27), linearised and unclipped
(:mod:`policies.mpc_matrices`): ``sigma_bar = s_0 + Pi u_bar``, ``Pi = S_l S_u`` (eq. 33). The
cost (eqs. 29, 34) is

    J = |l_bar|^2_Qbar + |u_bar|^2_Rbar + W sum_{j in N_i} |sigma_bar_i - sigma_bar_j|^2,

``Qbar = diag(Q, ..., Q, Q_M)`` (terminal weight of Lemma 1 on ``l(k+M)``), ``Rbar =
diag(R, ..., R)``, the synchronisation sum over ``sigma(k+1) .. sigma(k+M)`` (the ``l = 0``
term of eq. 29 is a constant) and ``sigma_bar_j`` the neighbour's prediction from its previous
plan: the message sent at ``k-1`` holds ``sigma_j(k .. k+M | k-1)``; its entries for
``k+1 .. k+M`` are used, shifted by the difference between the neighbour's path parameter now
(observed in the neighbour slot of the agent's own row) and the message's value for ``k``
(nonzero only when the env's clip acted). Without a message (first step) a neighbour is assumed
to advance at ``v_s`` from its observed value. Constraints: input bounds ``|u| <= u_max``
(eq. 35) and error-state bounds ``|l_pos| <= position_error_bound``, ``|l_vel| <=
velocity_error_bound`` on ``l(k+1) .. l(k+M)`` componentwise (eq. 36), i.e. the QP (37-38)

    min 1/2 u' B u + c' u   s.t.   l <= A u <= h,   A = [I; S_u],

    B = 2 (S_u' Qbar S_u + Rbar + W |N_i| Pi' Pi),
    c = 2 (S_u' Qbar l_free + W Pi' sum_j (s_0 - sigma_bar_j)).

``A`` is constant. ``B`` depends on the agent's neighbour count and, through ``Pi``, on the
baseline tangent ``t`` in ``Z = [w_pos t', w_vel t']``. The tangent is read from a table of the
(static) baseline built once, at the agent's own path parameter, and **rounded to a grid of
``tangent_tol`` rad** (default 0.01); that rounded tangent is used for the whole horizon and for
``B``, ``c`` and the sent prediction alike, so each QP is consistent. ``B`` (and ``Pi``) are
cached per rounded tangent, and the joint policy caches the prepared (factorised, scaled)
batched GPNN problem per tuple of all agents' rounded tangents: on Example A that is a handful
of preparations per episode, on Example B a few more around the path switch.

Solving
-------
All 2n QPs of a step are solved in one batched :class:`~policies.gpnn.GPNNSolver` call,
warm-started from the previous step's duals (``solver="daqp"`` solves them one by one with
DAQP instead). A QP reported infeasible (error-state bounds that cannot be met) is re-solved
with the input bounds only and counted (``last_info["infeasible"]``, ``infeasible_total``); a
GPNN solve that hits ``max_iter`` keeps its last iterate clipped to the input box and is counted
as ``unconverged``. The first input of each plan is applied, divided by ``u_max`` and clipped
to [-1, 1] (the QP already bounds it; the clip only removes round-off).

Diagnostics of the last step are in :attr:`DistributedMPC.last_info`; ``record_qps = True``
keeps every step's QPs (:meth:`DistributedMPC.recorded_qps`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .base import Policy
from .gpnn import GPNNSolver, kkt_residual
from .mpc_matrices import (
    TerminalWeight,
    double_integrator,
    path_parameter_matrix,
    prediction_matrices,
    terminal_weight,
)

__all__ = ["DistributedMPC", "LocalMPC", "MPCDesign", "Message"]

SPACES = ("task", "null")
_NX = 4  # error state [pos x, pos y, vel x, vel y]


@dataclass(frozen=True)
class Message:
    """What agent ``sender`` broadcasts to its neighbours after solving step k.

    Attributes
    ----------
    sender : int
        Index of the sending agent.
    sigma : ndarray (2, M + 1)
        Its predicted path parameters ``sigma(k+1) .. sigma(k+M+1) | k``, rows ``[EE, base]``.
    """

    sender: int
    sigma: np.ndarray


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


class LocalMPC:
    """Agent ``index``'s controller: its task- and null-space MPCs (a stacked pair).

    It reads only its own observation row (:meth:`build`) and the messages of its neighbours;
    after the joint solve, :meth:`finish` turns the plan into its action and its message.

    Parameters
    ----------
    index : int
        The agent.
    neighbours : sequence of int
        Its neighbours on the communication graph.
    design : MPCDesign
    layout : ObservationLayout
    v_s, gamma, w_pos, w_vel : float
        The path law's rate and gains (the scenario's, as the env uses them).
    W : float
        Synchronisation weight per neighbour.
    tangent : tuple (sigma grid, unwrapped tangent angle)
        Table of the static baseline's tangent angle (rad).
    tangent_tol : float
        Grid of the rounded tangent, rad.
    """

    def __init__(self, index, neighbours, design, layout, v_s, gamma, w_pos, w_vel, W,
                 tangent, tangent_tol):
        self.index = int(index)
        self.neighbours = tuple(int(j) for j in neighbours)
        self.d = design
        self.v_s, self.gamma, self.w_pos, self.w_vel = float(v_s), gamma, w_pos, w_vel
        self.W = float(W)
        self._tab_s, self._tab_phi = tangent
        self.tangent_tol = float(tangent_tol)
        M, H = design.M, layout.H
        sl = layout.slices

        def idx(name, shape):
            return np.arange(sl[name].start, sl[name].stop).reshape(shape)

        self._i_vel = np.stack([idx("ee_vel", (2,)), idx("base_vel", (2,))])  # (2, 2)
        rp = np.stack([idx("ee_ref_pos", (H + 1, 2)), idx("base_ref_pos", (H + 1, 2))])
        rv = np.stack([idx("ee_ref_vel", (H + 1, 2)), idx("base_ref_vel", (H + 1, 2))])
        # the error-state gather: [ref pos, ref vel] at steps 0 .. M, (2, M + 1, 4)
        self._i_ref = np.concatenate([rp[:, : M + 1], rv[:, : M + 1]], axis=-1)
        self._i_sigma = idx("sigma", (2,))
        nb = idx("neighbours", (layout.n - 1, 11))
        slots = [j if j < self.index else j - 1 for j in self.neighbours]
        self._i_nb_sigma = nb[slots][:, 9:11] if slots else np.zeros((0, 2), dtype=int)
        self._cache: dict[int, tuple] = {}
        self.B = None  # (2, nu, nu), current
        self.key: tuple[int, int] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the last plan."""
        self.plan = None  # (2, nu) last optimal input sequences
        self.message: Message | None = None

    # ----------------------------------------------------------------------------------------
    def _terms(self, key: tuple[int, int]) -> tuple:
        """Cached ``(z (2, 4), Pi_ext (2, M+1, nu), Pi' (2, nu, M), B (2, nu, nu))`` of a pair
        of rounded tangent indices (task, null)."""
        entry = self._cache.get(key)
        if entry is None:
            d = self.d
            phi = np.asarray(key, dtype=float) * self.tangent_tol
            t = np.stack([np.cos(phi), np.sin(phi)], axis=1)  # (2, 2)
            z = self.gamma * np.concatenate([self.w_pos * t, self.w_vel * t], axis=1)
            pi = path_parameter_matrix(z, d.M, d.M + 1) @ d.S_u  # (2, M + 1, nu)
            piT = np.ascontiguousarray(np.swapaxes(pi[:, : d.M], 1, 2))
            B = d.H0 + 2.0 * self.W * len(self.neighbours) * (piT @ pi[:, : d.M])
            entry = (z, pi, piT, 0.5 * (B + np.swapaxes(B, 1, 2)))
            self._cache[key] = entry
        return entry

    def build(self, row: np.ndarray, inbox: dict) -> tuple:
        """This step's QP data from the agent's observation row and its neighbours' messages.

        Parameters
        ----------
        row : ndarray (obs_size,)
            The agent's own observation (float64).
        inbox : dict {int: Message}
            Messages received from neighbours at the previous step (may be empty).

        Returns
        -------
        c, l, h : ndarray (2, nu), (2, mc), (2, mc)
            Linear cost and bounds of the task- and null-space QPs (``B``: :attr:`B`).
        """
        d = self.d
        M = d.M
        v = row[self._i_vel]  # (2, 2)
        ref = row[self._i_ref]  # (2, M + 1, 4): ref pos minus own pos, ref vel
        sigma = row[self._i_sigma]  # (2,)
        l0 = np.concatenate([-ref[:, 0, :2], v - ref[:, 0, 2:]], axis=1)  # (2, 4)
        l_free = v @ d.S_xv.T  # (2, 4M)
        l_free -= ref[:, 1:].reshape(2, _NX * M)

        # rounded tangent per space -> z, Pi, B (cached)
        phi = np.interp(sigma, self._tab_s, self._tab_phi) * (1.0 / self.tangent_tol)
        key = (int(round(phi[0])), int(round(phi[1])))
        z, pi, piT, B = self._terms(key)
        if key != self.key:
            self.key, self.B = key, B

        # path-parameter free response s_0, (2, M + 1)
        zl = (l_free.reshape(2, M, _NX) @ z[:, :, None])[:, :, 0]  # (2, M)
        s0 = np.empty((2, M + 1))
        s0[:, 0] = 0.0
        np.cumsum(zl, axis=1, out=s0[:, 1:])
        s0 += (sigma + (z * l0).sum(axis=1))[:, None] + self.v_s * d.steps
        self._l_free, self._s0, self._pi = l_free, s0, pi

        g = l_free[:, :, None]
        if self.neighbours and self.W > 0:
            gap = len(self.neighbours) * s0[:, :M] - self.neighbour_sigma(row, inbox).sum(axis=1)
            c = (d.SuQ2 @ g + (2.0 * self.W) * (piT @ gap[:, :, None]))[:, :, 0]
        else:
            c = (d.SuQ2 @ g)[:, :, 0]
        if d.has_state_bounds:
            nu = d.nu
            lo = np.empty((2, d.mc))
            hi = np.empty((2, d.mc))
            lo[:, :nu] = d.lower[:nu]
            hi[:, :nu] = d.upper[:nu]
            np.subtract(d.lower[nu:], l_free, out=lo[:, nu:])
            np.subtract(d.upper[nu:], l_free, out=hi[:, nu:])
        else:
            lo = np.broadcast_to(d.lower, (2, d.mc))
            hi = np.broadcast_to(d.upper, (2, d.mc))
        return c, lo, hi

    def neighbour_sigma(self, row: np.ndarray, inbox: dict) -> np.ndarray:
        """Neighbours' predicted ``sigma(k+1) .. sigma(k+M)``, (2, n_neighbours, M)."""
        d = self.d
        now = row[self._i_nb_sigma]  # (n_nb, 2) observed path parameters of the neighbours
        out = np.empty((2, len(self.neighbours), d.M))
        for a, j in enumerate(self.neighbours):
            msg = inbox.get(j)
            if msg is None:
                out[:, a] = now[a][:, None] + self.v_s * d.steps[: d.M]
            else:
                out[:, a] = msg.sigma[:, 1:] + (now[a] - msg.sigma[:, 0])[:, None]
        return out

    def finish(self, u: np.ndarray) -> tuple[np.ndarray, Message]:
        """Action (4,) in m/s^2 ``[task x, y, null x, y]`` and the outgoing message."""
        self.plan = u
        sigma_pred = self._s0 + (self._pi @ u[:, :, None])[:, :, 0]
        self.message = Message(self.index, sigma_pred)
        return u[:, :2].reshape(4), self.message

    def predicted_errors(self) -> np.ndarray:
        """Predicted error states ``l(k+1) .. l(k+M)`` of the last plan, (2, M, 4)."""
        if self.plan is None:
            raise RuntimeError("no plan yet")
        lb = self._l_free + np.einsum("ij,sj->si", self.d.S_u, self.plan)
        return lb.reshape(2, self.d.M, _NX)


class DistributedMPC(Policy):
    """GPNN-based distributed MPC (the paper's controller) for every agent and both spaces.

    Parameters
    ----------
    scenario, layout, action_format
        See :class:`~policies.base.Policy`.
    M : int
        Prediction horizon, steps (default 5; at most ``layout.H``).
    N : int
        Control horizon, steps (default 1; 1 <= N <= M).
    Q_task, Q_null : float or (4, 4) array
        Error-state weights (default 20 I4 and 25 I4; a scalar means ``q I4``).
    R_task, R_null : float or (2, 2) array
        Input weights (default 0.1 I2).
    W : float
        Path-parameter synchronisation weight per neighbour (default 0.1).
    position_error_bound, velocity_error_bound : float or None
        Eq. 36: bounds on every predicted error component, m and m/s (defaults 1.5 and 1.5:
        loose enough for Examples A and B from their start states; None drops the rows).
    terminal_margin : float
        ``eps`` of Lemma 1 (default 0.1; ``F = eps (Q + kappa' R kappa)``).
    solver : {"gpnn", "daqp"}
        Batched GPNN (default) or DAQP one QP at a time (exact reference).
    tol : float
        GPNN tolerance (scaled projection residual, default 1e-9).
    max_iter : int
        GPNN step limit per QP (default 5000).
    tangent_tol : float
        Rounding grid of the baseline tangent used in ``Z``, rad (default 0.01).
    record_qps : bool
        Keep every step's QPs for tests and benchmarks (:meth:`recorded_qps`).
    kkt_check : bool
        Also report every QP's KKT residual (``last_info["kkt"]``; costs ~20 us a step).

    The policy is built for one scenario (graph, baseline tangent table, rates): build a new
    one when the scenario changes (e.g. procedural envs that redraw it at reset).

    Attributes
    ----------
    design : MPCDesign
        Prediction matrices, terminal weights, ``A`` and the bounds.
    controllers : list of LocalMPC
        One per agent.
    terminal : dict {"task", "null": TerminalWeight}
        ``kappa``, ``Q_M``, ``F`` per space (also :attr:`kappa`, :attr:`Q_M`, :attr:`F`).
    sync_bound : dict {"task", "null": float}
        Eq. 43's bound ``sqrt(lambda_min(F) / ((L - 1) lambda_max(Q_M)))``.
    last_info : dict
        Diagnostics of the last step: ``residual``, ``iterations``, ``status`` (per QP, order
        agent-major ``[agent 0 task, agent 0 null, agent 1 task, ...]``),
        ``infeasible``, ``unconverged`` (counts this step), ``reprepared`` (a new batched GPNN
        preparation was needed), ``u`` (n, 4) the applied first inputs in m/s^2 before the
        final clip, ``build_time``, ``solve_time`` and ``step_time`` (s); with ``kkt_check``
        also ``kkt`` (2n,), the largest KKT residual of each returned primal-dual pair.
    infeasible_total, unconverged_total : int
        Counts over the episode.
    """

    name = "dmpc"

    def __init__(
        self,
        scenario,
        layout,
        action_format: str = "dict",
        *,
        M: int = 5,
        N: int = 1,
        Q_task=20.0,
        Q_null=25.0,
        R_task=0.1,
        R_null=0.1,
        W: float = 0.1,
        position_error_bound: float | None = 1.5,
        velocity_error_bound: float | None = 1.5,
        terminal_margin: float = 0.1,
        solver: str = "gpnn",
        tol: float = 1e-9,
        max_iter: int = 5000,
        tangent_tol: float = 0.01,
        record_qps: bool = False,
        kkt_check: bool = False,
    ):
        super().__init__(scenario, layout, action_format)
        if not (int(M) == M and 1 <= M <= layout.H):
            raise ValueError(f"M must be an integer in [1, layout.H = {layout.H}], got {M!r}")
        if not (int(N) == N and 1 <= N <= M):
            raise ValueError(f"N must be an integer in [1, M = {M}], got {N!r}")
        if solver not in ("gpnn", "daqp"):
            raise ValueError(f"unknown solver {solver!r}; choose 'gpnn' or 'daqp'")
        if not (np.isfinite(W) and W >= 0):
            raise ValueError(f"W must be finite and >= 0, got {W!r}")
        if not (np.isfinite(tangent_tol) and tangent_tol > 0):
            raise ValueError(f"tangent_tol must be positive, got {tangent_tol!r}")
        bounds = (position_error_bound, velocity_error_bound)
        if (bounds[0] is None) != (bounds[1] is None):
            raise ValueError("give both error bounds or neither")
        if bounds[0] is not None:
            for b in bounds:
                if not (np.isfinite(b) and b > 0):
                    raise ValueError(f"error bounds must be positive and finite, got {b!r}")
            error_bounds = np.array([bounds[0], bounds[0], bounds[1], bounds[1]], dtype=float)
        else:
            error_bounds = None
        sc = scenario
        self.design = d = MPCDesign(
            sc.control_period, M, N, (_weight(Q_task, 4), _weight(Q_null, 4)),
            (_weight(R_task, 2), _weight(R_null, 2)), sc.u_max, error_bounds, terminal_margin,
        )
        self.solver_name = solver
        self.terminal = dict(zip(SPACES, d.terminal, strict=True))
        self.kappa = {s: t.kappa for s, t in self.terminal.items()}
        self.Q_M = {s: t.Q_M for s, t in self.terminal.items()}
        self.F = {s: t.F for s, t in self.terminal.items()}
        self.sync_bound = {s: t.sync_bound(sc.n_robots) for s, t in self.terminal.items()}
        self.adjacency = np.asarray(sc.adjacency, dtype=bool)

        # static tangent table of the baseline (the scenario is static information)
        lo = min(float(sc.baseline.sigma_start), float(np.min(sc.sigma_ee_init)),
                 float(np.min(sc.sigma_base_init)))
        grid = np.linspace(lo, float(sc.sigma_end), max(2, int((sc.sigma_end - lo) / 0.01) + 1))
        table = (grid, np.unwrap(sc.baseline.heading(grid)))
        law = sc.path_law
        self.controllers = [
            LocalMPC(i, np.flatnonzero(self.adjacency[i]), d, layout, sc.v_s, law.gamma,
                     law.w_pos, law.w_vel, W, table, tangent_tol)
            for i in range(sc.n_robots)
        ]
        self._gpnn = GPNNSolver(tol=tol, max_iter=max_iter)
        self._prep_cache: dict[tuple, object] = {}
        self.record_qps = bool(record_qps)
        self.kkt_check = bool(kkt_check)
        self.reset()

    # ----------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """New episode: clear plans, messages, warm starts and counters (recordings kept)."""
        for ctrl in self.controllers:
            ctrl.reset()
        self._inbox: list[dict] = [{} for _ in self.controllers]
        self._y = None
        self.infeasible_total = 0
        self.unconverged_total = 0
        self.last_info: dict = {}
        if not hasattr(self, "_records"):
            self._records: list[tuple] = []

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's signature for **one** team per call (the controllers keep per-team messages
        and warm starts; use one policy per env). See :meth:`Policy.predict`."""
        obs = np.asarray(observation)
        teams = obs.size // (self.layout.size * self.scenario.n_robots) if obs.size else 0
        if teams > 1:
            raise ValueError(
                f"DistributedMPC keeps per-team state (messages, warm starts); got {teams} "
                "teams in one batch: use one policy per env"
            )
        return super().predict(observation, state, episode_start, deterministic)

    def _prepared(self):
        key = tuple(ctrl.key for ctrl in self.controllers)
        prep = self._prep_cache.get(key)
        fresh = prep is None
        if fresh:
            B = np.concatenate([ctrl.B for ctrl in self.controllers])
            prep = self._gpnn.prepare(B, self.design.A)
            if len(self._prep_cache) >= 64:
                self._prep_cache.clear()
            self._prep_cache[key] = prep
        return prep, fresh

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 4) in [-1, 1] from the team's observations (n, obs_size).

        Each agent's QP is built by its own :class:`LocalMPC` from its own row and its inbox;
        the 2n QPs are solved together; each agent then sends its message to its neighbours.
        """
        t0 = time.perf_counter()
        obs = np.asarray(obs, dtype=np.float64)
        n = len(self.controllers)
        if obs.shape != (n, self.layout.size):
            raise ValueError(f"obs must have shape ({n}, {self.layout.size}), got {obs.shape}")
        parts = [ctrl.build(obs[i], self._inbox[i]) for i, ctrl in enumerate(self.controllers)]
        c = np.concatenate([p[0] for p in parts])
        lo = np.concatenate([p[1] for p in parts])
        hi = np.concatenate([p[2] for p in parts])
        t1 = time.perf_counter()
        if self.solver_name == "gpnn":
            U, info = self._solve_gpnn(c, lo, hi)
        else:
            U, info = self._solve_daqp(c, lo, hi)
        t2 = time.perf_counter()
        if self.record_qps:
            B = np.concatenate([ctrl.B for ctrl in self.controllers])
            self._records.append((B, c, lo.copy(), hi.copy()))

        actions = np.empty((n, 4))
        outbox = []
        for i, ctrl in enumerate(self.controllers):
            u_i, msg = ctrl.finish(U[2 * i : 2 * i + 2])
            actions[i] = u_i
            outbox.append(msg)
        # route: agent j hears only its neighbours
        self._inbox = [{i: outbox[i] for i in self.controllers[j].neighbours} for j in range(n)]
        actions /= self.design.u_max
        np.clip(actions, -1.0, 1.0, out=actions)
        self.infeasible_total += info["infeasible"]
        self.unconverged_total += info["unconverged"]
        info["u"] = U[:, :2].reshape(n, 4)  # first inputs, m/s^2, before the final clip
        info["build_time"] = t1 - t0
        info["solve_time"] = t2 - t1
        info["step_time"] = time.perf_counter() - t0
        self.last_info = info
        return actions

    def _fallback(self, B, c):
        """Input-bounds-only QPs for the rows that were infeasible (GPNN or DAQP)."""
        nu, umax = self.design.nu, self.design.u_max
        box = np.full((len(c), nu), umax)
        if self.solver_name == "gpnn":
            res = self._gpnn.prepare(B, np.eye(nu)).solve(c, -box, box)
            return np.clip(res.u, -umax, umax)
        return np.array([_daqp(B[k], c[k], np.eye(nu), -box[k], box[k])[0]
                         for k in range(len(c))])

    def _solve_gpnn(self, c, lo, hi):
        prep, fresh = self._prepared()
        # the QP data are built here from checked observations: skip the solver's re-checks
        res = prep.solve(c, lo, hi, self._y, check=False)
        U = res.u
        y = res.y
        status = res.status
        infeas = status == "infeasible"
        unconv = status == "max_iter"
        if unconv.any():
            U = U.copy()
            U[unconv] = np.clip(U[unconv], -self.design.u_max, self.design.u_max)
        if infeas.any():
            B = np.concatenate([ctrl.B for ctrl in self.controllers])
            U = U.copy()
            U[infeas] = self._fallback(B[infeas], c[infeas])
            y = y.copy()
            y[infeas] = 0.0
        self._y = y
        if self.kkt_check:
            B = np.concatenate([ctrl.B for ctrl in self.controllers])
            kkt = kkt_residual(B, c, self.design.A, lo, hi, U, y).max
            kkt[infeas] = np.nan  # the fallback solved another QP
        info = {
            "solver": "gpnn",
            "residual": res.residual,
            "iterations": res.iterations,
            "status": status,
            "infeasible": int(infeas.sum()),
            "unconverged": int(unconv.sum()),
            "reprepared": fresh,
        }
        if self.kkt_check:
            info["kkt"] = kkt
        return U, info

    def _solve_daqp(self, c, lo, hi):
        A = self.design.A
        n2 = len(c)
        U = np.empty((n2, self.design.nu))
        status = np.empty(n2, dtype=object)
        infeas = np.zeros(n2, dtype=bool)
        k = 0
        for ctrl in self.controllers:
            for s in (0, 1):
                u, flag = _daqp(ctrl.B[s], c[k], A, lo[k], hi[k])
                if flag < 0:
                    infeas[k] = True
                    status[k] = "infeasible"
                else:
                    U[k] = u
                    status[k] = "solved"
                k += 1
        if infeas.any():
            B = np.concatenate([ctrl.B for ctrl in self.controllers])
            U[infeas] = self._fallback(B[infeas], c[infeas])
        info = {
            "solver": "daqp",
            "residual": np.zeros(n2),
            "iterations": np.zeros(n2, dtype=int),
            "status": status.astype(str),
            "infeasible": int(infeas.sum()),
            "unconverged": 0,
            "reprepared": False,
        }
        return U, info

    # ----------------------------------------------------------------------------------------
    def recorded_qps(self) -> dict:
        """All recorded QPs stacked: ``B`` (K, nu, nu), ``c`` (K, nu), ``A`` (mc, nu), ``l``,
        ``h`` (K, mc), and ``agent``, ``space`` (K,) ints; K = 2n x recorded steps, in time
        order (agent-major within a step). Suitable for ``np.savez`` and
        ``benchmarks/bench_gpnn.py --qp-file`` (``--warm-stride 2n``)."""
        if not self._records:
            raise RuntimeError("no QPs recorded: construct with record_qps=True and run it")
        B, c, lo, hi = (np.concatenate(x) for x in zip(*self._records, strict=True))
        n = len(self.controllers)
        steps = len(self._records)
        agent = np.tile(np.repeat(np.arange(n), 2), steps)
        space = np.tile(np.arange(2), n * steps)
        return {"B": B, "c": c, "A": self.design.A.copy(), "l": lo, "h": hi,
                "agent": agent, "space": space}

    def clear_records(self) -> None:
        """Drop the recorded QPs."""
        self._records = []


def _weight(w, size: int) -> np.ndarray:
    """A scalar ``w`` as ``w I``, or a validated symmetric positive definite matrix."""
    arr = np.asarray(w, dtype=float)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    if arr.shape != (size, size) or not np.all(np.isfinite(arr)):
        raise ValueError(f"weight must be a scalar or a ({size}, {size}) array, got {arr.shape}")
    if not np.allclose(arr, arr.T) or np.linalg.eigvalsh(arr)[0] <= 0:
        raise ValueError("weights must be symmetric positive definite")
    return arr


def _daqp(B, c, A, lo, hi):
    """DAQP solve (primal tolerance 1e-10) -> (u, exitflag); imported lazily."""
    import daqp

    sense = np.zeros(A.shape[0], dtype=np.int32)
    x, _, flag, _ = daqp.solve(B, c, A, hi, lo, sense, primal_tol=1e-10)
    return np.asarray(x), flag
