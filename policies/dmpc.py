r"""The paper's GPNN-based distributed MPC (sections IV-V, eqs. 28-38, 42-43) as a policy.

Structure
---------
Every agent ``i`` runs two local MPCs, one per space (task space: the EE; null space: the base
look-ahead point). A local problem is built **only from the agent's own observation row** and
the predictions its graph neighbours sent at the previous control step (Jacobi-style exchange:
each agent's predicted path-parameter sequences). The policy computes all local problems of all
agents -- and, with :meth:`DistributedMPC.act_batch`, of all envs of a batch -- in one compiled
loop over the rows ``(env, agent, space)`` (:mod:`policies.dmpc_kernels`, numba, compiled on
the first step) in which a row reads only its own observation row and the messages routed to
it along ``scenario.adjacency`` (a sum over the agent's adjacency row: cost per agent linear in
the team size on any graph), and solves them in one batched GPNN call.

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
``B``, ``c`` and the sent prediction alike, so each QP is consistent. ``Pi`` is cached per
(space, rounded tangent) and ``B`` per (space, rounded tangent, neighbour count); the distinct
``B`` matrices met so far are prepared (factorised, scaled) once as one stacked GPNN problem,
and a step's batched problem is gathered from it (:meth:`~policies.gpnn.PreparedQP.take`),
reused while the step's tuple of ``B`` indices repeats.

Solving
-------
All QPs of a step are solved in one batched :class:`~policies.gpnn.GPNNSolver` call,
warm-started from the previous step's duals of the same env (``solver="daqp"`` solves them
one by one with DAQP instead). A QP reported infeasible (error-state bounds that cannot be met)
is re-solved with the input bounds only and counted (``last_info["infeasible"]``,
``infeasible_total``); a GPNN solve that hits ``max_iter`` keeps its last iterate clipped to
the input box and is counted as ``unconverged``. The first input of each plan is applied,
divided by ``u_max`` and clipped to [-1, 1] (the QP already bounds it; the clip only removes
round-off).

Batches
-------
:meth:`DistributedMPC.act_batch` takes ``(B, n, obs_size)`` (B envs of the same scenario) and
keeps the messages and warm starts per env; :meth:`~DistributedMPC.reset` clears all envs,
:meth:`~DistributedMPC.reset_envs` the envs of a mask. The single-env ``act`` / ``act_array``
/ ``predict`` are the ``B = 1`` case. Diagnostics of the last step are in
:attr:`DistributedMPC.last_info`; ``record_qps = True`` keeps every step's QPs
(:meth:`DistributedMPC.recorded_qps`).
"""

from __future__ import annotations

import time

import numpy as np

from nmm_envs.envs.observation import NEIGHBOUR_FIELDS

from .base import Policy
from .gpnn.prepare import _check_finite
from .gpnn.results import kkt_residual
from .gpnn.solver import GPNNSolver
from .mpc_matrices import MPCDesign, TangentTerms, error_bounds, weight

__all__ = ["DistributedMPC", "MPCDesign"]

SPACES = ("task", "null")
_NX = 4  # error state [pos x, pos y, vel x, vel y]
_NB_SIGMA = [NEIGHBOUR_FIELDS.index("sigma_ee"), NEIGHBOUR_FIELDS.index("sigma_base")]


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
    neighbours : tuple of tuple of int
        Each agent's neighbours on the communication graph.
    terminal : dict {"task", "null": TerminalWeight}
        ``kappa``, ``Q_M``, ``F`` per space (also :attr:`kappa`, :attr:`Q_M`, :attr:`F`).
    sync_bound : dict {"task", "null": float}
        Eq. 43's bound ``sqrt(lambda_min(F) / ((L - 1) lambda_max(Q_M)))``.
    last_info : dict
        Diagnostics of the last step: ``residual``, ``iterations``, ``status`` (per QP, order
        env-major then agent-major ``[env 0 agent 0 task, env 0 agent 0 null, env 0 agent 1
        task, ...]``), ``infeasible``, ``unconverged`` (counts this step), ``reprepared`` (a
        new batched GPNN problem was gathered), ``u`` the applied first inputs in m/s^2 before
        the final clip ((n, 4) after ``act``/``act_array``, (B, n, 4) after ``act_batch``),
        ``build_time``, ``solve_time`` and ``step_time`` (s); with ``kkt_check`` also ``kkt``,
        the largest KKT residual of each returned primal-dual pair.
    infeasible_total, unconverged_total : int
        Counts since the last :meth:`reset` (all envs).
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
        sc = scenario
        self.design = d = MPCDesign(
            sc.control_period, M, N, (weight(Q_task, 4), weight(Q_null, 4)),
            (weight(R_task, 2), weight(R_null, 2)), sc.u_max,
            error_bounds(position_error_bound, velocity_error_bound), terminal_margin,
        )
        self.solver_name = solver
        self.terminal = dict(zip(SPACES, d.terminal, strict=True))
        self.kappa = {s: t.kappa for s, t in self.terminal.items()}
        self.Q_M = {s: t.Q_M for s, t in self.terminal.items()}
        self.F = {s: t.F for s, t in self.terminal.items()}
        self.sync_bound = {s: t.sync_bound(sc.n_robots) for s, t in self.terminal.items()}
        self.adjacency = np.asarray(sc.adjacency, dtype=bool)
        n = sc.n_robots
        self.neighbours = tuple(tuple(int(j) for j in np.flatnonzero(r)) for r in self.adjacency)
        self._adj = self.adjacency.astype(np.float64)
        self._deg = self.adjacency.sum(axis=1).astype(np.intp)
        # slot s of agent i's neighbour block describes robot other[i, s]
        other = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
        self._slot_adj = self._adj[np.arange(n)[:, None], other.reshape(n, n - 1)]
        if layout.neighbour_slots is not None:
            raise ValueError("DistributedMPC reads one neighbour slot per other robot, in index "
                             "order: use the layout without neighbour_slots")
        # offsets in an observation row read by the QP build, per space (dmpc_kernels.build_qps)
        sl, nb = layout.slices, len(NEIGHBOUR_FIELDS)
        self._f_sigma = sl["sigma"]
        self._fields = np.array(
            [[sl[f"{p}_vel"].start, sl[f"{p}_ref_pos"].start, sl[f"{p}_ref_vel"].start,
              sl["sigma"].start + s, sl["neighbours"].start + _NB_SIGMA[s], nb]
             for s, p in enumerate(("ee", "base"))], dtype=np.intp,
        )
        # static tangent table of the baseline (the scenario is static information)
        lo = min(float(sc.baseline.sigma_start), float(np.min(sc.sigma_ee_init)),
                 float(np.min(sc.sigma_base_init)))
        grid = np.linspace(lo, float(sc.sigma_end), max(2, int((sc.sigma_end - lo) / 0.01) + 1))
        self._tab_s, self._tab_phi = grid, np.unwrap(sc.baseline.heading(grid))
        self.v_s, self.W, self.tangent_tol = float(sc.v_s), float(W), float(tangent_tol)
        self._gpnn = GPNNSolver(tol=tol, max_iter=max_iter)
        law = sc.path_law
        self._terms = TangentTerms(
            d, law.gamma, law.w_pos, law.w_vel, W, tangent_tol, n, self._gpnn
        )
        self.record_qps = bool(record_qps)
        self.kkt_check = bool(kkt_check)
        self._records: list[tuple] = []
        self.reset()

    # -- per-env state --------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """New episode(s): clear messages, warm starts and counters of every env (recordings
        kept); the next call fixes the batch size again."""
        self._batch: int | None = None
        self._sigma_msg = None  # (E, n, 2, M + 1) last predictions sent
        self._has_msg = None  # (E,) whether the env's agents have sent one
        self._y = None  # (E, 2n, mc) duals of the last step
        self._has_y = None  # (E,)
        self._plan = self._l_free = None
        self.infeasible_total = 0
        self.unconverged_total = 0
        self.last_info: dict = {}

    def reset_envs(self, done) -> None:
        """Clear the messages and warm starts of the envs where ``done`` (B,) bool is True."""
        done = np.asarray(done)
        if done.dtype != bool or done.ndim != 1:
            raise TypeError(f"done must be a 1-D bool array, got {done.dtype} {done.shape}")
        if self._batch is None:
            return  # nothing is stored yet
        if done.shape != (self._batch,):
            raise ValueError(f"done must have shape ({self._batch},), got {done.shape}")
        self._has_msg[done] = False
        self._has_y[done] = False
        self._y[done] = 0.0

    def _state(self, E: int) -> None:
        if self._batch is None:
            n, d = self.scenario.n_robots, self.design
            self._batch = E
            self._sigma_msg = np.zeros((E, n, 2, d.M + 1))
            self._has_msg = np.zeros(E, dtype=bool)
            self._y = np.zeros((E, 2 * n, d.mc))
            self._has_y = np.zeros(E, dtype=bool)
        elif self._batch != E:
            raise ValueError(
                f"obs holds {E} envs, the policy's state holds {self._batch}: call reset() "
                "before changing the batch size"
            )

    # -- acting -----------------------------------------------------------------------------------
    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's signature for **one** team per call (the controllers keep per-team messages
        and warm starts; use :meth:`act_batch` for several). See :meth:`Policy.predict`."""
        obs = np.asarray(observation)
        teams = obs.size // (self.layout.size * self.scenario.n_robots) if obs.size else 0
        if teams > 1:
            raise ValueError(
                f"DistributedMPC keeps per-team state (messages, warm starts); got {teams} "
                "teams in one batch: use act_batch or one policy per env"
            )
        return super().predict(observation, state, episode_start, deterministic)

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 4) in [-1, 1] from the team's observations (n, obs_size): the B = 1
        case of :meth:`act_batch`."""
        obs = np.ascontiguousarray(obs, dtype=np.float64)
        n = self.scenario.n_robots
        if obs.shape != (n, self.layout.size):
            raise ValueError(f"obs must have shape ({n}, {self.layout.size}), got {obs.shape}")
        actions = self._step(obs[None])
        self.last_info["u"] = self.last_info["u"][0]
        return actions[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, n, 4) in [-1, 1] for B envs' observations (B, n, obs_size).

        Every local MPC of every env and agent is solved in one GPNN call; messages and warm
        starts are kept per env (:meth:`reset_envs` clears some).
        """
        obs = np.ascontiguousarray(obs, dtype=np.float64)
        n, size = self.scenario.n_robots, self.layout.size
        if obs.ndim != 3 or obs.shape[1:] != (n, size) or obs.shape[0] < 1:
            raise ValueError(f"obs must have shape (B, {n}, {size}), got {obs.shape}")
        _check_finite("obs", obs)
        return self._step(obs)

    def _step(self, obs: np.ndarray) -> np.ndarray:
        from .dmpc_kernels import messages  # numba: imported and compiled on the first step

        t0 = time.perf_counter()
        E, n = obs.shape[:2]
        d = self.design
        self._state(E)
        c, lo, hi, brows = self._build(obs)
        t1 = time.perf_counter()
        if self.solver_name == "gpnn":
            U, info = self._solve_gpnn(c, lo, hi, brows)
        else:
            U, info = self._solve_daqp(c, lo, hi, brows)
        t2 = time.perf_counter()
        if self.record_qps:
            # fresh arrays each step; Hessian rows keep their index (gathered when read)
            self._records.append((brows, c, lo, hi))
        U = np.ascontiguousarray(U).reshape(E, n, 2, d.nu)
        # each agent's message: its predicted path parameters sigma(k+1 .. k+M+1 | k)
        self._sigma_msg = messages(self._s0, self._trows, self._terms.pi, U)
        self._has_msg[:] = True
        self._plan = U
        u = U[..., :2].reshape(E, n, 4)
        actions = np.clip(u / d.u_max, -1.0, 1.0)
        self.infeasible_total += info["infeasible"]
        self.unconverged_total += info["unconverged"]
        info["u"] = u.copy()  # first inputs, m/s^2, before the final clip
        info["build_time"] = t1 - t0
        info["solve_time"] = t2 - t1
        info["step_time"] = time.perf_counter() - t0
        self.last_info = info
        return actions

    def _build(self, obs: np.ndarray) -> tuple:
        """The QPs of every (env, agent, space) from the observations and the messages.

        Returns ``c`` (K, nu), ``l``, ``h`` (K, mc) and the Hessian rows (K,) of
        ``K = 2 n E`` problems; keeps ``s0``, the tangent rows and ``l_free`` for the messages.
        The per-row work is one compiled loop (:func:`policies.dmpc_kernels.build_qps`).
        """
        from .dmpc_kernels import build_qps  # numba: imported and compiled on the first step

        # rounded tangent per space -> rows of the cached z, Pi
        phi = np.interp(obs[..., self._f_sigma], self._tab_s, self._tab_phi)
        phi *= 1.0 / self.tangent_tol
        trows = self._terms.tangent_rows(np.rint(phi).astype(np.int64))
        d, t = self.design, self._terms
        l_free, s0, c, lo, hi = build_qps(
            obs, self._fields, trows, t.z, t.pi, self._sigma_msg, self._has_msg, self._adj,
            self._slot_adj, self._deg, d.S_xv, d.SuQ2, d.lower, d.upper, d.steps, self.v_s,
            self.W,
        )
        self._s0, self._trows, self._l_free = s0, trows, l_free
        brows = t.hessian_rows(trows, self._deg).reshape(-1)
        return c, lo, hi, brows

    # -- solving ---------------------------------------------------------------------------------
    def _fallback(self, B, c):
        """Input-bounds-only QPs for the rows that were infeasible (GPNN or DAQP)."""
        nu, umax = self.design.nu, self.design.u_max
        box = np.full((len(c), nu), umax)
        if self.solver_name == "gpnn":
            res = self._gpnn.prepare(B, np.eye(nu)).solve(c, -box, box)
            return np.clip(res.u, -umax, umax)
        return np.array([_daqp(B[k], c[k], np.eye(nu), -box[k], box[k])[0]
                         for k in range(len(c))])

    def _solve_gpnn(self, c, lo, hi, brows):
        prep, fresh = self._terms.prepared(brows)
        mc = self.design.mc
        y0 = self._y.reshape(-1, mc) if self._has_y.any() else None
        # the QP data are built here from checked observations: skip the solver's re-checks
        res = prep.solve(c, lo, hi, y0, check=False)
        U, y, status = res.u, res.y, res.status
        infeas = status == "infeasible"
        unconv = status == "max_iter"
        if unconv.any():
            U = U.copy()
            U[unconv] = np.clip(U[unconv], -self.design.u_max, self.design.u_max)
        if infeas.any():
            U = U.copy()
            U[infeas] = self._fallback(self._terms.B[brows[infeas]], c[infeas])
            y = y.copy()
            y[infeas] = 0.0
        self._y = y.reshape(self._batch, -1, mc)  # the solver's fresh array
        self._has_y[:] = True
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
            kkt = kkt_residual(self._terms.B[brows], c, self.design.A, lo, hi, U, y).max
            kkt[infeas] = np.nan  # the fallback solved another QP
            info["kkt"] = kkt
        return U, info

    def _solve_daqp(self, c, lo, hi, brows):
        A = self.design.A
        K = len(c)
        B = self._terms.B[brows]
        U = np.empty((K, self.design.nu))
        infeas = np.zeros(K, dtype=bool)
        for k in range(K):  # the exact reference: one QP at a time
            u, flag = _daqp(B[k], c[k], A, lo[k], hi[k])
            if flag < 0:
                infeas[k] = True
            else:
                U[k] = u
        if infeas.any():
            U[infeas] = self._fallback(B[infeas], c[infeas])
        info = {
            "solver": "daqp",
            "residual": np.zeros(K),
            "iterations": np.zeros(K, dtype=int),
            "status": np.where(infeas, "infeasible", "solved"),
            "infeasible": int(infeas.sum()),
            "unconverged": 0,
            "reprepared": False,
        }
        return U, info

    # -- inspection ------------------------------------------------------------------------------
    def predicted_errors(self) -> np.ndarray:
        """Predicted error states ``l(k+1) .. l(k+M)`` of the last plans, (B, n, 2, M, 4)."""
        if self._plan is None:
            raise RuntimeError("no plan yet")
        lb = self._l_free + np.einsum("ij,ensj->ensi", self.design.S_u, self._plan)
        return lb.reshape(lb.shape[:3] + (self.design.M, _NX))

    def recorded_qps(self) -> dict:
        """All recorded QPs stacked: ``B`` (K, nu, nu), ``c`` (K, nu), ``A`` (mc, nu), ``l``,
        ``h`` (K, mc), and ``agent``, ``space`` (K,) ints; in time order, env-major then
        agent-major within a step. Suitable for ``np.savez`` and
        ``benchmarks/bench_gpnn.py --qp-file`` (``--warm-stride 2n``)."""
        if not self._records:
            raise RuntimeError("no QPs recorded: construct with record_qps=True and run it")
        brows, c, lo, hi = (np.concatenate(x) for x in zip(*self._records, strict=True))
        n = self.scenario.n_robots
        k = np.arange(len(c))
        return {"B": self._terms.B[brows], "c": c, "A": self.design.A.copy(), "l": lo, "h": hi,
                "agent": (k // 2) % n, "space": k % 2}

    def clear_records(self) -> None:
        """Drop the recorded QPs."""
        self._records = []


def _daqp(B, c, A, lo, hi):
    """DAQP solve (primal tolerance 1e-10) -> (u, exitflag); imported lazily."""
    import daqp

    sense = np.zeros(A.shape[0], dtype=np.int32)
    x, _, flag, _ = daqp.solve(B, c, A, hi, lo, sense, primal_tol=1e-10)
    return np.asarray(x), flag
