"""The state read-out shared by both backends, and the command checks."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["TeamState", "Contacts", "as_commands"]


@dataclass(frozen=True)
class Contacts:
    """Contacts during the last control period (non-ground contacts only).

    A flag is set when the contact happened at any physics substep of the period (the PyBullet
    backend samples every substep; the ideal backend checks the state at the period's end).

    Attributes
    ----------
    base_obstacle : ndarray (n,) of bool
        A robot's base (chassis, wheels, caster) touched an obstacle.
    base_base : ndarray (n,) of bool
        A robot's base touched another robot's base.
    arm_obstacle : ndarray (n,) of bool
        A robot's arm or EE touched an obstacle.
    object_obstacle : bool
        The carried object touched an obstacle.
    substeps : int
        Number of physics substeps of the period with any of these contacts (0 when none;
        the ideal backend reports 1 for a contact at the period's end).
    """

    base_obstacle: np.ndarray
    base_base: np.ndarray
    arm_obstacle: np.ndarray
    object_obstacle: bool
    substeps: int = 0

    @property
    def any(self) -> bool:
        """Whether any contact other than with the ground happened."""
        return bool(
            self.base_obstacle.any()
            or self.base_base.any()
            or self.arm_obstacle.any()
            or self.object_obstacle
        )


@dataclass(frozen=True)
class TeamState:
    """Read-out of a team after a control period. n robots, k arm joints, m = 2 + k.

    Attributes
    ----------
    time : float
        Simulated time, s.
    ee_pos, ee_vel : ndarray (n, 2)
        Task-space state: EE position X_m (m) and velocity (m/s).
    base_pos, base_vel : ndarray (n, 2)
        Null-space state: look-ahead point X_b (m) and velocity (m/s).
    heading, yaw_rate : ndarray (n,)
        Base heading phi (rad) and its rate (rad/s).
    axle_pos : ndarray (n, 2)
        Axle centre, m.
    lateral_slip : ndarray (n,)
        Velocity of the axle centre across the heading, m/s (zero for perfect rolling).
    arm_angles : ndarray (n, k)
        Arm joint angles, rad.
    joint_vel : ndarray (n, m)
        theta_dot = [w_R, w_L, arm rates], rad/s.
    object_pose : ndarray (3,)
        Object frame (x, y in m, yaw in rad).
    object_vel : ndarray (3,)
        Object frame velocity (vx, vy in m/s, yaw rate in rad/s).
    grasp_force : ndarray (n, 3)
        Force the object exerts on each EE through its grasp, world frame, N.
    internal_force : ndarray (n, 2)
        Internal-force estimate of eq. 22 with equal contribution ratios c_i = 1/n: the planar
        grasp force minus the team's mean planar grasp force, N.
    grasp_intact : bool
        False once a grasp force has exceeded the limit (the grasps are released).
    contacts : Contacts
        Contacts during the last control period.
    torque_clipped : ndarray (n,)
        Fraction of the last period's physics steps in which a torque hit its limit.
    singular : ndarray (n,) of bool
        Whether the damped inverse was needed during the last period.
    peak_grasp_force : ndarray (n,) or None
        Largest grasp-force norm (3-D, N) of each robot over the last period's physics substeps
        (the ideal backend: the norm at the period's end). None means: not measured, use the
        norm of ``grasp_force``.
    """

    time: float
    ee_pos: np.ndarray
    ee_vel: np.ndarray
    base_pos: np.ndarray
    base_vel: np.ndarray
    heading: np.ndarray
    yaw_rate: np.ndarray
    axle_pos: np.ndarray
    lateral_slip: np.ndarray
    arm_angles: np.ndarray
    joint_vel: np.ndarray
    object_pose: np.ndarray
    object_vel: np.ndarray
    grasp_force: np.ndarray
    internal_force: np.ndarray
    grasp_intact: bool
    contacts: Contacts
    torque_clipped: np.ndarray
    singular: np.ndarray
    peak_grasp_force: np.ndarray | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = v.copy()
                v.setflags(write=False)
                object.__setattr__(self, f.name, v)

    @property
    def n_robots(self) -> int:
        return self.ee_pos.shape[0]

    @property
    def peak_internal_force(self) -> float:
        """Largest internal-force magnitude in the team, N."""
        return float(np.linalg.norm(self.internal_force, axis=1).max())


def as_commands(value, n: int, name: str) -> np.ndarray:
    """Validate a team command and return it as a float array of shape (n, 2).

    ``value`` is an array of shape (n, 2), or a mapping ``{robot_index: (2,) array}`` that names
    every robot exactly once. Raises ``ValueError`` naming the problem for wrong shapes, NaN or
    inf entries, and unknown or missing robots.
    """
    if isinstance(value, Mapping):
        unknown = [
            key for key in value if not (isinstance(key, (int, np.integer)) and 0 <= key < n)
        ]
        if unknown:
            raise ValueError(f"{name}: unknown robot id(s) {unknown!r}; valid ids are 0..{n - 1}")
        missing = sorted(set(range(n)) - {int(k) for k in value})
        if missing:
            raise ValueError(f"{name}: no command for robot(s) {missing}")
        rows = []
        for i in range(n):
            row = np.asarray(value[i], dtype=float)
            if row.shape != (2,):
                raise ValueError(f"{name}[{i}] must have shape (2,), got {row.shape}")
            rows.append(row)
        arr = np.stack(rows)
    else:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a numeric array of shape ({n}, 2): {exc}") from None
        if arr.shape != (n, 2):
            raise ValueError(f"{name} must have shape ({n}, 2), got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        robots = sorted(set(np.nonzero(bad)[0].tolist()))
        raise ValueError(f"{name} contains NaN or inf for robot(s) {robots}: {arr.tolist()}")
    return arr
