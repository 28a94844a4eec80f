"""The ideal backend's per-step read-out of two-link teams, fused into one compiled loop (numba).

For every env of a set of rows and every robot it computes what
:meth:`~nmm_envs.sim.ideal_world.BatchIdealWorld._derive` reports: the axle position and yaw
rate of the look-ahead unicycle, the arm angles (two-link inverse kinematics at elbow +1,
:func:`~nmm_envs.sim.two_link.ik_one`), the manipulability and the ``singular`` flag, the
object pose (the rigid fit :func:`~nmm_envs.sim.rigid_fit.fit_one`, or the frozen pose of an
env whose grasp broke), the grasp forces (planar ``k (T(pose) g_i - X_m,i)``, vertical
``-weight share``), the internal forces (planar minus the team mean), the object twist
(:func:`~nmm_envs.sim.rigid_fit.twist_one`) and the grasp force norms. Envs whose grasp broke
get zero forces and twist. The formulas themselves live in :mod:`~nmm_envs.sim.two_link` and
:mod:`~nmm_envs.sim.rigid_fit`; the general (any-arm) numpy read-out stays in
:mod:`~nmm_envs.sim.ideal_world`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .rigid_fit import fit_one, transform_one, twist_one
from .two_link import ik_one

__all__ = ["two_link_readout"]


def two_link_readout(rows, heading, ee_pos, ee_vel, base_pos, base_vel, reach_flag,
                     out_of_reach, intact, grasp_points, frozen_pose, weight_share, *,
                     lookahead: float, l1: float, l2: float, threshold: float,
                     stiffness: float) -> dict:
    """The read-out of the envs ``rows`` (R of them) of a batch of B teams of n robots.

    Parameters
    ----------
    rows : ndarray (R,) of int
        Which envs.
    heading : ndarray (B, n)
        Headings, rad.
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
    R, n = len(rows), heading.shape[1]
    out = dict(axle_pos=np.empty((R, n, 2)), yaw_rate=np.empty((R, n)),
               arm_angles=np.empty((R, n, 2)), manipulability=np.empty((R, n)),
               singular=np.empty((R, n), dtype=np.bool_), object_pose=np.empty((R, 3)),
               object_vel=np.empty((R, 3)), grasp_force=np.empty((R, n, 3)),
               internal_force=np.empty((R, n, 2)), peak_grasp_force=np.empty((R, n)))
    _kernel(rows, heading, ee_pos, ee_vel, base_pos, base_vel, reach_flag, out_of_reach, intact,
            grasp_points, frozen_pose, weight_share, float(lookahead), float(l1), float(l2),
            float(threshold), float(stiffness), out["axle_pos"], out["yaw_rate"],
            out["arm_angles"], out["manipulability"], out["singular"], out["object_pose"],
            out["object_vel"], out["grasp_force"], out["internal_force"],
            out["peak_grasp_force"])
    return out


@numba.njit(nogil=True)
def _kernel(rows, heading, x_m, v_m, x_b, v_b, reach_flag, out_of_reach, intact, gp, frozen,
            weight, d, l1, l2, threshold, k, axle, yaw_rate, arm, manip, singular, pose,
            obj_vel, force, internal, peak):  # pragma: no cover - compiled
    n = heading.shape[1]
    grasp = np.empty((n, 2))  # the grasp points in the world
    for r in range(rows.shape[0]):
        b = rows[r]
        for i in range(n):
            p = heading[b, i]
            c, s = math.cos(p), math.sin(p)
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
            c, s = fit_one(gp[b], x_m[b], pose[r])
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
        transform_one(pose[r, 0], pose[r, 1], c, s, gp[b], grasp)
        mx = my = 0.0
        fz = -weight[b]
        for i in range(n):
            fx = k * (grasp[i, 0] - x_m[b, i, 0])
            fy = k * (grasp[i, 1] - x_m[b, i, 1])
            force[r, i, 0], force[r, i, 1], force[r, i, 2] = fx, fy, fz
            peak[r, i] = math.sqrt(fx * fx + fy * fy + fz * fz)
            mx += fx
            my += fy
        mx, my = mx / n, my / n
        for i in range(n):
            internal[r, i, 0] = force[r, i, 0] - mx
            internal[r, i, 1] = force[r, i, 1] - my
        twist_one(pose[r, 0], pose[r, 1], grasp, v_m[b], obj_vel[r])
