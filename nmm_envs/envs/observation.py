"""Per-agent observation vector: layout, named slices and the vectorised builder.

Every agent observes a float32 vector whose parts are listed below (n robots, k arm joints,
H preview steps, K obstacle slots). Positions are in m, velocities m/s, accelerations m/s^2,
angles rad, forces N; the world frame is the scenario's.

========================  =================  ==================================================
name                      shape              content
========================  =================  ==================================================
``ee_pos``                (2,)               own EE position X_m (absolute)
``ee_vel``                (2,)               own EE velocity
``base_pos``              (2,)               own base look-ahead point X_b (absolute)
``base_vel``              (2,)               own base point velocity
``heading``               (2,)               cos, sin of the base heading
``arm_angles``            (k,)               arm joint angles, rad, wrapped to (-pi, pi]
``ee_ref_pos``            (H+1, 2)           EE reference now and H steps ahead, *minus* ee_pos
``ee_ref_vel``            (H+1, 2)           EE reference velocities, same steps
``ee_ref_acc``            (2,)               EE reference acceleration now
``base_ref_pos``          (H+1, 2)           base reference now and ahead, *minus* base_pos
``base_ref_vel``          (H+1, 2)           base reference velocities
``base_ref_acc``          (2,)               base reference acceleration now
``sigma``                 (2,)               own path parameters: EE node, base node
``formation_scale``       (1,)               base formation scale Y (1 = untransformed)
``time_left``             (1,)               remaining fraction of the nominal duration
``neighbours``            (n-1, 11)          one slot per other robot, in index order: mask
                          or (M, 11)         (1 = neighbour on the graph), EE position minus
                                             own, EE velocity, base position minus own, base
                                             velocity, sigma EE, sigma base; zeros when masked.
                                             With ``neighbour_slots=M``: the graph neighbours,
                                             nearest first, in M slots (fields by name:
                                             ``NEIGHBOUR_FIELDS``)
``obstacles``             (K, 4)             K nearest obstacles to the base point: mask,
                                             closest point minus base_pos (2), signed distance
``object``                (7,)               object position minus own EE (2), cos, sin of its
                                             yaw, its velocity (vx, vy, omega)
``grasp``                 (4,)               own internal force (2, eq. 22), grasp force norm,
                                             grasp intact (1/0)
========================  =================  ==================================================
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..sim.batch_state import BatchState
from ..sim.heading import wrap_angle
from ..sim.ideal_contacts import PaddedObstacles
from ..task.geometry import box_distance
from ..task.transport import References

__all__ = ["ObservationLayout", "NEIGHBOUR_FIELDS"]

NEIGHBOUR_FIELDS = (
    "mask",
    "ee_dx",
    "ee_dy",
    "ee_vx",
    "ee_vy",
    "base_dx",
    "base_dy",
    "base_vx",
    "base_vy",
    "sigma_ee",
    "sigma_base",
)


class ObservationLayout:
    """Names, shapes and slices of the per-agent observation vector.

    Parameters
    ----------
    n_robots, n_arm_joints, horizon, obstacle_slots : int
        n, k, H and K of the table in the module docstring.
    neighbour_slots : int, optional
        None (default): one neighbour slot per other robot, in index order (n - 1 slots).
        An int M: M slots holding the robot's neighbours on the communication graph, nearest
        first (by EE distance; ties by index), masked where there are fewer: the observation
        no longer depends on the team size, so one policy serves teams of any size.
    """

    def __init__(self, n_robots: int, n_arm_joints: int, horizon: int, obstacle_slots: int,
                 neighbour_slots: int | None = None):
        self.n, self.k, self.H, self.K = n_robots, n_arm_joints, horizon, obstacle_slots
        self.neighbour_slots = neighbour_slots
        self.neighbour_rows = n_robots - 1 if neighbour_slots is None else int(neighbour_slots)
        self._others = np.array(
            [[j for j in range(n_robots) if j != i] for i in range(n_robots)], dtype=np.int64
        ).reshape(n_robots, n_robots - 1)
        # every other robot in index order (no neighbour_slots): the kernel reads the graph
        self._by_graph = n_robots > 1 and self.neighbour_rows > 0 and neighbour_slots is None
        self._slot_order = self._others[None]  # (1, n, n - 1): every env's
        h1 = horizon + 1
        self.fields: list[tuple[str, tuple[int, ...]]] = [
            ("ee_pos", (2,)),
            ("ee_vel", (2,)),
            ("base_pos", (2,)),
            ("base_vel", (2,)),
            ("heading", (2,)),
            ("arm_angles", (n_arm_joints,)),
            ("ee_ref_pos", (h1, 2)),
            ("ee_ref_vel", (h1, 2)),
            ("ee_ref_acc", (2,)),
            ("base_ref_pos", (h1, 2)),
            ("base_ref_vel", (h1, 2)),
            ("base_ref_acc", (2,)),
            ("sigma", (2,)),
            ("formation_scale", (1,)),
            ("time_left", (1,)),
            ("neighbours", (self.neighbour_rows, len(NEIGHBOUR_FIELDS))),
            ("obstacles", (obstacle_slots, 4)),
            ("object", (7,)),
            ("grasp", (4,)),
        ]
        self.slices: dict[str, slice] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        start = 0
        for name, shape in self.fields:
            size = int(np.prod(shape))
            self.slices[name] = slice(start, start + size)
            self.shapes[name] = shape
            start += size
        self.size = start
        self._starts = np.array([self.slices[name].start for name, _ in self.fields],
                                dtype=np.int64)  # field order, read by _fill
        self._every_rows = np.zeros(0, dtype=np.int64)

    def unpack(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split one observation (size,) or a batch (..., size) into named, shaped views."""
        obs = np.asarray(obs)
        if obs.shape[-1] != self.size:
            raise ValueError(f"observation has {obs.shape[-1]} entries, the layout has {self.size}")
        lead = obs.shape[:-1]
        return {
            name: obs[..., self.slices[name]].reshape(lead + shape) for name, shape in self.fields
        }

    def build(self, s: BatchState, refs: References, obstacles: PaddedObstacles,
              adjacency: np.ndarray, clock: tuple, rows=None, out=None) -> np.ndarray:
        """Observations of all agents of B envs, shape (B, n, size), float32.

        Parameters
        ----------
        s : BatchState
        refs : References
            The task's batched references.
        obstacles : PaddedObstacles
            Every env's obstacles (padded).
        adjacency : ndarray (B, n, n) of bool
        clock : tuple
            ``(cycles (B,) int, T, duration (B,))``: every env's steps so far, the control
            period (s) and the nominal duration (s), whose ``time_left`` field is
            :func:`time_left` of them.
        rows, out : ndarray (R,) of int and ndarray (B, n, size) of float32, optional
            Write only the envs ``rows`` into ``out`` (a copy of the last observation: an env's
            observation depends on its own state only) and return it. Default: every env, into
            a new array.
        """
        out, rows, own, nb, tail = self._inputs(s, adjacency, rows, out)
        e, b, ep, bp = refs.ee, refs.base, refs.ee_preview, refs.base_preview
        _fill(out, rows, self._starts, *own, _f64(e.pos), _f64(e.vel), _f64(e.acc), _f64(ep.pos),
              _f64(ep.vel), _f64(b.pos), _f64(b.vel), _f64(b.acc), _f64(bp.pos), _f64(bp.vel),
              _f64(refs.sigma_ee), _f64(refs.sigma_base), _f64(refs.scale), time_left(*clock),
              *nb, *tail)
        return self._obstacles(out, rows, s, obstacles)

    def build_served(self, s: BatchState, served: tuple, obstacles: PaddedObstacles,
                     adjacency: np.ndarray, clock: tuple, rows=None, out=None) -> np.ndarray:
        """:meth:`build` from the arrays of the task's references ``(nodes, sigma, scale)``
        (:meth:`~nmm_envs.task.transport.TransportTask.served`) instead of its
        :class:`References`: the same observations, without building the references, in one
        compiled call (``clock``, ``rows``, ``out``: as there)."""
        out, rows, own, nb, tail = self._inputs(s, adjacency, rows, out)
        nodes, sigma, scale = served
        ob = obstacles  # (float64 and bool arrays by construction)
        _observe_served(out, rows, self._starts, *own, nodes, sigma, scale, *clock, *nb, *tail,
                        self.slices["obstacles"].start, self.K, ob.centre, ob.half, ob.yaw,
                        ob.valid)
        return out

    def _inputs(self, s: BatchState, adjacency: np.ndarray, rows, out):
        """The output array, the rows to fill and the state's and the neighbour slots'
        arguments of ``_fill``."""
        B, n = s.ee_pos.shape[:2]
        if rows is None:
            out = np.empty((B, n, self.size), dtype=np.float32)  # values are rounded once, here
            rows = self._every(B)
        else:
            rows = np.asarray(rows, dtype=np.int64)
            if out is None or out.shape != (B, n, self.size) or out.dtype != np.float32:
                raise ValueError(f"out must be a float32 array ({B}, {n}, {self.size}) with rows")
        if self._by_graph:  # (1, n, n - 1) and the graph (B, n, n)
            nb = (self._slot_order, np.asarray(adjacency), True)
        elif n > 1 and self.neighbour_rows:
            idx, mask = self._neighbours(s, adjacency)  # (B, n, M) each
            nb = (_f64(idx, dtype=np.int64), mask, False)
        else:
            nb = (np.zeros((B, n, 0), np.int64), np.zeros((B, n, 0)), False)
        hd = s.heading_dir  # cos, sin of the headings where the world keeps them
        # a BatchState's fields are arrays (the kernel takes any real dtype and strides)
        own = (s.ee_pos, s.ee_vel, s.base_pos, s.base_vel, s.heading,
               _NO_DIRECTION if hd is None else hd, hd is not None, s.arm_angles)
        tail = (s.object_pose, s.object_vel, s.internal_force, s.grasp_force, s.grasp_intact)
        return out, rows, own, nb, tail

    def _every(self, B: int) -> np.ndarray:
        """0 .. B - 1 (kept: every full build passes it)."""
        if len(self._every_rows) != B:
            self._every_rows = np.arange(B, dtype=np.int64)
        return self._every_rows

    def _obstacles(self, out: np.ndarray, rows, s: BatchState, obstacles: PaddedObstacles):
        """``out`` with the obstacle slots of the envs ``rows`` filled (they start empty)."""
        if self.K and obstacles.K and obstacles.valid.any():
            _obstacle_slots(out, rows, self.slices["obstacles"].start, self.K, _f64(s.base_pos),
                            _f64(obstacles.centre), _f64(obstacles.half), _f64(obstacles.yaw),
                            _f64(obstacles.valid, dtype=np.bool_))
        return out

    def _neighbours(self, s: BatchState, adjacency: np.ndarray):
        """Which robot fills each of the ``neighbour_slots`` slots (B, n, M) and the slot's mask
        (B, n, M). (Without ``neighbour_slots`` the fill kernel reads the graph itself.)"""
        B, n = adjacency.shape[:2]
        # graph neighbours, nearest first (EE distance; ties by index), padded with masked slots
        gap = s.ee_pos[:, None, :, :] - s.ee_pos[:, :, None, :]
        dist = np.where(adjacency, np.hypot(gap[..., 0], gap[..., 1]), np.inf)
        order = np.argsort(dist, axis=2, kind="stable")
        M = self.neighbour_slots
        if M > n:
            order = np.concatenate([order, np.broadcast_to(order[..., :1], (B, n, M - n))], 2)
        idx = order[..., :M]
        mask = np.isfinite(np.take_along_axis(dist, idx, axis=2))
        if M > n:
            mask[..., n:] = False
        return idx, mask.astype(np.float64)


_NO_DIRECTION = np.zeros((1, 1, 2))


def _f64(a, dtype=np.float64):  # strided views pass as they are (no copies)
    return np.asarray(a, dtype=dtype)


@numba.njit(nogil=True)
def time_left(cycles, T, duration):  # pragma: no cover - compiled
    """The ``time_left`` field (B,): ``max(0, 1 - cycles T / duration)``, the remaining
    fraction of each env's nominal duration (``cycles`` (B,) steps so far, ``T`` the control
    period and ``duration`` (B,) the nominal duration, s)."""
    out = np.empty(cycles.shape[0])
    for b in range(cycles.shape[0]):
        out[b] = max(0.0, 1.0 - cycles[b] * T / duration[b])
    return out


@numba.njit(nogil=True)
def _obstacle_slots(out, rows, start, k, points, centre, half, yaw, valid
                    ):  # pragma: no cover - compiled
    """The ``obstacles`` field of ``out`` (B, n, size) at ``start`` for the envs ``rows``: each
    point's k nearest valid boxes (signed distance, ties by index), as mask, closest point minus
    the point, distance; empty slots stay zero."""
    n, K = points.shape[1], centre.shape[1]
    dist = np.empty(K)
    taken = np.empty(K, dtype=np.bool_)
    for r in range(rows.shape[0]):
        b = rows[r]
        for i in range(n):
            px, py = points[b, i, 0], points[b, i, 1]
            for j in range(K):  # (a padding box's distance is never read)
                taken[j] = not valid[b, j]
                if valid[b, j]:
                    dist[j] = box_distance(px, py, centre[b, j, 0], centre[b, j, 1],
                                           half[b, j, 0], half[b, j, 1], yaw[b, j])
            for m in range(min(k, K)):
                best = -1
                for j in range(K):  # the smallest remaining distance, lowest index first
                    if not taken[j] and (best < 0 or dist[j] < dist[best]):
                        best = j
                if best < 0:
                    break
                taken[best] = True
                c, s = math.cos(yaw[b, best]), math.sin(yaw[b, best])
                lx = c * (px - centre[b, best, 0]) + s * (py - centre[b, best, 1])
                ly = -s * (px - centre[b, best, 0]) + c * (py - centre[b, best, 1])
                qx = min(max(lx, -half[b, best, 0]), half[b, best, 0])
                qy = min(max(ly, -half[b, best, 1]), half[b, best, 1])
                at = start + 4 * m
                out[b, i, at] = 1.0
                out[b, i, at + 1] = centre[b, best, 0] + (c * qx - s * qy) - px
                out[b, i, at + 2] = centre[b, best, 1] + (s * qx + c * qy) - py
                out[b, i, at + 3] = dist[best]


@numba.njit(nogil=True, inline="always")
def _preview_rows(out, e, i, at, src, x0, y0):  # pragma: no cover - compiled
    """Rows 1 .. H of a preview field starting at ``at``: ``src[e, j, i] - (x0, y0)``."""
    for j in range(src.shape[1]):
        q = at + 2 * (j + 1)
        out[e, i, q] = src[e, j, i, 0] - x0
        out[e, i, q + 1] = src[e, j, i, 1] - y0


@numba.njit(nogil=True)
def _fill(out, rows, starts, ee_pos, ee_vel, base_pos, base_vel, heading, hdir, has_dir, arm, e_pos,
          e_vel, e_acc, ep_pos, ep_vel, b_pos, b_vel, b_acc, bp_pos, bp_vel, sig_ee, sig_base,
          scale, time_left, nb_idx, nb_mask, by_graph, obj_pose, obj_vel, internal, grasp_force,
          intact):  # pragma: no cover - compiled
    """Every field of the envs ``rows`` into ``out`` (B, n, size), ``obstacles`` as empty slots
    (zeros); ``starts`` in field order; ``hdir`` (B, n, 2) holds the headings' cos and sin if
    ``has_dir``.
    ``by_graph``: ``nb_idx`` (1, n, M) is every env's slot order and ``nb_mask`` the graph
    (B, n, n); otherwise both are per env and slot (B, n, M); a mask is 1/0 (float) or bool."""
    n = ee_pos.shape[1]
    k, M = arm.shape[2], nb_idx.shape[2]
    (o_ee, o_eev, o_b, o_bv, o_h, o_arm, o_erp, o_erv, o_era, o_brp, o_brv, o_bra, o_sig,
     o_sc, o_tl, o_nb, o_ob, o_obj, o_gr) = starts
    for r in range(rows.shape[0]):
        e = rows[r]
        yaw = obj_pose[e, 2]
        cy, sy = math.cos(yaw), math.sin(yaw)
        for i in range(n):
            for d in range(2):
                out[e, i, o_ee + d] = ee_pos[e, i, d]
                out[e, i, o_eev + d] = ee_vel[e, i, d]
                out[e, i, o_b + d] = base_pos[e, i, d]
                out[e, i, o_bv + d] = base_vel[e, i, d]
                out[e, i, o_erp + d] = e_pos[e, i, d] - ee_pos[e, i, d]
                out[e, i, o_erv + d] = e_vel[e, i, d]
                out[e, i, o_brp + d] = b_pos[e, i, d] - base_pos[e, i, d]
                out[e, i, o_brv + d] = b_vel[e, i, d]
                out[e, i, o_era + d] = e_acc[e, i, d]
                out[e, i, o_bra + d] = b_acc[e, i, d]
                out[e, i, o_obj + d] = obj_pose[e, d] - ee_pos[e, i, d]
                out[e, i, o_gr + d] = internal[e, i, d]
            if has_dir:
                out[e, i, o_h], out[e, i, o_h + 1] = hdir[e, i, 0], hdir[e, i, 1]
            else:
                out[e, i, o_h] = math.cos(heading[e, i])
                out[e, i, o_h + 1] = math.sin(heading[e, i])
            # the preview rows, each field written in order (positions relative to the robot's)
            _preview_rows(out, e, i, o_erp, ep_pos, ee_pos[e, i, 0], ee_pos[e, i, 1])
            _preview_rows(out, e, i, o_erv, ep_vel, 0.0, 0.0)
            _preview_rows(out, e, i, o_brp, bp_pos, base_pos[e, i, 0], base_pos[e, i, 1])
            _preview_rows(out, e, i, o_brv, bp_vel, 0.0, 0.0)
            for j in range(k):
                out[e, i, o_arm + j] = wrap_angle(arm[e, i, j])
            out[e, i, o_sig] = sig_ee[e, i]
            out[e, i, o_sig + 1] = sig_base[e, i]
            out[e, i, o_sc] = scale[e]
            out[e, i, o_tl] = time_left[e]
            for m in range(M):
                if by_graph:  # slot m holds robot j; its mask is the graph's a_ij
                    j = nb_idx[0, i, m]
                    w = 1.0 if nb_mask[e, i, j] else 0.0
                else:
                    w = 1.0 if nb_mask[e, i, m] else 0.0
                    j = nb_idx[e, i, m]
                at = o_nb + 11 * m  # NEIGHBOUR_FIELDS order
                out[e, i, at] = w
                for d in range(2):
                    out[e, i, at + 1 + d] = (ee_pos[e, j, d] - ee_pos[e, i, d]) * w
                    out[e, i, at + 3 + d] = ee_vel[e, j, d] * w
                    out[e, i, at + 5 + d] = (base_pos[e, j, d] - base_pos[e, i, d]) * w
                    out[e, i, at + 7 + d] = base_vel[e, j, d] * w
                out[e, i, at + 9] = sig_ee[e, j] * w
                out[e, i, at + 10] = sig_base[e, j] * w
            for q in range(o_ob, o_obj):  # the obstacle slots start empty
                out[e, i, q] = 0.0
            out[e, i, o_obj + 2] = cy
            out[e, i, o_obj + 3] = sy
            for d in range(3):
                out[e, i, o_obj + 4 + d] = obj_vel[e, d]
            g = grasp_force[e, i]
            out[e, i, o_gr + 2] = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
            out[e, i, o_gr + 3] = 1.0 if intact[e] else 0.0


@numba.njit(nogil=True)
def _fill_served(out, rows, starts, ee_pos, ee_vel, base_pos, base_vel, heading, hdir, has_dir, arm,
                 nodes, sigma, scale, time_left, nb_idx, nb_mask, by_graph, obj_pose, obj_vel,
                 internal, grasp_force, intact):  # pragma: no cover - compiled
    """:func:`_fill` with the references read from a served pass: ``nodes`` (4, B, 2, H + 1,
    n, 2), ``sigma`` (B, 2, n) and ``scale`` (B,)."""
    _fill(out, rows, starts, ee_pos, ee_vel, base_pos, base_vel, heading, hdir, has_dir, arm,
          nodes[0, :, 0, 0], nodes[1, :, 0, 0], nodes[2, :, 0, 0], nodes[0, :, 0, 1:],
          nodes[1, :, 0, 1:], nodes[0, :, 1, 0], nodes[1, :, 1, 0], nodes[2, :, 1, 0],
          nodes[0, :, 1, 1:], nodes[1, :, 1, 1:], sigma[:, 0], sigma[:, 1], scale,
          time_left, nb_idx, nb_mask, by_graph, obj_pose, obj_vel, internal, grasp_force, intact)


@numba.njit(nogil=True)
def _observe_served(out, rows, starts, ee_pos, ee_vel, base_pos, base_vel, heading, hdir, has_dir,
                    arm, nodes, sigma, scale, cycles, T, duration, nb_idx, nb_mask, by_graph,
                    obj_pose, obj_vel, internal, grasp_force, intact, ob_start, k, centre, half,
                    yaw, valid):  # pragma: no cover - compiled
    """:meth:`ObservationLayout.build_served` in one call: :func:`_fill_served` with the
    ``time_left`` of the clock ``(cycles, T, duration)``, then the ``obstacles`` field (the
    ``k`` slots at ``ob_start``: :func:`_obstacle_slots` of the base points; none filled when
    no box is valid)."""
    _fill_served(out, rows, starts, ee_pos, ee_vel, base_pos, base_vel, heading, hdir, has_dir,
                 arm, nodes, sigma, scale, time_left(cycles, T, duration), nb_idx, nb_mask,
                 by_graph, obj_pose, obj_vel, internal, grasp_force, intact)
    if k > 0:
        _obstacle_slots(out, rows, ob_start, k, base_pos, centre, half, yaw, valid)
