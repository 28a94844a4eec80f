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


@numba.njit(nogil=True)
def _window(t0, dt, t_start, t_end, w, ph, w2):  # pragma: no cover - compiled
    """The unit disturbance's integrals (``sin(w t + ph)``, :meth:`Disturbance.integrals`)
    over ``[t0, t0 + dt]`` inside the window: (velocity increment, position increment)."""
    te = t0 + dt
    a, b = max(t0, t_start), min(te, t_end)
    if not b > a:
        return 0.0, 0.0
    if w == 0.0:
        sn = math.sin(ph)
        return sn * (b - a), sn * ((te - a) ** 2 - (te - b) ** 2) / 2
    ca, cb = math.cos(w * a + ph), math.cos(w * b + ph)
    # velocity gained inside [a, b]; position at te: int_a^b (te - s) sin(w s + ph) ds
    dv = (ca - cb) / w
    dx = (-(te - b) * cb + (te - a) * ca) / w
    dx = dx - (math.sin(w * b + ph) - math.sin(w * a + ph)) / w2
    return dv, dx


@numba.njit(nogil=True)
def _integrals_of(t0, dt, t_start, t_end, w, ph, w2, amp, dv, dx):  # pragma: no cover
    """:func:`_window` of every pair ``t0[m]``, ``dt[m]`` times the amplitude, into ``dv``,
    ``dx`` (m, 2)."""
    for m in range(t0.shape[0]):
        v, x = _window(t0[m], dt[m], t_start, t_end, w, ph, w2)
        for d in range(2):
            dv[m, d], dx[m, d] = v * amp[d], x * amp[d]


@numba.njit(nogil=True)
def _period_of(t0, T, samples, t_start, t_end, w, ph, w2, amp, at, live, dv, dx
               ):  # pragma: no cover - compiled
    """:meth:`Disturbance.period` into ``at`` (>= L, S, 2), ``live``, ``dv``, ``dx``;
    returns L."""
    L = 0
    for b in range(t0.shape[0]):
        t = t0[b]
        if not (t + T > t_start and t < t_end):
            for d in range(2):
                dv[b, d] = dx[b, d] = 0.0 * amp[d]
            continue
        if L > 0 and t == t0[live[L - 1]]:  # (envs stepped together share their time)
            for d in range(2):
                dv[b, d], dx[b, d] = dv[live[L - 1], d], dx[live[L - 1], d]
            for j in range(samples.shape[0]):
                for d in range(2):
                    at[L, j, d] = at[L - 1, j, d]
        else:
            v, x = _window(t, T, t_start, t_end, w, ph, w2)
            for d in range(2):
                dv[b, d], dx[b, d] = v * amp[d], x * amp[d]
            for j in range(samples.shape[0]):
                x = _window(t, samples[j], t_start, t_end, w, ph, w2)[1]
                for d in range(2):
                    at[L, j, d] = x * amp[d]
        live[L] = b
        L += 1
    return L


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

    def _args(self) -> tuple:
        return self.t_start, self.t_end, self.omega, self.phase, self.omega**2, self.amplitude

    def integrals(self, t0, dt):
        """Exact ``int_t0^t0+dt w`` and ``int_t0^t0+dt int_t0^s w`` over the window.

        Returns the velocity increment and the position increment that ``w`` adds over a step
        of length ``dt`` starting at ``t0`` from zero velocity: (2,) each for scalar ``t0`` and
        ``dt``, (..., 2) for arrays (they broadcast: one call serves a batch of envs, each at
        its own time).
        """
        t0, dt = np.broadcast_arrays(np.asarray(t0, dtype=float), np.asarray(dt, dtype=float))
        dv, dx = np.empty(t0.shape + (2,)), np.empty(t0.shape + (2,))
        _integrals_of(np.ascontiguousarray(t0).reshape(-1), np.ascontiguousarray(dt).reshape(-1),
                      *self._args(), dv.reshape(-1, 2), dx.reshape(-1, 2))
        return dv, dx

    def period(self, t0: np.ndarray, T: float, samples: np.ndarray):
        """The integrals of one control period of B envs at times ``t0`` (B,), s.

        Returns None where no env is inside the window during ``[t0, t0 + T)``; else
        ``(at_samples, live, dv, dx)``: the position integral at the sub-step ``samples``
        (S,) of the L envs inside, (L, S, 2) (C-contiguous: one compiled reach check for
        every L), their indices ``live`` (L,), and the period's
        velocity and position increments of every env, (B, 2) each (the formula's zeros,
        ``0 * amplitude``, for the envs outside). Envs with equal times share one evaluation.
        """
        B, S = t0.shape[0], samples.shape[0]
        at, live = np.empty((B, S, 2)), np.empty(B, dtype=np.int64)
        dv, dx = np.empty((B, 2)), np.empty((B, 2))
        L = _period_of(t0, float(T), samples, *self._args(), at, live, dv, dx)
        return None if L == 0 else (at[:L], live[:L], dv, dx)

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
