"""The two-link planar arm in closed form: the one home of its formulas (numpy and numba).

Conventions as in :mod:`nmm_envs.sim.robot`: link lengths ``l1, l2`` (m), joint angles
``q1`` (shoulder, relative to the base heading) and ``q2`` (elbow), rad; the arm Jacobian's
determinant is ``l1 l2 sin q2``, so the manipulability is ``l1 l2 |sin q2|`` and the reach
where it stays above a threshold is an interval of shoulder-to-EE distances. Users:
:meth:`~nmm_envs.sim.robot.RobotParams.reach_interval`,
:meth:`~nmm_envs.sim.dynamics.NominalModel.inverse_kinematics` (its first two joints) and the
ideal backend's joint-rate read-out. The PyBullet decoupling layer's scalar copy of the same
2x2 solve (:mod:`nmm_envs.sim.fast_decoupling`) stays in plain floats for the 240 Hz hot path;
the tests hold it to the generic model. The inverse kinematics is the compiled scalar
:func:`ik_one`, which the numpy :func:`inverse_kinematics` loops over and the ideal backend's
fused read-out (:mod:`nmm_envs.sim.readout_kernel`) calls directly.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["ik_one", "inverse_kinematics", "joint_rates", "manipulability", "reach_interval"]


def manipulability(q2, l1: float, l2: float) -> np.ndarray:
    """``l1 l2 |sin q2|`` (m^2), the arm Jacobian's absolute determinant, for q2 (...,)."""
    return np.abs(l1 * l2 * np.sin(q2))


def reach_interval(l1: float, l2: float, threshold: float) -> tuple[float, float]:
    """Shoulder-to-EE distances (m) with manipulability >= ``threshold`` (NaNs if none).

    ``|sin q2| >= s`` with ``s = threshold / (l1 l2)`` is ``|cos q2| <= sqrt(1 - s^2)``, and
    ``rho^2 = l1^2 + l2^2 + 2 l1 l2 cos q2``.
    """
    s_min = threshold / (l1 * l2)
    if s_min >= 1:
        return (math.nan, math.nan)
    c = math.sqrt(1.0 - s_min**2)
    lo = math.sqrt(max(l1**2 + l2**2 - 2 * l1 * l2 * c, 0.0))
    hi = math.sqrt(l1**2 + l2**2 + 2 * l1 * l2 * c)
    return (lo, hi)


def inverse_kinematics(x, y, l1: float, l2: float, elbow: float = 1.0):
    """Joint angles (q1, q2), each (...,), that put the tip at (x, y) in the arm's frame.

    ``x`` and ``y`` (m) broadcast against each other. ``elbow`` = +1 or -1 picks the elbow
    side; targets out of reach are clamped (the arm stretched, or folded, towards them).
    ``q1`` is in (-pi, pi]. Computed by :func:`ik_one` for each target.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    q1, q2 = np.empty(x.shape), np.empty(x.shape)
    _ik_kernel(np.ascontiguousarray(x).reshape(-1), np.ascontiguousarray(y).reshape(-1),
               float(l1), float(l2), float(elbow), q1.reshape(-1), q2.reshape(-1))
    return q1, q2


@numba.njit(nogil=True)
def ik_one(x, y, l1, l2, elbow):  # pragma: no cover - compiled
    """Inverse kinematics of one target (x, y) (m, arm frame): ``(q1, q2, sin q2)``, rad.

    ``cos q2 = clip((x^2 + y^2 - l1^2 - l2^2) / (2 l1 l2), -1, 1)``, ``q2 = elbow acos(cos q2)``
    and ``q1 = atan2(y, x) - atan2(l2 sin q2, l1 + l2 cos q2)``, evaluated as the argument of
    ``(x + i y) conj(l1 + l2 cos q2 + i l2 sin q2)`` (so already in (-pi, pi]), with
    ``sin q2 = elbow sqrt((1 - cos q2)(1 + cos q2))``.
    """
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    c2 = min(max(c2, -1.0), 1.0)
    q2 = elbow * math.acos(c2)
    s2 = elbow * math.sqrt((1.0 - c2) * (1.0 + c2))
    ex, ey = l1 + l2 * c2, l2 * s2  # the tip in the frame of the first link
    q1 = math.atan2(y * ex - x * ey, x * ex + y * ey)
    return q1, q2, s2


@numba.njit(nogil=True)
def _ik_kernel(x, y, l1, l2, elbow, q1, q2):  # pragma: no cover - compiled
    for i in range(x.shape[0]):
        q1[i], q2[i], _ = ik_one(x[i], y[i], l1, l2, elbow)


def joint_rates(heading, q, axle, base_pos, base_vel, ee_vel, l1, l2, lookahead, wheel_radius,
                half_track) -> np.ndarray:
    """theta_dot = [w_R, w_L, qd_1, qd_2] (m, 4) of robots whose base point and EE move at the
    given velocities (the exact inverse of the square Jacobian; rows with ``sin q2 = 0`` get
    non-finite arm rates from a zero divisor replaced by 1: callers use a damped inverse there).

    Parameters
    ----------
    heading : (m,)
        rad.
    q : (m, 2)
        Arm angles, rad.
    axle, base_pos, base_vel, ee_vel : (m, 2)
        Axle centre (m), look-ahead point (the shoulder, m) and its velocity, EE velocity (m/s).
    l1, l2, lookahead, wheel_radius, half_track : float
        m.
    """
    cos, sin = np.cos(heading), np.sin(heading)
    psi1 = heading + q[:, 0]
    psi2 = psi1 + q[:, 1]
    e1 = l1 * np.stack([np.cos(psi1), np.sin(psi1)], axis=1)
    e2 = l2 * np.stack([np.cos(psi2), np.sin(psi2)], axis=1)
    tip = base_pos + e1 + e2
    v = cos * base_vel[:, 0] + sin * base_vel[:, 1]  # axle speed
    w = (-sin * base_vel[:, 0] + cos * base_vel[:, 1]) / lookahead  # yaw rate
    rel = tip - axle
    # EE velocity with the arm joints locked, and the rest from the arm's 2x2 Jacobian
    rhs_x = ee_vel[:, 0] - (v * cos - w * rel[:, 1])
    rhs_y = ee_vel[:, 1] - (v * sin + w * rel[:, 0])
    c1x, c1y = -(e1[:, 1] + e2[:, 1]), e1[:, 0] + e2[:, 0]  # perp(tip - shoulder)
    c2x, c2y = -e2[:, 1], e2[:, 0]  # perp(tip - elbow)
    det = c1x * c2y - c1y * c2x  # = l1 l2 sin q2
    safe = np.where(det == 0.0, 1.0, det)
    thd = np.empty((len(v), 4))
    thd[:, 0] = (v + half_track * w) / wheel_radius
    thd[:, 1] = (v - half_track * w) / wheel_radius
    thd[:, 2] = (rhs_x * c2y - rhs_y * c2x) / safe
    thd[:, 3] = (c1x * rhs_y - c1y * rhs_x) / safe
    return thd
