"""Nominal planar model of an NMM and the task-/null-space decoupling layer (paper eqs. 3-15).

Everything here is vectorised over a team of robots (leading axis ``n``) and computed from
:class:`~nmm_envs.sim.robot.RobotParams` alone.

Model
-----
Independent velocities (eq. 3): ``theta_dot = [w_R, w_L, qd_1 .. qd_k]`` (rad/s), ``m = 2 + k``.
Rolling without slip gives the axle speed ``v = r (w_R + w_L) / 2`` and the yaw rate
``omega = r (w_R - w_L) / (2 b)``. Every point of the robot is written as
``P = p + sum_j R(psi_j) c_j`` with ``p`` the axle centre, ``psi_0 = phi`` (heading),
``psi_j = phi + q_1 + .. + q_j`` the absolute link angles and ``c_j`` constant vectors in frame
``j``. Then

* velocity ``P_dot = J_P theta_dot`` with ``J_P = h jv + sum_j perp(R(psi_j) c_j) jpsi_j``;
* velocity-product acceleration ``J_P_dot theta_dot = v omega n - sum_j psi_dot_j^2 R(psi_j) c_j``

(``h`` = heading unit vector, ``n`` its left normal). The task output is the EE position
``X_m`` (eq. 4) and the null output the look-ahead point ``X_b = p + d h``, where the arm's
shoulder sits. The reduced (Kane) equations of the nonholonomic system are

    M(q) theta_ddot + c(q, theta_dot) = tau + J_m^T F_e,

with ``M = sum_bodies m J_c^T J_c + I_zz jpsi^T jpsi + diag(I_spin, I_spin, 0..)`` and
``c = sum_bodies m J_c^T (J_c_dot theta_dot)``. The arm joints turn about the vertical axis
on flat ground, so gravity does no work (G = 0). This model is exact for the rigid planar
robot rolling without slip; PyBullet's plant differs by contact compliance, slip, the caster,
the carried object and disturbances.

Decoupling (eq. 10 in the form of DESIGN.md)
--------------------------------------------
``theta_ddot* = J^-1 ([u_m; u_nb] - J_dot theta_dot)`` and
``tau = M theta_ddot* + c - J_m^T F_e``. ``J = [J_m; J_b]`` has the block structure
``[[J_mw, J_mq], [J_bw, 0]]``: the base point depends on the wheels only, so the wheel
accelerations come from the always-invertible 2x2 ``J_bw`` (det = r^2 d / (2 b)) and the arm
accelerations from the arm block with the inertia-weighted (dynamically consistent) inverse
``J_mq^# = M_q^-1 J_mq^T (J_mq M_q^-1 J_mq^T + lambda^2 I)^-1``. For two links this is exactly
``J^-1``; near an arm singularity (manipulability below ``singularity_threshold``) lambda > 0
damps the inverse and the robot is flagged. For more than two links the arm's self-motion is
damped in the null space of ``J_mq``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import two_link
from .robot import RobotParams

__all__ = ["NominalModel", "Kinematics"]


@dataclass(frozen=True)
class Kinematics:
    """Kinematic quantities of a team, all arrays with leading axis n (robots).

    Attributes
    ----------
    ee_pos, ee_vel : ndarray, shape (n, 2)
        Task-space output X_m (m) and its velocity (m/s).
    base_pos, base_vel : ndarray, shape (n, 2)
        Null-space output X_b, the look-ahead point (m), and its velocity (m/s).
    jacobian : ndarray, shape (n, 4, m)
        ``[J_m; J_b]`` mapping theta_dot to ``[X_m_dot; X_b_dot]``.
    jdot_thetadot : ndarray, shape (n, 4)
        ``J_dot theta_dot`` (m/s^2).
    mass_matrix : ndarray, shape (n, m, m)
        Reduced inertia M(q) (kg m^2).
    bias : ndarray, shape (n, m)
        Velocity-product generalised forces c(q, theta_dot) (N m).
    manipulability : ndarray, shape (n,)
        ``sqrt(det(J_mq J_mq^T))`` of the arm block (m^2).
    body_jacobians : ndarray, shape (n, k+1, 2, m)
        Velocity Jacobians of the composite bodies' centres of mass (base, then each link).
    """

    ee_pos: np.ndarray
    ee_vel: np.ndarray
    base_pos: np.ndarray
    base_vel: np.ndarray
    jacobian: np.ndarray
    jdot_thetadot: np.ndarray
    mass_matrix: np.ndarray
    bias: np.ndarray
    manipulability: np.ndarray
    body_jacobians: np.ndarray


class NominalModel:
    """Analytic planar model of identical NMMs, built once from :class:`RobotParams`.

    Parameters
    ----------
    params : RobotParams
        The robot. The same object generates the simulated URDF.
    null_space_damping : float
        Gain (1/s) damping the arm's self-motion when it has more than two links.
    """

    def __init__(self, params: RobotParams, null_space_damping: float = 5.0):
        self.params = p = params
        k = p.n_arm_joints
        self.k = k
        self.m = m = 2 + k
        r, b = p.wheel_radius, p.half_track
        # linear-velocity and frame-angle-rate rows of the generalised velocity
        self._jv = np.zeros(m)
        self._jv[:2] = r / 2
        jpsi = np.zeros((k + 1, m))
        jpsi[:, 0] = r / (2 * b)
        jpsi[:, 1] = -r / (2 * b)
        for j in range(1, k + 1):
            jpsi[j, 2 : 2 + j] = 1.0
        self._jpsi = jpsi
        chain = np.zeros((k + 1, 2))  # vector to the next frame's origin, in each frame
        chain[0] = (p.lookahead, 0.0)
        for j in range(1, k + 1):
            chain[j] = (p.link_lengths[j - 1], 0.0)

        def point(frame: int, local) -> np.ndarray:
            c = np.zeros((k + 1, 2))
            c[:frame] = chain[:frame]
            c[frame] = local
            return c

        # composite rigid bodies, one per frame: (frame, com, mass, izz about com)
        w_izz = p.wheel_mass * (3 * r**2 + p.wheel_width**2) / 12
        hx, hy, _ = p.chassis_half_extents
        base_parts = [
            (
                p.chassis_mass,
                (p.chassis_com_x, 0.0),
                p.chassis_mass * ((2 * hx) ** 2 + (2 * hy) ** 2) / 12,
            ),
            (p.wheel_mass, (0.0, -b), w_izz),
            (p.wheel_mass, (0.0, b), w_izz),
            (p.caster_mass, (p.caster_x, 0.0), 0.4 * p.caster_mass * p.caster_radius**2),
        ]
        bodies = [_composite(base_parts)]
        for j in range(k):
            length, mass = p.link_lengths[j], p.link_masses[j]
            parts = [(mass, (length / 2, 0.0), mass * (3 * p.link_radius**2 + length**2) / 12)]
            if j == k - 1:
                parts.append((p.ee_mass, (length, 0.0), 0.4 * p.ee_mass * p.ee_radius**2))
            bodies.append(_composite(parts))
        self._body_mass = np.array([bm for bm, _, _ in bodies])
        self._body_izz = np.array([bi for _, _, bi in bodies])
        points = [point(f, com) for f, (_, com, _) in enumerate(bodies)]
        points.append(point(k, (p.link_lengths[-1], 0.0)))  # EE
        points.append(point(0, (p.lookahead, 0.0)))  # base look-ahead point (shoulder)
        self._points = np.array(points)  # (P, k+1, 2)
        self._n_bodies = len(bodies)
        m_const = np.zeros((m, m))
        for f, (_, _, izz) in enumerate(bodies):
            m_const += izz * np.outer(jpsi[f], jpsi[f])
        spin = p.wheel_mass * r**2 / 2
        m_const[0, 0] += spin
        m_const[1, 1] += spin
        self._m_const = m_const
        self._null_damping = float(null_space_damping)
        self._w0 = p.singularity_threshold
        self._limits = p.torque_limits

    # ------------------------------------------------------------------------------------
    def kinematics(self, axle_pos, heading, arm_angles, theta_dot) -> Kinematics:
        """Forward kinematics, Jacobians and the nominal dynamics terms.

        Parameters
        ----------
        axle_pos : array (n, 2)
            Axle centre p (m).
        heading : array (n,)
            Base heading phi (rad).
        arm_angles : array (n, k)
            Arm joint angles (rad).
        theta_dot : array (n, m)
            Independent velocities [w_R, w_L, arm rates] (rad/s).
        """
        axle_pos = np.asarray(axle_pos, dtype=float)
        heading = np.asarray(heading, dtype=float)
        theta_dot = np.asarray(theta_dot, dtype=float)
        psi = np.concatenate(
            [heading[:, None], heading[:, None] + np.cumsum(arm_angles, axis=1)], axis=1
        )
        cos, sin = np.cos(psi), np.sin(psi)  # (n, k+1)
        cx, cy = self._points[..., 0], self._points[..., 1]  # (P, k+1)
        rcx = cos[:, None, :] * cx - sin[:, None, :] * cy  # (n, P, k+1)
        rcy = sin[:, None, :] * cx + cos[:, None, :] * cy
        pos = axle_pos[:, None, :] + np.stack([rcx.sum(-1), rcy.sum(-1)], axis=-1)  # (n, P, 2)
        h = np.stack([cos[:, 0], sin[:, 0]], axis=-1)  # (n, 2)
        nrm = np.stack([-sin[:, 0], cos[:, 0]], axis=-1)
        # J_P[c, :] = h_c jv + sum_j perp(R c_j)_c jpsi_j ;  perp(x, y) = (-y, x)
        jac = np.empty((len(heading), self._points.shape[0], 2, self.m))
        jac[:, :, 0, :] = h[:, None, 0, None] * self._jv - rcy @ self._jpsi
        jac[:, :, 1, :] = h[:, None, 1, None] * self._jv + rcx @ self._jpsi
        v = theta_dot @ self._jv  # (n,)
        psid = theta_dot @ self._jpsi.T  # (n, k+1)
        psid2 = (psid**2)[:, None, :]
        avp = (v * psid[:, 0])[:, None, None] * nrm[:, None, :] - np.stack(
            [(psid2 * rcx).sum(-1), (psid2 * rcy).sum(-1)], axis=-1
        )  # (n, P, 2)
        vel = np.einsum("npcm,nm->npc", jac, theta_dot)
        nb = self._n_bodies
        jb = jac[:, :nb]  # (n, B, 2, m)
        wj = jb * self._body_mass[None, :, None, None]
        mass = self._m_const + np.einsum("nbcm,nbcl->nml", wj, jb)
        bias = np.einsum("nbcm,nbc->nm", wj, avp[:, :nb])
        ee, bp = nb, nb + 1
        jacobian = np.concatenate([jac[:, ee], jac[:, bp]], axis=1)  # (n, 4, m)
        jq = jacobian[:, :2, 2:]
        manip = np.sqrt(np.abs(np.linalg.det(jq @ np.swapaxes(jq, 1, 2))))
        return Kinematics(
            ee_pos=pos[:, ee],
            ee_vel=vel[:, ee],
            base_pos=pos[:, bp],
            base_vel=vel[:, bp],
            jacobian=jacobian,
            jdot_thetadot=np.concatenate([avp[:, ee], avp[:, bp]], axis=1),
            mass_matrix=mass,
            bias=bias,
            manipulability=manip,
            body_jacobians=jb,
        )

    def _solve_accelerations(self, kin: Kinematics, rhs: np.ndarray, theta_dot: np.ndarray):
        """theta_ddot with J theta_ddot = rhs (n, 4); returns (theta_ddot, singular flags)."""
        jac = kin.jacobian
        a_w = np.linalg.solve(jac[:, 2:, :2], rhs[:, 2:, None])[..., 0]  # wheels from the base
        r_m = rhs[:, :2] - np.einsum("nij,nj->ni", jac[:, :2, :2], a_w)
        jq = jac[:, :2, 2:]  # (n, 2, k)
        mq_inv = np.linalg.inv(kin.mass_matrix[:, 2:, 2:])
        w_inv_jt = mq_inv @ np.swapaxes(jq, 1, 2)  # (n, k, 2)
        a_mat = jq @ w_inv_jt  # (n, 2, 2)
        w = kin.manipulability
        singular = w < self._w0
        if np.any(singular):
            ratio = np.clip(w / self._w0, 0.0, 1.0)
            lam2 = np.where(
                singular, 0.1 * np.trace(a_mat, axis1=1, axis2=2) / 2 * (1 - ratio**2) ** 2, 0.0
            )
            a_mat = a_mat + lam2[:, None, None] * np.eye(2)
        pinv = w_inv_jt @ np.linalg.inv(a_mat)  # (n, k, 2)
        a_q = np.einsum("nkc,nc->nk", pinv, r_m)
        if self.k > 2:
            proj = np.eye(self.k) - pinv @ jq
            a_q = a_q - self._null_damping * np.einsum("nij,nj->ni", proj, theta_dot[:, 2:])
        return np.concatenate([a_w, a_q], axis=1), singular

    def decoupling_torques(
        self, kin: Kinematics, theta_dot, u_task, u_null, ee_force=None, gravity=None
    ):
        """Joint torques that realise the commanded task- and null-space accelerations.

        Parameters
        ----------
        kin : Kinematics
            From :meth:`kinematics` at the current state.
        theta_dot : array (n, m)
            Independent velocities (rad/s).
        u_task, u_null : array (n, 2)
            Commanded EE and base-point accelerations (m/s^2).
        ee_force : array (n, 2), optional
            Planar force F_e that the carried object exerts on each EE (N), compensated by
            ``-J_m^T F_e``.
        gravity : array (n, 2), optional
            Gravity's component in each base's (slightly tilted) plane, world-frame axes,
            m/s^2. It is compensated on the arm joints only: the arm turns in the base's plane,
            while the base moves on the horizontal ground where gravity does no work.

        Returns
        -------
        tau : ndarray (n, m)
            Torques clipped to the limits (N m).
        clipped : ndarray (n,) of bool
            Whether any torque of the robot hit its limit.
        singular : ndarray (n,) of bool
            Whether the damped inverse was used.
        """
        rhs = np.concatenate([u_task, u_null], axis=1) - kin.jdot_thetadot
        acc, singular = self._solve_accelerations(kin, rhs, theta_dot)
        tau = np.einsum("nij,nj->ni", kin.mass_matrix, acc) + kin.bias
        if ee_force is not None:
            tau = tau - np.einsum("nci,nc->ni", kin.jacobian[:, :2], ee_force)
        if gravity is not None:
            g_arm = np.einsum(
                "b,nbcm,nc->nm", self._body_mass[1:], kin.body_jacobians[:, 1:, :, 2:], gravity
            )
            tau[:, 2:] -= g_arm
        clipped = np.any(np.abs(tau) > self._limits, axis=1)
        return np.clip(tau, -self._limits, self._limits), clipped, singular

    def joint_velocities(self, kin: Kinematics, ee_vel, base_vel) -> np.ndarray:
        """theta_dot that gives the EE and base-point velocities (n, 2) each (m/s)."""
        rhs = np.concatenate([np.asarray(ee_vel, float), np.asarray(base_vel, float)], axis=1)
        zeros = np.zeros((rhs.shape[0], self.m))
        thd, _ = self._solve_accelerations(kin, rhs, zeros)
        return thd

    def inverse_kinematics(self, base_pos, heading, ee_pos, elbow: float = 1.0) -> np.ndarray:
        """Arm angles (n, k) that put the EE at ``ee_pos`` with the shoulder at ``base_pos``.

        Joints beyond the second are set to zero (the outer links act as one straight link).
        ``elbow`` = +1 or -1 picks the elbow side. Targets out of reach are clamped.
        """
        p = self.params
        rel = np.asarray(ee_pos, float) - np.asarray(base_pos, float)
        c, s = np.cos(heading), np.sin(heading)
        x = c * rel[:, 0] + s * rel[:, 1]
        y = -s * rel[:, 0] + c * rel[:, 1]
        q = np.zeros((len(x), self.k))
        q[:, 0], q[:, 1] = two_link.inverse_kinematics(
            x, y, p.link_lengths[0], float(sum(p.link_lengths[1:])), elbow
        )
        return q

    def axle_from_base_point(self, base_pos, heading) -> np.ndarray:
        """Axle centre p (n, 2) from the look-ahead point X_b and the heading."""
        d = self.params.lookahead
        return np.asarray(base_pos, float) - d * np.stack(
            [np.cos(heading), np.sin(heading)], axis=-1
        )


def _composite(parts):
    """Mass, centre of mass and yaw inertia (about the com) of rigidly joined point bodies."""
    mass = sum(m for m, _, _ in parts)
    com = np.sum([m * np.asarray(c) for m, c, _ in parts], axis=0) / mass
    izz = sum(i + m * float(np.sum((np.asarray(c) - com) ** 2)) for m, c, i in parts)
    return mass, tuple(com), izz
