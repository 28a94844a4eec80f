"""Closed-form decoupling layer for the two-link arm, in scalar Python (the physics hot path).

It computes exactly what :meth:`nmm_envs.sim.dynamics.NominalModel.decoupling_torques`
computes for ``k = 2`` arm joints (the tests hold the two to 1e-9), but per robot with plain
floats: at 240 Hz the generic batched numpy version spends most of its time in numpy's
per-call overhead on 4x4 arrays.

It works in the base frame and in the quasi-velocities ``nu = (v, omega, qd_1, qd_2)``
(forward speed, yaw rate, arm rates), related to ``theta_dot = (w_R, w_L, qd_1, qd_2)`` by
``v = r (w_R + w_L) / 2``, ``omega = r (w_R - w_L) / (2 b)``. In these coordinates the
base-point Jacobian is ``[[1, 0, 0, 0], [0, d, 0, 0]]``, so the base rows of
``J nu_dot = u - J_dot nu`` give ``v_dot`` and ``omega_dot`` directly, and the EE rows leave a
2x2 system for the arm with determinant ``l1 l2 sin q2``. Generalised forces map back to
joint torques by ``tau_theta = T^T tau_nu``: ``tau_R = r/2 tau_v + r/(2b) tau_omega``,
``tau_L = r/2 tau_v - r/(2b) tau_omega``.

Gravity: the arm turns about the base's z axis, which PyBullet tilts by a fraction of a degree
(contact compliance under the arm's weight). The component of gravity in the arm's plane then
drives the arm joints; it is compensated on the arm joints from the measured base attitude
(``G`` of eq. 10). The base itself moves on the horizontal ground, where gravity does no work.
"""

from __future__ import annotations

import math

from .dynamics import NominalModel

__all__ = ["TwoLinkDecoupler"]


class TwoLinkDecoupler:
    """Per-robot closed-form decoupling torques for a robot with exactly two arm links."""

    def __init__(self, model: NominalModel):
        p = model.params
        if p.n_arm_joints != 2:
            raise ValueError("TwoLinkDecoupler needs exactly two arm links")
        self.r, self.b, self.d = p.wheel_radius, p.half_track, p.lookahead
        self.l1, self.l2 = p.link_lengths
        pts = model._points  # composite bodies 0..2, then EE, then base point
        self.m0, self.m1, self.m2 = (float(v) for v in model._body_mass)
        self.s0x, self.s0y = float(pts[0, 0, 0]), float(pts[0, 0, 1])
        self.a1 = float(pts[1, 1, 0])
        self.a2 = float(pts[2, 2, 0])
        self.i0, self.i1, self.i2 = (float(v) for v in model._body_izz)
        self.spin = p.wheel_mass * p.wheel_radius**2 / 2
        self.w0 = p.singularity_threshold
        self.lim_w = p.wheel_torque_limit
        self.lim_1, self.lim_2 = p.arm_torque_limits

    def torques(self, cphi, sphi, q1, q2, wr, wl, q1d, q2d, um, ub, fe, g_base):
        """Decoupling torques of one robot.

        Parameters
        ----------
        cphi, sphi : float
            cos and sin of the heading.
        q1, q2 : float
            Arm angles, rad.
        wr, wl, q1d, q2d : float
            Wheel and arm rates, rad/s.
        um, ub : tuple of 2 floats
            Commanded EE and base-point accelerations in the world frame, m/s^2.
        fe : tuple of 2 floats or None
            Planar force of the object on the EE, world frame, N.
        g_base : tuple of 2 floats or None
            Gravity's component in the base's plane, base frame, m/s^2.

        Returns
        -------
        (tau_R, tau_L, tau_1, tau_2), clipped, singular
        """
        r, b, d, l1, l2 = self.r, self.b, self.d, self.l1, self.l2
        m0, m1, m2 = self.m0, self.m1, self.m2
        v = r * (wr + wl) / 2
        om = r * (wr - wl) / (2 * b)
        p1 = om + q1d
        p2 = p1 + q2d
        c1, s1 = math.cos(q1), math.sin(q1)
        c12, s12 = math.cos(q1 + q2), math.sin(q1 + q2)
        # chain vectors in the base frame
        b1x, b1y = self.a1 * c1, self.a1 * s1  # link-1 com from the shoulder
        b2x, b2y = l1 * c1, l1 * s1  # elbow from the shoulder
        c2x, c2y = self.a2 * c12, self.a2 * s12  # link-2 com from the elbow
        cex, cey = l2 * c12, l2 * s12  # EE from the elbow
        # S = full vector from axle, U = from shoulder, C = from elbow, per body
        s0x, s0y = self.s0x, self.s0y
        s1x, s1y, u1x, u1y = d + b1x, b1y, b1x, b1y
        s2x, s2y = d + b2x + c2x, b2y + c2y
        u2x, u2y = b2x + c2x, b2y + c2y
        vw = v * om
        # velocity-product accelerations: (0, v om) - om^2 A - p1^2 B - p2^2 C
        om2, p12, p22 = om * om, p1 * p1, p2 * p2
        a0x, a0y = -om2 * s0x, vw - om2 * s0y
        a1x, a1y = -om2 * d - p12 * b1x, vw - p12 * b1y
        a2x, a2y = -om2 * d - p12 * b2x - p22 * c2x, vw - p12 * b2y - p22 * c2y
        # mass matrix in nu coordinates (symmetric)
        mt = m0 + m1 + m2
        m00 = mt + 2 * self.spin / r**2
        m01 = -(m0 * s0y + m1 * s1y + m2 * s2y)
        m02 = -(m1 * u1y + m2 * u2y)
        m03 = -m2 * c2y
        i0, i1, i2 = self.i0, self.i1, self.i2
        m11 = (
            m0 * (s0x * s0x + s0y * s0y)
            + m1 * (s1x * s1x + s1y * s1y)
            + m2 * (s2x * s2x + s2y * s2y)
            + i0
            + i1
            + i2
            + 2 * self.spin * b * b / r**2
        )
        m12 = m1 * (s1x * u1x + s1y * u1y) + m2 * (s2x * u2x + s2y * u2y) + i1 + i2
        m13 = m2 * (s2x * c2x + s2y * c2y) + i2
        m22 = m1 * (u1x * u1x + u1y * u1y) + m2 * (u2x * u2x + u2y * u2y) + i1 + i2
        m23 = m2 * (u2x * c2x + u2y * c2y) + i2
        m33 = m2 * (c2x * c2x + c2y * c2y) + i2
        # bias in nu coordinates: sum m J^T avp; columns (1,0), perp(S), perp(U), perp(C)
        # perp(x, y) . (ax, ay) = -y ax + x ay
        f0 = m0 * a0x + m1 * a1x + m2 * a2x
        f1 = (
            m0 * (-s0y * a0x + s0x * a0y)
            + m1 * (-s1y * a1x + s1x * a1y)
            + m2 * (-s2y * a2x + s2x * a2y)
        )
        f2 = m1 * (-u1y * a1x + u1x * a1y) + m2 * (-u2y * a2x + u2x * a2y)
        f3 = m2 * (-c2y * a2x + c2x * a2y)
        # commands into the base frame; subtract the EE's and base point's J_dot nu
        umx, umy = cphi * um[0] + sphi * um[1], -sphi * um[0] + cphi * um[1]
        ubx, uby = cphi * ub[0] + sphi * ub[1], -sphi * ub[0] + cphi * ub[1]
        sex, sey = d + b2x + cex, b2y + cey  # EE from the axle
        uex, uey = b2x + cex, b2y + cey  # EE from the shoulder
        jd_ex = -om2 * d - p12 * b2x - p22 * cex
        jd_ey = vw - p12 * b2y - p22 * cey
        jd_bx, jd_by = -om2 * d, vw
        vdot = ubx - jd_bx
        omdot = (uby - jd_by) / d
        # EE rows: vdot (1,0) + omdot perp(S_e) + q1dd perp(U_e) + q2dd perp(C_e) = um - jd_e
        rx = umx - jd_ex - vdot + omdot * sey
        ry = umy - jd_ey - omdot * sex
        # arm Jacobian columns perp(U_e) = (-uey, uex), perp(C_e) = (-cey, cex)
        ja, jb, jc, jd_ = -uey, -cey, uex, cex  # [[ja, jb], [jc, jd_]]
        det = ja * jd_ - jb * jc  # = l1 l2 sin q2
        singular = abs(det) < self.w0
        if not singular:
            q1dd = (jd_ * rx - jb * ry) / det
            q2dd = (-jc * rx + ja * ry) / det
        else:
            # inertia-weighted damped inverse, as in NominalModel._solve_accelerations
            idet = m22 * m33 - m23 * m23
            w11, w12, w22 = m33 / idet, -m23 / idet, m22 / idet  # M_q^-1
            # W J^T (k x 2): rows = arm joints
            x11, x12 = w11 * ja + w12 * jb, w11 * jc + w12 * jd_
            x21, x22 = w12 * ja + w22 * jb, w12 * jc + w22 * jd_
            a11 = ja * x11 + jb * x21
            a12 = ja * x12 + jb * x22
            a22 = jc * x12 + jd_ * x22
            ratio = min(max(abs(det) / self.w0, 0.0), 1.0)
            lam2 = 0.1 * (a11 + a22) / 2 * (1 - ratio**2) ** 2
            a11 += lam2
            a22 += lam2
            adet = a11 * a22 - a12 * a12
            yx = (a22 * rx - a12 * ry) / adet
            yy = (-a12 * rx + a11 * ry) / adet
            q1dd = x11 * yx + x12 * yy
            q2dd = x21 * yx + x22 * yy
        t0 = m00 * vdot + m01 * omdot + m02 * q1dd + m03 * q2dd + f0
        t1 = m01 * vdot + m11 * omdot + m12 * q1dd + m13 * q2dd + f1
        t2 = m02 * vdot + m12 * omdot + m22 * q1dd + m23 * q2dd + f2
        t3 = m03 * vdot + m13 * omdot + m23 * q1dd + m33 * q2dd + f3
        if fe is not None:
            fx, fy = cphi * fe[0] + sphi * fe[1], -sphi * fe[0] + cphi * fe[1]
            t0 -= fx
            t1 -= -sey * fx + sex * fy
            t2 -= -uey * fx + uex * fy
            t3 -= -cey * fx + cex * fy
        if g_base is not None:
            gx, gy = g_base
            t2 -= m1 * (-u1y * gx + u1x * gy) + m2 * (-u2y * gx + u2x * gy)
            t3 -= m2 * (-c2y * gx + c2x * gy)
        kr, kb = r / 2, r / (2 * b)
        tr = kr * t0 + kb * t1
        tl = kr * t0 - kb * t1
        lw, l1m, l2m = self.lim_w, self.lim_1, self.lim_2
        clipped = abs(tr) > lw or abs(tl) > lw or abs(t2) > l1m or abs(t3) > l2m
        if clipped:
            tr = min(max(tr, -lw), lw)
            tl = min(max(tl, -lw), lw)
            t2 = min(max(t2, -l1m), l1m)
            t3 = min(max(t3, -l2m), l2m)
        return (tr, tl, t2, t3), clipped, singular
