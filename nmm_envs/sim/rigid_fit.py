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


# The compiled routines take whole arrays and an index (no array views: in compiled code each
# view costs reference counting)
@numba.njit(nogil=True)
def fit_one(local, world, m):  # pragma: no cover - compiled
    """The least-squares pose of the point set ``m`` (as :func:`fit_rigid_2d`).

    ``local``, ``world`` (M, n, 2), m. Returns ``(x, y, yaw, cos yaw, sin yaw)``, with
    ``yaw = atan2(sum a_i x b_i, sum a_i . b_i)`` for the centred points ``a_i`` (body) and
    ``b_i`` (world); 0 for a single point.
    """
    n = local.shape[1]
    clx = cly = cwx = cwy = 0.0
    for i in range(n):
        clx += local[m, i, 0]
        cly += local[m, i, 1]
        cwx += world[m, i, 0]
        cwy += world[m, i, 1]
    clx, cly, cwx, cwy = clx / n, cly / n, cwx / n, cwy / n
    yaw = 0.0
    if n > 1:
        cross = dot = 0.0
        for i in range(n):
            ax, ay = local[m, i, 0] - clx, local[m, i, 1] - cly
            bx, by = world[m, i, 0] - cwx, world[m, i, 1] - cwy
            cross += ax * by - ay * bx
            dot += ax * bx + ay * by
        yaw = math.atan2(cross, dot)
    c, s = math.cos(yaw), math.sin(yaw)
    return cwx - (c * clx - s * cly), cwy - (s * clx + c * cly), yaw, c, s


@numba.njit(nogil=True)
def transform_one(px, py, c, s, local, m, out, mo):  # pragma: no cover - compiled
    """World points ``out[mo]`` (n, 2) of the body points ``local[m]`` (n, 2) for the pose
    (px, py, yaw) given as its position (m) and ``c, s = cos yaw, sin yaw``."""
    for i in range(local.shape[1]):
        lx, ly = local[m, i, 0], local[m, i, 1]
        out[mo, i, 0] = c * lx - s * ly + px
        out[mo, i, 1] = s * lx + c * ly + py


@numba.njit(nogil=True)
def twist_one(px, py, points, mp, vel, mv):  # pragma: no cover - compiled
    """The least-squares twist (vx, vy, omega) (m/s, m/s, rad/s; as :func:`rigid_velocity_2d`)
    of a body at (px, py) (m), from the world positions ``points[mp]`` (n, 2), m, and the
    velocities ``vel[mv]`` (n, 2), m/s, of its points."""
    n = points.shape[1]
    if n == 1:
        return vel[mv, 0, 0], vel[mv, 0, 1], 0.0
    rmx = rmy = vmx = vmy = 0.0
    for i in range(n):
        rmx += points[mp, i, 0] - px
        rmy += points[mp, i, 1] - py
        vmx += vel[mv, i, 0]
        vmy += vel[mv, i, 1]
    rmx, rmy, vmx, vmy = rmx / n, rmy / n, vmx / n, vmy / n
    num = den = 0.0
    for i in range(n):
        rx, ry = (points[mp, i, 0] - px) - rmx, (points[mp, i, 1] - py) - rmy
        vx, vy = vel[mv, i, 0] - vmx, vel[mv, i, 1] - vmy
        num += rx * vy - ry * vx
        den += rx * rx + ry * ry
    omega = num / den
    return vmx + omega * rmy, vmy - omega * rmx, omega


@numba.njit(nogil=True)
def _fit_kernel(local, world, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        out[m, 0], out[m, 1], out[m, 2], _, _ = fit_one(local, world, m)


@numba.njit(nogil=True)
def _transform_kernel(pose, local, out):  # pragma: no cover - compiled
    for m in range(out.shape[0]):
        yaw = pose[m, 2]
        transform_one(pose[m, 0], pose[m, 1], math.cos(yaw), math.sin(yaw), local, m, out, m)


@numba.njit(nogil=True)
def _twist_kernel(pose, local, vel, out):  # pragma: no cover - compiled
    points = np.empty((1, local.shape[1], 2))
    for m in range(out.shape[0]):
        yaw = pose[m, 2]
        transform_one(pose[m, 0], pose[m, 1], math.cos(yaw), math.sin(yaw), local, m, points, 0)
        out[m, 0], out[m, 1], out[m, 2] = twist_one(pose[m, 0], pose[m, 1], points, 0, vel, m)
