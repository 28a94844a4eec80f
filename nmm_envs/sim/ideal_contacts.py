"""Contact read-out of the ideal backend for a batch of envs (exact planar tests, padded obstacles).

The ideal backend has no physics engine: its contacts come from the planar tests of
:mod:`nmm_envs.sim.geometry2d` on the state at the end of the period. This module owns the
per-env obstacle arrays (:class:`PaddedObstacles`: every env's boxes padded to a common count
K with a validity mask, so envs with different obstacle fields share one array) and the batched
test :func:`batch_contacts`, with a bounding-circle broad phase before the exact tests.
"""

from __future__ import annotations

import math

import numpy as np

from .batch_state import BatchContacts
from .config import BoxObstacle
from .geometry2d import capsules_overlap_rects, rects_overlap

__all__ = ["PaddedObstacles", "batch_contacts"]

_FAR = 1e9  # centre of a padding box: never near anything


class PaddedObstacles:
    """Obstacles of B envs padded to K boxes each (mutable per env, growing K as needed).

    Attributes
    ----------
    centre, half : ndarray (B, K, 2)
        Box centres and half extents, m (padding: far away, unit size).
    yaw, height, radius : ndarray (B, K)
        Orientation (rad), height (m), bounding radius (m; 0 for padding).
    valid : ndarray (B, K) of bool
        Which slots hold a real box.
    """

    def __init__(self, num_envs: int):
        self.centre = np.full((num_envs, 0, 2), _FAR)
        self.half = np.ones((num_envs, 0, 2))
        self.yaw = np.zeros((num_envs, 0))
        self.height = np.zeros((num_envs, 0))
        self.radius = np.zeros((num_envs, 0))
        self.valid = np.zeros((num_envs, 0), dtype=bool)

    @property
    def K(self) -> int:
        return self.valid.shape[1]

    def _grow(self, k: int) -> None:
        extra = k - self.K
        if extra <= 0:
            return
        B = self.valid.shape[0]
        self.centre = np.concatenate([self.centre, np.full((B, extra, 2), _FAR)], axis=1)
        self.half = np.concatenate([self.half, np.ones((B, extra, 2))], axis=1)
        for name in ("yaw", "height", "radius"):
            setattr(self, name, np.concatenate([getattr(self, name), np.zeros((B, extra))], 1))
        self.valid = np.concatenate([self.valid, np.zeros((B, extra), dtype=bool)], axis=1)

    def set(self, b: int, obstacles: tuple[BoxObstacle, ...]) -> None:
        """Put env ``b``'s obstacles in its row (the arrays are replaced, never mutated)."""
        self._grow(len(obstacles))
        for name in ("centre", "half", "yaw", "height", "radius", "valid"):
            setattr(self, name, getattr(self, name).copy())
        self.centre[b], self.half[b] = _FAR, 1.0
        self.yaw[b] = self.height[b] = self.radius[b] = 0.0
        self.valid[b] = False
        for j, o in enumerate(obstacles):
            self.centre[b, j] = o.center
            self.half[b, j] = o.half_extents
            self.yaw[b, j] = o.yaw
            self.height[b, j] = o.height
            self.radius[b, j] = math.hypot(*o.half_extents)
            self.valid[b, j] = True


def batch_contacts(w, rows, axle, phi, arm, ee_pos, base_pos, obj_pose, intact) -> BatchContacts:
    """Contacts of the envs ``rows`` of the ideal world ``w`` at the given state.

    Parameters
    ----------
    w : BatchIdealWorld
        Supplies the static geometry (footprint, arm radii and links, object boxes, obstacles).
    rows : slice or ndarray of int
        Which envs (R of them) the state arrays below belong to.
    axle, ee_pos, base_pos : ndarray (R, n, 2)
    phi : ndarray (R, n)
    arm : ndarray (R, n, k)
    obj_pose : ndarray (R, 3)
    intact : ndarray (R,) of bool
    """
    R, n = phi.shape
    cos, sin = np.cos(phi), np.sin(phi)
    fc, half, r_fp = w._fp_center, w._fp_half, w._fp_radius
    centers = np.empty((R, n, 2))
    centers[..., 0] = axle[..., 0] + cos * fc[0] - sin * fc[1]
    centers[..., 1] = axle[..., 1] + sin * fc[0] + cos * fc[1]
    zeros = np.zeros((R, n), dtype=bool)
    base_base = zeros
    if n > 1:
        gap = centers[:, :, None] - centers[:, None, :]
        near = (gap[..., 0] ** 2 + gap[..., 1] ** 2) < (2.0 * r_fp) ** 2
        near[:, np.arange(n), np.arange(n)] = False
        if near.any():  # the exact test only on the pairs whose bounding circles meet
            e, i, j = np.nonzero(near)
            bb = rects_overlap(centers[e, i], half, phi[e, i], centers[e, j], half, phi[e, j])
            base_base = np.zeros((R, n), dtype=bool)
            base_base[e[bb], i[bb]] = True
    ob = w.obstacles
    if ob.K == 0:
        return _contacts(zeros, base_base, zeros, np.zeros(R, dtype=bool))
    oc, oh, oy, r_obs = ob.centre[rows], ob.half[rows], ob.yaw[rows], ob.radius[rows]
    # bases
    base_obstacle = zeros
    gap = centers[:, :, None] - oc[:, None]
    near = (gap[..., 0] ** 2 + gap[..., 1] ** 2) < (r_fp + r_obs[:, None]) ** 2  # (R, n, K)
    if near.any():
        e, i, j = np.nonzero(near)
        hit = rects_overlap(centers[e, i], half, phi[e, i], oc[e, j], oh[e, j], oy[e, j])
        base_obstacle = np.zeros((R, n), dtype=bool)
        base_obstacle[e[hit], i[hit]] = True
    # arm: joints from the shoulder (X_b) out; the EE disc sits on X_m
    arm_obstacle = zeros
    arm_mask = w._arm_mask[rows]  # (R, k+1, K)
    rel = ee_pos - base_pos
    arm_r = np.maximum(np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2), w._max_reach)
    gap = base_pos[:, :, None] - oc[:, None]
    reach = arm_r[..., None] + w._arm_radii.max() + r_obs[:, None]
    near = ((gap[..., 0] ** 2 + gap[..., 1] ** 2) < reach**2) & arm_mask.any(axis=1)[:, None]
    if near.any():
        psi = phi[..., None] + np.cumsum(arm, axis=-1)  # (R, n, k)
        steps = w._link_lengths[:, None] * np.stack([np.cos(psi), np.sin(psi)], axis=-1)
        shoulder = base_pos[:, :, None]
        joints = np.concatenate([shoulder, shoulder + np.cumsum(steps, axis=2)], axis=2)
        starts = np.concatenate([joints[:, :, :-1], ee_pos[:, :, None]], axis=2)  # (R, n, k+1, 2)
        ends = np.concatenate([joints[:, :, 1:], ee_pos[:, :, None]], axis=2)
        hit = capsules_overlap_rects(
            starts[..., None, :],
            ends[..., None, :],
            w._arm_radii[:, None],
            oc[:, None, None],
            oh[:, None, None],
            oy[:, None, None],
        )  # (R, n, k+1, K)
        arm_obstacle = np.any(hit & arm_mask[:, None] & near[:, :, None], axis=(2, 3))
    # object: its box at its pose, against the obstacles taller than its underside (all, once
    # dropped)
    bc, bh = w._obj_box_center[rows], w._obj_box_half[rows]
    c, s = np.cos(obj_pose[:, 2]), np.sin(obj_pose[:, 2])
    oc_obj = np.stack(
        [
            obj_pose[:, 0] + c * bc[:, 0] - s * bc[:, 1],
            obj_pose[:, 1] + s * bc[:, 0] + c * bc[:, 1],
        ],
        axis=-1,
    )
    mask = np.where(intact[:, None], w._object_mask[rows], ob.valid[rows])
    gap = oc - oc_obj[:, None]
    near = mask & (
        (gap[..., 0] ** 2 + gap[..., 1] ** 2) < (w._obj_radius[rows][:, None] + r_obs) ** 2
    )
    object_obstacle = np.zeros(R, dtype=bool)
    if near.any():
        e, j = np.nonzero(near)
        hit = rects_overlap(oc_obj[e], bh[e], obj_pose[e, 2], oc[e, j], oh[e, j], oy[e, j])
        object_obstacle[e[hit]] = True
    return _contacts(base_obstacle, base_base, arm_obstacle, object_obstacle)


def _contacts(base_obstacle, base_base, arm_obstacle, object_obstacle) -> BatchContacts:
    any_ = base_obstacle.any(axis=1) | base_base.any(axis=1) | arm_obstacle.any(axis=1)
    substeps = (any_ | object_obstacle).astype(np.int64)
    return BatchContacts(base_obstacle, base_base, arm_obstacle, object_obstacle, substeps)
