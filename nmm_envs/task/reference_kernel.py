"""A batch's served references in compiled passes (numba): eq. 26's formation schedule, and the
baseline state and eq. 23's nodes of every served step.

For batches whose baselines are data (:mod:`.baseline_kernel`), every node of both structures
(EE: rigid, base: uniformly scaled) at the current step and the H preview steps is computed
point by point -- the preview sigma ``min(sigma + j T v_s, sigma_end)``, the baseline state
there (:func:`~.baseline_kernel.state_point`) and the node formulas
(:func:`~.node_kernel.node_point`) -- without intermediate baseline arrays. The rates are the
ones :mod:`.transport` documents: the current row's actual sigma_dot, ``v_s`` in the preview
rows below the end and 0 from there on; sigma_ddot and Yddot are 0. The step's pass
(``full=False``) writes the preview's positions and velocities only; the rest of the preview
comes from a full pass when first read (:class:`~.outcome.PreviewState`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .baseline_kernel import POLYLINE, SINE, kernel_args, state_point
from .node_kernel import node_point

__all__ = ["count_sequence", "formation_schedule", "next_count", "served_references"]


def served_references(kind, which, params, sigma, step, end, rate, v_s, ee_off, base_off,
                      scales, scale_rates, full: bool = True, tangent_out=None):
    """Sigmas, tangent angles and nodes of both structures now and H steps ahead.

    Parameters
    ----------
    kind, which, params
        The batch's compiled baselines (:func:`~.baseline_kernel.baseline_states`).
    sigma, rate : ndarray (R, 2, n)
        Path parameters of the EE (0) and base (1) nodes and their current rates (1/s).
    step, end, v_s : ndarray (R,)
        ``T v_s`` (sigma per step), ``sigma_end`` and ``v_s`` (1/s) of each env.
    ee_off, base_off : ndarray (R, n, 2)
        Node offsets, m.
    scales, scale_rates : ndarray (R, H + 1)
        The base formation's uniform scale and its rate (1/s) at each served step.
    full : bool, optional
        False: the preview steps (1 .. H) get their positions and velocities only; their
        sigmas, tangent angles, accelerations and dGamma/dsigma are left unset (garbage), for
        a caller that computes them later with ``full=True`` if they are read.
    tangent_out : ndarray (R, 2, n, 2), optional
        Receives the current nodes' unit tangents ``(cos phi, sin phi)`` (the same values the
        node formulas use).

    Returns
    -------
    sig, phi : ndarray (R, 2, H + 1, n)
    nodes : ndarray (4, R, 2, H + 1, n, 2)
        Position (m), velocity (m/s), acceleration (m/s^2) and dGamma/dsigma.

    Raises
    ------
    ValueError
        If a baseline's velocity vanishes at a served sigma.
    """
    f = np.ascontiguousarray
    R, _, n = np.shape(sigma)
    M = np.shape(scales)[1]
    sig, phi = np.empty((R, 2, M, n)), np.empty((R, 2, M, n))
    nodes = np.empty((4, R, 2, M, n, 2))
    tangent = np.empty((R, 2, n, 2)) if tangent_out is None else tangent_out
    if (tangent.shape != (R, 2, n, 2) or tangent.dtype != np.float64
            or not tangent.flags.c_contiguous):
        raise ValueError(f"tangent_out must be a C-contiguous float64 array of shape "
                         f"{(R, 2, n, 2)}")
    bad = _SERVED[kind](f(which, np.int64), *kernel_args(kind, params), f(sigma, np.float64),
                  f(step, np.float64), f(end, np.float64), f(rate, np.float64),
                  f(v_s, np.float64), f(ee_off, np.float64), f(base_off, np.float64),
                  f(scales, np.float64), f(scale_rates, np.float64), bool(full), sig, phi,
                  nodes, tangent)
    if bad:
        raise ValueError("baseline velocity vanishes: tangent angle undefined")
    return sig, phi, nodes


def formation_schedule(count, near, L, a, b, T: float):
    """The base formation's uniform scale and its rate at the served steps (eq. 26's schedule).

    The transform's count steps up (to at most ``L``) at every step with a detection and down
    (to at least 0) at every other: ``c_0 = count``, ``c_{j+1} = min(c_j + 1, L)`` if
    ``near[:, j]`` else ``max(c_j - 1, 0)``; the scale is ``Y_j = a (1 - b clip(c_j, 0, L) / L)``
    and its rate ``(Y_{j+1} - Y_j) / T``.

    Parameters
    ----------
    count : ndarray (R,) of int
        The transform's count now.
    near : ndarray (R, H + 1) of bool
        Detections at the served steps.
    L, a, b : ndarray (R,)
        The transform's steps to the full shrink, its scale and its shrink fraction.
    T : float
        Control period, s.

    Returns
    -------
    scales, rates : ndarray (R, H + 1)
        Y (1) and dY/dt (1/s) at steps k .. k + H.
    following : ndarray (R,) of int
        The count at step k + 1 (``c_1``).
    """
    R, M = np.shape(near)
    scales, rates = np.empty((R, M)), np.empty((R, M))
    following = np.empty(R, dtype=np.int64)
    f = np.ascontiguousarray
    _schedule(f(count, np.int64), f(near, np.bool_), f(L, np.float64), f(a, np.float64),
              f(b, np.float64), float(T), scales, rates, following)
    return scales, rates, following


@numba.njit(nogil=True)
def next_count(c, near, L):  # pragma: no cover - compiled
    """Eq. 26's count transition: ``min(c + 1, L)`` after a detection (``near``), else
    ``max(c - 1, 0)``."""
    return min(c + 1, L) if near else max(c - 1, 0)


@numba.njit(nogil=True)
def count_sequence(count, near, L):  # pragma: no cover - compiled
    """The counts (J + 1,) of int from ``count`` through the detections ``near`` (J,) bool."""
    out = np.empty(near.shape[0] + 1, dtype=np.int64)
    out[0] = count
    for j in range(near.shape[0]):
        out[j + 1] = next_count(out[j], near[j], L)
    return out


@numba.njit(nogil=True, inline="always")
def _scale_at(c, a, b, L):  # pragma: no cover - compiled
    """``a (1 - b clip(c, 0, L) / L)``."""
    return a * (1.0 - b * min(max(float(c), 0.0), L) / L)


@numba.njit(nogil=True, error_model="numpy")
def _schedule(count, near, L, a, b, T, scales, rates, following):  # pragma: no cover - compiled
    R, M = near.shape
    for r in range(R):
        c = count[r]
        prev = _scale_at(c, a[r], b[r], L[r])
        for j in range(M):
            c = int(next_count(c, near[r, j], L[r]))
            if j == 0:
                following[r] = c
            y = _scale_at(c, a[r], b[r], L[r])
            scales[r, j], rates[r, j] = prev, (y - prev) / T
            prev = y


def _served_for(kind: int):
    """The pass compiled for one baseline kind (a constant inside it, as in
    :mod:`.baseline_kernel`)."""

    @numba.njit(nogil=True, error_model="numpy")
    def served(which, sine, s0, p0, v0, cs, w, dv, theta, sigma, step, end, rate, v_s, ee_off,
               base_off, scales, srates, full, sig, phi, out, tangent
               ):  # pragma: no cover - compiled
        R, _, M, n = sig.shape
        bad = 0
        a0 = a1 = b0 = b1 = c0 = c1 = ang = ra = rb = sq = 0.0
        c = s = 0.0
        for r in range(R):
            e = which[r]
            last = math.nan
            for j in range(M):  # steps outer: equal EE and base sigmas share one state
                for st in range(2):
                    off = ee_off if st == 0 else base_off
                    y, yd = (1.0, 0.0) if st == 0 else (scales[r, j], srates[r, j])
                    for i in range(n):
                        x = min(sigma[r, st, i] + float(j) * step[r], end[r])
                        if x != last:  # a repeated sigma keeps the previous point's state
                            last = x
                            a0, a1, b0, b1, c0, c1, ang, ra, rb, sq = state_point(
                                kind, x, e, sine, s0, p0, v0, cs, w, dv, theta,
                                full or j == 0)  # the angle only where it is written
                            bad += sq <= 1e-24
                            # cos / sin of the tangent angle: the unit tangent (no trigonometry)
                            inv = 1.0 / math.sqrt(sq)
                            c, s = b0 * inv, b1 * inv
                        if j == 0:
                            v = rate[r, st, i]
                        else:
                            v = v_s[r] if x < end[r] else 0.0
                        lx, ly = off[r, i, 0], off[r, i, 1]
                        px, py, vx, vy, ax, ay, gx, gy = node_point(
                            c, s, ra, rb, v, 0.0, y * lx, y * ly, yd * lx, yd * ly, 0.0, 0.0,
                            a0, a1, b0, b1, c0, c1)
                        out[0, r, st, j, i, 0], out[0, r, st, j, i, 1] = px, py
                        out[1, r, st, j, i, 0], out[1, r, st, j, i, 1] = vx, vy
                        if j == 0:
                            tangent[r, st, i, 0], tangent[r, st, i, 1] = c, s
                        if full or j == 0:
                            sig[r, st, j, i], phi[r, st, j, i] = x, ang
                            out[2, r, st, j, i, 0], out[2, r, st, j, i, 1] = ax, ay
                            out[3, r, st, j, i, 0], out[3, r, st, j, i, 1] = gx, gy
        return bad

    return served


_SERVED = {k: _served_for(k) for k in (SINE, POLYLINE)}
