"""The graph (pairwise) terms of the transport task's score, as one compiled loop (numba).

For every env and every pair of robots: the path-parameter differences
``dsm = sigma_ee,i - sigma_ee,j`` and ``dsb`` (bases), each agent's synchronisation penalty
``sum_j a_ij (dsm^2 + dsb^2)``, and over the graph's edges ``i < j`` the largest
``max(|dsm|, |dsb|)``, the sum of ``dsm^2 + dsb^2``, and the formation gaps
``|e_j - e_i|`` of the position errors ``e = reference - position`` (EEs and bases), summed
and summed squared. :meth:`~.transport.TransportTask._score` owns what they mean.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["graph_terms"]


def graph_terms(diff, sigma_ee, sigma_base, adjacency, edges):
    """The pairwise score terms of B envs.

    Parameters
    ----------
    diff : ndarray (B, k >= 2, n, 2)
        Reference minus state; rows 0 and 1 are the EE and base position errors, m.
    sigma_ee, sigma_base : ndarray (B, n)
        Path parameters.
    adjacency : ndarray (B, n, n) of bool
        The communication graph.
    edges : ndarray (B, n, n) of bool
        Its edges ``i < j``.

    Returns
    -------
    sync_i : ndarray (B, n)
        ``sum_j a_ij (dsm^2 + dsb^2)``.
    sync_max, sync_sq, gap_sum, gap_sq : ndarray (B,)
        Over the edges: the largest ``max(|dsm|, |dsb|)`` (0 without edges), the sum of
        ``dsm^2 + dsb^2``, the sum of the formation gaps (m) and of their squares (m^2).
    """
    B, n = sigma_ee.shape
    sync_i = np.zeros((B, n))
    out = np.zeros((4, B))
    _kernel(np.ascontiguousarray(diff, np.float64), np.ascontiguousarray(sigma_ee, np.float64),
            np.ascontiguousarray(sigma_base, np.float64),
            np.ascontiguousarray(adjacency, np.bool_), np.ascontiguousarray(edges, np.bool_),
            sync_i, out)
    return sync_i, out[0], out[1], out[2], out[3]


@numba.njit(nogil=True)
def _kernel(diff, sm, sb, adj, edges, sync_i, out):  # pragma: no cover - compiled
    B, n = sm.shape
    for b in range(B):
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
                        gx = diff[b, k, j, 0] - diff[b, k, i, 0]
                        gy = diff[b, k, j, 1] - diff[b, k, i, 1]
                        g2 = gx * gx + gy * gy
                        out[2, b] += math.sqrt(g2)
                        out[3, b] += g2
            sync_i[b, i] = acc
