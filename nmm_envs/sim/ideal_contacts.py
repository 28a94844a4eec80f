"""Contact read-out of the ideal backend for a batch of envs (exact planar tests, padded obstacles).

The ideal backend has no physics engine: its contacts come from the planar tests of
:mod:`nmm_envs.sim.geometry2d` on the state at the end of the period. This module owns the
per-env obstacle arrays (:class:`PaddedObstacles`: every env's boxes padded to a common count
K with a validity mask, so envs with different obstacle fields share one array) and the batched
test :func:`batch_contacts`, one compiled loop (numba) with a bounding-circle broad phase before
the exact tests (:func:`~nmm_envs.sim.geometry2d.rect_gap_one`,
:func:`~nmm_envs.sim.geometry2d.segment_rect_distance_one`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .batch_state import BatchContacts
from .config import BoxObstacle
from .geometry2d import rect_gap_one, segment_rect_distance_one

__all__ = ["PaddedObstacles", "batch_contacts", "contact_geometry", "readonly"]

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
        self.set_many([b], [obstacles])

    def set_many(self, index, obstacles) -> None:
        """Put the obstacles ``obstacles[m]`` (a tuple of :class:`BoxObstacle`) in the row of
        env ``index[m]``, for every m (the arrays are replaced once, never mutated)."""
        index, obstacles = [int(b) for b in index], list(obstacles)
        if len(index) != len(obstacles):
            raise ValueError("set_many needs one tuple of obstacles per env index")
        self._grow(max((len(o) for o in obstacles), default=0))
        names = ("centre", "half", "yaw", "height", "radius", "valid")
        for name in names:
            setattr(self, name, getattr(self, name).copy())
        groups = {}  # the envs of each tuple of obstacles, written together (an env listed
        for b, obs in dict(zip(index, obstacles, strict=True)).items():  # twice: its last)
            groups.setdefault(id(obs), (obs, []))[1].append(b)
        K = self.K
        for obs, envs in groups.values():
            row = (np.full((K, 2), _FAR), np.ones((K, 2)), np.zeros(K), np.zeros(K), np.zeros(K),
                   np.zeros(K, dtype=bool))
            for j, o in enumerate(obs):
                row[0][j], row[1][j], row[2][j] = o.center, o.half_extents, o.yaw
                row[3][j], row[4][j], row[5][j] = o.height, math.hypot(*o.half_extents), True
            rows = np.array(envs)
            for name, value in zip(names, row, strict=True):
                getattr(self, name)[rows] = value


def readonly(a, dtype=float) -> np.ndarray:
    """``a`` as a read-only C-contiguous array of ``dtype`` (a view if ``a`` is writable).

    The compiled loops' inputs go through it, so that they see one array type whether the
    world's arrays were already handed out (frozen) or not, and are compiled once.
    """
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def batch_contacts(w, rows, axle, phi, direction, arm, ee_pos, base_pos, obj_pose, intact
                   ) -> BatchContacts:
    """Contacts of the envs ``rows`` of the ideal world ``w`` at the given state.

    Parameters
    ----------
    w : BatchIdealWorld
        Supplies the static geometry (footprint, arm radii and links, object boxes, obstacles)
        through its ``contact_geometry()`` (:func:`contact_geometry`, kept between resets).
    rows : slice or ndarray of int
        Which envs (R of them) the state arrays below belong to.
    axle, ee_pos, base_pos : ndarray (R, n, 2)
        m.
    phi : ndarray (R, n)
        Headings, rad.
    direction : ndarray (R, n, 2)
        Their cos and sin (:func:`~.heading.heading_direction`).
    arm : ndarray (R, n, k)
        Arm angles, rad.
    obj_pose : ndarray (R, 3)
        m, m, rad.
    intact : ndarray (R,) of bool
    """
    R, n = phi.shape
    index = (np.arange(w.num_envs)[rows] if isinstance(rows, slice)
             else np.asarray(rows, dtype=np.int64))
    base_obstacle = np.zeros((R, n), dtype=bool)
    base_base = np.zeros((R, n), dtype=bool)
    arm_obstacle = np.zeros((R, n), dtype=bool)
    object_obstacle = np.zeros(R, dtype=bool)
    substeps = np.zeros(R, dtype=np.int64)
    f = readonly
    _kernel(f(index, np.int64), f(axle), f(phi), f(direction), f(arm), f(ee_pos), f(base_pos),
            f(obj_pose), f(intact, np.bool_), *w.contact_geometry(), base_obstacle, base_base,
            arm_obstacle, object_obstacle, substeps)
    return BatchContacts(base_obstacle, base_base, arm_obstacle, object_obstacle, substeps)


def contact_geometry(w) -> tuple:
    """The static geometry arguments of the contacts kernel, from the ideal world ``w``: its
    footprint (centre, half extents, bounding radius), arm (link lengths, part radii, max
    reach), object boxes (centres, half extents, radii), obstacle masks and padded obstacles
    (read-only views; the world keeps them until a reset replaces those arrays)."""
    f, ob = readonly, w.obstacles
    return (f(w._fp_center), f(w._fp_half), float(w._fp_radius), f(w._link_lengths),
            f(w._arm_radii), float(w._max_reach), f(w._obj_box_center), f(w._obj_box_half),
            f(w._obj_radius), f(w._arm_mask, np.bool_), f(w._object_mask, np.bool_),
            f(ob.centre), f(ob.half), f(ob.yaw), f(ob.radius), f(ob.valid, np.bool_))


@numba.njit(nogil=True)
def _kernel(rows, axle, phi, hdir, arm, ee_pos, base_pos, obj_pose, intact, fc, fh, r_fp,
            lengths, radii, max_reach, box_c, box_h, obj_r, arm_mask, obj_mask, oc, oh, oy, o_r,
            valid, base_obstacle, base_base, arm_obstacle, object_obstacle, substeps
            ):  # pragma: no cover - compiled
    R, n = phi.shape
    k, K = arm.shape[2], oc.shape[1]
    cs, sn = np.empty(n), np.empty(n)
    cx, cy = np.empty(n), np.empty(n)  # footprint centres
    jx, jy = np.empty(k + 2), np.empty(k + 2)  # the arm's part endpoints: joints, then the EE
    ocs, osn = np.empty(K), np.empty(K)
    part_max = 0.0
    for p in range(k + 1):
        part_max = max(part_max, radii[p])
    near_bb = (2.0 * r_fp) ** 2
    for r in range(R):
        b = rows[r]
        for i in range(n):
            c, s = hdir[r, i, 0], hdir[r, i, 1]
            cs[i], sn[i] = c, s
            cx[i] = axle[r, i, 0] + c * fc[0] - s * fc[1]
            cy[i] = axle[r, i, 1] + s * fc[0] + c * fc[1]
        for j in range(K):
            ocs[j], osn[j] = math.cos(oy[b, j]), math.sin(oy[b, j])
        contact = False
        for i in range(n):
            hit = False
            for j in range(n):  # the other bases (bounding circles first)
                gx, gy = cx[i] - cx[j], cy[i] - cy[j]
                if j != i and gx * gx + gy * gy < near_bb and rect_gap_one(
                        cx[i], cy[i], cs[i], sn[i], fh[0], fh[1],
                        cx[j], cy[j], cs[j], sn[j], fh[0], fh[1]) < 0.0:
                    hit = True
                    break
            base_base[r, i] = hit
            hit = False
            for j in range(K):  # the obstacles (padding slots lie far away)
                gx, gy = cx[i] - oc[b, j, 0], cy[i] - oc[b, j, 1]
                if gx * gx + gy * gy < (r_fp + o_r[b, j]) ** 2 and rect_gap_one(
                        cx[i], cy[i], cs[i], sn[i], fh[0], fh[1], oc[b, j, 0], oc[b, j, 1],
                        ocs[j], osn[j], oh[b, j, 0], oh[b, j, 1]) < 0.0:
                    hit = True
                    break
            base_obstacle[r, i] = hit
            # arm: capsules shoulder -> joints -> tip, and the EE disc on X_m
            hit = False
            if K > 0:
                rx, ry = ee_pos[r, i, 0] - base_pos[r, i, 0], ee_pos[r, i, 1] - base_pos[r, i, 1]
                reach = max(math.sqrt(rx * rx + ry * ry), max_reach) + part_max
                jx[0], jy[0] = base_pos[r, i, 0], base_pos[r, i, 1]
                psum = sx = sy = 0.0
                for m in range(k):
                    psum += arm[r, i, m]
                    psi = phi[r, i] + psum
                    sx += lengths[m] * math.cos(psi)
                    sy += lengths[m] * math.sin(psi)
                    jx[m + 1], jy[m + 1] = base_pos[r, i, 0] + sx, base_pos[r, i, 1] + sy
                jx[k + 1], jy[k + 1] = ee_pos[r, i, 0], ee_pos[r, i, 1]
                for j in range(K):
                    gx, gy = base_pos[r, i, 0] - oc[b, j, 0], base_pos[r, i, 1] - oc[b, j, 1]
                    if not gx * gx + gy * gy < (reach + o_r[b, j]) ** 2:
                        continue
                    for p in range(k + 1):
                        if not arm_mask[b, p, j]:
                            continue
                        # link p: joint p -> joint p + 1; part k: the EE disc (a point)
                        a, e = (p, p + 1) if p < k else (k + 1, k + 1)
                        if segment_rect_distance_one(
                                jx[a], jy[a], jx[e], jy[e], oc[b, j, 0], oc[b, j, 1], ocs[j],
                                osn[j], oh[b, j, 0], oh[b, j, 1]) < radii[p]:
                            hit = True
                            break
                    if hit:
                        break
            arm_obstacle[r, i] = hit
            contact = contact or base_base[r, i] or base_obstacle[r, i] or hit
        # the object's box at its pose: against the obstacles taller than its underside while
        # held, against every obstacle once dropped
        c, s = math.cos(obj_pose[r, 2]), math.sin(obj_pose[r, 2])
        ox = obj_pose[r, 0] + c * box_c[b, 0] - s * box_c[b, 1]
        oy_ = obj_pose[r, 1] + s * box_c[b, 0] + c * box_c[b, 1]
        hit = False
        for j in range(K):
            use = obj_mask[b, j] if intact[r] else valid[b, j]
            gx, gy = oc[b, j, 0] - ox, oc[b, j, 1] - oy_
            if use and gx * gx + gy * gy < (obj_r[b] + o_r[b, j]) ** 2 and rect_gap_one(
                    ox, oy_, c, s, box_h[b, 0], box_h[b, 1], oc[b, j, 0], oc[b, j, 1], ocs[j],
                    osn[j], oh[b, j, 0], oh[b, j, 1]) < 0.0:
                hit = True
                break
        object_obstacle[r] = hit
        substeps[r] = 1 if contact or hit else 0
