"""Input bounds derived from the torque limits through the decoupling map (paper Remark 5).

The env's commands are the task- and null-space accelerations ``u = [u_m; u_nb]`` (m/s^2).
The decoupling layer turns them into joint torques (eq. 10, DESIGN.md)::

    tau = M J^-1 (u - J_dot theta_dot) + c + J_m^T (m_o / n) u_m      (carried share of the object)

At rest (``theta_dot = 0``: no velocity-product terms, which are small at the scenarios'
0.07-0.2 m/s) this is linear in ``u``, ``tau = A u``, so a box ``|u_j| <= u_bar`` keeps every
torque within its limit ``tau_max_k`` exactly when ``u_bar sum_j |A_kj| <= tau_max_k`` for
all k. :func:`torque_input_bound` returns the largest such ``u_bar`` over the configurations
a scenario's formations ask for: every EE-to-base offset of both structures (unshrunk and
shrunk by the transform), at every base heading relative to it (sampled).
"""

from __future__ import annotations

import numpy as np

from .dynamics import NominalModel
from .robot import RobotParams

__all__ = ["torque_input_bound", "decoupling_map"]


def decoupling_map(model: NominalModel, offsets, headings, payload: float = 0.0) -> np.ndarray:
    """The at-rest map ``A`` (c, m, 4) from ``[u_m; u_nb]`` (m/s^2) to joint torques (N m).

    Parameters
    ----------
    model : NominalModel
    offsets : array (c, 2)
        EE position minus base look-ahead point, world frame, m (one configuration per row).
    headings : array (c,)
        Base headings, rad.
    payload : float
        Mass each EE carries (kg): its inertia ``J_m^T payload u_m`` is added.
    """
    offsets = np.asarray(offsets, dtype=float)
    headings = np.asarray(headings, dtype=float)
    c = len(offsets)
    base = np.zeros((c, 2))
    arm = model.inverse_kinematics(base, headings, offsets, elbow=1.0)
    kin = model.kinematics(
        model.axle_from_base_point(base, headings), headings, arm, np.zeros((c, model.m))
    )
    columns = []
    for j in range(4):
        rhs = np.zeros((c, 4))
        rhs[:, j] = 1.0
        acc, _ = model._solve_accelerations(kin, rhs, np.zeros((c, model.m)))
        columns.append(np.einsum("nij,nj->ni", kin.mass_matrix, acc))
    a = np.stack(columns, axis=-1)  # (c, m, 4)
    a[:, :, :2] += payload * np.swapaxes(kin.jacobian[:, :2], 1, 2)
    return a


def torque_input_bound(
    robot: RobotParams,
    ee_offsets,
    base_offsets,
    scales=(1.0,),
    payload: float = 0.0,
    n_headings: int = 24,
) -> float:
    """Largest box bound ``u_bar`` (m/s^2) on every command component that no torque exceeds.

    Parameters
    ----------
    robot : RobotParams
        The robots (identical); their ``torque_limits``.
    ee_offsets, base_offsets : array (n, 2)
        The formations' Frenet-frame offsets, m.
    scales : sequence of float
        Base formation scales to cover (the transform's unshrunk and shrunk ``Y``).
    payload : float
        Object mass per robot, kg (>= 0).
    n_headings : int
        Base headings sampled over a full turn relative to each EE-to-base offset (>= 4).

    Raises
    ------
    ValueError
        Bad shapes, a negative payload, too few headings, or an offset out of the arm's reach.
    """
    ee = np.asarray(ee_offsets, dtype=float)
    base = np.asarray(base_offsets, dtype=float)
    if ee.ndim != 2 or ee.shape[1] != 2 or base.shape != ee.shape:
        raise ValueError(
            f"ee_offsets and base_offsets must both have shape (n, 2), got {ee.shape}, "
            f"{base.shape}"
        )
    if not (np.isfinite(payload) and payload >= 0):
        raise ValueError(f"payload must be finite and >= 0, got {payload!r}")
    if not (isinstance(n_headings, (int, np.integer)) and n_headings >= 4):
        raise ValueError(f"n_headings must be an int >= 4, got {n_headings!r}")
    scales = np.asarray(scales, dtype=float).ravel()
    if scales.size == 0 or not np.all(np.isfinite(scales) & (scales > 0)):
        raise ValueError(f"scales must be positive and finite, got {scales!r}")
    d = np.concatenate([ee - s * base for s in scales])  # (c0, 2) EE minus base
    robot.check_reach(np.linalg.norm(d, axis=1), what="torque_input_bound offsets")
    phi = np.linspace(0.0, 2 * np.pi, n_headings, endpoint=False)
    offsets = np.repeat(d, len(phi), axis=0)
    headings = np.tile(phi, len(d))
    a = decoupling_map(NominalModel(robot), offsets, headings, payload)
    need = np.abs(a).sum(axis=-1)  # (c, m): torque per unit u_bar
    return float((robot.torque_limits / need).min())
