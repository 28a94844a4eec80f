"""The ideal backend's read-out of the state after a period: one compiled loop for two-link arms.

:func:`derive` computes, for a set of envs, what
:meth:`~nmm_envs.sim.ideal_world.BatchIdealWorld.state` reports besides the integrated
outputs. For two-link arms it is one compiled pass (numba, :func:`two_link_readout`): per robot
the axle position and yaw rate of the look-ahead unicycle, the arm angles (inverse kinematics
at elbow +1, :func:`~nmm_envs.sim.two_link.ik_one`), the manipulability and the ``singular``
flag; per env the object pose (the rigid fit :func:`~nmm_envs.sim.rigid_fit.fit_one`, or the
frozen pose of an env whose grasp broke), the grasp forces (planar ``k (T(pose) g_i - X_m,i)``,
vertical ``-weight share``), the internal forces (planar minus the team mean), the object twist
(:func:`~nmm_envs.sim.rigid_fit.twist_one`) and the grasp force norms; envs whose grasp broke
get zero forces and twist. Other arms take the general numpy path through
:class:`~nmm_envs.sim.dynamics.NominalModel`. The formulas live in
:mod:`~nmm_envs.sim.two_link` and :mod:`~nmm_envs.sim.rigid_fit`, the contacts in
:mod:`~nmm_envs.sim.ideal_contacts`. Joint velocities are computed only when read
(:class:`Lazy`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import two_link
from .ideal_contacts import batch_contacts, readonly
from .rigid_fit import (
    fit_one,
    fit_rigid_2d,
    rigid_velocity_2d,
    transform_one,
    transform_points,
    twist_one,
)
from .two_link import ik_one

__all__ = ["Lazy", "derive", "two_link_readout"]


class Lazy:
    """An array computed on first use (``BatchState`` evaluates it when the field is read),
    once: later calls return the same array."""

    def __init__(self, fn):
        self.fn, self._value = fn, None

    def __call__(self) -> np.ndarray:
        if self._value is None:
            self._value, self.fn = self.fn(), None  # (drops what the computation held)
        return self._value


def derive(w, rows) -> dict:
    """The read-out of the envs ``rows`` (slice or int array) of the ideal world ``w``.

    Returns a dict of arrays with the envs ``rows`` on the leading axis: ``axle_pos``,
    ``yaw_rate``, ``arm_angles``, ``joint_vel`` (a :class:`Lazy` for two-link arms),
    ``singular``, ``object_pose``, ``object_vel``, ``grasp_force``, ``internal_force``,
    ``peak_grasp_force`` and ``contacts`` (a :class:`~nmm_envs.sim.batch_state.BatchContacts`).
    """
    return _two_link(w, rows) if w.model.k == 2 else _general(w, rows)


def _two_link(w, rows) -> dict:
    rp = w.config.robot
    l1, l2 = rp.link_lengths
    index = (np.arange(w.num_envs)[rows] if isinstance(rows, slice)
             else np.asarray(rows, dtype=np.int64))
    out = two_link_readout(
        index, w._heading_dir, w._ee_pos, w._ee_vel, w._base_pos, w._base_vel, w._reach_flag,
        w.out_of_reach, w._intact, w.grasp_points, w._object_pose, w._weight_share,
        lookahead=w._d, l1=l1, l2=l2, threshold=rp.singularity_threshold,
        stiffness=w.config.grasp_stiffness)
    manip = out.pop("manipulability")
    phi, x_m, x_b = w._heading[rows], w._ee_pos[rows], w._base_pos[rows]
    v_b, v_m = w._base_vel[rows], w._ee_vel[rows]
    axle, arm = out["axle_pos"], out["arm_angles"]
    R, n = phi.shape

    def joint_vel():
        # theta_dot is only read out (no observation uses it): computed when first asked for
        m = R * n
        flat_in = (axle.reshape(m, 2), phi.reshape(m), arm.reshape(m, 2), x_b.reshape(m, 2),
                   v_b.reshape(m, 2), v_m.reshape(m, 2))
        low = manip.reshape(m) < rp.singularity_threshold
        return _joint_rates(w, flat_in, low).reshape(R, n, -1)

    out["joint_vel"] = Lazy(joint_vel)
    out["contacts"] = batch_contacts(w, rows, axle, phi, w._heading_dir[rows], arm, x_m, x_b,
                                     out["object_pose"], w._intact[rows])
    return out


def _general(w, rows) -> dict:
    """The numpy read-out (any arm)."""
    model, d = w.model, w._d
    phi = w._heading[rows]
    x_m, v_m = w._ee_pos[rows], w._ee_vel[rows]
    x_b, v_b = w._base_pos[rows], w._base_vel[rows]
    R, n = phi.shape
    cos, sin = np.cos(phi), np.sin(phi)
    axle = x_b - d * np.stack([cos, sin], axis=-1)
    yaw_rate = (-sin * v_b[..., 0] + cos * v_b[..., 1]) / d
    flat = R * n
    arm = model.inverse_kinematics(x_b.reshape(flat, 2), phi.ravel(), x_m.reshape(flat, 2),
                                   elbow=1.0)
    joint_vel, manip = _model_rates(model, axle.reshape(flat, 2), phi.ravel(), arm,
                                    x_b.reshape(flat, 2), v_b.reshape(flat, 2),
                                    v_m.reshape(flat, 2))
    low = (manip < w.config.robot.singularity_threshold).reshape(R, n)
    singular = w._reach_flag[rows] | low | w.out_of_reach[rows]
    # object and grasp (envs whose grasp broke keep their dropped object where it lies)
    intact = w._intact[rows]
    gp = w.grasp_points[rows]
    pose = np.where(intact[:, None], fit_rigid_2d(gp, x_m), w._object_pose[rows])
    planar = w.config.grasp_stiffness * (transform_points(pose, gp) - x_m)
    keep = intact[:, None, None]
    force = np.empty((R, n, 3))
    force[..., :2] = planar
    force[..., 2] = -w._weight_share[rows][:, None]
    force = np.where(keep, force, 0.0)
    internal = np.where(keep, planar - planar.mean(axis=1, keepdims=True), 0.0)
    obj_vel = np.where(intact[:, None], rigid_velocity_2d(pose, gp, v_m), 0.0)
    arm = arm.reshape(R, n, -1)
    contacts = batch_contacts(w, rows, axle, phi, w._heading_dir[rows], arm, x_m, x_b, pose,
                              intact)
    return dict(axle_pos=axle, yaw_rate=yaw_rate, arm_angles=arm,
                joint_vel=joint_vel.reshape(R, n, -1), singular=singular, object_pose=pose,
                object_vel=obj_vel, grasp_force=force, internal_force=internal,
                peak_grasp_force=np.linalg.norm(force, axis=2), contacts=contacts)


def _model_rates(model, axle, phi, arm, x_b, v_b, v_m):
    """theta_dot (m, k+2) and manipulability (m,) from the nominal model (damped inverse)."""
    kin = model.kinematics(axle, phi, arm, np.zeros((len(phi), model.m)))
    return model.joint_velocities(kin, v_m, v_b), kin.manipulability


def _joint_rates(w, flat_in, low: np.ndarray) -> np.ndarray:
    """theta_dot of two-link arms: closed form (:func:`two_link.joint_rates`, equal to
    :meth:`NominalModel.joint_velocities` away from singularities, where the model's
    weighted inverse is the exact inverse), the model's damped inverse where ``low``."""
    axle, phi, arm, x_b, v_b, v_m = flat_in
    rp = w.config.robot
    l1, l2 = rp.link_lengths
    thd = two_link.joint_rates(phi, arm, axle, x_b, v_b, v_m, l1, l2, w._d, rp.wheel_radius,
                               rp.half_track)
    if low.any():
        idx = np.nonzero(low)[0]
        thd[idx] = _model_rates(w.model, axle[idx], phi[idx], arm[idx], x_b[idx], v_b[idx],
                                v_m[idx])[0]
    return thd


def two_link_readout(rows, heading_dir, ee_pos, ee_vel, base_pos, base_vel, reach_flag,
                     out_of_reach, intact, grasp_points, frozen_pose, weight_share, *,
                     lookahead: float, l1: float, l2: float, threshold: float,
                     stiffness: float) -> dict:
    """The read-out of the envs ``rows`` (R of them) of a batch of B teams of n robots.

    Parameters
    ----------
    rows : ndarray (R,) of int
        Which envs.
    heading_dir : ndarray (B, n, 2)
        cos and sin of the headings (:func:`~.heading.heading_direction`).
    ee_pos, ee_vel, base_pos, base_vel : ndarray (B, n, 2)
        X_m (m), its velocity (m/s), X_b (the shoulder, m), its velocity (m/s).
    reach_flag, out_of_reach : ndarray (B, n) of bool
        The period's reach flags (both set ``singular``).
    intact : ndarray (B,) of bool
        Whether the grasp holds.
    grasp_points : ndarray (B, n, 2)
        Body frame, m.
    frozen_pose : ndarray (B, 3)
        The object pose kept by envs whose grasp broke (m, m, rad).
    weight_share : ndarray (B,)
        The object's weight per robot, N.
    lookahead, l1, l2 : float
        d and the link lengths, m.
    threshold : float
        Manipulability below which a robot is singular, m^2.
    stiffness : float
        Grasp stiffness, N/m.

    Returns
    -------
    dict
        ``axle_pos`` (R, n, 2), ``yaw_rate`` (R, n), ``arm_angles`` (R, n, 2),
        ``manipulability`` (R, n), ``singular`` (R, n) bool, ``object_pose`` (R, 3),
        ``object_vel`` (R, 3), ``grasp_force`` (R, n, 3), ``internal_force`` (R, n, 2),
        ``peak_grasp_force`` (R, n): units as in :class:`~nmm_envs.sim.state.TeamState`.
    """
    R, n = len(rows), heading_dir.shape[1]
    out = dict(axle_pos=np.empty((R, n, 2)), yaw_rate=np.empty((R, n)),
               arm_angles=np.empty((R, n, 2)), manipulability=np.empty((R, n)),
               singular=np.empty((R, n), dtype=np.bool_), object_pose=np.empty((R, 3)),
               object_vel=np.empty((R, 3)), grasp_force=np.empty((R, n, 3)),
               internal_force=np.empty((R, n, 2)), peak_grasp_force=np.empty((R, n)))
    f = readonly
    _kernel(f(rows, np.int64), f(heading_dir), f(ee_pos), f(ee_vel), f(base_pos), f(base_vel),
            f(reach_flag, np.bool_), f(out_of_reach, np.bool_), f(intact, np.bool_),
            f(grasp_points), f(frozen_pose), f(weight_share), float(lookahead), float(l1),
            float(l2), float(threshold), float(stiffness), out["axle_pos"], out["yaw_rate"],
            out["arm_angles"], out["manipulability"], out["singular"], out["object_pose"],
            out["object_vel"], out["grasp_force"], out["internal_force"],
            out["peak_grasp_force"])
    return out


@numba.njit(nogil=True)
def _kernel(rows, hdir, x_m, v_m, x_b, v_b, reach_flag, out_of_reach, intact, gp, frozen,
            weight, d, l1, l2, threshold, k, axle, yaw_rate, arm, manip, singular, pose,
            obj_vel, force, internal, peak):  # pragma: no cover - compiled
    n = hdir.shape[1]
    grasp = np.empty((1, n, 2))  # the grasp points in the world
    for r in range(rows.shape[0]):
        b = rows[r]
        for i in range(n):
            c, s = hdir[b, i, 0], hdir[b, i, 1]
            axle[r, i, 0] = x_b[b, i, 0] - d * c
            axle[r, i, 1] = x_b[b, i, 1] - d * s
            yaw_rate[r, i] = (-s * v_b[b, i, 0] + c * v_b[b, i, 1]) / d
            rx, ry = x_m[b, i, 0] - x_b[b, i, 0], x_m[b, i, 1] - x_b[b, i, 1]
            q1, q2, s2 = ik_one(c * rx + s * ry, -s * rx + c * ry, l1, l2, 1.0)
            arm[r, i, 0], arm[r, i, 1] = q1, q2
            mu = abs(l1 * l2 * s2)  # two_link.manipulability: l1 l2 |sin q2|
            manip[r, i] = mu
            singular[r, i] = reach_flag[b, i] or mu < threshold or out_of_reach[b, i]
        if intact[b]:
            pose[r, 0], pose[r, 1], pose[r, 2], c, s = fit_one(gp, x_m, b)
        else:
            pose[r, 0], pose[r, 1], pose[r, 2] = frozen[b, 0], frozen[b, 1], frozen[b, 2]
            c, s = math.cos(frozen[b, 2]), math.sin(frozen[b, 2])
        if not intact[b]:
            for i in range(n):
                force[r, i, 0] = force[r, i, 1] = force[r, i, 2] = 0.0
                internal[r, i, 0] = internal[r, i, 1] = 0.0
                peak[r, i] = 0.0
            obj_vel[r, 0] = obj_vel[r, 1] = obj_vel[r, 2] = 0.0
            continue
        transform_one(pose[r, 0], pose[r, 1], c, s, gp, b, grasp, 0)
        mx = my = 0.0
        fz = -weight[b]
        for i in range(n):
            fx = k * (grasp[0, i, 0] - x_m[b, i, 0])
            fy = k * (grasp[0, i, 1] - x_m[b, i, 1])
            force[r, i, 0], force[r, i, 1], force[r, i, 2] = fx, fy, fz
            peak[r, i] = math.sqrt(fx * fx + fy * fy + fz * fz)
            mx += fx
            my += fy
        mx, my = mx / n, my / n
        for i in range(n):
            internal[r, i, 0] = force[r, i, 0] - mx
            internal[r, i, 1] = force[r, i, 1] - my
        obj_vel[r, 0], obj_vel[r, 1], obj_vel[r, 2] = twist_one(pose[r, 0], pose[r, 1], grasp, 0,
                                                                v_m, b)
