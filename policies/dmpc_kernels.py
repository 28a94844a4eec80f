r"""Compiled per-row kernels of the distributed MPC: the QP build and the sent predictions.

:mod:`policies.dmpc` imports this module on its first step (``numba`` is imported then, and
each kernel is compiled on its first call, in about a second; nothing is cached on disk). Each
kernel is one loop over the rows ``(env, agent, space)`` of a batch that does, per row, what
:class:`~policies.dmpc.DistributedMPC` documents (its module docstring has the formulas); a
row reads only its own observation row and the messages routed to it along the adjacency.

Shapes: ``E`` envs, ``n`` agents, 2 spaces (0 task: the EE, 1 null: the base point), horizon
``M``, ``nu = 2N`` inputs, ``mc`` constraint rows (``nu``, plus ``4M`` with error bounds).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["build_qps", "messages"]


@numba.njit(nogil=True)
def build_qps(obs, fields, trows, z_tab, pi_tab, msg, has_msg, adj, slot_adj, deg, S_xv, SuQ2,
              lower, upper, steps, v_s, W):
    """The QPs of every row from the observations, the rounded tangents and the messages.

    Parameters
    ----------
    obs : ndarray (E, n, size)
        The observations (C-contiguous).
    fields : ndarray (2, 6) of int
        Per space (task, null), offsets in an observation row of: the own EE / base point
        velocity (2, m/s); the reference preview now and ahead minus own position ((H + 1, 2)
        row-major, H >= M, m); its velocities (same, m/s); the own path parameter; the first
        neighbour slot's path parameter; the stride between neighbour slots (slot ``j`` of
        agent ``i`` describes the ``j``-th other robot in index order).
    trows : ndarray (E, n, 2) of int
        Rows of ``z_tab`` / ``pi_tab`` (the rounded tangent of each row).
    z_tab : ndarray (R, 4)
        ``gamma [w_pos t', w_vel t']`` per tangent row.
    pi_tab : ndarray (R, M + 1, nu)
        ``Pi = S_l S_u`` per tangent row.
    msg : ndarray (E, n, 2, M + 1)
        Each agent's last sent ``sigma(k .. k+M | k-1)``.
    has_msg : ndarray (E,) of bool
        Whether the env's agents have sent one (else neighbours advance at ``v_s``).
    adj : ndarray (n, n) of float
        Adjacency (1 neighbour, 0 not).
    slot_adj : ndarray (n, n - 1) of float
        Adjacency per neighbour slot.
    deg : ndarray (n,) of int
        Neighbour counts.
    S_xv : ndarray (4M, 2)
        Free response per unit own velocity.
    SuQ2 : ndarray (2, nu, 4M)
        ``2 S_u' Qbar`` per space.
    lower, upper : ndarray (mc,)
        Bounds on ``A u`` before the free response is subtracted from the state rows.
    steps : ndarray (M + 1,)
        ``T j``, ``j = 1 .. M + 1``, s.
    v_s, W : float
        Nominal path speed and synchronisation weight.

    Returns
    -------
    l_free : ndarray (E, n, 2, 4M)
        Free error response ``l(k+1) .. l(k+M)``.
    s0 : ndarray (E, n, 2, M + 1)
        Free path-parameter response ``sigma(k+1) .. sigma(k+M+1)``.
    c : ndarray (2nE, nu)
        Linear costs, rows env-major then agent-major then space.
    lo, hi : ndarray (2nE, mc)
        Bounds on ``A u``.
    """
    E, n = obs.shape[0], obs.shape[1]
    M4, nu, mc = S_xv.shape[0], SuQ2.shape[1], lower.shape[0]
    M = M4 // 4
    K = 2 * n * E
    l_free = np.empty((E, n, 2, M4))
    s0 = np.empty((E, n, 2, M + 1))
    c = np.empty((K, nu))
    lo = np.empty((K, mc))
    hi = np.empty((K, mc))
    l0 = np.empty(4)
    gap = np.empty(M)
    two_w = 2.0 * W
    for e in range(E):
        for i in range(n):
            row = obs[e, i]
            for s in range(2):
                k = (e * n + i) * 2 + s
                f_vel, f_pos, f_rvel, f_sig, f_nb, nb_stride = fields[s]
                v0, v1 = row[f_vel], row[f_vel + 1]
                lf = l_free[e, i, s]
                for m in range(M):
                    p, q = f_pos + 2 * (m + 1), f_rvel + 2 * (m + 1)
                    r = 4 * m
                    lf[r] = (v0 * S_xv[r, 0] + v1 * S_xv[r, 1]) - row[p]
                    lf[r + 1] = (v0 * S_xv[r + 1, 0] + v1 * S_xv[r + 1, 1]) - row[p + 1]
                    lf[r + 2] = (v0 * S_xv[r + 2, 0] + v1 * S_xv[r + 2, 1]) - row[q]
                    lf[r + 3] = (v0 * S_xv[r + 3, 0] + v1 * S_xv[r + 3, 1]) - row[q + 1]
                # path-parameter free response: sigma + z'l(k) + v_s T j + z' sum l(k+1 ..)
                z = z_tab[trows[e, i, s]]
                l0[0], l0[1] = -row[f_pos], -row[f_pos + 1]
                l0[2], l0[3] = v0 - row[f_rvel], v1 - row[f_rvel + 1]
                base = row[f_sig] + (z[0] * l0[0] + z[1] * l0[1] + z[2] * l0[2] + z[3] * l0[3])
                cum = 0.0
                for m in range(M + 1):
                    s0[e, i, s, m] = cum + (base + v_s * steps[m])
                    if m < M:
                        r = 4 * m
                        cum += (z[0] * lf[r] + z[1] * lf[r + 1] + z[2] * lf[r + 2]
                                + z[3] * lf[r + 3])
                # the neighbours' predicted sigma(k+1 .. k+M), summed; the gap to deg * s0
                now = 0.0
                for j in range(n - 1):
                    now += slot_adj[i, j] * row[f_nb + j * nb_stride]
                for m in range(M):
                    if has_msg[e]:
                        via = 0.0
                        for j in range(n):
                            via += adj[i, j] * (msg[e, j, s, m + 1] - msg[e, j, s, 0])
                        pred = via + now
                    else:
                        pred = now + deg[i] * (v_s * steps[m])
                    gap[m] = deg[i] * s0[e, i, s, m] - pred
                # c = 2 W Pi' gap + 2 S_u' Qbar l_free
                pi = pi_tab[trows[e, i, s]]
                for u in range(nu):
                    acc = 0.0
                    for m in range(M):
                        acc += pi[m, u] * gap[m]
                    acc *= two_w
                    for r in range(M4):
                        acc += SuQ2[s, u, r] * lf[r]
                    c[k, u] = acc
                for r in range(nu):
                    lo[k, r] = lower[r]
                    hi[k, r] = upper[r]
                for r in range(mc - nu):
                    lo[k, nu + r] = lower[nu + r] - lf[r]
                    hi[k, nu + r] = upper[nu + r] - lf[r]
    return l_free, s0, c, lo, hi


@numba.njit(nogil=True)
def messages(s0, trows, pi_tab, U):
    """Each row's predicted path parameters ``s0 + Pi u_bar``, (E, n, 2, M + 1).

    Parameters
    ----------
    s0 : ndarray (E, n, 2, M + 1)
    trows : ndarray (E, n, 2) of int
    pi_tab : ndarray (R, M + 1, nu)
    U : ndarray (E, n, 2, nu)
        The plans, m/s^2.
    """
    E, n, _, J = s0.shape
    nu = U.shape[-1]
    out = np.empty_like(s0)
    for e in range(E):
        for i in range(n):
            for s in range(2):
                pi = pi_tab[trows[e, i, s]]
                for m in range(J):
                    acc = 0.0
                    for u in range(nu):
                        acc += pi[m, u] * U[e, i, s, u]
                    out[e, i, s, m] = s0[e, i, s, m] + acc
    return out
