"""Configuration of a simulated team: obstacles, disturbance, object, initial state, rates.

All configuration objects are frozen dataclasses validated at construction; arrays are stored
as read-only float64 numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from .robot import RobotParams

__all__ = [
    "all_finite",
    "readonly_array",
    "BoxObstacle",
    "Disturbance",
    "ObjectParams",
    "TeamInit",
    "WorldConfig",
]


@numba.njit(nogil=True)
def _finite(flat) -> bool:  # pragma: no cover - compiled
    for x in flat:
        if not math.isfinite(x):
            return False
    return True


def all_finite(arr: np.ndarray) -> bool:
    """Whether every entry of the float array ``arr`` is finite. Up to 4096 entries one
    compiled pass (no numpy reduction's fixed cost); above, one summing pass, entry by entry
    only when the sum is not finite (a NaN or inf, or finite entries whose sum overflows,
    which then pass without a warning)."""
    if arr.size <= 4096:
        return _finite(arr.reshape(-1))
    with np.errstate(over="ignore", invalid="ignore"):
        if math.isfinite(arr.sum()):
            return True
    return bool(np.isfinite(arr).all())


def readonly_array(value, shape, name: str) -> np.ndarray:
    """A validated read-only float array: ``shape`` (None: any), finite; errors name ``name``."""
    arr = np.array(value, dtype=float)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class BoxObstacle:
    """A static box standing on the ground.

    Parameters
    ----------
    center : array (2,)
        Centre in the plane, m.
    half_extents : array (2,)
        Half sizes along the box's own x and y axes, m (> 0).
    yaw : float
        Rotation about the vertical axis, rad.
    height : float
        Height, m (taller than the arm plane by default, so arms and the object can hit it).
    """

    center: np.ndarray
    half_extents: np.ndarray
    yaw: float = 0.0
    height: float = 0.8

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", readonly_array(self.center, (2,), "BoxObstacle.center"))
        he = readonly_array(self.half_extents, (2,), "BoxObstacle.half_extents")
        if np.any(he <= 0):
            raise ValueError(f"BoxObstacle.half_extents must be positive, got {he!r}")
        object.__setattr__(self, "half_extents", he)
        if not (math.isfinite(self.yaw) and math.isfinite(self.height) and self.height > 0):
            raise ValueError("BoxObstacle.yaw must be finite and height positive")


@dataclass(frozen=True)
class Disturbance:
    """External disturbance on the object: ``w(t) = amplitude * sin(omega t + phase)``.

    Active for ``t_start <= t < t_end`` (s). ``amplitude`` is an acceleration (m/s^2): the
    PyBullet backend applies the force ``object_mass * w(t)`` at the object's centre of mass;
    the ideal backend adds ``w(t)`` to every EE's acceleration (the paper's additive disturbance
    on the double integrator (11)). Example A: amplitude (0.5, 0.2), omega 1, 50 s to 55 s.
    """

    amplitude: np.ndarray
    omega: float = 1.0
    phase: float = 0.0
    t_start: float = 0.0
    t_end: float = math.inf

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "amplitude", readonly_array(self.amplitude, (2,), "Disturbance.amplitude")
        )
        if not (math.isfinite(self.omega) and math.isfinite(self.phase)):
            raise ValueError("Disturbance.omega and phase must be finite")
        if math.isnan(self.t_start) or math.isnan(self.t_end) or self.t_end < self.t_start:
            raise ValueError(f"Disturbance window [{self.t_start}, {self.t_end}) is invalid")

    def value(self, t: float) -> np.ndarray:
        """w(t), shape (2,), m/s^2."""
        if self.t_start <= t < self.t_end:
            return self.amplitude * math.sin(self.omega * t + self.phase)
        return np.zeros(2)

    def integrals(self, t0, dt):
        """Exact ``int_t0^t0+dt w`` and ``int_t0^t0+dt int_t0^s w`` over the window.

        Returns the velocity increment and the position increment that ``w`` adds over a step
        of length ``dt`` starting at ``t0`` from zero velocity: (2,) each for scalar ``t0`` and
        ``dt``, (..., 2) for arrays (they broadcast: one call serves a batch of envs, each at
        its own time).
        """
        t0 = np.asarray(t0, dtype=float)
        te = t0 + np.asarray(dt, dtype=float)
        a, b = np.maximum(t0, self.t_start), np.minimum(te, self.t_end)
        live = b > a
        b = np.where(live, b, a)
        w, ph = self.omega, self.phase
        if w == 0.0:
            sin = math.sin(ph)
            dv = sin * (b - a)
            dx = sin * ((te - a) ** 2 - (te - b) ** 2) / 2
        else:
            ca, cb = np.cos(w * a + ph), np.cos(w * b + ph)
            # velocity gained inside [a, b]; position at te: int_a^b (te - s) sin(w s + ph) ds
            dv = (ca - cb) / w
            dx = (-(te - b) * cb + (te - a) * ca) / w
            dx = dx - (np.sin(w * b + ph) - np.sin(w * a + ph)) / w**2
        dv = np.where(live, dv, 0.0)[..., None] * self.amplitude
        dx = np.where(live, dx, 0.0)[..., None] * self.amplitude
        return dv, dx

    def key(self) -> tuple:
        """A hashable identity of the disturbance (equal keys: the same w(t))."""
        return (tuple(self.amplitude.tolist()), self.omega, self.phase, self.t_start, self.t_end)


@dataclass(frozen=True)
class ObjectParams:
    """The carried object: a thin box covering the grasp points.

    Parameters
    ----------
    grasp_points : array (n, 2)
        Grasp points in the object frame, m (one per robot). The object frame's origin is the
        point that follows the baseline (the virtual reference object of eq. 23).
    mass : float
        Object mass, kg.
    thickness : float
        Box thickness, m.
    margin : float
        How far the box extends beyond the grasp points' bounding rectangle, m.
    """

    grasp_points: np.ndarray
    mass: float = 2.0
    thickness: float = 0.03
    margin: float = 0.08

    def __post_init__(self) -> None:
        gp = np.array(self.grasp_points, dtype=float)
        if gp.ndim != 2 or gp.shape[1] != 2 or gp.shape[0] < 1:
            raise ValueError(f"ObjectParams.grasp_points must have shape (n, 2), got {gp.shape}")
        object.__setattr__(
            self, "grasp_points", readonly_array(gp, None, "ObjectParams.grasp_points")
        )
        for name in ("mass", "thickness"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ObjectParams.{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"ObjectParams.margin must be >= 0, got {self.margin!r}")
        if gp.shape[0] > 1:
            d = np.linalg.norm(gp[:, None] - gp[None], axis=-1) + np.eye(len(gp))
            if d.min() < 1e-6:
                raise ValueError("ObjectParams.grasp_points contains coincident points")

    @property
    def box_center(self) -> np.ndarray:
        """Centre of the object box (and its centre of mass) in the object frame, (2,)."""
        return (self.grasp_points.min(axis=0) + self.grasp_points.max(axis=0)) / 2

    @property
    def box_half_extents(self) -> np.ndarray:
        """Half sizes of the object box (x, y), m."""
        return (self.grasp_points.max(axis=0) - self.grasp_points.min(axis=0)) / 2 + self.margin


@dataclass(frozen=True)
class TeamInit:
    """Initial state of the team (one row per robot).

    Parameters
    ----------
    ee_pos, base_pos : array (n, 2)
        EE positions X_m and base look-ahead points X_b, m.
    heading : array (n,)
        Base headings, rad.
    ee_vel, base_vel : array (n, 2), optional
        Initial velocities, m/s (default zero).
    """

    ee_pos: np.ndarray
    base_pos: np.ndarray
    heading: np.ndarray
    ee_vel: np.ndarray | None = None
    base_vel: np.ndarray | None = None

    def __post_init__(self) -> None:
        ee = np.array(self.ee_pos, dtype=float)
        if ee.ndim != 2 or ee.shape[1] != 2:
            raise ValueError(f"TeamInit.ee_pos must have shape (n, 2), got {ee.shape}")
        n = ee.shape[0]
        object.__setattr__(self, "ee_pos", readonly_array(ee, (n, 2), "TeamInit.ee_pos"))
        object.__setattr__(
            self, "base_pos", readonly_array(self.base_pos, (n, 2), "TeamInit.base_pos")
        )
        object.__setattr__(
            self,
            "heading",
            readonly_array(np.broadcast_to(self.heading, (n,)), (n,), "TeamInit.heading"),
        )
        for name in ("ee_vel", "base_vel"):
            v = getattr(self, name)
            object.__setattr__(
                self,
                name,
                readonly_array(np.zeros((n, 2)) if v is None else v, (n, 2), f"TeamInit.{name}"),
            )

    @property
    def n_robots(self) -> int:
        return self.ee_pos.shape[0]


@dataclass(frozen=True)
class WorldConfig:
    """Everything a world (either backend) needs besides the initial state.

    Parameters
    ----------
    robot : RobotParams
        Parameters shared by all robots.
    obj : ObjectParams
        The carried object (its grasp points fix the team size).
    obstacles : tuple of BoxObstacle
        Static obstacles.
    disturbance : Disturbance or None
        External disturbance on the object.
    control_period : float
        T, s: commands are held for one control period (eq. 28).
    physics_hz : float
        PyBullet physics rate, Hz; ``control_period * physics_hz`` must be an integer.
    grasp_force_limit : float
        A grasp whose constraint force exceeds this (N) breaks.
    force_feedforward : {"estimate", "measured", "none"}
        What the decoupling layer uses for the object's force F_e on each EE: ``"estimate"``
        is eq. 22 with equal contribution ratios c_i = 1/n and zero internal force,
        ``F_e = -(1/n) M_o a_o`` with a_o the commanded mean EE acceleration;
        ``"measured"`` feeds back the grasp constraint forces of the previous physics step;
        ``"none"`` ignores the object.
    reach : tuple of 2 floats
        EE-to-base distances (m) the robot must reach; the robot is rejected at construction if
        its well-conditioned reach does not cover them (the scenarios use 0.1-0.7 m).
    ideal_grasp_breaks : bool
        Ideal backend only: whether the virtual grasp breaks at ``grasp_force_limit``. Off by
        default: the paper's model has no physical grasp, and its examples start with the EEs
        far from the object's formation (the reported internal force is then large but says
        only how far the EEs are from a rigid fit).
    carry_object : bool
        PyBullet backend: whether the object exists and is grasped. Without it the robots move
        alone and the reported object pose is the rigid fit of the grasp points to the EEs.
    solver_iterations : int
        PyBullet constraint-solver iterations per physics step (speed against accuracy of the
        contacts and of the grasp constraints).
    grasp_stiffness : float
        Ideal backend only: stiffness (N/m) that turns the EEs' deviation from the rigid fit
        into the reported internal force.
    """

    robot: RobotParams = field(default_factory=RobotParams)
    obj: ObjectParams = field(
        default_factory=lambda: ObjectParams(np.array([[0.3, 0.5], [-0.58, 0.0], [0.3, -0.5]]))
    )
    obstacles: tuple[BoxObstacle, ...] = ()
    disturbance: Disturbance | None = None
    control_period: float = 0.1
    physics_hz: float = 240.0
    grasp_force_limit: float = 400.0
    force_feedforward: str = "estimate"
    reach: tuple[float, float] = (0.1, 0.7)
    grasp_stiffness: float = 2000.0
    solver_iterations: int = 50
    carry_object: bool = True
    ideal_grasp_breaks: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.robot, RobotParams):
            raise TypeError(
                f"WorldConfig.robot must be RobotParams, got {type(self.robot).__name__}"
            )
        if not isinstance(self.obj, ObjectParams):
            raise TypeError(f"WorldConfig.obj must be ObjectParams, got {type(self.obj).__name__}")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        for ob in self.obstacles:
            if not isinstance(ob, BoxObstacle):
                raise TypeError(
                    f"WorldConfig.obstacles must hold BoxObstacle, got {type(ob).__name__}"
                )
        for name in ("control_period", "physics_hz", "grasp_force_limit", "grasp_stiffness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"WorldConfig.{name} must be positive and finite, got {v!r}")
        ratio = self.control_period * self.physics_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"control_period={self.control_period} s is not a whole multiple of the physics "
                f"step 1/{self.physics_hz} s (ratio {ratio:.6g})"
            )
        if not (
            isinstance(self.solver_iterations, (int, np.integer)) and self.solver_iterations >= 1
        ):
            raise ValueError(
                "WorldConfig.solver_iterations must be a positive int, "
                f"got {self.solver_iterations!r}"
            )
        if self.force_feedforward not in ("estimate", "measured", "none"):
            raise ValueError(
                "force_feedforward must be 'estimate', 'measured' or 'none', "
                f"got {self.force_feedforward!r}"
            )
        lo, hi = self.reach
        if not (0 <= lo <= hi):
            raise ValueError(
                f"WorldConfig.reach must be an interval (lo <= hi), got {self.reach!r}"
            )
        self.robot.check_reach([lo, hi], what="required reach interval (WorldConfig.reach)")

    @property
    def n_robots(self) -> int:
        return self.obj.grasp_points.shape[0]

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(self.control_period * self.physics_hz))
