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


def reach_flags(ee_pos, base_pos, ee_vel, base_vel, u_task, u_null, dist_pos, samples, reach_sq,
                max_reach_sq):
    """Which robots left the arm's well-conditioned reach, or its maximal reach, in a period.

    Parameters
    ----------
    ee_pos, base_pos, ee_vel, base_vel : ndarray (B, n, 2)
        X_m, X_b (m) and their velocities (m/s) at the start.
    u_task, u_null : ndarray (B, n, 2)
        The period's commands u_m, u_nb, m/s^2.
    dist_pos : (ndarray (L, S, 2), ndarray (L,) of int) or None
        The disturbance's position integral at the samples (m) of the L envs it reaches in
        the period and their indices (the others': none), or None.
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
    B, n = np.shape(ee_pos)[:2]
    flag = np.empty((B, n), dtype=np.bool_)
    out = np.empty((B, n), dtype=np.bool_)
    f = np.ascontiguousarray
    dist, live = (_NONE, _NO_ENVS) if dist_pos is None else dist_pos
    _kernel(f(ee_pos, float), f(base_pos, float), f(ee_vel, float), f(base_vel, float),
            f(u_task, float), f(u_null, float), dist, live, f(samples, float), float(reach_sq[0]),
            float(reach_sq[1]), float(max_reach_sq), flag, out)
    return flag, out


_NONE, _NO_ENVS = np.zeros((0, 0, 2)), np.zeros(0, dtype=np.int64)  # (C-contiguous, as a
# period's: one compilation)


@numba.njit(nogil=True)
def _kernel(x_m, x_b, v_m, v_b, u_m, u_b, dist, live, samples, lo, hi, top, flag, out
            ):  # pragma: no cover - compiled
    B, n = x_m.shape[0], x_m.shape[1]
    N = B * n
    # the samples are the outer loop and the robots the inner one (vectorised, on copies in
    # structure-of-arrays form): the smallest and largest squared distance of every robot over
    # the samples decide both flags
    px, py, vx, vy = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    ax, ay = np.empty(N), np.empty(N)
    for b in range(B):
        for i in range(n):
            m = b * n + i
            px[m], py[m] = x_m[b, i, 0] - x_b[b, i, 0], x_m[b, i, 1] - x_b[b, i, 1]
            vx[m], vy[m] = v_m[b, i, 0] - v_b[b, i, 0], v_m[b, i, 1] - v_b[b, i, 1]
            ax[m], ay[m] = u_m[b, i, 0] - u_b[b, i, 0], u_m[b, i, 1] - u_b[b, i, 1]
    smallest, largest = np.full(N, np.inf), np.full(N, -np.inf)
    any_live = live.shape[0] > 0
    dx, dy = np.zeros(N), np.zeros(N)  # (zero for the envs the disturbance does not reach)
    for j in range(samples.shape[0]):
        s = samples[j]
        h = s * s / 2.0
        for k in range(live.shape[0]):  # the disturbance's offset of its envs at this sample
            b = live[k]
            for i in range(n):
                dx[b * n + i], dy[b * n + i] = dist[k, j, 0], dist[k, j, 1]
        for m in range(N):
            x = px[m] + vx[m] * s + ax[m] * h
            y = py[m] + vy[m] * s + ay[m] * h
            if any_live:  # (+0: the squared distance below is that of no offset)
                x += dx[m]
                y += dy[m]
            d2 = x * x + y * y
            smallest[m] = d2 if d2 < smallest[m] else smallest[m]
            largest[m] = d2 if d2 > largest[m] else largest[m]
    for b in range(B):
        for i in range(n):
            m = b * n + i
            flag[b, i] = smallest[m] < lo or largest[m] > hi
            out[b, i] = largest[m] > top
