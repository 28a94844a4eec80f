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
                                             (1 = neighbour on the graph), EE position minus
                                             own, EE velocity, base position minus own, base
                                             velocity, sigma EE, sigma base; zeros when masked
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

from ..sim.state import TeamState
from ..task.geometry import Boxes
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
    """

    def __init__(self, n_robots: int, n_arm_joints: int, horizon: int, obstacle_slots: int):
        self.n, self.k, self.H, self.K = n_robots, n_arm_joints, horizon, obstacle_slots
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
            ("neighbours", (n_robots - 1, len(NEIGHBOUR_FIELDS))),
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

    def build(
        self, s: TeamState, refs: References, boxes: Boxes, adjacency: np.ndarray, time_left: float
    ) -> np.ndarray:
        """Observations of all agents, shape (n, size), float32."""
        n = self.n
        out = np.zeros((n, self.size), dtype=np.float64)

        def put(name, value):
            out[:, self.slices[name]] = np.asarray(value, dtype=np.float64).reshape(n, -1)

        put("ee_pos", s.ee_pos)
        put("ee_vel", s.ee_vel)
        put("base_pos", s.base_pos)
        put("base_vel", s.base_vel)
        put("heading", np.stack([np.cos(s.heading), np.sin(s.heading)], axis=1))
        put("arm_angles", np.arctan2(np.sin(s.arm_angles), np.cos(s.arm_angles)))
        for part, own, now, ahead in (
            ("ee", s.ee_pos, refs.ee, refs.ee_preview),
            ("base", s.base_pos, refs.base, refs.base_preview),
        ):
            pos = np.concatenate([now.pos[None], ahead.pos], axis=0) - own[None]  # (H+1, n, 2)
            vel = np.concatenate([now.vel[None], ahead.vel], axis=0)
            put(f"{part}_ref_pos", np.swapaxes(pos, 0, 1))
            put(f"{part}_ref_vel", np.swapaxes(vel, 0, 1))
            put(f"{part}_ref_acc", now.acc)
        put("sigma", np.stack([refs.sigma_ee, refs.sigma_base], axis=1))
        put("formation_scale", np.full(n, refs.scale[0, 0]))
        put("time_left", np.full(n, time_left))
        if n > 1:
            idx = np.array([[j for j in range(n) if j != i] for i in range(n)])  # (n, n-1)
            mask = adjacency[np.arange(n)[:, None], idx].astype(np.float64)
            nb = (
                np.concatenate(
                    [
                        mask[..., None],
                        s.ee_pos[idx] - s.ee_pos[:, None],
                        s.ee_vel[idx],
                        s.base_pos[idx] - s.base_pos[:, None],
                        s.base_vel[idx],
                        refs.sigma_ee[idx][..., None],
                        refs.sigma_base[idx][..., None],
                    ],
                    axis=-1,
                )
                * mask[..., None]
            )
            put("neighbours", nb)
        if self.K and len(boxes.centres):
            put("obstacles", _nearest_obstacles(s.base_pos, boxes, self.K))
        yaw = s.object_pose[2]
        obj = np.concatenate(
            [
                s.object_pose[None, :2] - s.ee_pos,
                np.tile([np.cos(yaw), np.sin(yaw), *s.object_vel], (n, 1)),
            ],
            axis=1,
        )
        put("object", obj)
        grasp = np.concatenate(
            [
                s.internal_force,
                np.linalg.norm(s.grasp_force, axis=1)[:, None],
                np.full((n, 1), float(s.grasp_intact)),
            ],
            axis=1,
        )
        put("grasp", grasp)
        return out.astype(np.float32)


def _nearest_obstacles(points: np.ndarray, boxes: Boxes, k: int) -> np.ndarray:
    """(n, k, 4): mask, closest point minus the point (2), signed distance; nearest first."""
    n = len(points)
    dist = boxes.signed_distance(points)  # (n, K)
    local = points[:, None, :] - boxes.centres[None]  # (n, K, 2)
    yaw = boxes.yaw if boxes.yaw is not None else np.zeros(len(boxes.centres))
    c, s_ = np.cos(yaw), np.sin(yaw)
    lx = c * local[..., 0] + s_ * local[..., 1]
    ly = -s_ * local[..., 0] + c * local[..., 1]
    he = boxes.half_extents
    qx, qy = np.clip(lx, -he[:, 0], he[:, 0]), np.clip(ly, -he[:, 1], he[:, 1])
    closest = boxes.centres[None] + np.stack([c * qx - s_ * qy, s_ * qx + c * qy], axis=-1)
    order = np.argsort(dist, axis=1)[:, :k]
    rows = np.arange(n)[:, None]
    out = np.zeros((n, k, 4))
    m = order.shape[1]
    out[:, :m, 0] = 1.0
    out[:, :m, 1:3] = closest[rows, order] - points[:, None, :]
    out[:, :m, 3] = dist[rows, order]
    return out
