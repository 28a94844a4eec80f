"""Least-squares rigid fit of a planar point set (2-D Kabsch / Procrustes without scaling).

Every numpy function broadcasts over leading axes: points ``(..., n, 2)`` give poses
``(..., 3)``, so one call fits the object of every env of a batch. They loop over the compiled
single-set routines :func:`fit_one`, :func:`transform_one` and :func:`twist_one` (numba), the
one home of the formulas, which the ideal backend's fused read-out
(:mod:`nmm_envs.sim.readout_kernel`) calls directly.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["fit_one", "fit_rigid_2d", "rigid_velocity_2d", "transform_one", "transform_points",
           "twist_one"]


def _flat(points, lead: tuple, n: int) -> np.ndarray:
    """``points`` (..., n, 2) broadcast to ``lead + (n, 2)`` as a C-contiguous (M, n, 2)."""
    return np.ascontiguousarray(np.broadcast_to(points, lead + (n, 2))).reshape(-1, n, 2)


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
        The body frame's pose (m, m, rad). With a single point the yaw is 0.
    """
    local = np.asarray(local, dtype=float)
    world = np.asarray(world, dtype=float)
    shape = np.broadcast_shapes(local.shape, world.shape)
    lead, n = shape[:-2], shape[-2]
    out = np.empty(lead + (3,))
    _fit_kernel(_flat(local, lead, n), _flat(world, lead, n), out.reshape(-1, 3))
    return out


def transform_points(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World coordinates (..., n, 2) of body-frame points ``local`` (..., n, 2) at ``pose``
    (..., 3); a single point ``local`` (2,) is taken as (1, 2)."""
    pose = np.asarray(pose, dtype=float)
    local = np.asarray(local, dtype=float)
    if local.ndim < 2:
        local = local.reshape(1, 2)
    lead = np.broadcast_shapes(pose.shape[:-1], local.shape[:-2])
    n = local.shape[-2]
    out = np.empty(lead + (n, 2))
    poses = np.ascontiguousarray(np.broadcast_to(pose, lead + (3,))).reshape(-1, 3)
    _transform_kernel(poses, _flat(local, lead, n), out.reshape(-1, n, 2))
    return out


def rigid_velocity_2d(pose: np.ndarray, local: np.ndarray, world_vel: np.ndarray) -> np.ndarray:
    """Least-squares rigid twist (vx, vy, omega) (..., 3) of the body frame from point velocities.

    Minimises ``sum_i |v + omega perp(r_i) - world_vel_i|^2`` with ``r_i`` the world offsets of
    the points from the body frame's origin at ``pose`` (..., 3); ``local`` and ``world_vel``
    are (..., n, 2). Units m/s and rad/s.
    """
    pose = np.asarray(pose, dtype=float)
    local = np.asarray(local, dtype=float)
    world_vel = np.asarray(world_vel, dtype=float)
    n = np.broadcast_shapes(local.shape, world_vel.shape)[-2]
    lead = np.broadcast_shapes(pose.shape[:-1], local.shape[:-2], world_vel.shape[:-2])
    out = np.empty(lead + (3,))
    poses = np.ascontiguousarray(np.broadcast_to(pose, lead + (3,))).reshape(-1, 3)
    _twist_kernel(poses, _flat(local, lead, n), _flat(world_vel, lead, n), out.reshape(-1, 3))
    return out


@numba.njit(nogil=True)
def fit_one(local, world, out):  # pragma: no cover - compiled
    """The least-squares pose of one point set (as :func:`fit_rigid_2d`).

    ``local``, ``world`` (n, 2), m; writes (x, y, yaw) into ``out`` (3,) and returns
    ``(cos yaw, sin yaw)``. ``yaw = atan2(sum a_i x b_i, sum a_i . b_i)`` for the centred
    points ``a_i`` (body) and ``b_i`` (world); 0 for a single point.
    """
    n = local.shape[0]
    clx = cly = cwx = cwy = 0.0
    for i in range(n):
        clx += local[i, 0]
        cly += local[i, 1]
        cwx += world[i, 0]
        cwy += world[i, 1]
    clx, cly, cwx, cwy = clx / n, cly / n, cwx / n, cwy / n
    yaw = 0.0
    if n > 1:
        cross = dot = 0.0
        for i in range(n):
            ax, ay = local[i, 0] - clx, local[i, 1] - cly
            bx, by = world[i, 0] - cwx, world[i, 1] - cwy
            cross += ax * by - ay * bx
            dot += ax * bx + ay * by
        yaw = math.atan2(cross, dot)
    c, s = math.cos(yaw), math.sin(yaw)
    out[0] = cwx - (c * clx - s * cly)
    out[1] = cwy - (s * clx + c * cly)
    out[2] = yaw
    return c, s


@numba.njit(nogil=True)
def transform_one(px, py, c, s, local, out):  # pragma: no cover - compiled
    """World points ``out`` (n, 2) of body points ``local`` (n, 2) for the pose (px, py, yaw)
    given as its position (m) and ``c, s = cos yaw, sin yaw``."""
    for i in range(local.shape[0]):
        lx, ly = local[i, 0], local[i, 1]
        out[i, 0] = c * lx - s * ly + px
        out[i, 1] = s * lx + c * ly + py


@numba.njit(nogil=True)
def twist_one(px, py, points, vel, out):  # pragma: no cover - compiled
    """The least-squares twist (as :func:`rigid_velocity_2d`) of one body at (px, py) (m),
    from the world positions ``points`` (n, 2), m, and velocities ``vel`` (n, 2), m/s, of its
    points; written into ``out`` (3,) (m/s, m/s, rad/s)."""
    n = points.shape[0]
    if n == 1:
        out[0], out[1], out[2] = vel[0, 0], vel[0, 1], 0.0
        return
    rmx = rmy = vmx = vmy = 0.0
    for i in range(n):
        rmx += points[i, 0] - px
        rmy += points[i, 1] - py
        vmx += vel[i, 0]
        vmy += vel[i, 1]
    rmx, rmy, vmx, vmy = rmx / n, rmy / n, vmx / n, vmy / n
    num = den = 0.0
    for i in range(n):
        rx, ry = (points[i, 0] - px) - rmx, (points[i, 1] - py) - rmy
        vx, vy = vel[i, 0] - vmx, vel[i, 1] - vmy
        num += rx * vy - ry * vx
        den += rx * rx + ry * ry
    omega = num / den
    out[0] = vmx + omega * rmy
    out[1] = vmy - omega * rmx
    out[2] = omega


@numba.njit(nogil=True)
def _fit_kernel(local, world, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        fit_one(local[m], world[m], out[m])


@numba.njit(nogil=True)
def _transform_kernel(pose, local, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        yaw = pose[m, 2]
        transform_one(pose[m, 0], pose[m, 1], math.cos(yaw), math.sin(yaw), local[m], out[m])


@numba.njit(nogil=True)
def _twist_kernel(pose, local, vel, out):  # pragma: no cover - compiled
    points = np.empty((local.shape[1], 2))
    for m in range(out.shape[0]):
        yaw = pose[m, 2]
        transform_one(pose[m, 0], pose[m, 1], math.cos(yaw), math.sin(yaw), local[m], points)
        twist_one(pose[m, 0], pose[m, 1], points, vel[m], out[m])
