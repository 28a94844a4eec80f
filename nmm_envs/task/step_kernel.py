"""The task's control step of a batch as one compiled call (numba), for baselines that are data.

:func:`compiled_step` runs, for every env at once and without leaving compiled code, the steps
that :meth:`~.transport.TransportTask.advance` documents: eq. 27's update of both structures'
path parameters (:mod:`.path_kernel`), eq. 26's formation schedule and the served references
of the new step (:mod:`.reference_kernel`), the step's score terms and the episode
accumulators (:mod:`.score_kernel`). It composes those modules' kernels (the formulas' one
home each); what it adds is only the calling: one dispatch instead of five Python-level calls
and the objects between them, which at B = 1 cost several times the arithmetic.

:func:`compiled_detections` is the formation transform's obstacle detection for the same
baselines: the baseline's point and tangent (:func:`~.baseline_kernel.state_point`), the node
and the box test (:func:`~.geometry.formation_node_near`) at every
look-ahead sigma, in one loop that stores nothing between them, for the nodes that a broad
phase (the baseline's speed bound, :func:`~.baseline_kernel.speed_bound`) leaves: a node that
stays farther than the detection range from every box over the window is not evaluated there.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .baseline_kernel import POLYLINE, SINE, speed_bound, state_point
from .geometry import formation_node_near, lookahead_flags
from .outcome import REWARD_TERMS
from .path_kernel import _advance
from .reference_kernel import _SERVED, _schedule
from .score_kernel import ENV_TERMS, _accumulate, _step

__all__ = ["AGENT_ROWS", "PARAMS", "compiled_detections", "compiled_step"]

_GAP_SUM = ENV_TERMS.index("gap_sum")

PARAMS = ("sigma_end", "nominal", "gamma", "w_pos", "w_vel", "tr_L", "tr_a", "tr_b", "v_s", "tol",
          "denom", "u_max", "range", "n_edges")
"""The rows of the task's per-env parameter block (len(PARAMS), B) that :func:`compiled_step`
takes whole (one argument instead of one per parameter): sigma_end, T v_s (``nominal``), eq.
27's gamma and weights, the transform's L, a and b, v_s, the delivery tolerance, the sync
denominator ``max(2 |E|, 1)``, u_max, the detection range and the number of edges |E|."""

(_END, _NOMINAL, _GAMMA, _W_POS, _W_VEL, _L, _A, _B, _V_S, _TOL, _DENOM, _U_MAX) = (
    PARAMS.index(k) for k in ("sigma_end", "nominal", "gamma", "w_pos", "w_vel", "tr_L", "tr_a",
                              "tr_b", "v_s", "tol", "denom", "u_max"))

_FORCE, _SAT, _TERMS = 4, 5, 6
AGENT_ROWS = _TERMS + len(REWARD_TERMS)
"""Rows of the per-agent block (AGENT_ROWS, B, n) of :func:`compiled_step`: the errors (0-3),
the internal force (4), the saturation (5) and the reward terms (from 6, ``REWARD_TERMS``)."""


def _kernel_for(kind: int):
    """The step compiled for one baseline kind (a constant inside it, as in the served pass)."""
    served = _SERVED[kind]

    @numba.njit(nogil=True, error_model="numpy")
    def kernel(advance_here, full, sigma_k, nodes_k, tangent_k, xm0, xb0, vm0, vb0, T, params,
               count, near, baseline, which, offsets, xm, xb, vm, vb, c_bo, c_bb, c_ao, internal,
               actions, clipped, weights, flimit, pose, intact, peak_grasp, end_xy, term_col,
               graph, substeps, acc, counts, steps_k, max_cycles, sigma, rate, agent, rewards,
               sp, nodes, tangent, ss, ints, env_out, flags, collided
               ):  # pragma: no cover - compiled
        # the blocks' rows (PARAMS, AGENT_ROWS and compiled_step's Returns)
        end, nominal, gamma = params[_END], params[_NOMINAL], params[_GAMMA]
        w_pos, w_vel, L, a, b = params[_W_POS], params[_W_VEL], params[_L], params[_A], params[_B]
        v_s, tol, denom, u_max = params[_V_S], params[_TOL], params[_DENOM], params[_U_MAX]
        ee_off, base_off, adj, edges = offsets[0], offsets[1], graph[0], graph[1]
        if advance_here:  # else ``sigma`` and ``rate`` hold the update already
            _advance(sigma_k, end, T, nominal, gamma, w_pos, w_vel, nodes_k[0, :, 0, 0],
                     nodes_k[0, :, 1, 0], nodes_k[1, :, 0, 0], nodes_k[1, :, 1, 0], xm0, xb0,
                     vm0, vb0, tangent_k[:, 0], tangent_k[:, 1], sigma, rate)
        sig, phi, scales, srates = sp[0], sp[1], ss[0], ss[1]
        following, failure, steps = ints[0], ints[1], ints[2]
        _schedule(count, near, L, a, b, T, scales, srates, following)
        sine, s0, p0, v0, cs, w, dv, theta = baseline
        bad = served(which, sine, s0, p0, v0, cs, w, dv, theta, sigma, nominal, end, rate, v_s,
                     ee_off, base_off, scales, srates, full, sig, phi, nodes, tangent)
        if bad:
            return bad, False
        B, n = sigma.shape[0], sigma.shape[2]
        sync, sq = np.empty((B, n)), np.empty((4, B, n))
        E = env_out.shape[0] - 1
        env, formation_error = env_out[:E], env_out[E]
        terminated, truncated, delivered = flags[0], flags[1], flags[2]
        _step(xm, xb, vm, vb, nodes[0, :, 0, 0], nodes[0, :, 1, 0], nodes[1, :, 0, 0],
              nodes[1, :, 1, 0], sigma[:, 0], sigma[:, 1], adj, edges, c_bo, c_bb, c_ao,
              internal, actions, clipped, weights, flimit, pose, intact, peak_grasp, ee_off,
              end_xy, tol, end, term_col, sync, sq, agent[:_FORCE], agent[_FORCE], agent[_SAT],
              agent[_TERMS:], rewards, env, collided, delivered, terminated, failure)
        _accumulate(env, denom, u_max, substeps, acc, counts)
        ended = False
        for e in range(B):
            formation_error[e] = env[_GAP_SUM, e] / denom[e]
            steps[e] = steps_k[e] + 1
            truncated[e] = steps[e] >= max_cycles[e] and not terminated[e]
            ended = ended or truncated[e] or terminated[e]
        return 0, ended

    return kernel


_KERNELS = {k: _kernel_for(k) for k in (SINE, POLYLINE)}


def compiled_step(kind: int, advance_here: bool, sigma_k, nodes_k, tangent_k, prev, T, params,
                  count, near, baseline, which, offsets, own, contacts, internal, actions,
                  clipped, weights, flimit, pose, intact, peak_grasp, end_xy, term_col, graph,
                  substeps, acc, counts, steps_k, max_cycles, sigma, rate):
    """One control step of B envs (n robots, H preview steps, M = H + 1).

    Parameters
    ----------
    kind : int
        The baselines' kind (:data:`~.baseline_kernel.SINE` or ``POLYLINE``).
    advance_here : bool
        Update ``sigma`` and ``rate`` (outputs, (B, 2, n)) from ``sigma_k`` here; False: the
        caller did (it needed the new sigmas for the obstacle detection ``near``).
    sigma_k : ndarray (B, 2, n)
        Path parameters at step k.
    nodes_k, tangent_k : ndarray (4, B, 2, M, n, 2), (B, 2, n, 2)
        The served pass of step k (:func:`~.reference_kernel.served_references`) and its
        current nodes' unit tangents.
    prev, own : tuple of 4 ndarrays (B, n, 2)
        EE position, base position, EE velocity and base velocity at steps k and k + 1.
    T : float
        Control period, s.
    params : ndarray (len(PARAMS), B)
        The per-env parameters, rows :data:`PARAMS`.
    count : ndarray (B,) of int
        The transform's count at step k + 1; ``near`` (B, M) bool its detections.
    baseline, which : tuple, ndarray (B,) of int
        :func:`~.baseline_kernel.kernel_args` and each env's parameter set.
    offsets : ndarray (2, B, n, 2)
        The EE and base node offsets (``ee_off``, ``base_off`` of
        :func:`~.reference_kernel.served_references`).
    contacts ... peak_grasp, end_xy, term_col
        The rest of :func:`~.score_kernel.step_terms`' inputs at step k + 1 (``contacts`` its
        three flags, ``end_xy`` its ``end``, ``flimit`` its ``force_limit``).
    graph : ndarray (2, B, n, n) of bool
        The adjacency and its upper triangle (the edges).
    substeps, acc, counts
        :func:`~.score_kernel.accumulate`'s (``acc`` and ``counts`` updated in place).
    steps_k : ndarray (B,) of int
        Each env's steps so far (the returned ``steps`` is one more).
    max_cycles : ndarray (B,) of int
        Episode lengths: an env at that many steps that did not terminate is truncated.

    Returns
    -------
    served : tuple
        ``(sp, nodes, tangent, ss, following)`` of step k + 1: the served pass with
        ``full=False`` (:func:`~.reference_kernel.served_references`; ``sp`` (2, B, 2, M, n)
        its ``sig`` and ``phi``) and the schedule
        (:func:`~.reference_kernel.formation_schedule`; ``ss`` (2, B, M) its ``scales`` and
        ``rates``).
    score : tuple
        ``(err, force, saturation, rows, rewards, env, collided, delivered, terminated,
        failure)`` as :func:`~.score_kernel.step_terms` names them, the formation error
        ``env[gap_sum] / denom`` (B,) and the truncations (B,) bool.
    steps : ndarray (B,) of int
    any_ended : bool
        Whether any env terminated or was truncated.

    The outputs are views of a few new arrays per step (the rewards an array of their own): each
    has the shape and dtype named above.

    Raises
    ------
    ValueError
        If a baseline's velocity vanishes at a served sigma.
    """
    B, _, n = sigma_k.shape
    M = near.shape[1]
    agent, rewards = np.empty((AGENT_ROWS, B, n)), np.empty((B, n))
    sp, nodes, tangent = np.empty((2, B, 2, M, n)), np.empty((4, B, 2, M, n, 2)), np.empty(
        (B, 2, n, 2))
    ss, ints = np.empty((2, B, M)), np.empty((3, B), dtype=np.int64)
    env = np.zeros((len(ENV_TERMS) + 1, B))  # the terms, then the formation error
    flags, collided = np.empty((3, B), np.bool_), np.empty((B, n), np.bool_)
    # ``full`` is False, passed in: a constant in the kernel would compile the served pass
    # again for a literal argument (the reset's pass takes a run-time bool)
    xm0, xb0, vm0, vb0 = prev
    xm, xb, vm, vb = own
    bad, ended = _KERNELS[kind](advance_here, False, sigma_k, nodes_k, tangent_k, xm0, xb0, vm0,
                                vb0, T, params, count, near, baseline, which, offsets, xm, xb,
                                vm, vb, *contacts, internal, actions, clipped, weights, flimit,
                                pose, intact, peak_grasp, end_xy, term_col, graph, substeps,
                                acc, counts, steps_k, max_cycles, sigma, rate, agent, rewards,
                                sp, nodes, tangent, ss, ints, env, flags, collided)
    if bad:
        raise ValueError("baseline velocity vanishes: tangent angle undefined")
    E = len(ENV_TERMS)
    served = (sp, nodes, tangent, ss, ints[0])  # (blocks: split where they are read)
    score = (agent[:_FORCE], agent[_FORCE], agent[_SAT], agent[_TERMS:], rewards, env[:E],
             collided, flags[2], flags[0], ints[1], env[E], flags[1])
    return served, score, ints[2], ended


_SLACK = 1e-6  # m, added to the broad phase's bound (rounding in the node positions: ~1e-12)


def _detections_for(kind: int):
    """The detection loop compiled for one baseline kind (a constant inside it)."""

    @numba.njit(nogil=True, error_model="numpy")
    def detect(sigma, step, end, which, sine, s0, p0, v0, cs, w, dv, theta, off, scale, centre,
               half, yaw, radius, valid, rng, la, near):  # pragma: no cover - compiled
        R, n = sigma.shape
        hit = np.zeros(near.shape[1] + la, dtype=np.bool_)
        live = np.empty(n, dtype=np.bool_)
        last = hit.shape[0] - 1
        for r in range(R):
            e, a = which[r], scale[r]
            # broad phase: node i stays within rho_i of the baseline's point at its sigma now
            # over the window, so a box farther than rho_i + its radius + the range is missed
            speed = speed_bound(kind, e, sine, v0, dv)
            near_any = False
            for i in range(n):
                x = sigma[r, i]
                x0, y0, _, _, _, _, _, _, _, _ = state_point(kind, x, e, sine, s0, p0, v0, cs, w,
                                                             dv, theta, False)
                ox, oy = a * off[r, i, 0], a * off[r, i, 1]
                rho = ((min(x + last * step[r], end[r]) - x) * speed
                       + math.sqrt(ox * ox + oy * oy) + rng[r] + _SLACK)
                live[i] = False
                for k in range(centre.shape[1]):
                    if valid[r, k]:
                        dx, dy = x0 - centre[r, k, 0], y0 - centre[r, k, 1]
                        lim = rho + radius[r, k]
                        if dx * dx + dy * dy <= lim * lim:
                            live[i] = near_any = True
                            break
            if not near_any:
                continue  # near[r] stays False
            for t in range(hit.shape[0]):  # narrow phase, the nodes that may come near
                hit[t] = False
                for i in range(n):
                    if not live[i]:
                        continue
                    x = min(sigma[r, i] + t * step[r], end[r])
                    x0, y0, _, _, _, _, ang, _, _, _ = state_point(kind, x, e, sine, s0, p0, v0,
                                                                   cs, w, dv, theta)
                    if formation_node_near(ang, x0, y0, a * off[r, i, 0], a * off[r, i, 1], r,
                                           centre, half, yaw, radius, valid, rng):
                        hit[t] = True
                        break
            lookahead_flags(r, hit, la, near)

    return detect


_DETECTIONS = {}  # compiled at first use: only scenarios with obstacles detect


def compiled_detections(kind: int, baseline, which, sigma, step, end, offsets, scale, centres,
                        half_extents, yaw, radius, valid, detection_range, lookahead_steps: int,
                        steps: int) -> np.ndarray:
    """The formation transform's detection flags (R, M) of R envs' base formations.

    The flag of step j (j = 0 .. M - 1) says whether any valid box comes within the detection
    range of a node ``X_r0 + R(phi) (a l_i)`` of the unshrunk formation at the sigmas
    ``min(sigma + t T v_s, sigma_end)`` of any t = j .. j + ``lookahead_steps`` -- the same
    flags as :func:`~.geometry.formation_detections` of the baseline's states there. Node i is
    evaluated at those sigmas only if a valid box's bounding circle comes within
    ``rho_i = (sigma_last - sigma_i) S + a |l_i| + range`` of the baseline's point at its sigma
    now (S: the baseline's speed bound): farther boxes cannot be within range of it.

    Parameters
    ----------
    kind, baseline, which
        The baselines' kind, :func:`~.baseline_kernel.kernel_args` and each env's parameter set
        (R,).
    sigma : ndarray (R, n)
        The base nodes' path parameters now; ``step`` (R,) their advance per step (T v_s),
        ``end`` (R,) sigma_end.
    offsets, scale
        Node offsets l_i (R, n, 2), m, and the untransformed scale a (R,).
    centres, half_extents, yaw, radius, valid, detection_range
        As :func:`~.geometry.formation_detections` (R envs' padded boxes).
    lookahead_steps : int
    steps : int
        M, the number of flagged steps (the preview horizon + 1).

    Returns
    -------
    ndarray (R, M) of bool
    """
    if kind not in _DETECTIONS:
        _DETECTIONS[kind] = _detections_for(kind)
    near = np.zeros((len(sigma), int(steps)), dtype=np.bool_)
    _DETECTIONS[kind](sigma, step, end, which, *baseline, offsets, scale, centres, half_extents,
                      yaw, radius, valid, detection_range, int(lookahead_steps), near)
    return near
