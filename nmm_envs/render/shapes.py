"""Shared drawing geometry of the top-down pictures: colours and outlines (world frame, m)."""

from __future__ import annotations

import numpy as np

from ..sim.robot import ROBOT_COLORS

__all__ = ["ROBOT_COLORS", "OBSTACLE_COLOR", "robot_outlines", "arm_chain", "object_outline"]

"""RGB colour (0-1) of robot i is ``ROBOT_COLORS[i % 8]`` (as in the PyBullet backend)."""
OBSTACLE_COLOR = (0.33, 0.33, 0.36)
"""Fill colour of obstacles, RGB 0-1 (``(84, 84, 92)`` in uint8 frames)."""
OBJECT_COLOR = (0.95, 0.8, 0.2)
WHEEL_COLOR = (0.2, 0.2, 0.2)
BACKGROUND = (1.0, 1.0, 1.0)


def _color(i: int):
    return ROBOT_COLORS[i % len(ROBOT_COLORS)]


# -- geometry (numpy only) ---------------------------------------------------------------------
def _place(local: np.ndarray, origin: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Points ``local`` (m, P, 2) in frames (origin (n, 2), yaw (n,)) -> world (n, m, P, 2)."""
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return origin[:, None, None, :] + np.stack([x, y], axis=-1)


def _rect(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def _robot_shapes(robot) -> np.ndarray:
    """Chassis, right wheel, left wheel and caster outlines in the axle frame, (4, 8, 2)."""
    hx, hy, _ = robot.chassis_half_extents
    r, b, w = robot.wheel_radius, robot.half_track, robot.wheel_width
    ang = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
    caster = np.stack(
        [robot.caster_x + robot.caster_radius * np.cos(ang), robot.caster_radius * np.sin(ang)],
        axis=-1,
    )
    quads = [
        _rect(robot.chassis_com_x - hx, robot.chassis_com_x + hx, -hy, hy),
        _rect(-r, r, -b - w / 2, -b + w / 2),
        _rect(-r, r, b - w / 2, b + w / 2),
    ]
    # repeat corners so every outline has 8 vertices (one array, one transform)
    return np.stack([np.repeat(q, 2, axis=0) for q in quads] + [caster])


def robot_outlines(robot, base_pos, heading) -> np.ndarray:
    """World outlines of each robot's chassis, wheels and caster.

    Parameters
    ----------
    robot : RobotParams
    base_pos : array (n, 2)
        Look-ahead points X_b, m (the axle is ``lookahead`` behind them).
    heading : array (n,)
        Headings, rad.

    Returns
    -------
    ndarray (n, 4, 8, 2)
        Outline vertices (m) of chassis, right wheel, left wheel, caster.
    """
    base_pos = np.asarray(base_pos, dtype=float)
    heading = np.asarray(heading, dtype=float)
    axle = base_pos - robot.lookahead * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return _place(_robot_shapes(robot), axle, heading)


def arm_chain(robot, base_pos, heading, arm_angles) -> np.ndarray:
    """Joint positions shoulder, elbow, ..., arm tip by forward kinematics, (n, k+1, 2), m."""
    psi = np.asarray(heading, float)[:, None] + np.cumsum(np.asarray(arm_angles, float), axis=1)
    links = np.asarray(robot.link_lengths)[None, :, None] * np.stack(
        [np.cos(psi), np.sin(psi)], axis=-1
    )
    base_pos = np.asarray(base_pos, dtype=float)
    return np.concatenate([base_pos[:, None], base_pos[:, None] + np.cumsum(links, axis=1)], 1)


def object_outline(obj, pose) -> np.ndarray:
    """Corners (4, 2) of the object box at pose (x, y, yaw) (m, m, rad)."""
    pose = np.asarray(pose, dtype=float)
    c, h = obj.box_center, obj.box_half_extents
    local = _rect(c[0] - h[0], c[0] + h[0], c[1] - h[1], c[1] + h[1])
    return _place(local[None], pose[None, :2], pose[None, 2])[0, 0]


def _obstacle_outlines(obstacles) -> list[np.ndarray]:
    return [
        _place(_rect(-o.half_extents[0], o.half_extents[0], -o.half_extents[1],
                     o.half_extents[1])[None], o.center[None], np.array([o.yaw]))[0, 0]
        for o in obstacles
    ]


def _baseline_points(scenario, num: int = 1000) -> np.ndarray:
    lo = min(0.0, float(scenario.sigma_ee_init.min()), float(scenario.sigma_base_init.min()))
    return np.asarray(scenario.baseline.position(np.linspace(lo, scenario.sigma_end, num)))


def _edges(scenario) -> np.ndarray:
    adj = np.triu(scenario.adjacency, 1)
    return np.argwhere(adj)
