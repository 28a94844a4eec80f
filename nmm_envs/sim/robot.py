"""Physical parameters of one nonholonomic mobile manipulator (NMM), and its URDF.

The :class:`RobotParams` dataclass is the single source of truth for the robot: the URDF that
PyBullet simulates is generated from it (:func:`robot_urdf`), and the nominal model used by the
decoupling controller (:mod:`nmm_envs.sim.dynamics`) is computed from the same numbers, so the
plant and the controller's model can only differ through what PyBullet adds on purpose
(contacts, friction, the carried object, disturbances).

Geometry (all lengths in metres, base frame: x forward, y left, z up, origin at the middle of
the wheel axle, on the axle's height):

* two driven wheels of radius ``wheel_radius`` at ``y = +-half_track``; they look like
  cylinders but collide as spheres of the same radius, which touch the flat ground in exactly
  one point below the axle (Bullet's cylinder-plane contact jitters between the rim's edges and
  makes a parked robot creep);
* a passive caster (a frictionless sphere) at ``x = caster_x``;
* a box chassis whose centre of mass lies at ``x = chassis_com_x``;
* a planar arm whose shoulder sits above the *look-ahead point* ``x = lookahead`` (the null-space
  output X_b of the paper), with revolute joints about the vertical axis. The end effector (EE)
  is a small sphere at the tip of the last link. With the shoulder on the look-ahead point the
  EE-to-base offset of a scenario is exactly the arm's reach, which makes reach checks exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import two_link

__all__ = ["ROBOT_COLORS", "RobotParams", "robot_urdf"]

ROBOT_COLORS = (
    (0.15, 0.35, 0.85),
    (0.1, 0.1, 0.1),
    (0.85, 0.15, 0.15),
    (0.2, 0.65, 0.3),
    (0.6, 0.3, 0.75),
    (0.9, 0.55, 0.1),
    (0.2, 0.7, 0.75),
    (0.55, 0.55, 0.55),
)
"""RGB colour (0-1) of robot i: ``ROBOT_COLORS[i % 8]``, in the simulation and in every plot."""


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of one NMM (SI units: m, kg, N m).

    Parameters
    ----------
    wheel_radius, half_track : float
        Wheel radius r and half the distance between the wheels b, in m.
    wheel_mass, wheel_width : float
        Mass (kg) and width (m) of each driven wheel (a solid cylinder).
    lookahead : float
        Distance d > 0 of the look-ahead point (and the arm's shoulder) ahead of the axle, m.
        At d = 0 the base-point Jacobian has rank 1.
    chassis_mass : float
        Chassis mass, kg.
    chassis_half_extents : tuple of 3 floats
        Half sizes of the chassis box, m.
    chassis_com_x : float
        x of the chassis centre (and centre of mass) in the base frame, m.
    caster_x, caster_radius, caster_mass : float
        Position (m), radius (m) and mass (kg) of the frictionless caster sphere.
    arm_height : float
        Height of the arm's plane above the ground, m.
    link_lengths, link_masses : tuple of floats
        Lengths (m) and masses (kg) of the arm links (thin rods), shoulder first; at least 2.
    link_radius : float
        Radius of the arm links, m (geometry and inertia).
    ee_mass, ee_radius : float
        Mass (kg) and radius (m) of the EE sphere at the tip of the last link.
    wheel_torque_limit : float
        Bound on each wheel torque, N m.
    arm_torque_limits : tuple of floats
        Bound on each arm joint torque, N m.
    wheel_friction : float
        Coulomb friction coefficient of the wheels on the ground (the caster has none).
    elbow_limits : tuple of 2 floats
        Range of the second arm joint, rad, within (0, pi): the elbow stays on one side
        (the inverse kinematics' ``elbow=+1`` solution) and stops short of the stretched and
        the folded arm, where the arm would otherwise pass through its singularity and flip.
    singularity_threshold : float
        Arm manipulability (m^2, the area l1 l2 |sin q2| for two links) below which the
        decoupling layer switches to a damped inverse and flags the robot as singular.
    """

    wheel_radius: float = 0.1
    half_track: float = 0.2
    wheel_mass: float = 1.0
    wheel_width: float = 0.04
    lookahead: float = 0.25
    chassis_mass: float = 25.0
    chassis_half_extents: tuple[float, float, float] = (0.28, 0.16, 0.06)
    chassis_com_x: float = 0.12
    caster_x: float = 0.34
    caster_radius: float = 0.04
    caster_mass: float = 0.2
    arm_height: float = 0.32
    link_lengths: tuple[float, ...] = (0.4, 0.4)
    link_masses: tuple[float, ...] = (1.5, 1.0)
    link_radius: float = 0.025
    ee_mass: float = 0.2
    ee_radius: float = 0.03
    wheel_torque_limit: float = 30.0
    arm_torque_limits: tuple[float, ...] = (40.0, 25.0)
    wheel_friction: float = 1.2
    singularity_threshold: float = 0.012
    elbow_limits: tuple[float, float] = (0.05, math.pi - 0.05)

    def __post_init__(self) -> None:
        positive = {
            "wheel_radius": self.wheel_radius,
            "half_track": self.half_track,
            "wheel_mass": self.wheel_mass,
            "wheel_width": self.wheel_width,
            "lookahead": self.lookahead,
            "chassis_mass": self.chassis_mass,
            "caster_radius": self.caster_radius,
            "caster_mass": self.caster_mass,
            "arm_height": self.arm_height,
            "link_radius": self.link_radius,
            "ee_mass": self.ee_mass,
            "ee_radius": self.ee_radius,
            "wheel_torque_limit": self.wheel_torque_limit,
            "wheel_friction": self.wheel_friction,
            "singularity_threshold": self.singularity_threshold,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(
                    f"RobotParams.{name} must be a positive finite number, got {value!r}"
                )
        if len(self.chassis_half_extents) != 3 or min(self.chassis_half_extents) <= 0:
            raise ValueError(
                f"RobotParams.chassis_half_extents must be 3 positive numbers, "
                f"got {self.chassis_half_extents!r}"
            )
        k = len(self.link_lengths)
        if k < 2:
            raise ValueError(
                f"the arm needs at least 2 links, got link_lengths={self.link_lengths!r}"
            )
        for name in ("link_masses", "arm_torque_limits"):
            seq = getattr(self, name)
            if len(seq) != k:
                raise ValueError(
                    f"RobotParams.{name} needs {k} entries (one per link), got {seq!r}"
                )
        for name in ("link_lengths", "link_masses", "arm_torque_limits"):
            seq = getattr(self, name)
            if not all(np.isfinite(v) and v > 0 for v in seq):
                raise ValueError(
                    f"RobotParams.{name} must all be positive finite numbers, got {seq!r}"
                )
        lo, hi = self.elbow_limits
        if not (0.0 < lo < hi < math.pi):
            raise ValueError(
                f"RobotParams.elbow_limits must satisfy 0 < lo < hi < pi, got {self.elbow_limits!r}"
            )
        if self.caster_x <= 0:
            raise ValueError("RobotParams.caster_x must be > 0 (the caster is ahead of the axle)")
        if not 0 < self.chassis_com_x < self.caster_x:
            raise ValueError(
                "RobotParams.chassis_com_x must lie between the axle and the caster "
                f"(0 < {self.chassis_com_x} < {self.caster_x}), or the robot tips over"
            )
        chassis_top = self.wheel_radius + self.chassis_half_extents[2]
        if self.arm_height - self.link_radius <= chassis_top:
            raise ValueError(
                f"RobotParams.arm_height={self.arm_height} puts the arm into the chassis "
                f"(chassis top at {chassis_top:.3f} m)"
            )
        if self.half_track - self.wheel_width / 2 <= self.chassis_half_extents[1]:
            raise ValueError(
                "the wheels overlap the chassis: half_track too small for the chassis width"
            )

    # -- derived quantities -------------------------------------------------------------------
    @property
    def n_arm_joints(self) -> int:
        """Number of arm joints (= links)."""
        return len(self.link_lengths)

    @property
    def n_joints(self) -> int:
        """Number of independent velocities theta_dot = [wheel_R, wheel_L, arm joints] (eq. 3)."""
        return 2 + self.n_arm_joints

    @property
    def torque_limits(self) -> np.ndarray:
        """Torque bounds per independent joint, shape (n_joints,), N m."""
        return np.array([self.wheel_torque_limit] * 2 + list(self.arm_torque_limits), dtype=float)

    @property
    def max_reach(self) -> float:
        """Largest EE distance from the shoulder (fully stretched arm), m."""
        return float(sum(self.link_lengths))

    def reach_interval(self) -> tuple[float, float]:
        """EE-to-shoulder distances (m) reachable with manipulability above the threshold.

        Computed by sweeping the arm's configuration space; for two links this is the set of
        distances rho with l1 l2 |sin q2| >= ``singularity_threshold``.
        """
        ls = np.asarray(self.link_lengths)
        if len(ls) == 2:
            return two_link.reach_interval(float(ls[0]), float(ls[1]), self.singularity_threshold)
        # more links: the outer links can fold back, the reach is wider; use a grid sweep of the
        # two outermost joints with the rest straight (a conservative inner estimate)
        inner = float(ls[:-1].sum())
        l2 = float(ls[-1])
        sub = RobotParams(
            link_lengths=(inner, l2),
            link_masses=(1.0, 1.0),
            arm_torque_limits=(1.0, 1.0),
            singularity_threshold=self.singularity_threshold,
        )
        return sub.reach_interval()

    def check_reach(self, distances, what: str = "EE-to-base offsets") -> None:
        """Raise ``ValueError`` if any EE-to-base-point distance (m) is outside the reach.

        Parameters
        ----------
        distances : array_like
            Distances between an EE and its base's look-ahead point, m.
        what : str
            What the distances are, for the error message.
        """
        d = np.asarray(distances, dtype=float).ravel()
        lo, hi = self.reach_interval()
        if not np.all(np.isfinite(d)):
            raise ValueError(f"{what} contain NaN or inf: {d!r}")
        bad = (d < lo) | (d > hi)
        if np.any(bad):
            raise ValueError(
                f"arm reach too short for the {what}: distances {np.round(d[bad], 3).tolist()} m "
                f"lie outside the well-conditioned reach [{lo:.3f}, {hi:.3f}] m of "
                f"link_lengths={self.link_lengths}"
            )


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    """Principal inertias of a solid box with full side lengths sx, sy, sz."""
    return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)


def _inertial(m: float, xyz, ixx: float, iyy: float, izz: float) -> str:
    x, y, z = xyz
    return (
        f'<inertial><origin xyz="{x:.9g} {y:.9g} {z:.9g}" rpy="0 0 0"/><mass value="{m:.9g}"/>'
        f'<inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/>'
        "</inertial>"
    )


def robot_urdf(p: RobotParams, color=(0.2, 0.4, 0.8)) -> str:
    """URDF text of one NMM generated from ``p``.

    Joint order (PyBullet joint indices): 0 right wheel, 1 left wheel, 2 caster (fixed),
    3 .. 2+k arm joints, 3+k EE (fixed). The wheel joints turn about +y (positive = forward).
    The base link's frame is the axle centre.
    """
    r, b = p.wheel_radius, p.half_track
    hx, hy, hz = p.chassis_half_extents
    rgba = f"{color[0]} {color[1]} {color[2]} 1"
    z_arm = p.arm_height - r  # arm plane height relative to the base frame (axle height)
    parts = ['<?xml version="1.0"?>', '<robot name="nmm">']
    parts.append('<material name="body"><color rgba="' + rgba + '"/></material>')
    parts.append('<material name="dark"><color rgba="0.15 0.15 0.15 1"/></material>')
    parts.append('<material name="arm"><color rgba="0.9 0.6 0.1 1"/></material>')
    cx = p.chassis_com_x
    ixx, iyy, izz = _box_inertia(p.chassis_mass, 2 * hx, 2 * hy, 2 * hz)
    column_h = z_arm - hz
    parts.append(
        '<link name="base_link">'
        + _inertial(p.chassis_mass, (cx, 0, 0), ixx, iyy, izz)
        + f'<visual><origin xyz="{cx} 0 0"/><geometry><box size="{2 * hx} {2 * hy} {2 * hz}"/>'
        '</geometry><material name="body"/></visual>'
        f'<visual><origin xyz="{p.lookahead} 0 {hz + column_h / 2}"/><geometry>'
        f'<cylinder radius="{1.5 * p.link_radius}" length="{column_h}"/></geometry>'
        '<material name="dark"/></visual>'
        f'<collision><origin xyz="{cx} 0 0"/><geometry><box size="{2 * hx} {2 * hy} {2 * hz}"/>'
        "</geometry></collision></link>"
    )
    w_ixx = p.wheel_mass * (3 * r**2 + p.wheel_width**2) / 12
    w_iyy = p.wheel_mass * r**2 / 2
    for name, y in (("wheel_right", -b), ("wheel_left", b)):
        geom = f'<cylinder radius="{r}" length="{p.wheel_width}"/>'
        parts.append(
            f'<link name="{name}">'
            + _inertial(p.wheel_mass, (0, 0, 0), w_ixx, w_iyy, w_ixx)
            + f'<visual><origin rpy="1.5707963267948966 0 0"/><geometry>{geom}</geometry>'
            '<material name="dark"/></visual>'
            f'<collision><geometry><sphere radius="{r}"/></geometry></collision></link>'
        )
        parts.append(
            f'<joint name="{name}_joint" type="continuous"><parent link="base_link"/>'
            f'<child link="{name}"/><origin xyz="0 {y} 0"/><axis xyz="0 1 0"/>'
            f'<limit effort="{p.wheel_torque_limit}" velocity="100"/>'
            '<dynamics damping="0" friction="0"/></joint>'
        )
    rc = p.caster_radius
    ci = 0.4 * p.caster_mass * rc**2
    parts.append(
        '<link name="caster">'
        + _inertial(p.caster_mass, (0, 0, 0), ci, ci, ci)
        + f'<visual><geometry><sphere radius="{rc}"/></geometry><material name="dark"/></visual>'
        f'<collision><geometry><sphere radius="{rc}"/></geometry></collision></link>'
        f'<joint name="caster_joint" type="fixed"><parent link="base_link"/><child link="caster"/>'
        f'<origin xyz="{p.caster_x} 0 {rc - r}"/></joint>'
    )
    parent = "base_link"
    origin = (p.lookahead, 0.0, z_arm)
    for i, (length, mass) in enumerate(zip(p.link_lengths, p.link_masses, strict=True)):
        name = f"arm_link{i + 1}"
        rod_i = mass * (3 * p.link_radius**2 + length**2) / 12
        rod_a = mass * p.link_radius**2 / 2
        geom = f'<cylinder radius="{p.link_radius}" length="{length}"/>'
        parts.append(
            f'<link name="{name}">'
            + _inertial(mass, (length / 2, 0, 0), rod_a, rod_i, rod_i)
            + f'<visual><origin xyz="{length / 2} 0 0" rpy="0 1.5707963267948966 0"/>'
            f'<geometry>{geom}</geometry><material name="arm"/></visual>'
            f'<collision><origin xyz="{length / 2} 0 0" rpy="0 1.5707963267948966 0"/>'
            f"<geometry>{geom}</geometry></collision></link>"
        )
        if i == 1:  # the elbow keeps to one side: it stops short of the stretched/folded arm
            lo, hi = p.elbow_limits
            kind, limits = "revolute", f'lower="{lo}" upper="{hi}" '
        else:
            kind, limits = "continuous", ""
        parts.append(
            f'<joint name="arm_joint{i + 1}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="{name}"/><origin xyz="{origin[0]} {origin[1]} {origin[2]}"/>'
            f'<axis xyz="0 0 1"/><limit {limits}effort="{p.arm_torque_limits[i]}" velocity="100"/>'
            '<dynamics damping="0" friction="0"/></joint>'
        )
        parent = name
        origin = (length, 0.0, 0.0)
    ei = 0.4 * p.ee_mass * p.ee_radius**2
    parts.append(
        '<link name="end_effector">'
        + _inertial(p.ee_mass, (0, 0, 0), ei, ei, ei)
        + f'<visual><geometry><sphere radius="{p.ee_radius}"/></geometry>'
        '<material name="dark"/></visual>'
        f'<collision><geometry><sphere radius="{p.ee_radius}"/></geometry></collision></link>'
        f'<joint name="ee_joint" type="fixed"><parent link="{parent}"/>'
        f'<child link="end_effector"/><origin xyz="{origin[0]} 0 0"/></joint>'
    )
    parts.append("</robot>")
    return "\n".join(parts)
