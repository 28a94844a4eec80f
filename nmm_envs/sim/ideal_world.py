"""The ideal backend: the paper's own closed-loop model, integrated exactly.

:class:`IdealWorld` is what the decoupling layer of section II promises when it works
perfectly: the task-space output X_m (the EE) and the null-space output X_b (the base's
look-ahead point) of every robot are exact double integrators (paper eqs. 11 and 15),

    X_m_ddot = u_m + w(t),        X_b_ddot = u_nb,

with the commands held over each control period T and ``w`` the configured
:class:`~nmm_envs.sim.config.Disturbance` (added to every EE, not to the bases). Over one period
the update is closed form, ``x += v T + u T^2 / 2 + dx_w``, ``v += u T + dv_w``, with the
disturbance's exact integrals :meth:`Disturbance.integrals`; there is no sub-stepping of X.

Everything else is read off that state:

* **Heading.** The base is a unicycle (no lateral slip at the axle) whose look-ahead point at
  distance ``d = robot.lookahead`` ahead of the axle is X_b, so
  ``phi_dot = n(phi) . X_b_dot / d`` with ``n(phi) = (-sin phi, cos phi)``. Inside a period
  ``X_b_dot(s) = v + u s`` is linear in time. With ``z = exp(i phi)`` and
  ``V = X_b_dot`` as a complex number the ODE is the Riccati equation
  ``z' = (V - conj(V) z^2) / (2 d)``, i.e. ``z = y1 / y2`` for the *linear* system
  ``y' = A(s) y``, ``A = [[0, V], [conj(V), 0]] / (2 d)``. We integrate that linear system with
  the fourth-order Magnus method on ``config.substeps`` sub-steps (exact integrals of the
  linear-in-time ``A``: ``Omega = h A(mid) + h^3/12 [A', A(mid)]``, a closed-form 2x2
  exponential). This is more accurate than RK4 on the same sub-steps, exact when the base point
  moves along a fixed direction, and keeps ``|z| = 1`` (the propagators lie in SU(1,1)).
  Reported: ``axle_pos = X_b - d h(phi)``, ``yaw_rate = phi_dot``, ``lateral_slip = 0``.
  Headings are reported wrapped to (-pi, pi], as in the PyBullet backend.
* **Arm.** ``arm_angles`` from :meth:`NominalModel.inverse_kinematics` (elbow +1) with the
  shoulder on X_b; ``joint_vel`` = theta_dot from :meth:`NominalModel.joint_velocities` at that
  configuration (for two-link arms away from singularities the same theta_dot is computed in
  closed form, the exact inverse of the square Jacobian, which is what the model's weighted
  inverse reduces to there; it is several times cheaper). ``singular`` is True for a robot
  whose EE-to-shoulder distance left the arm's well-conditioned reach
  ``robot.reach_interval()`` at any sub-step sample of the period
  (this includes EEs beyond ``robot.max_reach``, where the inverse kinematics clamps the arm
  straight and the reported arm no longer reaches the EE: see :attr:`IdealWorld.out_of_reach`),
  or whose manipulability at the end of the period is below ``robot.singularity_threshold``.
* **Object.** Its pose is the least-squares rigid fit of the grasp points to the EE positions
  (:func:`fit_rigid_2d`) and its twist the least-squares rigid twist of the EE velocities.
* **Grasp and internal force.** There is no physical grasp. The grasp force on EE i is a
  spring pulling the EE towards its grasp point on the fitted object,
  ``k (T(pose) g_i - X_m,i)`` in the plane with ``k = config.grasp_stiffness``, and
  ``-mass g / n`` vertically (the object's weight shared equally; object inertia and the
  disturbance are not part of it). ``internal_force`` is the planar grasp force minus its team
  mean (eq. 22 with c_i = 1/n; for the least-squares fit the mean is zero, so it equals the
  planar grasp force). With ``config.ideal_grasp_breaks`` (off by default) the grasp breaks
  at the end of a period in which any grasp force's norm (3-D, N) exceeds
  ``config.grasp_force_limit``, for good, as in the PyBullet backend: from
  that state on ``grasp_intact`` is False and ``grasp_force`` and ``internal_force`` are zero;
  the object is dropped where it was, its pose frozen at the last fit and its velocity zero
  (the force that broke it is kept in :attr:`IdealWorld.break_force`). The EEs go on as double
  integrators.
* **Contacts** (:mod:`nmm_envs.sim.geometry2d`), from the state at the end of the period: the
  base footprint (an oriented rectangle covering chassis, wheels and caster) against the
  obstacles and the other bases; the arm (capsules shoulder -> elbow -> ... -> EE of radius
  ``link_radius``, plus the EE disc of radius ``ee_radius`` on X_m) against the obstacles that
  are taller than the part's lowest point (``arm_height - radius``); the object's box
  (``ObjectParams.box_center`` / ``box_half_extents`` at its pose) against the obstacles
  taller than its underside (``arm_height + ee_radius``, where the PyBullet object sits), or
  against every obstacle once dropped. Bases touch any obstacle (obstacles stand on the ground).
* ``torque_clipped`` is zero (the ideal model has no torques).

The model is deterministic: identical commands give bitwise-identical trajectories.
"""

from __future__ import annotations

import math

import numpy as np

from .config import TeamInit, WorldConfig
from .geometry2d import base_footprint, capsules_overlap_rects, rects_overlap
from .rigid_fit import fit_rigid_2d, rigid_velocity_2d, transform_points
from .state import Contacts, TeamState
from .world import World, place_team

__all__ = ["IdealWorld", "heading_step"]

_GRAVITY = 9.81
_TWO_PI = 2.0 * math.pi


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi] (as atan2 gives them); values inside are returned as they are."""
    out = math.pi - np.mod(math.pi - angle, _TWO_PI)
    return np.where((angle > -math.pi) & (angle <= math.pi), angle, out)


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
    V0 = v0[:, 0] + 1j * v0[:, 1]
    U = u[:, 0] + 1j * u[:, 1]
    tm = (np.arange(S) + 0.5) * h
    vm = V0[None, :] + tm[:, None] * U[None, :]  # (S, n), velocity at the sub-step midpoints
    beta = (h / (2.0 * d)) * vm
    # the commutator term: Im(U conj(V(s))) does not depend on s
    kappa = (h**3 / (24.0 * d * d)) * (U * np.conj(V0)).imag  # (n,)
    s2 = beta.real**2 + beta.imag**2 - kappa[None, :] ** 2  # Omega^2 = s2 * I
    r = np.sqrt(np.abs(s2))
    small = r < 1e-3
    rs = np.where(small, 1.0, r)
    grow = s2 >= 0
    c = np.where(grow, np.cosh(r), np.cos(r))
    series = 1.0 + s2 / 6.0 + s2 * s2 / 120.0
    g = np.where(small, series, np.where(grow, np.sinh(rs), np.sin(rs)) / rs)
    # propagator [[A, B], [conj B, conj A]] of each sub-step
    A = c + 1j * g * kappa[None, :]
    B = g * beta
    # an upper bound of int |V| / d over the whole period decides whether the composed
    # propagator can be applied at once (the heading change it gives is known modulo 4 pi)
    bound = (duration / d) * (np.abs(V0) + np.abs(U) * duration)
    if np.all(bound < 6.0):
        while A.shape[0] > 1:  # pairwise product, later sub-steps on the left
            a0, b0, a1, b1 = A[0:-1:2], B[0:-1:2], A[1::2], B[1::2]
            na = a1 * a0 + b1 * np.conj(b0)
            nb = a1 * b0 + b1 * np.conj(a0)
            if A.shape[0] % 2:
                na = np.concatenate([na, A[-1:]])
                nb = np.concatenate([nb, B[-1:]])
            A, B = na, nb
        q = A[0] + B[0] * np.exp(-1j * phi)
        return phi + 2.0 * np.angle(q)
    for j in range(S):  # very fast bases: apply the sub-steps one by one
        q = A[j] + B[j] * np.exp(-1j * phi)
        phi = phi + 2.0 * np.angle(q)
    return phi


class IdealWorld(World):
    """The team as the paper models it: exact double integrators plus the disturbance.

    Parameters
    ----------
    config : WorldConfig
        Robot, object, obstacles, disturbance and control period. ``physics_hz`` only sets the
        number of heading sub-steps (``config.substeps``).
    init : TeamInit
        Requested start state. The EEs start where asked (they are not moved onto the grasp
        points); bases out of their arm's reach are moved (see ``self.placement``).
    anchor_grasps_at_start : bool, keyword-only
        If False (default), the grasps are the object's grasp points, so EEs that do not start
        in the grasp formation start with a grasp force ``k * residual``. If True, each EE
        grasps the object where it starts: the grasp points used for the fit and for the grasp
        force are the initial EE positions in the initial fitted object frame, so the initial
        internal force is zero and it measures the formation's deformation since the start.
        (In the paper's examples the EEs start far from the grasp formation and converge to
        it, so neither choice keeps the grasp force below the default limit there.)

    Attributes
    ----------
    placement : InitialPlacement
        The start state actually used.
    grasp_points : ndarray (n, 2)
        Grasp points used by the fit, object frame, m.
    out_of_reach : ndarray (n,) of bool
        Whether an EE was farther from its shoulder than ``robot.max_reach`` at a sub-step
        sample of the last period (also flagged in ``singular``).
    break_force : ndarray (n, 3) or None
        The grasp forces (N) that broke the grasp, once it is broken.
    """

    backend = "ideal"

    def __init__(
        self, config: WorldConfig, init: TeamInit, *, anchor_grasps_at_start: bool = False
    ):
        super().__init__(config, init)
        self.placement = pl = place_team(config, init, ees_on_grasp_points=False)
        rp, n = config.robot, config.n_robots
        T = config.control_period
        self._T = T
        self._half_T2 = T * T / 2.0
        self._d = rp.lookahead
        self._S = config.substeps
        self._reach_lo, self._reach_hi = rp.reach_interval()
        self._max_reach = rp.max_reach
        # state of the double integrators and the headings
        self._ee_pos = pl.ee_pos.astype(float).copy()
        self._ee_vel = pl.ee_vel.astype(float).copy()
        self._base_pos = pl.base_pos.astype(float).copy()
        self._base_vel = pl.base_vel.astype(float).copy()
        self._heading = _wrap(pl.heading.astype(float))
        if anchor_grasps_at_start:
            pose = pl.object_pose
            c, s = math.cos(pose[2]), math.sin(pose[2])
            rel = self._ee_pos - pose[:2]
            self.grasp_points = np.stack(
                [c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1
            )
        else:
            self.grasp_points = config.obj.grasp_points.copy()
        self.grasp_points.setflags(write=False)
        # static geometry
        self._fp_center, self._fp_half = base_footprint(rp)
        self._fp_radius = float(np.hypot(*self._fp_half))
        self._obj_radius = float(np.hypot(*config.obj.box_half_extents))
        obs = config.obstacles
        self._obs_c = np.array([o.center for o in obs], dtype=float).reshape(-1, 2)
        self._obs_h = np.array([o.half_extents for o in obs], dtype=float).reshape(-1, 2)
        self._obs_yaw = np.array([o.yaw for o in obs], dtype=float)
        self._obs_radius = np.hypot(self._obs_h[:, 0], self._obs_h[:, 1])
        height = np.array([o.height for o in obs], dtype=float)
        k = rp.n_arm_joints
        radii = np.array([rp.link_radius] * k + [rp.ee_radius])
        self._arm_radii = radii
        self._arm_mask = height[None, :] > rp.arm_height - radii[:, None]  # (k+1, K)
        self._object_mask = height > rp.arm_height + rp.ee_radius
        self._link_lengths = np.array(rp.link_lengths, dtype=float)
        self._weight_share = config.obj.mass * _GRAVITY / n
        self._grasp_intact = True
        self.break_force = None
        self._object_pose = pl.object_pose.copy()
        self._object_vel = np.zeros(3)
        dist = np.linalg.norm(self._ee_pos - self._base_pos, axis=1)
        self._reach_flag = (dist < self._reach_lo) | (dist > self._reach_hi)
        self.out_of_reach = dist > self._max_reach
        self._update_outputs()

    # -- dynamics -----------------------------------------------------------------------------
    def _advance(self, u_task: np.ndarray, u_null: np.ndarray) -> None:
        T, half_T2, S = self._T, self._half_T2, self._S
        t0 = self.time
        x_m, v_m, x_b, v_b = self._ee_pos, self._ee_vel, self._base_pos, self._base_vel
        # reach check at the sub-step samples (both outputs are quadratic in time)
        s = (np.arange(1, S + 1) * (T / S))[:, None, None]
        rel = (x_m - x_b) + (v_m - v_b) * s + (u_task - u_null) * (s * s / 2.0)
        dw = self._disturbance_samples(t0, s[:, 0, 0])
        if dw is not None:
            rel = rel + dw[:, None, :]
        dist = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)  # (S, n)
        self._reach_flag = np.any((dist < self._reach_lo) | (dist > self._reach_hi), axis=0)
        self.out_of_reach = np.any(dist > self._max_reach, axis=0)
        # heading over the period (uses the base point's velocity at the start)
        self._heading = _wrap(heading_step(self._heading, v_b, u_null, T, self._d, S))
        # exact double integrators
        new_x_m = x_m + v_m * T + u_task * half_T2
        new_v_m = v_m + u_task * T
        dist_model = self.config.disturbance
        if dist_model is not None:
            dv, dx = dist_model.integrals(t0, T)
            if dv.any() or dx.any():
                new_x_m = new_x_m + dx
                new_v_m = new_v_m + dv
        self._ee_pos, self._ee_vel = new_x_m, new_v_m
        self._base_pos = x_b + v_b * T + u_null * half_T2
        self._base_vel = v_b + u_null * T
        self._update_outputs(check_break=True)

    def _disturbance_samples(self, t0: float, s: np.ndarray) -> np.ndarray | None:
        """Position increments (S, 2) the disturbance adds from t0 to t0 + s (or None)."""
        w = self.config.disturbance
        if w is None or w.t_end <= t0 or w.t_start >= t0 + self._T:
            return None
        return np.array([w.integrals(t0, float(si))[1] for si in s])

    # -- read-out -----------------------------------------------------------------------------
    def _update_outputs(self, check_break: bool = False) -> None:
        n = self.n_robots
        model, d = self.model, self._d
        phi = self._heading
        cos, sin = np.cos(phi), np.sin(phi)
        x_b, v_b = self._base_pos, self._base_vel
        self._axle = x_b - d * np.stack([cos, sin], axis=1)
        self._yaw_rate = (-sin * v_b[:, 0] + cos * v_b[:, 1]) / d
        arm = model.inverse_kinematics(x_b, phi, self._ee_pos, elbow=1.0)
        self._arm = arm
        threshold = self.config.robot.singularity_threshold
        fast = self._arm_rates_2link(cos, sin, arm) if model.k == 2 else None
        if fast is not None and not np.any(fast[1] < threshold):
            self._joint_vel, manip = fast
        else:
            kin = model.kinematics(self._axle, phi, arm, np.zeros((n, model.m)))
            self._joint_vel = model.joint_velocities(kin, self._ee_vel, v_b)
            manip = kin.manipulability
        manip_low = manip < threshold
        self._singular = self._reach_flag | manip_low | self.out_of_reach
        # object and grasp
        if self._grasp_intact:
            pose = fit_rigid_2d(self.grasp_points, self._ee_pos)
            fitted = transform_points(pose, self.grasp_points)
            planar = self.config.grasp_stiffness * (fitted - self._ee_pos)
            force = np.empty((n, 3))
            force[:, :2] = planar
            force[:, 2] = -self._weight_share
            self._object_pose = pose
            self._object_vel = rigid_velocity_2d(pose, self.grasp_points, self._ee_vel)
            too_big = np.linalg.norm(force, axis=1) > self.config.grasp_force_limit
            if check_break and self.config.ideal_grasp_breaks and np.any(too_big):
                self._grasp_intact = False
                self.break_force = force
                self.break_force.setflags(write=False)
                self._object_vel = np.zeros(3)
                self._grasp_force = np.zeros((n, 3))
                self._internal = np.zeros((n, 2))
            else:
                self._grasp_force = force
                self._internal = planar - planar.mean(axis=0)
        self._contacts = self._compute_contacts(cos, sin, arm)

    def _arm_rates_2link(self, cos: np.ndarray, sin: np.ndarray, arm: np.ndarray):
        """theta_dot (n, 4) and manipulability (n,) of two-link arms, in closed form.

        Equal to :meth:`NominalModel.joint_velocities` wherever the arm is not singular (there
        the model's weighted inverse is the exact inverse of the square Jacobian); callers use
        the model itself when any robot is singular, so that the damping is the model's.
        """
        rp = self.config.robot
        l1, l2 = rp.link_lengths
        x_b, v_b, v_m = self._base_pos, self._base_vel, self._ee_vel
        psi1 = np.arctan2(sin, cos) + arm[:, 0]
        psi2 = psi1 + arm[:, 1]
        e1 = l1 * np.stack([np.cos(psi1), np.sin(psi1)], axis=1)
        e2 = l2 * np.stack([np.cos(psi2), np.sin(psi2)], axis=1)
        tip = x_b + e1 + e2
        v = cos * v_b[:, 0] + sin * v_b[:, 1]  # axle speed
        w = (-sin * v_b[:, 0] + cos * v_b[:, 1]) / self._d  # yaw rate
        r, b = rp.wheel_radius, rp.half_track
        rel = tip - self._axle
        # EE velocity with the arm joints locked, and the rest from the arm's 2x2 Jacobian
        rhs_x = v_m[:, 0] - (v * cos - w * rel[:, 1])
        rhs_y = v_m[:, 1] - (v * sin + w * rel[:, 0])
        c1x, c1y = -(e1[:, 1] + e2[:, 1]), e1[:, 0] + e2[:, 0]  # perp(tip - shoulder)
        c2x, c2y = -e2[:, 1], e2[:, 0]  # perp(tip - elbow)
        det = c1x * c2y - c1y * c2x
        manip = np.abs(det)
        safe = np.where(det == 0.0, 1.0, det)
        thd = np.empty((len(v), 4))
        thd[:, 0] = (v + b * w) / r
        thd[:, 1] = (v - b * w) / r
        thd[:, 2] = (rhs_x * c2y - rhs_y * c2x) / safe
        thd[:, 3] = (c1x * rhs_y - c1y * rhs_x) / safe
        return thd, manip

    def _compute_contacts(self, cos: np.ndarray, sin: np.ndarray, arm: np.ndarray) -> Contacts:
        """Contacts at the current state: bounding-circle broad phase, then exact tests."""
        n = self.n_robots
        phi = self._heading
        fc = self._fp_center
        offset = np.stack([cos * fc[0] - sin * fc[1], sin * fc[0] + cos * fc[1]], axis=1)
        centers = self._axle + offset
        half, r_fp = self._fp_half, self._fp_radius
        base_base = np.zeros(n, dtype=bool)
        if n > 1:
            gap = centers[:, None] - centers[None, :]
            near = (gap[..., 0] ** 2 + gap[..., 1] ** 2) < (2.0 * r_fp) ** 2
            np.fill_diagonal(near, False)
            if near.any():
                bb = rects_overlap(
                    centers[:, None], half, phi[:, None], centers[None, :], half, phi[None, :]
                )
                base_base = (bb & near).any(axis=1)
        K = len(self._obs_yaw)
        if K == 0:
            z = np.zeros(n, dtype=bool)
            return Contacts(z, base_base, z.copy(), False)
        oc, oh, oy, r_obs = self._obs_c, self._obs_h, self._obs_yaw, self._obs_radius
        # bases
        base_obstacle = np.zeros(n, dtype=bool)
        gap = centers[:, None] - oc[None]
        near = (gap[..., 0] ** 2 + gap[..., 1] ** 2) < (r_fp + r_obs) ** 2  # (n, K)
        if near.any():
            hit = rects_overlap(centers[:, None], half, phi[:, None], oc[None], oh[None], oy[None])
            base_obstacle = (hit & near).any(axis=1)
        # arm: joints from the shoulder (X_b) out; the EE disc sits on X_m
        arm_obstacle = np.zeros(n, dtype=bool)
        rel = self._ee_pos - self._base_pos
        arm_r = np.maximum(np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2), self._max_reach)
        gap = self._base_pos[:, None] - oc[None]
        near = (gap[..., 0] ** 2 + gap[..., 1] ** 2) < (
            arm_r[:, None] + self._arm_radii.max() + r_obs[None]
        ) ** 2
        near &= self._arm_mask.any(axis=0)[None]
        if near.any():
            psi = phi[:, None] + np.cumsum(arm, axis=1)  # (n, k)
            steps = self._link_lengths * np.stack([np.cos(psi), np.sin(psi)], axis=-1)
            shoulder = self._base_pos[:, None]
            joints = np.concatenate([shoulder, shoulder + np.cumsum(steps, axis=1)], axis=1)
            starts = np.concatenate([joints[:, :-1], self._ee_pos[:, None]], axis=1)  # (n, k+1, 2)
            ends = np.concatenate([joints[:, 1:], self._ee_pos[:, None]], axis=1)
            hit = capsules_overlap_rects(
                starts[:, :, None], ends[:, :, None], self._arm_radii[None, :, None], oc, oh, oy
            )  # (n, k+1, K)
            arm_obstacle = np.any(hit & self._arm_mask[None] & near[:, None], axis=(1, 2))
        # object
        pose = self._object_pose
        obj = self.config.obj
        c, s = math.cos(pose[2]), math.sin(pose[2])
        bc = obj.box_center
        oc_obj = np.array([pose[0] + c * bc[0] - s * bc[1], pose[1] + s * bc[0] + c * bc[1]])
        mask = self._object_mask if self._grasp_intact else np.ones(K, dtype=bool)
        gap = oc[mask] - oc_obj
        object_obstacle = False
        if np.any((gap[:, 0] ** 2 + gap[:, 1] ** 2) < (self._obj_radius + r_obs[mask]) ** 2):
            hit = rects_overlap(oc_obj, obj.box_half_extents, pose[2], oc, oh, oy)
            object_obstacle = bool(np.any(hit & mask))
        return Contacts(base_obstacle, base_base, arm_obstacle, object_obstacle)

    def state(self) -> TeamState:
        """The current state read-out (see the module docstring for what each field means)."""
        n = self.n_robots
        return TeamState(
            time=self.time,
            ee_pos=self._ee_pos,
            ee_vel=self._ee_vel,
            base_pos=self._base_pos,
            base_vel=self._base_vel,
            heading=self._heading,
            yaw_rate=self._yaw_rate,
            axle_pos=self._axle,
            lateral_slip=np.zeros(n),
            arm_angles=self._arm,
            joint_vel=self._joint_vel,
            object_pose=self._object_pose,
            object_vel=self._object_vel,
            grasp_force=self._grasp_force,
            internal_force=self._internal,
            grasp_intact=self._grasp_intact,
            contacts=self._contacts,
            torque_clipped=np.zeros(n),
            singular=self._singular,
        )

    def close(self) -> None:
        """Mark the world closed (nothing to release); idempotent."""
        super().close()
