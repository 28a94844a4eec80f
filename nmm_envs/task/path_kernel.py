"""Eq. 27's clipped path-parameter increment as compiled code (numba): the one home of the formula.

``increment = clip(nominal - gamma Z dl, min_rate nominal, max_rate nominal)`` with
``Z dl = w_pos t . dl[:2] + w_vel t . dl[2:]`` and ``t = (cos phi, sin phi)``
(:func:`~.virtual_structure.path_increment` is its array form; :func:`advance_sigmas` is the
env's batched update of both structures' path parameters).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["advance_sigmas", "increment_point", "increments"]


@numba.njit(nogil=True, inline="always")
def increment_point(c, s, d0, d1, d2, d3, nominal, gamma, w_pos, w_vel, min_rate, max_rate
                    ):  # pragma: no cover - compiled
    """(increment, clipped) of one node from cos/sin of its tangent angle and its error dl."""
    proj = w_pos * (c * d0 + s * d1) + w_vel * (c * d2 + s * d3)
    raw = nominal - gamma * proj
    lo, hi = min_rate * nominal, max_rate * nominal
    return min(max(raw, lo), hi), (raw < lo) or (raw > hi)


@numba.njit(nogil=True)
def _loop(dl, phi, nominal, gamma, w_pos, w_vel, min_rate, max_rate, inc, clipped
          ):  # pragma: no cover - compiled
    for i in range(phi.shape[0]):
        inc[i], clipped[i] = increment_point(
            math.cos(phi[i]), math.sin(phi[i]), dl[i, 0], dl[i, 1], dl[i, 2], dl[i, 3],
            nominal[i], gamma[i], w_pos[i], w_vel[i], min_rate, max_rate)


def increments(dl, phi, nominal, gamma, w_pos, w_vel, min_rate, max_rate):
    """The increment (...,) and clip mask (...,) for ``dl`` (..., 4), the rest broadcasting."""
    dl = np.asarray(dl, dtype=np.float64)
    shape = np.broadcast_shapes(dl.shape[:-1], np.shape(phi), np.shape(nominal),
                                np.shape(gamma), np.shape(w_pos), np.shape(w_vel))
    m = int(np.prod(shape))

    def flat(a, tail=()):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float64), shape + tail)
                                    ).reshape((m,) + tail)

    inc, clipped = np.empty(m), np.empty(m, dtype=np.bool_)
    _loop(flat(dl, (4,)), flat(phi), flat(nominal), flat(gamma), flat(w_pos), flat(w_vel),
          float(min_rate), float(max_rate), inc, clipped)
    return inc.reshape(shape), clipped.reshape(shape)


def advance_sigmas(sigma, end, T, nominal, gamma, w_pos, w_vel, nodes, robots, tangent):
    """The env's eq. 27 step for both structures: new sigmas and their rates.

    Parameters
    ----------
    sigma : ndarray (B, 2, n)
        Path parameters of the EE (0) and base (1) nodes; capped at ``end`` (B,).
    T : float
        Control period, s.
    nominal, gamma, w_pos, w_vel : ndarray (B,)
        ``T v_s``, the gain and the weights of each env (bounds: 0 and 2 nominal).
    nodes, robots : sequence of 4 ndarrays (B, n, 2)
        Reference and state: EE position, base position, EE velocity, base velocity.
    tangent : sequence of 2 ndarrays (B, n, 2)
        The EE and base nodes' unit tangents ``(cos phi, sin phi)``.

    Returns
    -------
    sigma, rate : ndarray (B, 2, n)
        ``min(sigma + increment, end)`` and ``(new - old) / T`` (1/s).
    """
    new, rate = np.empty_like(sigma), np.empty_like(sigma)
    _advance(sigma, end, float(T), nominal, gamma, w_pos, w_vel, *nodes, *robots, *tangent, new,
             rate)
    return new, rate


@numba.njit(nogil=True)
def _advance(sigma, end, T, nominal, gamma, w_pos, w_vel, nm, nb, nvm, nvb, xm, xb, vm, vb,
             tm, tb, new, rate):  # pragma: no cover - compiled
    B, _, n = sigma.shape
    for b in range(B):
        for st in range(2):
            for i in range(n):
                if st == 0:
                    c, s = tm[b, i, 0], tm[b, i, 1]
                    d0, d1 = nm[b, i, 0] - xm[b, i, 0], nm[b, i, 1] - xm[b, i, 1]
                    d2, d3 = nvm[b, i, 0] - vm[b, i, 0], nvm[b, i, 1] - vm[b, i, 1]
                else:
                    c, s = tb[b, i, 0], tb[b, i, 1]
                    d0, d1 = nb[b, i, 0] - xb[b, i, 0], nb[b, i, 1] - xb[b, i, 1]
                    d2, d3 = nvb[b, i, 0] - vb[b, i, 0], nvb[b, i, 1] - vb[b, i, 1]
                inc, _ = increment_point(c, s, d0, d1, d2, d3,
                                         nominal[b], gamma[b], w_pos[b], w_vel[b], 0.0, 2.0)
                old = sigma[b, st, i]
                s = min(old + inc, end[b])
                new[b, st, i] = s
                rate[b, st, i] = (s - old) / T
