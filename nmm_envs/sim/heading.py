"""The look-ahead unicycle's heading over a control period (the ideal backend's base kinematics).

``phi_dot = n(phi) . X_b_dot / d`` with ``n(phi) = (-sin phi, cos phi)`` and the look-ahead
point's velocity linear in time inside a period. With ``z = exp(i phi)`` and ``V = X_b_dot``
as a complex number this is the Riccati equation ``z' = (V - conj(V) z^2) / (2 d)``, i.e.
``z = y1 / y2`` for the linear system ``y' = A(s) y``, ``A = [[0, V], [conj(V), 0]] / (2 d)``,
integrated with the fourth-order Magnus method (see :mod:`nmm_envs.sim.ideal_world`).

The propagation is one compiled loop over robots (numba, compiled on first use).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["heading_step"]


def heading_step(heading, base_vel, base_acc, duration: float, lookahead: float, substeps: int):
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

    Returns
    -------
    ndarray (n,)
        Headings at the end (not wrapped: the heading changes continuously), rad.
    """
    phi = np.ascontiguousarray(heading, dtype=float)
    v0 = np.ascontiguousarray(base_vel, dtype=float)
    u = np.ascontiguousarray(base_acc, dtype=float)
    out = np.empty_like(phi)
    _heading_kernel(phi, v0, u, float(duration), float(lookahead), int(substeps), out)
    return out


@numba.njit(nogil=True)
def _heading_kernel(phi, v0, u, duration, d, S, out):  # pragma: no cover - compiled
    h = duration / S
    k = h / (2.0 * d)
    kc = h**3 / (24.0 * d * d)
    for i in range(phi.shape[0]):
        vx, vy, ux, uy = v0[i, 0], v0[i, 1], u[i, 0], u[i, 1]
        # the commutator term: Im(U conj(V(s))) does not depend on s
        kappa = kc * (uy * vx - ux * vy)
        # an upper bound of int |V| / d over the period decides whether the composed
        # propagator can be applied at once (the heading change it gives is known modulo
        # 4 pi) or the sub-steps must be applied one by one (very fast bases)
        slow = (duration / d) * (math.hypot(vx, vy) + math.hypot(ux, uy) * duration) < 6.0
        pa = 1.0 + 0.0j  # composed propagator [[pa, pb], [conj pb, conj pa]]
        pb = 0.0j
        p = phi[i]
        for j in range(S):
            tm = (j + 0.5) * h  # sub-step midpoint
            br = k * (vx + tm * ux)  # beta = h / (2 d) V(midpoint)
            bi = k * (vy + tm * uy)
            s2 = br * br + bi * bi - kappa * kappa  # Omega^2 = s2 I
            # c = cosh(sqrt(s2)) (cos(sqrt(-s2)) for s2 < 0), g = sinh(r) / r (sin(r) / r):
            # entire functions of s2; their Taylor series to s2^3 are exact to rounding for
            # |s2| <= 2.5e-3, larger arguments use the closed forms
            if abs(s2) > 2.5e-3:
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
        out[i] = p
