"""The look-ahead unicycle's heading over a control period (the ideal backend's base kinematics).

``phi_dot = n(phi) . X_b_dot / d`` with ``n(phi) = (-sin phi, cos phi)`` and the look-ahead
point's velocity linear in time inside a period. With ``z = exp(i phi)`` and ``V = X_b_dot``
as a complex number this is the Riccati equation ``z' = (V - conj(V) z^2) / (2 d)``, i.e.
``z = y1 / y2`` for the linear system ``y' = A(s) y``, ``A = [[0, V], [conj(V), 0]] / (2 d)``,
integrated with the fourth-order Magnus method (see :mod:`nmm_envs.sim.ideal_world`).

The propagation is compiled (numba, on first use). Robots are taken in blocks; in a block the
sub-steps are the outer loop and the robots the inner one, on real structure-of-arrays
arithmetic without branches, so that the compiler vectorises it. That loop uses the Taylor
series of the sub-step exponential; a robot for which a cheap bound does not guarantee that
series on every sub-step (a fast base: ``|V| h / (2 d)`` beyond ~0.05), or whose composed
propagator may not be applied at once, is stepped by the scalar routine :func:`_heading_one`
instead (the same arithmetic, with the closed forms). Both give the same results to rounding
(the kernel uses fused multiply-adds; the tests hold both within 1e-12 rad of a plain complex
arithmetic recursion).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["heading_direction", "heading_step", "heading_step_with_direction", "wrap_angle",
           "wrap_angles"]

_TAYLOR_MAX = 2.5e-3  # |s2| up to which the sub-step exponential uses its Taylor series
_BOUND = 2.4e-3  # what the routing bound must stay below (a margin for its rounding)
_BLOCK = 256  # robots per block of the vectorised loop (its arrays stay in L1)
_PI = math.pi
_TWO_PI = 2.0 * math.pi


def heading_step(heading, base_vel, base_acc, duration: float, lookahead: float, substeps: int,
                 *, wrap: bool = False):
    """Heading after ``duration`` of a look-ahead unicycle whose point accelerates uniformly.

    Solves ``phi_dot = n(phi) . (v + u s) / d`` for ``s`` in [0, duration] with the
    fourth-order Magnus method on the linear lift described in the module docstring.

    Parameters
    ----------
    heading : array (n,)
        Initial headings, rad.
    base_vel : array (n, 2)
        Look-ahead point velocity v at the start, m/s.
    base_acc : array (n, 2)
        Its constant acceleration u, m/s^2.
    duration : float
        Length of the interval, s.
    lookahead : float
        d > 0, m.
    substeps : int
        Number of Magnus sub-steps (>= 1).
    wrap : bool, keyword-only
        Return the headings wrapped to (-pi, pi] (as :func:`wrap_angles`).

    Returns
    -------
    ndarray (n,)
        Headings at the end, rad: not wrapped unless ``wrap`` (the heading changes
        continuously).
    """
    phi = np.ascontiguousarray(heading, dtype=float)
    v0 = np.ascontiguousarray(base_vel, dtype=float)
    u = np.ascontiguousarray(base_acc, dtype=float)
    out = np.empty_like(phi)
    _heading_kernel(phi, _NO_DIRECTION, v0, u, float(duration), float(lookahead), int(substeps),
                    bool(wrap), out, _NO_DIRECTION, False)
    return out


def heading_step_with_direction(heading, direction, base_vel, base_acc, duration: float,
                                lookahead: float, substeps: int):
    """:func:`heading_step` (``wrap=True``) for a world that keeps the headings' cos and sin.

    Parameters
    ----------
    heading : array (n,)
        Initial headings, rad.
    direction : array (n, 2)
        Their cos and sin, exactly as :func:`heading_direction` gives them (they replace the
        kernel's own evaluation, so the results are those of :func:`heading_step`).
    base_vel, base_acc, duration, lookahead, substeps
        As :func:`heading_step`.

    Returns
    -------
    heading : ndarray (n,)
        Headings at the end, wrapped to (-pi, pi], rad.
    direction : ndarray (n, 2)
        Their cos and sin (:func:`heading_direction` of them).
    """
    phi = np.ascontiguousarray(heading, dtype=float)
    cs = np.ascontiguousarray(direction, dtype=float)
    if cs.shape != phi.shape + (2,):
        raise ValueError(f"direction must have shape {phi.shape + (2,)}, got {cs.shape}")
    v0 = np.ascontiguousarray(base_vel, dtype=float)
    u = np.ascontiguousarray(base_acc, dtype=float)
    out, cs_out = np.empty_like(phi), np.empty_like(cs)
    _heading_kernel(phi, cs, v0, u, float(duration), float(lookahead), int(substeps), True, out,
                    cs_out, True)
    return out, cs_out


def heading_direction(heading) -> np.ndarray:
    """cos and sin of headings (any shape (...)), as the compiled loops evaluate them:
    (..., 2)."""
    a = np.ascontiguousarray(heading, dtype=float)
    out = np.empty(a.shape + (2,))
    _direction_kernel(a.reshape(-1), out.reshape(-1, 2))
    return out


_NO_DIRECTION = np.zeros((0, 2))


@numba.njit(nogil=True)
def _direction_kernel(a, out):  # pragma: no cover - compiled
    for i in range(a.shape[0]):
        out[i, 0], out[i, 1] = math.cos(a[i]), math.sin(a[i])


def wrap_angles(angle) -> np.ndarray:
    """Angles (any shape), rad, wrapped to (-pi, pi] (as atan2 gives them); angles already
    inside are returned as they are, the others as ``pi - mod(pi - angle, 2 pi)``."""
    a = np.ascontiguousarray(angle, dtype=float)
    out = np.empty_like(a)
    _wrap_kernel(a.reshape(-1), out.reshape(-1))
    return out


@numba.njit(nogil=True)
def wrap_angle(a):  # pragma: no cover - compiled
    """One angle wrapped to (-pi, pi] (compiled; :func:`wrap_angles` for arrays): an angle
    already inside is returned as it is."""
    if a > -_PI and a <= _PI:
        return a
    return _PI - (_PI - a) % _TWO_PI  # numba's float % is Python's (and numpy's) floor mod


@numba.njit(nogil=True)
def _wrap_kernel(a, out):  # pragma: no cover - compiled
    for i in range(a.shape[0]):
        out[i] = wrap_angle(a[i])


@numba.njit(nogil=True, inline="always")
def _norm(x, y):  # pragma: no cover - compiled
    """|(x, y)| for the routing bounds (a plain square root: math.hypot's care for overflow
    costs ~20 ns a call, and a bound needs none)."""
    return math.sqrt(x * x + y * y)


@numba.njit(nogil=True)
def _heading_one(p, vx, vy, ux, uy, duration, d, S):  # pragma: no cover - compiled
    """The heading after the period of one robot: the reference scalar routine.

    Used for the robots the vectorised loop does not take (fast bases) and by the tests.
    """
    h = duration / S
    k = h / (2.0 * d)
    kc = h**3 / (24.0 * d * d)
    # the commutator term: Im(U conj(V(s))) does not depend on s
    kappa = kc * (uy * vx - ux * vy)
    # an upper bound of int |V| / d over the period decides whether the composed
    # propagator can be applied at once (the heading change it gives is known modulo
    # 4 pi) or the sub-steps must be applied one by one (very fast bases)
    slow = (duration / d) * (_norm(vx, vy) + _norm(ux, uy) * duration) < 6.0
    pa = 1.0 + 0.0j  # composed propagator [[pa, pb], [conj pb, conj pa]]
    pb = 0.0j
    for j in range(S):
        tm = (j + 0.5) * h  # sub-step midpoint
        br = k * (vx + tm * ux)  # beta = h / (2 d) V(midpoint)
        bi = k * (vy + tm * uy)
        s2 = br * br + bi * bi - kappa * kappa  # Omega^2 = s2 I
        # c = cosh(sqrt(s2)) (cos(sqrt(-s2)) for s2 < 0), g = sinh(r) / r (sin(r) / r):
        # entire functions of s2; their Taylor series to s2^3 are exact to rounding for
        # |s2| <= 2.5e-3, larger arguments use the closed forms
        if abs(s2) > _TAYLOR_MAX:
            r = math.sqrt(abs(s2))
            if s2 >= 0:
                c, g = math.cosh(r), math.sinh(r) / r
            else:
                c, g = math.cos(r), math.sin(r) / r
        else:
            c = 1.0 + s2 * (1.0 / 2 + s2 * (1.0 / 24 + s2 * (1.0 / 720)))
            g = 1.0 + s2 * (1.0 / 6 + s2 * (1.0 / 120 + s2 * (1.0 / 5040)))
        a = complex(c, g * kappa)
        b = complex(g * br, g * bi)
        if slow:  # later sub-steps on the left
            pa, pb = a * pa + b * pb.conjugate(), a * pb + b * pa.conjugate()
        else:
            q = a + b * complex(math.cos(p), -math.sin(p))
            p = p + 2.0 * math.atan2(q.imag, q.real)
    if slow:
        q = pa + pb * complex(math.cos(p), -math.sin(p))
        p = p + 2.0 * math.atan2(q.imag, q.real)
    return p


@numba.njit(nogil=True, fastmath={"contract"})  # fused multiply-adds (module docstring)
def _heading_kernel(phi, cs, v0, u, duration, d, S, wrap, out, cs_out, with_cs
                    ):  # pragma: no cover - compiled
    # with_cs: cs (N, 2) holds cos / sin of phi; those of the results go to cs_out
    N = phi.shape[0]
    h = duration / S
    k = h / (2.0 * d)
    kc = h**3 / (24.0 * d * d)
    vx, vy = np.empty(_BLOCK), np.empty(_BLOCK)
    ux, uy = np.empty(_BLOCK), np.empty(_BLOCK)
    kap = np.empty(_BLOCK)
    par, pai = np.empty(_BLOCK), np.empty(_BLOCK)
    pbr, pbi = np.empty(_BLOCK), np.empty(_BLOCK)
    vec = np.empty(_BLOCK, dtype=np.bool_)
    for i0 in range(0, N, _BLOCK):
        m = min(_BLOCK, N - i0)
        for t in range(m):
            i = i0 + t
            x, y, ax, ay = v0[i, 0], v0[i, 1], u[i, 0], u[i, 1]
            vx[t], vy[t], ux[t], uy[t] = x, y, ax, ay
            kappa = kc * (ay * x - ax * y)
            kap[t] = kappa
            par[t], pai[t], pbr[t], pbi[t] = 1.0, 0.0, 0.0, 0.0
            # |s2| <= max(|beta|^2, kappa^2) with |beta| <= k (|v| + duration |u|) on every
            # sub-step; the scalar routine's "slow" test, as it computes it
            vn, un = _norm(x, y), _norm(ax, ay)
            bound = k * (vn + un * duration)
            slow = (duration / d) * (vn + un * duration) < 6.0
            vec[t] = slow and bound * bound < _BOUND and kappa * kappa < _BOUND
        for j in range(S):
            tm = (j + 0.5) * h
            for t in range(m):  # the vectorised loop: _heading_one's slow branch, in reals
                br = k * (vx[t] + tm * ux[t])
                bi = k * (vy[t] + tm * uy[t])
                kappa = kap[t]
                s2 = br * br + bi * bi - kappa * kappa
                c = 1.0 + s2 * (1.0 / 2 + s2 * (1.0 / 24 + s2 * (1.0 / 720)))
                g = 1.0 + s2 * (1.0 / 6 + s2 * (1.0 / 120 + s2 * (1.0 / 5040)))
                a_r, a_i = c, g * kappa
                b_r, b_i = g * br, g * bi
                ar, ai, brr, bii = par[t], pai[t], pbr[t], -pbi[t]  # pa, conj(pb)
                # pa' = a pa + b conj(pb), pb' = a pb + b conj(pa) (complex products spelled
                # out as numba computes them: (x + iy)(u + iv) = (xu - yv) + i(xv + yu))
                par[t] = (a_r * ar - a_i * ai) + (b_r * brr - b_i * bii)
                pai[t] = (a_r * ai + a_i * ar) + (b_r * bii + b_i * brr)
                pbr[t] = (a_r * brr - a_i * -bii) + (b_r * ar - b_i * -ai)
                pbi[t] = (a_r * -bii + a_i * brr) + (b_r * -ai + b_i * ar)
        for t in range(m):
            i = i0 + t
            p = phi[i]
            if vec[t]:
                if with_cs:
                    cr, ci = cs[i, 0], -cs[i, 1]
                else:
                    cr, ci = math.cos(p), -math.sin(p)
                qr = par[t] + (pbr[t] * cr - pbi[t] * ci)
                qi = pai[t] + (pbr[t] * ci + pbi[t] * cr)
                p = p + 2.0 * math.atan2(qi, qr)
            else:
                p = _heading_one(p, vx[t], vy[t], ux[t], uy[t], duration, d, S)
            p = wrap_angle(p) if wrap else p
            out[i] = p
            if with_cs:
                cs_out[i, 0], cs_out[i, 1] = math.cos(p), math.sin(p)
