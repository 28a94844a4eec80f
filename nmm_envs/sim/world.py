"""The interface both backends implement, and the initial-state preparation they share."""

from __future__ import annotations

import abc
import warnings
from dataclasses import dataclass

import numpy as np

from .config import TeamInit, WorldConfig
from .dynamics import NominalModel
from .rigid_fit import fit_rigid_2d, transform_points
from .state import TeamState, as_commands

__all__ = ["World", "InitialPlacement", "place_team", "reset_placement_warnings"]


@dataclass(frozen=True, eq=False)
class InitialPlacement:
    """Where a world actually starts the team, and why it differs from what was asked.

    Immutable (its arrays are read-only copies, also after unpickling): a world keeps the
    placement of a fixed start and starts every later episode from it, so a changed placement
    would change those episodes.

    Attributes
    ----------
    ee_pos, base_pos, heading, ee_vel, base_vel : ndarray
        The start state used (shapes as in :class:`TeamInit`).
    object_pose : ndarray (3,)
        Object pose at start: the least-squares rigid fit of the grasp points to the requested
        EE positions.
    adjustments : tuple of str
        One human-readable line per change made to the request.
    """

    ee_pos: np.ndarray
    base_pos: np.ndarray
    heading: np.ndarray
    ee_vel: np.ndarray
    base_vel: np.ndarray
    object_pose: np.ndarray
    adjustments: tuple

    def __post_init__(self) -> None:
        self.__setstate__(dict(self.__dict__))

    def __setstate__(self, state: dict) -> None:
        for name, value in state.items():
            if name == "adjustments":
                value = tuple(str(line) for line in value)
            else:
                value = np.array(value, dtype=np.float64)
                value.setflags(write=False)
            object.__setattr__(self, name, value)


_WARNED: set = set()
"""Keys of the placement warnings already shown (see :func:`_warn_once`)."""


def reset_placement_warnings() -> None:
    """Forget which placement warnings were shown (each is shown again once)."""
    _WARNED.clear()


def _warn_once(config: WorldConfig, adjustments: list[str]) -> None:
    """Warn about start-state adjustments once per scenario and kind of change.

    The key is the object's grasp points, the reach and which robot had which part moved, so
    random start perturbations (``init_noise``) that move the same base again stay quiet.
    """
    kinds = tuple(" ".join(line.split()[:3]) for line in adjustments)  # "robot 1: base"
    key = (np.asarray(config.obj.grasp_points).tobytes(), tuple(config.reach), kinds)
    if key in _WARNED:
        return
    _WARNED.add(key)
    warnings.warn(
        "initial state adjusted: " + "; ".join(adjustments)
        + " (shown once per scenario; every reset's adjustments are in the placement's "
        "`adjustments`, e.g. env.placement_adjustments)",
        stacklevel=4,
    )


def place_team(config: WorldConfig, init: TeamInit, ees_on_grasp_points: bool) -> InitialPlacement:
    """Resolve the requested start state into one the robots can take.

    * The object's start pose is the least-squares rigid fit of its grasp points to the
      requested EE positions. With ``ees_on_grasp_points`` (PyBullet: the EEs hold the object)
      the EEs start exactly on the fitted grasp points.
    * A base whose look-ahead point is not within ``config.reach`` of its EE (the reach the
      scenarios are designed for, inside the arm's well-conditioned reach) is moved along the
      EE-base line to the nearest such distance.

    Every change is listed in the result's ``adjustments``; a warning says so once per
    scenario (object geometry, reach and the kinds of change made), not at every reset.
    """
    n = config.n_robots
    if init.n_robots != n:
        raise ValueError(f"TeamInit has {init.n_robots} robots but the object has {n} grasp points")
    pose = fit_rigid_2d(config.obj.grasp_points, init.ee_pos)
    adjustments: list[str] = []
    ee = init.ee_pos.copy()
    if ees_on_grasp_points:
        ee = transform_points(pose, config.obj.grasp_points)
        moved = np.linalg.norm(ee - init.ee_pos, axis=1)
        for i in np.nonzero(moved > 1e-9)[0]:
            adjustments.append(
                f"robot {i}: EE moved {moved[i]:.3f} m onto its grasp point "
                f"{np.round(ee[i], 3).tolist()}"
            )
    lo, hi = config.reach  # the reach the robot is designed for, inside its well-conditioned one
    base = init.base_pos.copy()
    for i in range(n):
        rel = base[i] - ee[i]
        dist = float(np.linalg.norm(rel))
        if lo <= dist <= hi:
            continue
        target = min(max(dist, lo), hi)
        direction = (
            rel / dist
            if dist > 1e-12
            else np.array([np.cos(init.heading[i]), np.sin(init.heading[i])])
        )
        base[i] = ee[i] + target * direction
        adjustments.append(
            f"robot {i}: base point {np.round(init.base_pos[i], 3).tolist()} is {dist:.3f} m "
            f"from its EE, outside the arm's reach [{lo:.3f}, {hi:.3f}] m; "
            f"moved to {np.round(base[i], 3).tolist()}"
        )
    if adjustments:
        _warn_once(config, adjustments)
    return InitialPlacement(
        ee, base, init.heading.copy(), init.ee_vel.copy(), init.base_vel.copy(), pose, adjustments
    )


class World(abc.ABC):
    """A team of NMMs carrying one object; advanced one control period at a time.

    Subclasses: :class:`~nmm_envs.sim.pybullet_world.PyBulletWorld` (the physical plant) and
    :class:`~nmm_envs.sim.ideal_world.IdealWorld` (the paper's double integrators).

    Commands are accelerations (m/s^2): ``u_task`` for the EEs (X_m) and ``u_null`` for the base
    look-ahead points (X_b), each of shape (n, 2) or a mapping ``{robot: (2,)}``; they are held
    for one control period ``config.control_period``.
    """

    backend: str = ""

    def __init__(self, config: WorldConfig, init: TeamInit):
        if not isinstance(config, WorldConfig):
            raise TypeError(f"config must be a WorldConfig, got {type(config).__name__}")
        if not isinstance(init, TeamInit):
            raise TypeError(f"init must be a TeamInit, got {type(init).__name__}")
        self.config = config
        self.model = NominalModel(config.robot)
        self._closed = False
        self._time = 0.0
        self._steps = 0

    @property
    def n_robots(self) -> int:
        return self.config.n_robots

    @property
    def time(self) -> float:
        """Simulated time, s (control steps times the control period, exactly)."""
        return self._steps * self.config.control_period

    @property
    def closed(self) -> bool:
        return self._closed

    def step(self, u_task, u_null) -> TeamState:
        """Hold the commands for one control period and return the new state."""
        if self._closed:
            raise RuntimeError(f"step() called on a closed {type(self).__name__}")
        u_t = as_commands(u_task, self.n_robots, "u_task")
        u_n = as_commands(u_null, self.n_robots, "u_null")
        self._advance(u_t, u_n)
        self._steps += 1
        return self.state()

    @abc.abstractmethod
    def _advance(self, u_task: np.ndarray, u_null: np.ndarray) -> None:
        """Advance one control period with validated commands."""

    @abc.abstractmethod
    def state(self) -> TeamState:
        """The current state read-out."""

    def close(self) -> None:
        """Release resources; idempotent."""
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
