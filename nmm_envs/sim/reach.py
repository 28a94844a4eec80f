"""The ideal world's arm-reach check over one control period (a compiled loop, numba).

Within a period both outputs move quadratically in time, so the EE-to-shoulder vector at the
sub-step samples ``s_j = j T / S`` (j = 1 .. S) is
``rel(s) = (X_m - X_b) + (V_m - V_b) s + (u_m - u_nb) s^2 / 2 + w(s)``, with ``w`` the
disturbance's position integral (zero without one).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["reach_flags"]


def reach_flags(rel0, rel_vel, rel_acc, dist_pos, samples, reach_sq, max_reach_sq):
    """Which robots left the arm's well-conditioned reach, or its maximal reach, in a period.

    Parameters
    ----------
    rel0, rel_vel, rel_acc : ndarray (B, n, 2)
        ``X_m - X_b`` (m), ``V_m - V_b`` (m/s) and ``u_m - u_nb`` (m/s^2) at the start.
    dist_pos : ndarray (S, B, 2) or None
        The disturbance's position integral at the samples (m), or None.
    samples : ndarray (S,)
        Sample times s_j in the period, s.
    reach_sq : (float, float)
        Squared bounds of the well-conditioned reach, m^2.
    max_reach_sq : float
        Squared maximal reach, m^2.

    Returns
    -------
    flag, out : ndarray (B, n) of bool
        Outside ``reach_sq`` at any sample; beyond the maximal reach at any sample.
    """
    B, n = rel0.shape[:2]
    flag = np.zeros((B, n), dtype=np.bool_)
    out = np.zeros((B, n), dtype=np.bool_)
    dist = np.zeros((0, B, 2)) if dist_pos is None else np.ascontiguousarray(dist_pos, float)
    _kernel(np.ascontiguousarray(rel0, float), np.ascontiguousarray(rel_vel, float),
            np.ascontiguousarray(rel_acc, float), dist, np.ascontiguousarray(samples, float),
            float(reach_sq[0]), float(reach_sq[1]), float(max_reach_sq), flag, out)
    return flag, out


@numba.njit(nogil=True)
def _kernel(rel0, rel_vel, rel_acc, dist, samples, lo, hi, top, flag, out
            ):  # pragma: no cover - compiled
    B, n = rel0.shape[0], rel0.shape[1]
    live = dist.shape[0] > 0
    for b in range(B):
        for i in range(n):
            f = False
            o = False
            for j in range(samples.shape[0]):
                s = samples[j]
                h = s * s / 2.0
                x = rel0[b, i, 0] + rel_vel[b, i, 0] * s + rel_acc[b, i, 0] * h
                y = rel0[b, i, 1] + rel_vel[b, i, 1] * s + rel_acc[b, i, 1] * h
                if live:
                    x += dist[j, b, 0]
                    y += dist[j, b, 1]
                d2 = x * x + y * y
                f = f or d2 < lo or d2 > hi
                o = o or d2 > top
            flag[b, i] = f
            out[b, i] = o
