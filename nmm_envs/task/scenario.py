"""Scenarios: everything that defines a transport task, as one validated frozen dataclass.

A :class:`Scenario` is the *static description* every policy may see: baseline, formations,
obstacles, communication graph, horizons and bounds. Two are the paper's (section VI, with the
corrections of DESIGN.md): :func:`example_a` and :func:`example_b`. The seeded procedural
family lives in :mod:`nmm_envs.task.procedural`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..sim.config import (
    BoxObstacle,
    Disturbance,
    ObjectParams,
    TeamInit,
    WorldConfig,
    readonly_array,
)
from ..sim.robot import RobotParams
from .baseline import Baseline, example_a_baseline, example_b_baseline
from .geometry import Boxes

__all__ = [
    "GRAPHS",
    "Scenario",
    "TransformSpec",
    "PathLawSpec",
    "communication_graph",
    "example_a",
    "example_b",
]

GRAPHS = ("full", "ring", "line")


def communication_graph(kind: str, n: int) -> np.ndarray:
    """Symmetric adjacency matrix (n, n) of bool, no self loops.

    ``"full"``: everyone talks to everyone; ``"ring"``: i talks to i +- 1 (mod n);
    ``"line"``: i talks to i +- 1 (no wrap-around).
    """
    if kind not in GRAPHS:
        raise ValueError(f"unknown communication graph {kind!r}; choose one of {GRAPHS}")
    if n < 1:
        raise ValueError(f"a team needs at least one robot, got n={n}")
    adj = np.zeros((n, n), dtype=bool)
    if kind == "full":
        adj[:] = True
    else:
        for i in range(n - 1):
            adj[i, i + 1] = adj[i + 1, i] = True
        if kind == "ring" and n > 2:
            adj[0, n - 1] = adj[n - 1, 0] = True
    np.fill_diagonal(adj, False)
    return adj


def _ro(value, shape, name) -> np.ndarray:
    return readonly_array(value, shape, f"Scenario.{name}")


@dataclass(frozen=True)
class TransformSpec:
    """The base formation's transform (eq. 26): ``Y = a (1 - b s / L)``.

    It starts when an obstacle comes within ``detection_range`` (m) of the unshrunk base
    formation's nodes (current and ``lookahead_steps`` ahead) and undoes itself the same way
    once the obstacles are passed.
    """

    a: float = 1.0
    b: float = 0.1
    L: int = 10
    detection_range: float = 1.0
    lookahead_steps: int = 10

    def __post_init__(self) -> None:
        if not (math.isfinite(self.a) and self.a > 0):
            raise ValueError(f"TransformSpec.a must be positive, got {self.a!r}")
        if not (0.0 <= self.b < 1.0):
            raise ValueError(f"TransformSpec.b must lie in [0, 1), got {self.b!r}")
        if not (isinstance(self.L, (int, np.integer)) and self.L >= 1):
            raise ValueError(f"TransformSpec.L must be a positive int, got {self.L!r}")
        if not (math.isfinite(self.detection_range) and self.detection_range >= 0):
            raise ValueError("TransformSpec.detection_range must be >= 0")
        if not (isinstance(self.lookahead_steps, (int, np.integer)) and self.lookahead_steps >= 0):
            raise ValueError("TransformSpec.lookahead_steps must be a non-negative int")


@dataclass(frozen=True)
class PathLawSpec:
    """Gains of the path-parameter update (eq. 27): gamma and Z = [w_pos t', w_vel t']."""

    gamma: float = 0.5
    w_pos: float = 1.0
    w_vel: float = 0.5

    def __post_init__(self) -> None:
        for name in ("gamma", "w_pos", "w_vel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"PathLawSpec.{name} must be finite and >= 0, got {v!r}")


@dataclass(frozen=True)
class Scenario:
    """A cooperative transport task (n robots).

    Parameters
    ----------
    name : str
        Identifier.
    baseline : Baseline
        The object's path X_r0(sigma).
    ee_offsets, base_offsets : array (n, 2)
        Frenet-frame offsets of the rigid EE structure and of the dynamic base structure, m.
        The EE offsets are also the object's grasp points (object frame = virtual reference
        object).
    ee_init, base_init : array (n, 2)
        Requested initial EE and base look-ahead positions, m.
    ee_vel_init, base_vel_init : array (n, 2)
        Initial velocities, m/s.
    heading_init : array (n,)
        Initial base headings, rad.
    sigma_ee_init, sigma_base_init : array (n,)
        Initial path parameters of the EE and base nodes.
    duration : float
        Nominal length of an episode, s (the baseline is done at ``sigma_end``).
    sigma_end : float
        Path parameter at which the object is to be delivered.
    obstacles : tuple of BoxObstacle
        Static obstacles.
    graph : str
        Communication graph, one of ``"full"``, ``"ring"``, ``"line"``.
    disturbance : Disturbance or None
        Disturbance on the object.
    transform : TransformSpec
        The base formation's transform.
    path_law : PathLawSpec
        Path-parameter update gains.
    control_period : float
        T, s.
    v_s : float
        Nominal rate of the path parameters, 1/s.
    u_max : float
        Bound on every command component, m/s^2 (the paper's +-1).
    object_mass : float
        kg.
    delivery_tolerance : float
        Delivered when the object frame is this close (m) to the baseline's end.
    robot : RobotParams
        The robots (identical).
    """

    name: str
    baseline: Baseline
    ee_offsets: np.ndarray
    base_offsets: np.ndarray
    ee_init: np.ndarray
    base_init: np.ndarray
    heading_init: np.ndarray
    sigma_ee_init: np.ndarray
    sigma_base_init: np.ndarray
    duration: float
    sigma_end: float
    ee_vel_init: np.ndarray | None = None
    base_vel_init: np.ndarray | None = None
    obstacles: tuple[BoxObstacle, ...] = ()
    graph: str = "full"
    disturbance: Disturbance | None = None
    transform: TransformSpec = field(default_factory=TransformSpec)
    path_law: PathLawSpec = field(default_factory=PathLawSpec)
    control_period: float = 0.1
    v_s: float = 1.0
    u_max: float = 1.0
    object_mass: float = 2.0
    delivery_tolerance: float = 0.1
    robot: RobotParams = field(default_factory=RobotParams)

    def __post_init__(self) -> None:
        if not isinstance(self.baseline, Baseline):
            raise TypeError(
                f"Scenario.baseline must be a Baseline, got {type(self.baseline).__name__}"
            )
        ee = np.asarray(self.ee_offsets, dtype=float)
        if ee.ndim != 2 or ee.shape[1] != 2 or ee.shape[0] < 1:
            raise ValueError(f"Scenario.ee_offsets must have shape (n, 2), got {ee.shape}")
        n = ee.shape[0]
        set_ = object.__setattr__
        set_(self, "ee_offsets", _ro(ee, (n, 2), "ee_offsets"))
        for name in ("base_offsets", "ee_init", "base_init"):
            set_(self, name, _ro(getattr(self, name), (n, 2), name))
        for name in ("ee_vel_init", "base_vel_init"):
            v = getattr(self, name)
            set_(self, name, _ro(np.zeros((n, 2)) if v is None else v, (n, 2), name))
        for name in ("heading_init", "sigma_ee_init", "sigma_base_init"):
            set_(self, name, _ro(np.broadcast_to(getattr(self, name), (n,)), (n,), name))
        set_(self, "obstacles", tuple(self.obstacles))
        for ob in self.obstacles:
            if not isinstance(ob, BoxObstacle):
                raise TypeError("Scenario.obstacles must hold BoxObstacle instances")
        communication_graph(self.graph, n)  # validates the name
        for name in (
            "duration",
            "control_period",
            "v_s",
            "u_max",
            "object_mass",
            "delivery_tolerance",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Scenario.{name} must be positive and finite, got {v!r}")
        if not math.isfinite(self.sigma_end):
            raise ValueError("Scenario.sigma_end must be finite")
        if np.any(self.sigma_ee_init > self.sigma_end) or np.any(
            self.sigma_base_init > self.sigma_end
        ):
            raise ValueError("initial path parameters lie beyond sigma_end")
        # the arm must reach every EE-to-base offset of both structures, shrunk and unshrunk
        a = self.transform.a
        dist = np.linalg.norm(a * self.base_offsets - self.ee_offsets, axis=1)
        shrink = a * (1 - self.transform.b)
        dist_shrunk = np.linalg.norm(shrink * self.base_offsets - self.ee_offsets, axis=1)
        self.robot.check_reach(
            np.concatenate([dist, dist_shrunk]), what=f"scenario {self.name!r} EE-to-base offsets"
        )
        ObjectParams(self.ee_offsets, mass=self.object_mass)  # validates the grasp points
        self.world_config()  # validates rates etc.

    # -- derived ------------------------------------------------------------------------
    @property
    def n_robots(self) -> int:
        return self.ee_offsets.shape[0]

    @property
    def adjacency(self) -> np.ndarray:
        """Communication graph as a (n, n) bool matrix."""
        return communication_graph(self.graph, self.n_robots)

    @property
    def max_cycles(self) -> int:
        """Default episode length in control steps: 10% beyond the nominal duration."""
        return int(math.ceil(1.1 * self.duration / self.control_period))

    @property
    def boxes(self) -> Boxes:
        """Obstacles as the task layer's :class:`~nmm_envs.task.geometry.Boxes`."""
        if not self.obstacles:
            return Boxes.empty()
        return Boxes(
            np.array([o.center for o in self.obstacles]),
            np.array([o.half_extents for o in self.obstacles]),
            np.array([o.yaw for o in self.obstacles]),
        )

    def world_config(self, **overrides) -> WorldConfig:
        """The simulation configuration of this scenario (keyword overrides allowed)."""
        kwargs = dict(
            robot=self.robot,
            obj=ObjectParams(self.ee_offsets, mass=self.object_mass),
            obstacles=self.obstacles,
            disturbance=self.disturbance,
            control_period=self.control_period,
        )
        kwargs.update(overrides)
        return WorldConfig(**kwargs)

    def team_init(self) -> TeamInit:
        """The requested initial state."""
        return TeamInit(
            ee_pos=self.ee_init,
            base_pos=self.base_init,
            heading=self.heading_init,
            ee_vel=self.ee_vel_init,
            base_vel=self.base_vel_init,
        )


_S3 = math.sqrt(3.0)
INPUT_BOUNDS = ("paper", "torque")


def _input_bounds(sc: Scenario, input_bounds: str, overrides: dict) -> Scenario:
    """``sc`` with ``u_max`` per ``input_bounds``: the paper's (as built) or Remark 5's."""
    if input_bounds not in INPUT_BOUNDS:
        raise ValueError(f"unknown input_bounds {input_bounds!r}; choose one of {INPUT_BOUNDS}")
    if input_bounds == "paper":
        return sc
    if "u_max" in overrides:
        raise ValueError("input_bounds='torque' derives u_max: do not pass u_max as well")
    import dataclasses

    from ..sim.input_bounds import torque_input_bound

    a, b = sc.transform.a, sc.transform.b
    bound = torque_input_bound(
        sc.robot, sc.ee_offsets, sc.base_offsets, (a, a * (1 - b)), sc.object_mass / sc.n_robots
    )
    return dataclasses.replace(sc, u_max=bound)


def example_a(*, input_bounds: str = "paper", **overrides) -> Scenario:
    """Paper Example A: no obstacles, 3 NMMs, T = 0.1 s, 100 s, disturbance at 50-55 s.

    The paper gives Example A's reference "first", as a function of time: by default every
    path parameter is the time, ``sigma = t`` (``v_s = 1``/s from ``sigma = 0``), and eq. 27's
    correction is off (``path_law=PathLawSpec(gamma=0.0)``), so the nodes never wait for their
    robots. Pass ``path_law=PathLawSpec()`` (or any gains) to run eq. 27 here too.

    Base offset 2 is DESIGN.md's ``[-1/sqrt3 - 0.6, 0]`` (the OCR's value puts the base 1.8 m
    from its EE). The requested start of base 2 is 1.28 m from its EE, beyond the arm's reach:
    the world moves it to the nearest reachable point and says so.

    Parameters
    ----------
    input_bounds : {"paper", "torque"}
        ``"paper"``: the paper's ``u in [-1, 1]`` m/s^2. ``"torque"``: Remark 5, the largest
        box bound that keeps every joint torque within the robot's limits at rest over the
        formation's configurations (:func:`nmm_envs.sim.input_bounds.torque_input_bound`;
        about 8.5 m/s^2 with the default robot: the paper's bound is far from the torque
        limits).
    **overrides
        Any :class:`Scenario` field, replacing the default above.
    """
    kwargs = dict(
        name="example_a",
        baseline=example_a_baseline(sigma_end=100.0),
        ee_offsets=[[1 / (2 * _S3), 0.5], [-1 / _S3, 0.0], [1 / (2 * _S3), -0.5]],
        base_offsets=[[1 / (2 * _S3), 1.1], [-1 / _S3 - 0.6, 0.0], [1 / (2 * _S3), -1.1]],
        ee_init=[[0.5, 1.0], [-0.3, 0.5], [0.6, -0.8]],
        base_init=[[0.3, 1.5], [0.7, -0.3], [0.72, -1.2]],
        heading_init=0.0,
        sigma_ee_init=0.0,
        sigma_base_init=0.0,
        duration=100.0,
        sigma_end=100.0,
        graph="full",
        disturbance=Disturbance([0.5, 0.2], omega=1.0, t_start=50.0, t_end=55.0),
        path_law=PathLawSpec(gamma=0.0),  # the given time reference: sigma = t
    )
    kwargs.update(overrides)
    return _input_bounds(Scenario(**kwargs), input_bounds, overrides)


# Example B obstacles. Base footprint relative to the look-ahead point: x in [-0.41, 0.15],
# y in [-0.30, 0.30] (chassis and the wheels' 0.1 m spheres). On the first straight (baseline
# y = 0.1) the top base (offset y 1.2) covers y up to 1.60 unshrunk and 1.48 shrunk by 10%;
# the bottom base (offset y -0.6) down to -0.80 unshrunk and -0.74 shrunk. The obstacles'
# edges at y = 1.55 and y = -0.77 are hit by the unshrunk formation and clear the shrunk one
# by 7 cm and 3 cm. Both span sigma ~ 13-20 (x 3.0-4.2 m), before the path switch at 30-40.
# They are 0.25 m tall, below the arm plane, so only the bases can touch them.
EXAMPLE_B_OBSTACLES = (
    BoxObstacle(center=[3.6, 1.80], half_extents=[0.6, 0.25], height=0.25),
    BoxObstacle(center=[3.6, -1.02], half_extents=[0.6, 0.25], height=0.25),
)


EXAMPLE_B_V_S = 1.0 / 3.0
"""Example B's nominal path-parameter rate, 1/s (see :func:`example_b`)."""
EXAMPLE_B_SIGMA_END = 50.0
"""Where Example B's path ends: the slowest node (sigma 0) gets there at 150 s nominal."""


def example_b(*, input_bounds: str = "paper", **overrides) -> Scenario:
    """Paper Example B: two rectangular obstacles, path switch at sigma 30-40, 150 s.

    Sigma rate: the paper's Fig. 9 shows the EE errors of the path switch (the baseline's
    corners at sigma 30 and 40) at 85-115 s, so its sigma does not advance at 1/s. Here
    ``v_s = 1/3`` per s: from the EE nodes' mean initial sigma 2 (initial values 4, 2, 0) the
    nominal sigma ``2 + t/3`` reaches 30 at 84 s and 40 at 114 s. The path ends at
    ``sigma_end = 50`` (x = 10.2 m), which the slowest node (sigma 0) reaches at the nominal
    ``duration`` of 150 s; episodes run 10% longer (``max_cycles``). The baseline moves at
    0.2 m per unit sigma, i.e. 0.067 m/s; the initial velocities [0.2, 0] m/s are the paper's.
    The obstacles span sigma ~13-20 (t ~ 35-55 s). Eq. 27 runs with the default
    :class:`PathLawSpec` gains (ours: the paper gives neither gamma nor Z).

    Parameters
    ----------
    input_bounds : {"paper", "torque"}
        As in :func:`example_a` (Remark 5's bound is about 6.7 m/s^2 here).
    **overrides
        Any :class:`Scenario` field, replacing the default above (a different ``v_s`` moves
        the switch in time; ``sigma_end`` needs a matching ``baseline``).
    """
    kwargs = dict(
        name="example_b",
        baseline=example_b_baseline(sigma_end=EXAMPLE_B_SIGMA_END),
        ee_offsets=[[0.29, 0.5], [-0.28, 0.0], [0.29, -0.7]],
        base_offsets=[[0.29, 1.2], [0.32, 0.3], [0.29, -0.6]],
        ee_init=[[1.29, 0.8], [-0.02, 0.2], [0.49, -0.45]],
        base_init=[[0.55, 1.5], [0.76, 0.3], [0.65, -0.8]],
        ee_vel_init=[[0.2, 0.0]] * 3,
        base_vel_init=[[0.2, 0.0]] * 3,
        heading_init=0.0,
        sigma_ee_init=[4.0, 2.0, 0.0],
        sigma_base_init=[0.52, 1.2, 0.5],
        duration=150.0,
        sigma_end=EXAMPLE_B_SIGMA_END,
        v_s=EXAMPLE_B_V_S,
        obstacles=EXAMPLE_B_OBSTACLES,
        graph="full",
        transform=TransformSpec(a=1.0, b=0.1, L=10, detection_range=1.0),
    )
    kwargs.update(overrides)
    return _input_bounds(Scenario(**kwargs), input_bounds, overrides)
