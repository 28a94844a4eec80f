"""The transport task's per-step score terms and episode sums as compiled loops (numba): the one
home of their formulas (:meth:`~.transport.TransportTask._score` owns what they mean and how
they combine).

Pairwise (graph) terms, for every env and pair of robots: the path-parameter differences
``dsm = sigma_ee,i - sigma_ee,j`` and ``dsb`` (bases), each agent's synchronisation penalty
``sum_j a_ij (dsm^2 + dsb^2)``, and over the graph's edges ``i < j`` the largest
``max(|dsm|, |dsb|)``, the sum of ``dsm^2 + dsb^2``, and the formation gaps
``|e_j - e_i|`` of the position errors ``e = reference - position`` (EEs and bases), summed
and summed squared.

Per agent and per env: the squared errors of EE/base position and velocity against the
references, the internal-force norm, the seven reward terms of :data:`~.outcome.REWARD_TERMS`
and their sum, delivery and failure, and the step's metrics (:func:`step_terms`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["ACC_COUNTS", "ACC_TERMS", "ENV_TERMS", "accumulate", "step_terms"]

ENV_TERMS = (
    "sync_max", "sync_sq", "gap_sum", "gap_sq",  # graph terms over the edges
    "object_to_end", "centroid_gap", "delivered", "failure",
    "peak_force", "peak_grasp", "peak_u", "colliding",
    "mean_sq_ee", "mean_sq_base", "mean_sq_ee_vel", "mean_sq_base_vel", "saturation",
)
"""Names of :func:`step_terms`' per-env outputs, in the order the kernel writes them."""
ACC_TERMS = ("ee_err", "base_err", "ee_vel_err", "base_vel_err", "sync_err", "formation_err",
             "saturation", "peak_force", "peak_grasp", "peak_u")
"""Rows of an episode's float accumulators (:func:`accumulate`): the sums of the team-mean
squared errors, of the graph terms over ``max(2 |E|, 1)``, of the saturation, and the peaks."""
ACC_COUNTS = ("count", "collision_steps", "collision_substeps")
"""Rows of an episode's int accumulators: steps, steps with a collision, colliding substeps."""


@numba.njit(nogil=True, inline="always")
def _env_graph(b, diff, sm, sb, adj, edges, sync_i, out):  # pragma: no cover - compiled
    """Env b's graph terms: ``sync_i[b]`` and ``out[0:4, b]`` (the first four ENV_TERMS), from
    its position errors ``diff`` (2, n, 2) (EEs, bases)."""
    n = sm.shape[1]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            dm = sm[b, i] - sm[b, j]
            db = sb[b, i] - sb[b, j]
            sq = dm * dm + db * db
            if adj[b, i, j]:
                acc += sq
            if edges[b, i, j]:
                out[0, b] = max(out[0, b], max(abs(dm), abs(db)))
                out[1, b] += sq
                for k in range(2):
                    gx = diff[k, j, 0] - diff[k, i, 0]
                    gy = diff[k, j, 1] - diff[k, i, 1]
                    g2 = gx * gx + gy * gy
                    out[2, b] += math.sqrt(g2)
                    out[3, b] += g2
        sync_i[b, i] = acc


def step_terms(own, ref, sigma_ee, sigma_base, adjacency, edges, contacts, internal, actions,
               clipped, weights, force_limit, pose, intact, peak_grasp, ee_off, end, tol,
               sigma_end, terminate_on_collision):
    """Every per-step score term of B envs (n robots) in one pass.

    Parameters
    ----------
    own, ref : sequence of 4 ndarrays (B, n, 2)
        State and reference EE position, base position, EE velocity, base velocity.
    sigma_ee, sigma_base : ndarray (B, n)
        The references' path parameters.
    adjacency, edges : ndarray (B, n, n) of bool
        The communication graph and its edges ``i < j``.
    contacts : sequence of 3 ndarrays (B, n) of bool
        The robot's contact flags (base-obstacle, base-base, arm-obstacle): it collided when
        any is set.
    internal : ndarray (B, n, 2)
        Internal forces, N.
    actions : ndarray (B, n, 4)
        Applied normalised actions; ``clipped`` (B, n) how many components were clipped.
    weights : ndarray (8,)
        Reward weights: tracking, velocity, synchronisation, effort, collision,
        internal_force, delivery, failure (the last two make the terminal term).
    force_limit : float
        Normalises the internal force, N.
    pose : ndarray (B, 3)
        Object poses; ``intact`` (B,) bool; ``peak_grasp`` (B, n) grasp-force norms, N.
    ee_off : ndarray (B, n, 2)
        EE offsets (object frame: the held point is their mean at the pose).
    end : ndarray (B, 2)
        Where the object is delivered; ``tol`` (B,) the tolerance, m; ``sigma_end`` (B,).
    terminate_on_collision : bool

    Returns
    -------
    dict of ndarrays
        ``sq`` (4, B, n) squared errors and ``err`` their square roots, ``collided`` (B, n)
        bool, ``delivered`` and ``terminated`` (B,) bool, ``failure`` (B,) int (the code of
        :data:`~.outcome.FAILURES`), ``sync`` (B, n) each
        agent's synchronisation penalty, ``force`` (B, n) internal-force norms, ``saturation``
        (B, n) the fraction of clipped action components, ``rows`` (7, B, n) reward terms,
        ``rewards`` (B, n) and ``env`` (len(ENV_TERMS), B): rows named by :data:`ENV_TERMS` -- the
        graph terms, object_to_end (m), the held point's gap to the EE centroid (m), delivered
        (0/1), the failure code, the step's largest internal force, grasp force and |action|,
        the number of colliding robots, the team means of the four squared errors and the mean
        fraction of clipped action components.
    """
    B, n = sigma_ee.shape
    out = dict(sq=np.empty((4, B, n)), err=np.empty((4, B, n)), sync=np.empty((B, n)),
               force=np.empty((B, n)), saturation=np.empty((B, n)), rows=np.empty((7, B, n)),
               rewards=np.empty((B, n)), collided=np.empty((B, n), np.bool_),
               delivered=np.empty(B, np.bool_), terminated=np.empty(B, np.bool_),
               failure=np.empty(B, np.int64))
    env = np.zeros((len(ENV_TERMS), B))  # the graph rows accumulate
    c_bo, c_bb, c_ao = contacts
    _step(*own, *ref, sigma_ee, sigma_base, adjacency, edges, c_bo, c_bb, c_ao, internal,
          actions, clipped, weights, float(force_limit), pose, intact, peak_grasp, ee_off, end,
          tol, sigma_end, bool(terminate_on_collision), out["sync"],
          out["sq"], out["err"], out["force"], out["saturation"], out["rows"], out["rewards"],
          env, out["collided"], out["delivered"], out["terminated"], out["failure"])
    out["env"] = env
    return out


def accumulate(env_rows, denom, u_max, substeps, acc, counts) -> None:
    """Add one step's terms to every env's episode accumulators, in place.

    Parameters
    ----------
    env_rows : ndarray (len(ENV_TERMS), B)
        :func:`step_terms`' per-env outputs (its ``env``).
    denom : ndarray (B,)
        ``max(2 |E|, 1)`` of each env's graph.
    u_max : ndarray (B,)
        Command bound, m/s^2 (the peak |u| is kept in m/s^2).
    substeps : ndarray (B,) of int
        The step's substeps with a contact.
    acc : ndarray (len(ACC_TERMS), B)
    counts : ndarray (len(ACC_COUNTS), B) of int
    """
    _accumulate(env_rows, denom, u_max, substeps, acc, counts)


@numba.njit(nogil=True, inline="always")
def _peak(a, v):  # pragma: no cover - compiled
    """np.maximum of two floats (nan if either is)."""
    if a != a or v != v:
        return math.nan
    return a if a >= v else v


@numba.njit(nogil=True)
def _accumulate(env, denom, u_max, substeps, acc, counts):  # pragma: no cover - compiled
    for b in range(env.shape[1]):  # ENV_TERMS rows -> ACC_TERMS rows
        acc[0, b] += env[12, b]
        acc[1, b] += env[13, b]
        acc[2, b] += env[14, b]
        acc[3, b] += env[15, b]
        acc[4, b] += env[1, b] / denom[b]
        acc[5, b] += env[3, b] / denom[b]
        acc[6, b] += env[16, b]
        acc[7, b] = _peak(acc[7, b], env[8, b])
        acc[8, b] = _peak(acc[8, b], env[9, b])
        acc[9, b] = _peak(acc[9, b], env[10, b] * u_max[b])
        counts[0, b] += 1
        counts[1, b] += env[11, b] > 0
        counts[2, b] += substeps[b]


@numba.njit(nogil=True)
def _step(xm, xb, vm, vb, rxm, rxb, rvm, rvb, sm, sb, adj, edges, c_bo, c_bb, c_ao, internal,
          actions, clipped, w, flimit, pose, intact, peak_grasp, ee_off, end, tol, sigma_end,
          term_col, sync_i, sq, err, force, sat, rows, rewards, env, collided, delivered_out,
          terminated, failure_out):  # pragma: no cover - compiled
    B, n = sm.shape
    diff = np.empty((2, n, 2))  # one env's position errors at a time
    for b in range(B):
        for i in range(n):
            collided[b, i] = c_bo[b, i] or c_bb[b, i] or c_ao[b, i]
            for k in range(4):
                if k == 0:
                    dx, dy = rxm[b, i, 0] - xm[b, i, 0], rxm[b, i, 1] - xm[b, i, 1]
                elif k == 1:
                    dx, dy = rxb[b, i, 0] - xb[b, i, 0], rxb[b, i, 1] - xb[b, i, 1]
                elif k == 2:
                    dx, dy = rvm[b, i, 0] - vm[b, i, 0], rvm[b, i, 1] - vm[b, i, 1]
                else:
                    dx, dy = rvb[b, i, 0] - vb[b, i, 0], rvb[b, i, 1] - vb[b, i, 1]
                if k < 2:
                    diff[k, i, 0], diff[k, i, 1] = dx, dy
                sq[k, b, i] = dx * dx + dy * dy
                err[k, b, i] = math.sqrt(sq[k, b, i])
        _env_graph(b, diff, sm, sb, adj, edges, sync_i, env)
        # the object's state: held point, distance to the end, delivery and failure
        c, s = math.cos(pose[b, 2]), math.sin(pose[b, 2])
        hx = hy = mx = my = 0.0
        done = True
        for i in range(n):
            hx += c * ee_off[b, i, 0] - s * ee_off[b, i, 1] + pose[b, 0]
            hy += s * ee_off[b, i, 0] + c * ee_off[b, i, 1] + pose[b, 1]
            mx += xm[b, i, 0]
            my += xm[b, i, 1]
            done = done and sm[b, i] >= sigma_end[b]
        ex, ey = pose[b, 0] - end[b, 0], pose[b, 1] - end[b, 1]
        to_end = math.sqrt(ex * ex + ey * ey)  # (math.hypot costs ~20 ns a call)
        delivered = intact[b] and to_end <= tol[b] and done
        hits = 0
        for i in range(n):
            hits += collided[b, i]
        failure = 0 if intact[b] else 1
        if term_col and failure == 0 and hits > 0:
            failure = 2
        terminal = w[6] * delivered - w[7] * (failure > 0)
        top_f = top_g = top_u = clip_sum = 0.0
        e0 = e1 = e2 = e3 = 0.0
        for i in range(n):
            e0 += sq[0, b, i]
            e1 += sq[1, b, i]
            e2 += sq[2, b, i]
            e3 += sq[3, b, i]
            sat[b, i] = clipped[b, i] / actions.shape[2]
            clip_sum += sat[b, i]
            fx, fy = internal[b, i, 0], internal[b, i, 1]
            f = math.sqrt(fx * fx + fy * fy)
            force[b, i] = f
            eff = 0.0
            for k in range(4):
                a = actions[b, i, k]
                eff += a * a
                top_u = max(top_u, abs(a))
            r0 = (sq[0, b, i] + sq[1, b, i]) * -w[0]
            r1 = (sq[2, b, i] + sq[3, b, i]) * -w[1]
            r2 = sync_i[b, i] * -w[2]
            r3 = eff * -w[3]
            r4 = collided[b, i] * -w[4]
            r5 = (f / flimit) ** 2 * -w[5]
            rows[0, b, i], rows[1, b, i], rows[2, b, i], rows[3, b, i] = r0, r1, r2, r3
            rows[4, b, i], rows[5, b, i], rows[6, b, i] = r4, r5, terminal
            rewards[b, i] = r0 + r1 + r2 + r3 + r4 + r5 + terminal
            top_f = max(top_f, f)
            top_g = max(top_g, peak_grasp[b, i])
        env[4, b] = to_end  # ENV_TERMS order
        gx, gy = hx / n - mx / n, hy / n - my / n
        env[5, b] = math.sqrt(gx * gx + gy * gy)
        env[6, b], env[7, b] = delivered, failure
        delivered_out[b], failure_out[b] = delivered, failure
        terminated[b] = delivered or failure > 0
        env[8, b], env[9, b], env[10, b], env[11, b] = top_f, top_g, top_u, hits
        env[12, b], env[13, b], env[14, b], env[15, b] = e0 / n, e1 / n, e2 / n, e3 / n
        env[16, b] = clip_sum / n
