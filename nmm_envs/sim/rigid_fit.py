"""Least-squares rigid fit of a planar point set (2-D Kabsch / Procrustes without scaling).

Every function broadcasts over leading axes: points ``(..., n, 2)`` give poses ``(..., 3)``,
so one call fits the object of every env of a batch.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fit_rigid_2d", "rigid_velocity_2d", "transform_points"]


def fit_rigid_2d(local: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Pose (x, y, yaw) minimising ``sum_i |R(yaw) local_i + (x, y) - world_i|^2``.

    Parameters
    ----------
    local : array (..., n, 2)
        Points in the body frame (e.g. grasp points), m.
    world : array (..., n, 2)
        Measured points in the world frame, m.

    Returns
    -------
    ndarray (..., 3)
        The body frame's pose. With a single point the yaw is 0.
    """
    local = np.asarray(local, dtype=float)
    world = np.asarray(world, dtype=float)
    cl, cw = local.mean(axis=-2), world.mean(axis=-2)
    a, b = local - cl[..., None, :], world - cw[..., None, :]
    if local.shape[-2] == 1:
        yaw = np.zeros(np.broadcast_shapes(cl.shape, cw.shape)[:-1])
    else:
        # maximise sum b_i . R a_i  ->  yaw = atan2(sum a x b, sum a . b)
        cross = np.sum(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], axis=-1)
        dot = np.sum(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1], axis=-1)
        yaw = np.arctan2(cross, dot)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty(yaw.shape + (3,))
    out[..., 0] = cw[..., 0] - (c * cl[..., 0] - s * cl[..., 1])
    out[..., 1] = cw[..., 1] - (s * cl[..., 0] + c * cl[..., 1])
    out[..., 2] = yaw
    return out


def transform_points(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World coordinates (..., n, 2) of body-frame points ``local`` (..., n, 2) at ``pose``."""
    pose = np.asarray(pose, dtype=float)
    local = np.asarray(local, dtype=float)
    c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])  # (..., 1)
    out = np.empty(np.broadcast_shapes(local.shape, pose.shape[:-1] + (1, 2)))
    out[..., 0] = c * local[..., 0] - s * local[..., 1] + pose[..., 0:1]
    out[..., 1] = s * local[..., 0] + c * local[..., 1] + pose[..., 1:2]
    return out


def rigid_velocity_2d(pose: np.ndarray, local: np.ndarray, world_vel: np.ndarray) -> np.ndarray:
    """Least-squares rigid twist (vx, vy, omega) (..., 3) of the body frame from point velocities.

    Minimises ``sum_i |v + omega perp(r_i) - world_vel_i|^2`` with ``r_i`` the world offsets of
    the points from the body frame's origin at ``pose`` (..., 3); ``local`` and ``world_vel``
    are (..., n, 2).
    """
    pose = np.asarray(pose, dtype=float)
    world_vel = np.asarray(world_vel, dtype=float)
    r = transform_points(pose, local) - pose[..., None, :2]
    out = np.empty(np.broadcast_shapes(r.shape, world_vel.shape)[:-2] + (3,))
    if r.shape[-2] == 1:
        out[..., :2] = world_vel[..., 0, :]
        out[..., 2] = 0.0
        return out
    rm, vm = r.mean(axis=-2), world_vel.mean(axis=-2)
    rc = r - rm[..., None, :]
    vc = world_vel - vm[..., None, :]
    num = np.sum(rc[..., 0] * vc[..., 1] - rc[..., 1] * vc[..., 0], axis=-1)
    omega = num / np.sum(rc[..., 0] ** 2 + rc[..., 1] ** 2, axis=-1)
    out[..., 0] = vm[..., 0] + omega * rm[..., 1]
    out[..., 1] = vm[..., 1] - omega * rm[..., 0]
    out[..., 2] = omega
    return out
