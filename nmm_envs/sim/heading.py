"""The look-ahead unicycle's heading over a control period (the ideal backend's base kinematics).

``phi_dot = n(phi) . X_b_dot / d`` with ``n(phi) = (-sin phi, cos phi)`` and the look-ahead
point's velocity linear in time inside a period. With ``z = exp(i phi)`` and ``V = X_b_dot``
as a complex number this is the Riccati equation ``z' = (V - conj(V) z^2) / (2 d)``, i.e.
``z = y1 / y2`` for the linear system ``y' = A(s) y``, ``A = [[0, V], [conj(V), 0]] / (2 d)``,
integrated with the fourth-order Magnus method (see :mod:`nmm_envs.sim.ideal_world`).
"""

from __future__ import annotations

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
    phi = np.asarray(heading, dtype=float)
    v0 = np.asarray(base_vel, dtype=float)
    u = np.asarray(base_acc, dtype=float)
    d = float(lookahead)
    S = int(substeps)
    h = duration / S
    k = h / (2.0 * d)
    tm = (np.arange(S) + 0.5) * h  # sub-step midpoints
    # beta = h / (2 d) * V(midpoint), (S, n), in real arithmetic (cheaper than complex here)
    br = k * (v0[:, 0][None, :] + tm[:, None] * u[:, 0][None, :])
    bi = k * (v0[:, 1][None, :] + tm[:, None] * u[:, 1][None, :])
    # the commutator term: Im(U conj(V(s))) does not depend on s
    kappa = (h**3 / (24.0 * d * d)) * (u[:, 1] * v0[:, 0] - u[:, 0] * v0[:, 1])  # (n,)
    s2 = br * br + bi * bi - kappa[None, :] ** 2  # Omega^2 = s2 * I
    # c = cosh(sqrt(s2)) (cos(sqrt(-s2)) for s2 < 0) and g = sinh(r) / r (sin(r) / r), both
    # entire functions of s2: their Taylor series to s2^3 are exact to rounding for |s2| <=
    # 2.5e-3 (the next terms are below 1e-15); larger arguments use the closed forms
    c = 1.0 + s2 * (1.0 / 2 + s2 * (1.0 / 24 + s2 * (1.0 / 720)))
    g = 1.0 + s2 * (1.0 / 6 + s2 * (1.0 / 120 + s2 * (1.0 / 5040)))
    big = np.abs(s2) > 2.5e-3
    if big.any():
        sb = s2[big]
        r = np.sqrt(np.abs(sb))
        grow = sb >= 0
        c[big] = np.where(grow, np.cosh(r), np.cos(r))
        g[big] = np.where(grow, np.sinh(r), np.sin(r)) / r
    # propagator [[A, B], [conj B, conj A]] of each sub-step
    A = np.empty(s2.shape, dtype=complex)
    A.real, A.imag = c, g * kappa[None, :]
    B = np.empty(s2.shape, dtype=complex)
    B.real, B.imag = g * br, g * bi
    V0 = v0[:, 0] + 1j * v0[:, 1]
    U = u[:, 0] + 1j * u[:, 1]
    # an upper bound of int |V| / d over the whole period decides, robot by robot, whether the
    # composed propagator can be applied at once (the heading change it gives is known modulo
    # 4 pi) or the sub-steps must be applied one by one (very fast bases)
    bound = (duration / d) * (np.abs(V0) + np.abs(U) * duration)
    slow = bound < 6.0
    if slow.all():
        return phi + 2.0 * np.angle(_composed(A, B, phi))
    out = phi.copy()
    if slow.any():
        out[slow] = phi[slow] + 2.0 * np.angle(_composed(A[:, slow], B[:, slow], phi[slow]))
    fast = ~slow
    p, Af, Bf = phi[fast], A[:, fast], B[:, fast]
    for j in range(S):
        p = p + 2.0 * np.angle(Af[j] + Bf[j] * np.exp(-1j * p))
    out[fast] = p
    return out


def _composed(A: np.ndarray, B: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``q`` of the product of the sub-step propagators (S, m), later ones on the left."""
    while A.shape[0] > 1:  # pairwise product
        a0, b0, a1, b1 = A[0:-1:2], B[0:-1:2], A[1::2], B[1::2]
        na = a1 * a0 + b1 * np.conj(b0)
        nb = a1 * b0 + b1 * np.conj(a0)
        if A.shape[0] % 2:
            na = np.concatenate([na, A[-1:]])
            nb = np.concatenate([nb, B[-1:]])
        A, B = na, nb
    return A[0] + B[0] * np.exp(-1j * phi)
