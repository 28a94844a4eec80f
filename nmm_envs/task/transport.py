"""The transport task of a batch of B envs: path parameters, references, rewards, metrics.

:class:`TransportTask` is the part of the environment that is the same for every backend and
every policy, written once on arrays with a leading env axis (a single env is B = 1). It owns
the path parameters sigma of the EE nodes (rigid structure) and of the base nodes (dynamic
structure), updates them with eq. 27 and the base formation's transform with eq. 26, serves the
reference states (current and a preview horizon), and turns each transition into per-agent
rewards, step metrics and episode summaries. Every env has its own scenario of one family
(same team size, control period and preview horizon).

Timing of one control step k -> k+1 (T = control period):

1. the references at step k use ``sigma(k)`` and the formation scale ``Y(k)``;
2. the world advances with the step-k commands;
3. ``sigma(k+1) = sigma(k) + clip(T v_s - gamma Z dl(k))`` with ``dl(k)`` the node-minus-robot
   error at step k (position and velocity), separately for the EE and the base nodes; sigma is
   capped at the scenario's ``sigma_end``, where the reference stops;
4. the transform's count moves up (an obstacle is within the detection range of the unshrunk
   base formation, now or ``lookahead_steps`` ahead) or down;
5. rewards and metrics compare the state at k+1 with the references at k+1.

Reference velocities are derivatives of the served positions: the current node's velocity
uses the path parameter's actual rate ``sigma_dot(k) = (sigma(k) - sigma(k-1)) / T`` (eq. 27's
correction and the cap at the end included; ``v_s`` at the start), so a central difference of
the served positions matches it to the discretisation error. The preview rows assume sigma
advances at ``v_s`` from now on and serve ``v_s`` (0 past the end) with their positions.

Rewards (per agent i, all terms <= 0 except the delivery bonus; weights in
:class:`RewardWeights`)::

    r_i = - w_track (|e_m,i|^2 + |e_b,i|^2)               position errors, m^2
          - w_vel   (|ev_m,i|^2 + |ev_b,i|^2)             velocity errors, (m/s)^2
          - w_sync  sum_j a_ij ((sm_i - sm_j)^2 + (sb_i - sb_j)^2)   path-parameter sync
          - w_effort |a_i|^2                              normalised action (in [-1, 1]^4)
          - w_collision [robot i touched an obstacle or another base]
          - w_force (|F_int,i| / F_limit)^2               internal force, eq. 22
          + w_delivery [delivered]  - w_failure [grasp broken or collision-termination]
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from ..sim.batch_state import BatchState
from ..sim.ideal_contacts import PaddedObstacles
from .baseline_batch import BaselineBatch
from .baseline_kernel import kernel_args
from .geometry import formation_detections
from .node_kernel import preview_nodes
from .outcome import (
    _SUMS,
    FAILURES,
    PER_AGENT_METRICS,
    REWARD_TERMS,
    SHARED_METRICS,
    SUMMARY_KEYS,
    References,
    RewardWeights,
    StepOutcome,
    UnbuiltReferences,
    _splice,
    with_scale_matrix,
)
from .path_kernel import advance_sigmas
from .reference_kernel import formation_schedule, served_references
from .scenario import Scenario
from .score_kernel import ACC_COUNTS, ACC_TERMS, ENV_TERMS, accumulate, step_terms
from .step_kernel import PARAMS, compiled_detections, compiled_step
from .virtual_structure import ReferenceState

__all__ = [
    "FAILURES",
    "PER_AGENT_METRICS",
    "REWARD_TERMS",
    "SHARED_METRICS",
    "SUMMARY_KEYS",
    "References",
    "RewardWeights",
    "StepOutcome",
    "TransportTask",
    "with_scale_matrix",
]

_REFERENCE_FIELDS = tuple(f.name for f in fields(ReferenceState))
_SYNC_MAX, _GAP_SUM, _TO_END, _CENTROID_GAP = (
    ENV_TERMS.index(k) for k in ("sync_max", "gap_sum", "object_to_end", "centroid_gap"))


_ALL = slice(None)  # the rows of every env

# the rows of an episode summary (SUMMARY_KEYS) and of the accumulators they are made of
_RMS_KEYS = [SUMMARY_KEYS.index(f"rms_{k}") for k in _SUMS]
_RMS_ROWS = [ACC_TERMS.index(k) for k in _SUMS]
_SATURATION, _SATURATION_ROW = (SUMMARY_KEYS.index("saturation_fraction"),
                                ACC_TERMS.index("saturation"))
_COUNTED = ("collision_steps", "collision_substeps")  # (the same names in ACC_COUNTS)
_INT_KEYS = _COUNTED + ("steps",)
_COUNT_KEYS = [SUMMARY_KEYS.index(k) for k in _COUNTED]
_COUNT, _COUNT_ROWS = ACC_COUNTS.index("count"), [ACC_COUNTS.index(k) for k in _COUNTED]
_PEAK_KEYS = [SUMMARY_KEYS.index(k) for k in ("peak_internal_force", "peak_grasp_force",
                                               "peak_abs_u")]
_PEAK_ROWS = [ACC_TERMS.index(k) for k in ("peak_force", "peak_grasp", "peak_u")]
_DELIVERED, _FAILURE, _STEPS = (SUMMARY_KEYS.index(k) for k in ("delivered", "failure", "steps"))


def _whole(a):
    return a


def _steps(m: int, step: np.ndarray) -> np.ndarray:
    """``j T v_s`` (R, m) for j = 0 .. m - 1 (``step`` (R,) = T v_s)."""
    return np.arange(m, dtype=float)[None, :] * step[:, None]


def _ref_rows(ref: ReferenceState, index) -> ReferenceState:
    return ReferenceState(*(getattr(ref, f)[index] for f in _REFERENCE_FIELDS))


class TransportTask:
    """Task logic of B envs (backend- and policy-independent).

    Parameters
    ----------
    scenarios : Scenario or sequence of Scenario
        One per env (a single Scenario: B = 1). All must share the team size, the control
        period and the transform's ``lookahead_steps``.
    preview_horizon : int
        Number of future reference steps served (H >= 1; the MPC's prediction horizon).
    reward_weights : RewardWeights
    grasp_force_limit : float
        The world's grasp-force limit, N (normalises the internal-force penalty).
    terminate_on_collision : bool
        End the episode (as a failure) when a robot touches an obstacle or another base.
    """

    def __init__(
        self,
        scenarios,
        preview_horizon: int = 5,
        reward_weights: RewardWeights | None = None,
        grasp_force_limit: float = 400.0,
        terminate_on_collision: bool = False,
    ):
        scenarios = [scenarios] if isinstance(scenarios, Scenario) else list(scenarios)
        if not scenarios:
            raise ValueError("TransportTask needs at least one scenario")
        for i, sc in enumerate(scenarios):
            if not isinstance(sc, Scenario):
                raise TypeError(f"scenarios[{i}] must be a Scenario, got {type(sc).__name__}")
        if isinstance(preview_horizon, bool) or int(preview_horizon) != preview_horizon or (
            preview_horizon < 1
        ):
            raise ValueError(f"preview_horizon must be a positive int, got {preview_horizon!r}")
        if reward_weights is not None and not isinstance(reward_weights, RewardWeights):
            raise TypeError(
                f"reward_weights must be a RewardWeights, got {type(reward_weights).__name__}"
            )
        first = scenarios[0]
        self.num_envs, self.n = len(scenarios), first.n_robots
        self.T = first.control_period
        self.lookahead = first.transform.lookahead_steps
        self.horizon = int(preview_horizon)
        self.weights = w = reward_weights or RewardWeights()
        self._weight_vector = np.array([w.tracking, w.velocity, w.synchronisation, w.effort,
                                        w.collision, w.internal_force, w.delivery, w.failure])
        self.grasp_force_limit = float(grasp_force_limit)
        self.terminate_on_collision = bool(terminate_on_collision)
        B, n = self.num_envs, self.n
        self.scenarios = [None] * B
        self.baselines = BaselineBatch([sc.baseline for sc in scenarios])
        self.obstacles = PaddedObstacles(B)
        # per-env parameters in three blocks, their names views of them (:meth:`_bind`)
        self._params = np.zeros((len(PARAMS), B))
        self._offsets = np.zeros((2, B, n, 2))  # EE and base node offsets
        self._graph = np.zeros((2, B, n, n), dtype=bool)  # adjacency and edges
        self._bind()
        self._end, self._sig_init = np.zeros((B, 2)), np.zeros((B, 2, n))
        self._no_near = np.zeros((B, self.horizon + 1), dtype=bool)
        # the references: built from the served pass when first read (``_pending``) or kept
        self._refs = self._unbuilt = None
        self._nodes = None  # the served pass's nodes, where the baselines are compiled
        self._scale = None  # the current formation scale (B,)
        self._start = None  # (scenario, its start's references) of one env (_start_references)
        self.reset_envs(np.arange(B), scenarios)

    # ------------------------------------------------------------------------------------
    def _bind(self) -> None:
        """The per-env parameters' names as views of their blocks: ``_<name>`` for each of
        :data:`~.step_kernel.PARAMS`, ``_ee_off`` / ``_base_off`` and ``adjacency`` /
        ``_edges`` (the compiled step takes the blocks whole)."""
        for name, row in zip(PARAMS, self._params, strict=True):
            setattr(self, "_" + name, row)
        self._ee_off, self._base_off = self._offsets
        self.adjacency, self._edges = self._graph

    def _load(self, b: int, sc: Scenario) -> None:
        if sc.n_robots != self.n:
            raise ValueError(
                f"env {b}: scenario {sc.name!r} has {sc.n_robots} robots, the batch has {self.n}"
            )
        if sc.control_period != self.T or sc.transform.lookahead_steps != self.lookahead:
            raise ValueError(
                f"env {b}: scenario {sc.name!r} differs from the batch's control period or "
                "transform lookahead_steps (all envs of a batch share them)"
            )
        self.scenarios[b] = sc
        self._ee_off[b], self._base_off[b] = sc.ee_offsets, sc.base_offsets
        self._sigma_end[b], self._v_s[b] = sc.sigma_end, sc.v_s
        law, tr = sc.path_law, sc.transform
        self._gamma[b], self._w_pos[b], self._w_vel[b] = law.gamma, law.w_pos, law.w_vel
        self._tr_a[b], self._tr_b[b], self._tr_L[b] = tr.a, tr.b, tr.L
        self._range[b] = tr.detection_range
        self._tol[b], self._u_max[b] = sc.delivery_tolerance, sc.u_max
        self._end[b] = sc.baseline.position(np.array(sc.sigma_end))
        self._sig_init[b] = np.minimum(
            np.stack([sc.sigma_ee_init, sc.sigma_base_init]).astype(float), sc.sigma_end
        )
        adj = sc.adjacency
        self.adjacency[b] = adj
        self._edges[b] = np.triu(adj, 1)
        self._n_edges[b] = self._edges[b].sum()

    def reset_envs(self, index, scenarios=None) -> None:
        """Start the envs ``index`` again (with new scenarios for them, if given); their
        references follow (:attr:`references`)."""
        index = np.asarray(index, dtype=np.int64).ravel()
        if scenarios is not None:
            # every block replaced, never mutated: what was handed out (references, the
            # deferred pass's arguments) keeps the arrays it had (the envs' scenarios stay
            # without new ones: so do the blocks and everything made of them)
            self._params, self._offsets, self._graph = (
                self._params.copy(), self._offsets.copy(), self._graph.copy())
            self._bind()
            self._start = None
            scenarios = list(scenarios)
            if len(scenarios) != len(index):
                raise ValueError("reset_envs needs one scenario per env index")
            self._end, self._sig_init = self._end.copy(), self._sig_init.copy()
            for b, sc in zip(index, scenarios, strict=True):
                self._load(int(b), sc)
            self.obstacles.set_many(index, [sc.obstacles for sc in scenarios])
            self.baselines.set(index, [sc.baseline for sc in scenarios])
            self._denom[:] = np.maximum(2.0 * self._n_edges, 1.0)
            valid = self.obstacles.valid
            self._any_obstacle = bool(valid.shape[1] and valid.any())  # detections to run
            self._nominal[:] = self.T * self._v_s  # T v_s: sigma per step at the nominal rate
            # the baselines' compiled parameters and the compiled step's arguments of them
            self._compiled = compiled = self.baselines.compiled()
            self._kargs = None if compiled is None else kernel_args(compiled[0], compiled[2])
        full = len(index) == self.num_envs
        if full:
            B = self.num_envs
            self._sigma = np.zeros((B, 2, self.n))
            self._rate = np.zeros((B, 2, self.n))
            self.count = np.zeros(B, dtype=np.int64)
            self.steps = np.zeros(B, dtype=np.int64)
            self._acc_rows = np.zeros((len(ACC_TERMS), B))
            self._count_rows = np.zeros((len(ACC_COUNTS), B), dtype=np.int64)
        for arr in ("_sigma", "_rate", "count", "steps"):
            setattr(self, arr, getattr(self, arr).copy())
        self._sigma[index] = self._sig_init[index]
        self._rate[index] = np.where(
            self._sig_init[index] < self._sigma_end[index, None, None],
            self._v_s[index, None, None],
            0.0,
        )
        self.count[index] = 0
        self.steps[index] = 0
        # the accumulators: copies with the envs' columns zeroed, updated in place by the steps
        self._acc_rows, self._count_rows = self._acc_rows.copy(), self._count_rows.copy()
        self._acc_rows[:, index] = 0.0
        self._count_rows[:, index] = 0
        rows = _ALL if full or (self._refs is None and self._unbuilt is None) else index
        made, following, tangent, nodes = (self._references(rows) if rows is _ALL
                                           else self._start_references(rows))
        if rows is _ALL:
            self._next_count, self._tangent, self._nodes = following, tangent, nodes
            if nodes is None:
                self._refs, self._pending, self._scale = made, None, made.scale
            else:  # built when first read
                self._refs, self._pending, self._scale = None, made, made.scales[:, 0]
            return
        self._next_count, self._tangent = self._next_count.copy(), self._tangent.copy()
        self._next_count[rows], self._tangent[rows] = following, tangent
        lazy = nodes is not None and self._nodes is not None
        if lazy:
            if self._refs is not None:  # built references are views of the nodes: keep them
                self._nodes = self._nodes.copy()
            self._nodes[:, rows] = nodes  # (else nothing handed out holds them)
        else:
            self._nodes = None
        if lazy and self._pending is not None:  # the references stay unbuilt
            self._pending = self._splice_pending(rows, made)
            self._scale = self._pending.scales[:, 0]
            return
        new = made if nodes is None else made.build()
        self._refs, self._pending = _splice(self.references, rows, new), None
        self._scale = self._refs.scale

    def _start_references(self, rows):
        """:meth:`_references` of the envs ``rows`` at their episodes' start. That of one env
        is kept for its scenario (read, never changed): a pure function of the scenario's
        parameters (the start's sigmas, rates and count), which stay while the envs keep their
        scenarios (a reset with new ones forgets it)."""
        if len(rows) != 1:
            return self._references(rows)
        sc, kept = self.scenarios[int(rows[0])], self._start
        if kept is None or kept[0] is not sc:
            kept = self._start = (sc, self._references(rows))
        return kept[1]

    def _splice_pending(self, rows, new: UnbuiltReferences) -> UnbuiltReferences:
        """The unbuilt references' arrays (``_pending``) with the envs ``rows`` replaced by
        ``new``'s (their served pass at the reset). The deferred pass's inputs are the task's
        arrays after the reset: the other envs' rows are the ones it had (every input array
        is replaced at a reset, never mutated), and the pass is row by row. Its outputs kept
        here, the sigmas and tangent angles, take the rows in place, as the nodes do: while
        the references are unbuilt, nothing handed out holds them (the scales are handed
        out, the current one as the ``formation_scale`` info: they are replaced)."""
        old = self._pending

        def put(a, b):
            out = a.copy()
            out[rows] = b
            return out

        scales = put(old.scales, new.scales)
        rates = put(old.args[-1], new.args[-1])  # the last argument: the scale rates
        args = self._deferred_args(self._compiled, scales, rates)
        old.sig[rows], old.phi[rows] = new.sig, new.phi
        return UnbuiltReferences(args, old.sig, old.phi, self._nodes, scales, self._sigma)

    @property
    def _pending(self) -> UnbuiltReferences | None:
        """The references not built yet (None once built). A step keeps only its served pass's
        own output blocks ``(sp, ss)`` (:func:`~.step_kernel.compiled_step`'s: ``sig`` and
        ``phi``, the scales and their rates); its other inputs and outputs are the task's
        current arrays (the nodes, sigmas, rates and parameters), which only the next step
        or reset changes, and each replaces or splices these first: they are gathered here
        when first asked for."""
        made = self._unbuilt
        if type(made) is tuple:
            (sig, phi), (scales, rates) = made
            made = self._unbuilt = UnbuiltReferences(
                self._deferred_args(self._compiled, scales, rates), sig, phi, self._nodes,
                scales, self._sigma)
        return made

    @_pending.setter
    def _pending(self, value: UnbuiltReferences | None) -> None:
        self._unbuilt = value

    def _deferred_args(self, compiled, scales, rates) -> tuple:
        """The arguments of every env's served pass (:func:`served_references`, the deferred
        preview fields' full pass) from the task's current arrays, the baselines' ``compiled``
        parameters and the formation's ``scales`` and scale ``rates`` (B, H + 1)."""
        return (*compiled, self._sigma, self._nominal, self._sigma_end, self._rate, self._v_s,
                self._ee_off, self._base_off, scales, rates)

    @property
    def references(self) -> References:
        if self._refs is None:
            self._refs, self._pending = self._pending.build(), None
        return self._refs

    def served(self):
        """``(nodes, sigma, scale)``: the arrays of the current references where the baselines
        are compiled (else None) -- nodes (4, B, 2, H + 1, n, 2) of both structures now and
        ahead (position, velocity, acceleration, dGamma/dsigma; the preview rows' positions
        and velocities only), the path parameters (B, 2, n) and the formation scale (B,).
        Read them before the next step or reset: a partial reset writes the reset envs' rows
        of ``nodes`` in place while no built :attr:`references` hold views of them."""
        if self._nodes is None:
            return None
        return self._nodes, self._sigma, self._scale

    @property
    def sigma_ee(self) -> np.ndarray:
        return self._sigma[:, 0]

    @property
    def sigma_base(self) -> np.ndarray:
        return self._sigma[:, 1]

    def _references(self, rows):
        """References now and H steps ahead, the transform's count at the next step, the
        current nodes' unit tangents (R, 2, n, 2) and, where the baselines are compiled, the
        served pass's nodes (else None), for ``rows``. Compiled baselines give the references
        unbuilt (:class:`~.outcome.UnbuiltReferences`)."""
        H, T = self.horizon, self.T
        pick = _whole if rows is _ALL else (lambda a: a[rows])  # every env: no views
        sigma, v_s, end = pick(self._sigma), pick(self._v_s), pick(self._sigma_end)
        R = len(sigma)
        valid = pick(self.obstacles.valid)
        step = pick(self._nominal)
        near = np.zeros((R, H + 1), dtype=bool)
        if valid.shape[1] and valid.any():
            near = self._detect(rows, sigma, step, end, valid)
        scales, rates, following = formation_schedule(  # (R, H + 1), (R, H + 1), (R,)
            pick(self.count), near, pick(self._tr_L), pick(self._tr_a), pick(self._tr_b), T)
        ee_off, base_off, rate = pick(self._ee_off), pick(self._base_off), pick(self._rate)
        compiled = self.baselines.compiled(rows)
        if compiled is not None:
            # the preview's positions and velocities now, its other fields when first read
            args = (*compiled, sigma, step, end, rate, v_s, ee_off, base_off, scales, rates)
            tangent = np.empty((R, 2, self.n, 2))  # the current nodes' (cos phi, sin phi)
            sig, phi, nodes = served_references(*args, full=False, tangent_out=tangent)
            made = UnbuiltReferences(args, sig, phi, nodes, scales, sigma)
            return made, following, tangent, nodes
        sig = np.minimum(sigma[:, :, None, :] + _steps(H + 1, step)[:, None, :, None],
                         end[:, None, None, None])  # (R, 2, H + 1, n)
        b = self.baselines.evaluate(sig, rows)
        phi = b.phi
        nodes = preview_nodes(b, ee_off, base_off, rate, v_s, end, scales, rates)
        ee, base = (ReferenceState(sig[:, k], *nodes[:, :, k], phi[:, k]) for k in (0, 1))
        cur, ahead = (slice(None), 0), (slice(None), slice(1, None))
        refs = References(_ref_rows(ee, cur), _ref_rows(base, cur), _ref_rows(ee, ahead),
                          _ref_rows(base, ahead), scales[:, 0], sigma[:, 0].copy(),
                          sigma[:, 1].copy())
        tangent = np.stack([np.cos(phi[:, :, 0]), np.sin(phi[:, :, 0])], axis=-1)
        return refs, following, tangent, None

    def _detect(self, rows, sigma, step, end, valid) -> np.ndarray:
        """Detection flags (R, H + 1): an obstacle within the detection range of the unshrunk
        base formation's nodes at steps k + j .. k + j + lookahead (j = 0 .. H).

        Compiled baselines: one compiled loop (:func:`~.step_kernel.compiled_detections`);
        others: the baseline at the base nodes' sigmas of those steps, then one compiled pass
        (:func:`~.geometry.formation_detections`). Both give the same flags.
        """
        H, la = self.horizon, self.lookahead
        ob = self.obstacles
        compiled = self.baselines.compiled(rows)
        if compiled is not None:
            kind, which, _ = compiled
            return compiled_detections(kind, self._kargs, which, sigma[:, 1], step,
                                       end, self._base_off[rows], self._tr_a[rows],
                                       ob.centre[rows], ob.half[rows], ob.yaw[rows],
                                       ob.radius[rows], valid, self._range[rows], la, H + 1)
        sig = np.minimum(sigma[:, 1, None, :] + _steps(H + 1 + la, step)[..., None],
                         end[:, None, None])  # (R, H + 1 + la, n)
        b = self.baselines.evaluate(sig, rows)
        return formation_detections(b.pos[:, : H + 1], b.phi[:, : H + 1], b.pos[:, H + 1:],
                                    b.phi[:, H + 1:], self._base_off[rows], self._tr_a[rows],
                                    ob.centre[rows], ob.half[rows], ob.yaw[rows],
                                    ob.radius[rows], valid, self._range[rows], la)

    # ------------------------------------------------------------------------------------
    def advance(self, prev: BatchState, new: BatchState, actions: np.ndarray,
                clipped: np.ndarray, max_cycles: np.ndarray) -> StepOutcome:
        """Account for the transitions ``prev -> new`` of every env driven by ``actions``.

        Parameters
        ----------
        prev, new : BatchState
            States at steps k and k+1.
        actions : ndarray (B, n, 4)
            Applied normalised actions (after clipping to [-1, 1]): task x, y, null x, y.
        clipped : ndarray (B, n)
            Number of action components that had to be clipped.
        max_cycles : ndarray (B,) of int
            Each env's episode length, steps: an env that reaches it without terminating is
            truncated.
        """
        compiled = None if self._nodes is None else self._compiled
        if compiled is not None:
            return self._advance_compiled(compiled, prev, new, actions, clipped, max_cycles)
        return self._advance_by_kernel(prev, new, actions, clipped, max_cycles)

    def _advance_by_kernel(self, prev, new, actions, clipped, max_cycles) -> StepOutcome:
        """:meth:`advance` one kernel at a time (the path of baselines that are not data)."""
        refs = self.references
        self._sigma, self._rate = self._eq27(
            (refs.ee.pos, refs.base.pos, refs.ee.vel, refs.base.vel), prev)
        self.count = self._next_count  # up after a detection now, else down (eq. 26)
        self.steps = self.steps + 1
        made, self._next_count, self._tangent, self._nodes = self._references(_ALL)
        self._refs = made if self._nodes is None else made.build()
        self._pending, self._scale = None, self._refs.scale
        return self._score(new, self._refs, actions, clipped, max_cycles)

    def _eq27(self, nodes, prev: BatchState):
        """New sigmas and rates (B, 2, n) of both structures from the current reference nodes
        ``nodes`` (EE position, base position, EE velocity, base velocity) and the state at k."""
        return advance_sigmas(self._sigma, self._sigma_end, self.T, self._nominal, self._gamma,
                              self._w_pos, self._w_vel, nodes,
                              (prev.ee_pos, prev.base_pos, prev.ee_vel, prev.base_vel),
                              (self._tangent[:, 0], self._tangent[:, 1]))

    def _advance_compiled(self, compiled, prev, new, actions, clipped,
                          max_cycles) -> StepOutcome:
        """:meth:`advance` in one compiled call (:func:`~.step_kernel.compiled_step`): the same
        steps, the references built when first read."""
        kind, which, _ = compiled
        T, nodes_k, end = self.T, self._nodes, self._sigma_end
        detect = self._any_obstacle
        if detect:  # the detections need the new sigmas first
            sigma, rate = self._eq27((nodes_k[0, :, 0, 0], nodes_k[0, :, 1, 0],
                                      nodes_k[1, :, 0, 0], nodes_k[1, :, 1, 0]), prev)
            near = self._detect(_ALL, sigma, self._nominal, end, self.obstacles.valid)
        else:
            B, n = self.num_envs, self.n
            sigma, rate, near = np.empty((B, 2, n)), np.empty((B, 2, n)), self._no_near
        c = new.contacts
        served, score, steps, ended = compiled_step(
            kind, not detect, self._sigma, nodes_k, self._tangent,
            (prev.ee_pos, prev.base_pos, prev.ee_vel, prev.base_vel), T, self._params,
            self._next_count, near, self._kargs, which, self._offsets,
            (new.ee_pos, new.base_pos, new.ee_vel, new.base_vel),
            (c.base_obstacle, c.base_base, c.arm_obstacle), new.internal_force, actions,
            clipped, self._weight_vector, self.grasp_force_limit, new.object_pose,
            new.grasp_intact, new.peak_grasp_force, self._end, self.terminate_on_collision,
            self._graph, np.ascontiguousarray(c.substeps, np.int64), self._acc_rows,
            self._count_rows, self.steps, max_cycles, sigma, rate)
        self.count, self.steps = self._next_count, steps  # the count: eq. 26's, as above
        sp, nodes, tangent, ss, following = served
        self._sigma, self._rate = sigma, rate
        self._next_count, self._tangent, self._nodes = following, tangent, nodes
        self._scale = ss[0, :, 0]
        self._refs, self._unbuilt = None, (sp, ss)  # (see ``_pending``)
        return self._outcome(*score[:-2], self._scale, *score[-2:], ended)

    def _score(self, s: BatchState, refs: References, actions, clipped,
               max_cycles) -> StepOutcome:
        c = s.contacts
        t = step_terms(
            (s.ee_pos, s.base_pos, s.ee_vel, s.base_vel),
            (refs.ee.pos, refs.base.pos, refs.ee.vel, refs.base.vel), refs.sigma_ee,
            refs.sigma_base, self.adjacency, self._edges,
            (c.base_obstacle, c.base_base, c.arm_obstacle), s.internal_force, actions,
            clipped, self._weight_vector, self.grasp_force_limit, s.object_pose, s.grasp_intact,
            s.peak_grasp_force, self._ee_off, self._end, self._tol, self._sigma_end,
            self.terminate_on_collision)
        accumulate(t["env"], self._denom, self._u_max,
                   np.ascontiguousarray(c.substeps, np.int64), self._acc_rows, self._count_rows)
        terminated = t["terminated"]
        truncated = (self.steps >= max_cycles) & ~terminated
        return self._outcome(t["err"], t["force"], t["saturation"], t["rows"], t["rewards"],
                             t["env"], t["collided"], t["delivered"], terminated, t["failure"],
                             refs.scale, t["env"][_GAP_SUM] / self._denom, truncated,
                             bool((terminated | truncated).any()))

    def _outcome(self, err, force, sat, rows, rewards, env, collided, delivered, terminated,
                 failure, scale, formation_error, truncated, any_ended) -> StepOutcome:
        """The :class:`StepOutcome` of the score terms (as :func:`~.score_kernel.step_terms`
        names them), the current formation scale (B,), the formation error (B,), the
        truncations (B,) and whether any env ended."""
        per_agent = dict(ee_error=err[0], base_error=err[1], ee_velocity_error=err[2],
                         base_velocity_error=err[3], internal_force=force, collision=collided,
                         saturation=sat)
        shared = dict(sync_error=env[_SYNC_MAX], formation_error=formation_error,
                      formation_scale=scale, object_to_end=env[_TO_END],
                      object_centroid_gap=env[_CENTROID_GAP])
        return StepOutcome(rewards, rows, per_agent, shared, terminated, delivered, failure,
                           truncated, any_ended)

    def episode_summaries(self, index, delivered, failure) -> np.ndarray:
        """Aggregates over the episodes so far of the envs ``index`` (R,) (RMS over steps and
        robots), given their ``delivered`` (R,) bool and ``failure`` (R,) int flags.

        Returns a float array (len(SUMMARY_KEYS), R), rows ``SUMMARY_KEYS``: the RMS errors,
        the saturation fraction, the collision step and substep counts, the peaks, delivered
        (0/1), the failure's index into ``FAILURES`` and the episode's steps.
        """
        index = np.asarray(index, dtype=np.int64)
        acc, counts = self._acc_rows[:, index], self._count_rows[:, index]
        k = np.maximum(counts[_COUNT], 1)
        out = np.empty((len(SUMMARY_KEYS), len(index)))
        out[_RMS_KEYS] = np.sqrt(acc[_RMS_ROWS] / k)
        out[_SATURATION] = acc[_SATURATION_ROW] / k
        out[_COUNT_KEYS] = counts[_COUNT_ROWS]
        out[_PEAK_KEYS] = acc[_PEAK_ROWS]
        out[_DELIVERED], out[_FAILURE], out[_STEPS] = delivered, failure, self.steps[index]
        return out

    def episode_summary(self, b: int, delivered: bool, failure: int) -> dict:
        """:meth:`episode_summaries` of env ``b`` by key, as Python numbers: the counts and
        ``steps`` ints, ``delivered`` a bool and ``failure`` the failure's name (None for
        none)."""
        col = self.episode_summaries([b], [delivered], [failure])[:, 0].tolist()
        out = dict(zip(SUMMARY_KEYS, col, strict=True))
        for key in _INT_KEYS:
            out[key] = int(out[key])
        out["delivered"] = bool(out["delivered"])
        out["failure"] = FAILURES[int(out["failure"])]
        return out
