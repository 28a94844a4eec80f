"""The state read-out of a batch of B teams (leading env axis), and its conversions.

:class:`BatchState` holds the fields of :class:`~nmm_envs.sim.state.TeamState` with a leading
env axis: B envs of n robots each. The ideal backend produces it directly (one pass over
all envs); the PyBullet backend stacks its worlds' ``TeamState`` (:meth:`BatchState.stack`).
The task layer consumes only this type. Arrays are fresh every step and read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .state import Contacts, TeamState

__all__ = ["BatchContacts", "BatchState"]


_FIELD_NAMES: dict = {}  # dataclass type -> its field names (dataclasses.fields is slow)


def _freeze(obj) -> None:
    names = _FIELD_NAMES.get(type(obj))
    if names is None:
        names = _FIELD_NAMES[type(obj)] = tuple(f.name for f in fields(obj))
    values = obj.__dict__
    for name in names:
        v = values.get(name)  # (a deferred field is not there yet)
        if isinstance(v, np.ndarray) and v.flags.writeable:
            v.flags.writeable = False


@dataclass(frozen=True, eq=False)
class BatchContacts:
    """Contacts of the last control period, per env (see :class:`~.state.Contacts`).

    Attributes
    ----------
    base_obstacle, base_base, arm_obstacle : ndarray (B, n) of bool
    object_obstacle : ndarray (B,) of bool
    substeps : ndarray (B,) of int
        Physics substeps of the period with any contact.
    """

    base_obstacle: np.ndarray
    base_base: np.ndarray
    arm_obstacle: np.ndarray
    object_obstacle: np.ndarray
    substeps: np.ndarray

    def __post_init__(self) -> None:
        _freeze(self)

    def env(self, b: int) -> Contacts:
        """The contacts of env ``b``."""
        return Contacts(
            self.base_obstacle[b],
            self.base_base[b],
            self.arm_obstacle[b],
            bool(self.object_obstacle[b]),
            int(self.substeps[b]),
        )


@dataclass(frozen=True, eq=False)
class BatchState:
    """Read-out of B teams after a control period (n robots, k arm joints, m = 2 + k).

    Every field is the :class:`~.state.TeamState` field of the same name with a leading env
    axis: ``time`` (B,), ``ee_pos``/``ee_vel``/``base_pos``/``base_vel``/``axle_pos`` (B, n, 2),
    ``heading``/``yaw_rate``/``lateral_slip``/``torque_clipped``/``peak_grasp_force`` (B, n),
    ``singular`` (B, n) bool, ``arm_angles`` (B, n, k), ``joint_vel`` (B, n, m),
    ``object_pose``/``object_vel`` (B, 3), ``grasp_force`` (B, n, 3), ``internal_force``
    (B, n, 2), ``grasp_intact`` (B,) bool, ``contacts`` :class:`BatchContacts`. Units as in
    ``TeamState``. A world may pass ``joint_vel`` as a callable: it is evaluated (once) when
    the field is first read, so batches that never read it do not pay for it.

    One field has no ``TeamState`` counterpart: ``heading_dir`` (B, n, 2), the cos and sin of
    ``heading`` (:func:`~.heading.heading_direction`) where the world keeps them (the ideal
    backend), else None.
    """

    time: np.ndarray
    ee_pos: np.ndarray
    ee_vel: np.ndarray
    base_pos: np.ndarray
    base_vel: np.ndarray
    heading: np.ndarray
    yaw_rate: np.ndarray
    axle_pos: np.ndarray
    lateral_slip: np.ndarray
    arm_angles: np.ndarray
    joint_vel: np.ndarray
    object_pose: np.ndarray
    object_vel: np.ndarray
    grasp_force: np.ndarray
    internal_force: np.ndarray
    grasp_intact: np.ndarray
    contacts: BatchContacts
    torque_clipped: np.ndarray
    singular: np.ndarray
    peak_grasp_force: np.ndarray
    heading_dir: np.ndarray | None = None

    def __post_init__(self) -> None:
        source = self.__dict__["joint_vel"]
        if callable(source):  # computed on first read (__getattr__), kept aside until then
            object.__setattr__(self, "_joint_vel_source", source)
            object.__delattr__(self, "joint_vel")
        _freeze(self)

    def __getattr__(self, name):
        # only called for attributes that are not set: the deferred joint_vel (a plain
        # attribute once computed, so the other fields' reads cost nothing extra)
        source = self.__dict__.get("_joint_vel_source") if name == "joint_vel" else None
        if source is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        value = np.asarray(source())
        value.setflags(write=False)
        object.__setattr__(self, "joint_vel", value)
        object.__delattr__(self, "_joint_vel_source")
        return value

    def __getstate__(self) -> dict:
        self.joint_vel  # noqa: B018 - a deferred field is computed: pickles hold arrays only
        return self.__dict__

    @property
    def num_envs(self) -> int:
        return self.ee_pos.shape[0]

    @property
    def n_robots(self) -> int:
        return self.ee_pos.shape[1]

    def env(self, b: int) -> TeamState:
        """The :class:`~.state.TeamState` of env ``b``."""
        kw = {f.name: getattr(self, f.name)[b] for f in fields(self)
              if f.name not in ("contacts", "heading_dir")}
        kw["time"] = float(kw["time"])
        kw["grasp_intact"] = bool(kw["grasp_intact"])
        return TeamState(contacts=self.contacts.env(b), **kw)

    @classmethod
    def stack(cls, states: list[TeamState]) -> BatchState:
        """One batch from B single-world read-outs (all with the same team size)."""
        if not states:
            raise ValueError("BatchState.stack needs at least one state")
        kw = {}
        for f in fields(TeamState):
            if f.name == "contacts":
                continue
            vals = [getattr(s, f.name) for s in states]
            if f.name == "peak_grasp_force":
                vals = [
                    np.linalg.norm(s.grasp_force, axis=1) if v is None else v
                    for s, v in zip(states, vals, strict=True)
                ]
            kw[f.name] = np.array(vals) if np.ndim(vals[0]) == 0 else np.stack(vals)
        c = [s.contacts for s in states]
        contacts = BatchContacts(
            np.stack([x.base_obstacle for x in c]),
            np.stack([x.base_base for x in c]),
            np.stack([x.arm_obstacle for x in c]),
            np.array([x.object_obstacle for x in c], dtype=bool),
            np.array([x.substeps for x in c], dtype=np.int64),
        )
        return cls(contacts=contacts, **kw)
