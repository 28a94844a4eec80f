"""Least-squares rigid fit of a planar point set (2-D Kabsch / Procrustes without scaling)."""

from __future__ import annotations

import numpy as np

__all__ = ["fit_rigid_2d", "rigid_velocity_2d", "transform_points"]


def fit_rigid_2d(local: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Pose (x, y, yaw) minimising ``sum_i |R(yaw) local_i + (x, y) - world_i|^2``.

    Parameters
    ----------
    local : array (n, 2)
        Points in the body frame (e.g. grasp points), m.
    world : array (n, 2)
        Measured points in the world frame, m.

    Returns
    -------
    ndarray (3,)
        The body frame's pose. With a single point the yaw is 0.
    """
    local = np.asarray(local, dtype=float)
    world = np.asarray(world, dtype=float)
    cl, cw = local.mean(axis=0), world.mean(axis=0)
    a, b = local - cl, world - cw
    if len(local) == 1:
        yaw = 0.0
    else:
        # maximise sum b_i . R a_i  ->  yaw = atan2(sum a x b, sum a . b)
        cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
        dot = float(np.sum(a * b))
        yaw = float(np.arctan2(cross, dot))
    c, s = np.cos(yaw), np.sin(yaw)
    t = cw - np.array([c * cl[0] - s * cl[1], s * cl[0] + c * cl[1]])
    return np.array([t[0], t[1], yaw])


def transform_points(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World coordinates (n, 2) of body-frame points ``local`` (n, 2) for ``pose`` (3,)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    local = np.asarray(local, dtype=float)
    return np.stack(
        [c * local[:, 0] - s * local[:, 1] + pose[0], s * local[:, 0] + c * local[:, 1] + pose[1]],
        axis=1,
    )


def rigid_velocity_2d(pose: np.ndarray, local: np.ndarray, world_vel: np.ndarray) -> np.ndarray:
    """Least-squares rigid twist (vx, vy, omega) of the body frame from point velocities.

    Minimises ``sum_i |v + omega perp(r_i) - world_vel_i|^2`` with ``r_i`` the world offsets of
    the points from the body frame's origin at ``pose``.
    """
    pts = transform_points(pose, local)
    r = pts - pose[:2]
    world_vel = np.asarray(world_vel, dtype=float)
    if len(r) == 1:
        return np.array([world_vel[0, 0], world_vel[0, 1], 0.0])
    rc = r - r.mean(axis=0)
    vc = world_vel - world_vel.mean(axis=0)
    omega = float(np.sum(rc[:, 0] * vc[:, 1] - rc[:, 1] * vc[:, 0]) / np.sum(rc**2))
    v = world_vel.mean(axis=0) - omega * np.array([-r[:, 1].mean(), r[:, 0].mean()])
    return np.array([v[0], v[1], omega])
