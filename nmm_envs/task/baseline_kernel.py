"""Baseline states in one compiled pass (numba): the one home of the tangent-angle derivatives.

For the baselines whose formulas are data (:class:`~.baseline.SineBaseline`, the smoothed
polylines of :class:`~.baseline.PiecewiseLinearBaseline` through :mod:`.ramp_kernel`) the whole
:class:`~.baseline.BaselineState` -- X_r0, X', X'', the tangent angle and its two sigma
derivatives -- is computed point by point in one loop, for E parameter sets at once (row r of
the sigmas uses parameter set ``which[r]``: one set shared by a batch, or one per env).

Tangent derivatives (:func:`tangent_rates`), from X', X'', X''' with ``|X'|^2 = sq``::

    phi'  = (X' x X'') / sq
    phi'' = (X' x X''') / sq - 2 (X' x X'') (X' . X'') / sq^2

Tangent angle: ``atan2(y', x')`` for sine baselines; for polylines the unwrapped segment
heading ``theta_k`` of the segment the sigma lies on plus the wrapped difference to ``atan2``
(continuous through the smoothed corners).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .ramp_kernel import ramp_point

__all__ = ["POLYLINE", "SINE", "baseline_states", "kernel_args", "sine_params", "sine_terms",
           "speed_bound", "state_point", "tangent_rates", "tangent_rates_array"]

SINE, POLYLINE = 0, 1
"""Kinds of compiled baselines (the first argument of :func:`baseline_states`)."""

_PI, _TWO_PI = math.pi, 2.0 * math.pi


@numba.njit(nogil=True, inline="always")
def tangent_rates(x1x, x1y, x2x, x2y, x3x, x3y):  # pragma: no cover - compiled
    """(phi', phi'', |X'|^2) from the first three derivatives of X_r0 (scalars)."""
    sq = x1x * x1x + x1y * x1y
    inv = 1.0 / sq
    c12 = x1x * x2y - x1y * x2x
    dot12 = x1x * x2x + x1y * x2y
    c13 = x1x * x3y - x1y * x3x
    dphi = c12 * inv
    return dphi, c13 * inv - 2.0 * dphi * dot12 * inv, sq


@numba.njit(nogil=True, error_model="numpy")  # 0/0 gives nan: flagged, then raised
def _rates_loop(x1, x2, x3, dphi, ddphi):  # pragma: no cover - compiled
    bad = 0
    for i in range(dphi.shape[0]):
        a, b, sq = tangent_rates(x1[i, 0], x1[i, 1], x2[i, 0], x2[i, 1], x3[i, 0], x3[i, 1])
        dphi[i], ddphi[i] = a, b
        bad += sq <= 1e-24
    return bad


def tangent_rates_array(x1, x2, x3):
    """phi' and phi'' (...,) from X', X'', X''' (..., 2); ValueError if X' vanishes."""
    shape = np.shape(x1)[:-1]
    flat = [np.ascontiguousarray(np.broadcast_to(a, shape + (2,)), np.float64).reshape(-1, 2)
            for a in (x1, x2, x3)]
    dphi, ddphi = np.empty(len(flat[0])), np.empty(len(flat[0]))
    if _rates_loop(*flat, dphi, ddphi):
        raise ValueError("baseline velocity vanishes: tangent angle undefined")
    return dphi.reshape(shape), ddphi.reshape(shape)


@numba.njit(nogil=True, inline="always")
def sine_point(x, p, e):  # pragma: no cover - compiled
    """X_r0 and its three derivatives (8 scalars) of sine baseline ``e`` with parameters
    ``p[e]`` (:func:`sine_params`) of ``X_c(s) = o_c + v_c s + A_c sin(s / tau_c)``."""
    sx = cx = sy = cy = 0.0  # an axis without a sine contributes exact zeros
    if p[e, 4] != 0.0:
        sx, cx = math.sin(x / p[e, 6]), math.cos(x / p[e, 6])
    if p[e, 5] != 0.0:
        sy, cy = math.sin(x / p[e, 7]), math.cos(x / p[e, 7])
    return (p[e, 0] + p[e, 2] * x + p[e, 4] * sx, p[e, 1] + p[e, 3] * x + p[e, 5] * sy,
            p[e, 2] + p[e, 8] * cx, p[e, 3] + p[e, 9] * cy, -p[e, 10] * sx, -p[e, 11] * sy,
            -p[e, 12] * cx, -p[e, 13] * cy)


def sine_params(origin, slope, amplitude, tau) -> np.ndarray:
    """The parameter row (14,) of :func:`sine_point`: o, v, A, tau (2 each) and the derivative
    amplitudes A / tau, A / tau^2, A / tau^3 (2 each; 0 where A = 0)."""
    o, v, A, tau = (np.asarray(a, dtype=float) for a in (origin, slope, amplitude, tau))
    with np.errstate(divide="ignore", invalid="ignore"):
        k = [np.where(A == 0.0, 0.0, A / tau**m) for m in (1, 2, 3)]
    return np.concatenate([o, v, A, tau, *k])


@numba.njit(nogil=True)
def _sine_loop(s, p, out):  # pragma: no cover - compiled
    for j in range(s.shape[0]):
        a0, a1, b0, b1, c0, c1, e0, e1 = sine_point(s[j], p, 0)
        out[0, j, 0], out[0, j, 1], out[1, j, 0], out[1, j, 1] = a0, a1, b0, b1
        out[2, j, 0], out[2, j, 1], out[3, j, 0], out[3, j, 1] = c0, c1, e0, e1


def sine_terms(sigma, p):
    """X_r0, X', X'', X''' (m, 2) of the sine baseline with parameters ``p`` (14,)
    (:func:`sine_params`) at ``sigma`` (m,)."""
    s = np.ascontiguousarray(sigma, dtype=np.float64)
    out = np.empty((4, len(s), 2))
    _sine_loop(s, np.ascontiguousarray(p, np.float64).reshape(1, -1), out)
    return out[0], out[1], out[2], out[3]


@numba.njit(nogil=True, inline="always", error_model="numpy")
def state_point(kind, x, e, sine, s0, p0, v0, cs, w, dv, theta, angle=True
                ):  # pragma: no cover - compiled
    """The baseline state at sigma ``x`` of parameter set ``e``: X_r0 (2), X' (2), X'' (2),
    phi, phi', phi'' and ``|X'|^2`` (10 scalars); phi is 0 unless ``angle``."""
    if kind == SINE:
        a0, a1, b0, b1, c0, c1, e0, e1 = sine_point(x, sine, e)
        ang = math.atan2(b1, b0) if angle else 0.0
    else:
        a0, a1, b0, b1, c0, c1, e0, e1 = ramp_point(x, e, s0, p0, v0, cs, w, dv)
        ang = 0.0
        if angle:
            seg = 0
            for k in range(cs.shape[1]):
                seg += x >= cs[e, k]
            ref = theta[e, seg]
            diff = math.atan2(b1, b0) - ref + _PI
            ang = ref + ((diff % _TWO_PI) - _PI)
    ra, rb, sq = tangent_rates(b0, b1, c0, c1, e0, e1)
    return a0, a1, b0, b1, c0, c1, ang, ra, rb, sq


@numba.njit(nogil=True, inline="always")
def speed_bound(kind, e, sine, v0, dv):  # pragma: no cover - compiled
    """An upper bound on ``|X'(sigma)|`` over all sigma of parameter set ``e`` (m per unit
    sigma): ``|X_r0(s2) - X_r0(s1)| <= |s2 - s1|`` times it. Sine: each axis's
    ``|v_c| + |A_c / tau_c|``; polyline: ``|V_0| + sum_k |dV_k|`` (each ramp's g' is in [0, 1])."""
    if kind == SINE:
        bx = abs(sine[e, 2]) + abs(sine[e, 8])
        by = abs(sine[e, 3]) + abs(sine[e, 9])
        return math.sqrt(bx * bx + by * by)
    out = math.sqrt(v0[e, 0] * v0[e, 0] + v0[e, 1] * v0[e, 1])
    for k in range(dv.shape[1]):
        out += math.sqrt(dv[e, k, 0] * dv[e, k, 0] + dv[e, k, 1] * dv[e, k, 1])
    return out


def _states_for(kind: int):
    """The states loop compiled for one baseline kind (a constant inside it: a kind chosen at
    run time keeps both formulas in the loop, which then runs several times slower)."""

    @numba.njit(nogil=True, error_model="numpy")
    def states(sig, which, sine, s0, p0, v0, cs, w, dv, theta, pos, d1, d2, phi, dphi, ddphi
               ):  # pragma: no cover - compiled
        R, m = sig.shape
        bad = 0
        a0 = a1 = b0 = b1 = c0 = c1 = ang = ra = rb = sq = 0.0
        for r in range(R):
            e = which[r]
            last = math.nan
            for j in range(m):
                x = sig[r, j]
                if x != last:  # a repeated sigma (nodes in step) keeps the previous state
                    last = x
                    a0, a1, b0, b1, c0, c1, ang, ra, rb, sq = state_point(
                        kind, x, e, sine, s0, p0, v0, cs, w, dv, theta)
                    bad += sq <= 1e-24
                pos[r, j, 0], pos[r, j, 1] = a0, a1
                d1[r, j, 0], d1[r, j, 1] = b0, b1
                d2[r, j, 0], d2[r, j, 1] = c0, c1
                phi[r, j], dphi[r, j], ddphi[r, j] = ang, ra, rb
        return bad

    return states


_STATES = {SINE: _states_for(SINE), POLYLINE: _states_for(POLYLINE)}


_NONE2 = np.zeros((1, 1))
_NONE3 = np.zeros((1, 1, 2))


def kernel_args(kind: int, params: dict) -> tuple:
    """The parameter arrays of :func:`state_point` for ``params`` (see :func:`baseline_states`;
    the other kind's arrays are dummies)."""
    if kind == SINE:
        return (params["sine"], _NONE2[0], _NONE2, _NONE2, _NONE2, _NONE2, _NONE3, _NONE2)
    return (_NONE2, params["s0"], params["p0"], params["v0"], params["corners"],
            params["widths"], params["dv"], params["theta"])


def baseline_states(kind: int, sigma: np.ndarray, which: np.ndarray, params: dict):
    """X_r0, X', X'' (R, ..., 2) and phi, phi', phi'' (R, ...) at ``sigma`` (R, ...).

    Parameters
    ----------
    kind : int
        :data:`SINE` or :data:`POLYLINE`.
    sigma : ndarray (R, ...)
        Finite path parameters; row r uses parameter set ``which[r]``.
    which : ndarray (R,) of int
    params : dict
        ``{"sine": (E, 14)}`` (:func:`sine_params`) or the stacked polyline arrays ``s0``
        (E,), ``p0``, ``v0`` (E, 2), ``corners``, ``widths`` (E, C), ``dv`` (E, C, 2) and
        ``theta`` (E, C + 1).

    Raises
    ------
    ValueError
        If the baseline's velocity vanishes somewhere (tangent angle undefined).
    """
    s = np.ascontiguousarray(sigma, dtype=np.float64)
    R = s.shape[0]
    flat = s.reshape(R, -1)
    m = flat.shape[1]
    pos, d1, d2 = np.empty((R, m, 2)), np.empty((R, m, 2)), np.empty((R, m, 2))
    phi, dphi, ddphi = np.empty((R, m)), np.empty((R, m)), np.empty((R, m))
    bad = _STATES[kind](flat, np.ascontiguousarray(which, np.int64),
                        *kernel_args(kind, params), pos, d1, d2, phi, dphi, ddphi)
    if bad:
        raise ValueError("baseline velocity vanishes: tangent angle undefined")
    vec, sca = s.shape + (2,), s.shape
    return pos.reshape(vec), d1.reshape(vec), d2.reshape(vec), phi.reshape(sca), \
        dphi.reshape(sca), ddphi.reshape(sca)
