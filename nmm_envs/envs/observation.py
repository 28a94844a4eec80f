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
``arm_angles``            (k,)               arm joint angles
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

import numpy as np

from ..sim.batch_state import BatchState
from ..sim.ideal_contacts import PaddedObstacles
from ..task.geometry import signed_distance_to_boxes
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
              adjacency: np.ndarray, time_left: np.ndarray) -> np.ndarray:
        """Observations of all agents of B envs, shape (B, n, size), float32.

        Parameters
        ----------
        s : BatchState
        refs : References
            The task's batched references.
        obstacles : PaddedObstacles
            Every env's obstacles (padded).
        adjacency : ndarray (B, n, n) of bool
        time_left : ndarray (B,)
        """
        B, n = s.ee_pos.shape[:2]
        out = np.zeros((B, n, self.size), dtype=np.float32)  # values are rounded once, here

        def put(name, value):
            out[:, :, self.slices[name]] = np.reshape(value, (B, n, -1))

        put("ee_pos", s.ee_pos)
        put("ee_vel", s.ee_vel)
        put("base_pos", s.base_pos)
        put("base_vel", s.base_vel)
        put("heading", np.stack([np.cos(s.heading), np.sin(s.heading)], axis=-1))
        put("arm_angles", np.arctan2(np.sin(s.arm_angles), np.cos(s.arm_angles)))
        for part, own, now, ahead in (
            ("ee", s.ee_pos, refs.ee, refs.ee_preview),
            ("base", s.base_pos, refs.base, refs.base_preview),
        ):
            pos = np.concatenate([now.pos[:, None], ahead.pos], axis=1) - own[:, None]
            vel = np.concatenate([now.vel[:, None], ahead.vel], axis=1)  # (B, H+1, n, 2)
            put(f"{part}_ref_pos", np.swapaxes(pos, 1, 2))
            put(f"{part}_ref_vel", np.swapaxes(vel, 1, 2))
            put(f"{part}_ref_acc", now.acc)
        put("sigma", np.stack([refs.sigma_ee, refs.sigma_base], axis=-1))
        put("formation_scale", np.broadcast_to(refs.scale[:, None], (B, n)))
        put("time_left", np.broadcast_to(np.asarray(time_left, dtype=float)[:, None], (B, n)))
        if n > 1 and self.neighbour_rows:
            idx, mask = self._neighbours(s, adjacency)  # (B, n, M) each
            bi = np.arange(B)[:, None, None]
            nb = np.concatenate(
                [
                    mask[..., None],
                    s.ee_pos[bi, idx] - s.ee_pos[:, :, None],
                    s.ee_vel[bi, idx],
                    s.base_pos[bi, idx] - s.base_pos[:, :, None],
                    s.base_vel[bi, idx],
                    refs.sigma_ee[bi, idx][..., None],
                    refs.sigma_base[bi, idx][..., None],
                ],
                axis=-1,
            ) * mask[..., None]
            put("neighbours", nb)
        if self.K and obstacles.valid.any():
            put("obstacles", _nearest_obstacles(s.base_pos, obstacles, self.K))
        yaw = s.object_pose[:, 2]
        obj = np.empty((B, n, 7))
        obj[..., :2] = s.object_pose[:, None, :2] - s.ee_pos
        obj[..., 2] = np.cos(yaw)[:, None]
        obj[..., 3] = np.sin(yaw)[:, None]
        obj[..., 4:] = s.object_vel[:, None]
        put("object", obj)
        grasp = np.empty((B, n, 4))
        grasp[..., :2] = s.internal_force
        grasp[..., 2] = np.linalg.norm(s.grasp_force, axis=-1)
        grasp[..., 3] = s.grasp_intact[:, None]
        put("grasp", grasp)
        return out

    def _neighbours(self, s: BatchState, adjacency: np.ndarray):
        """Which robot fills each neighbour slot (B, n, M) and the slot's mask (B, n, M)."""
        B, n = adjacency.shape[:2]
        if self.neighbour_slots is None:  # every other robot, in index order
            idx = np.broadcast_to(self._others, (B, n, n - 1))
            mask = np.take_along_axis(adjacency, idx, axis=2).astype(np.float64)
            return idx, mask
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


def _nearest_obstacles(points: np.ndarray, ob: PaddedObstacles, k: int) -> np.ndarray:
    """(B, n, k, 4): mask, closest point minus the point (2), signed distance; nearest first."""
    c_, h_, y_ = ob.centre[:, None], ob.half[:, None], ob.yaw[:, None]  # (B, 1, K, ...)
    dist = signed_distance_to_boxes(points, c_, h_, y_)  # (B, n, K)
    dist = np.where(ob.valid[:, None], dist, np.inf)
    local = points[:, :, None, :] - c_
    c, s_ = np.cos(y_), np.sin(y_)
    lx = c * local[..., 0] + s_ * local[..., 1]
    ly = -s_ * local[..., 0] + c * local[..., 1]
    qx = np.clip(lx, -h_[..., 0], h_[..., 0])
    qy = np.clip(ly, -h_[..., 1], h_[..., 1])
    closest = c_ + np.stack([c * qx - s_ * qy, s_ * qx + c * qy], axis=-1)  # (B, n, K, 2)
    order = np.argsort(dist, axis=2, kind="stable")[..., :k]
    m = order.shape[2]
    d = np.take_along_axis(dist, order, axis=2)
    live = np.isfinite(d)
    out = np.zeros(points.shape[:2] + (k, 4))
    out[..., :m, 0] = live
    out[..., :m, 1:3] = np.where(
        live[..., None],
        np.take_along_axis(closest, order[..., None], axis=2) - points[:, :, None, :],
        0.0,
    )
    out[..., :m, 3] = np.where(live, d, 0.0)
    return out
