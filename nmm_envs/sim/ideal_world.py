"""The ideal backend: the paper's own closed-loop model, integrated exactly.

:class:`IdealWorld` is what the decoupling layer of section II promises when it works
perfectly: the task-space output X_m (the EE) and the null-space output X_b (the base's
look-ahead point) of every robot are exact double integrators (paper eqs. 11 and 15),

    X_m_ddot = u_m + w(t),        X_b_ddot = u_nb,

with the commands held over each control period T and ``w`` the configured
:class:`~nmm_envs.sim.config.Disturbance` (added to every EE, not to the bases). Over one period
the update is closed form, ``x += v T + u T^2 / 2 + dx_w``, ``v += u T + dv_w``, with the
disturbance's exact integrals :meth:`Disturbance.integrals`; there is no sub-stepping of X.

Everything else is read off that state:

* **Heading.** The base is a unicycle (no lateral slip at the axle) whose look-ahead point at
  distance ``d = robot.lookahead`` ahead of the axle is X_b, so
  ``phi_dot = n(phi) . X_b_dot / d`` with ``n(phi) = (-sin phi, cos phi)``. Inside a period
  ``X_b_dot(s) = v + u s`` is linear in time. With ``z = exp(i phi)`` and
  ``V = X_b_dot`` as a complex number the ODE is the Riccati equation
  ``z' = (V - conj(V) z^2) / (2 d)``, i.e. ``z = y1 / y2`` for the *linear* system
  ``y' = A(s) y``, ``A = [[0, V], [conj(V), 0]] / (2 d)``. We integrate that linear system with
  the fourth-order Magnus method on ``config.substeps`` sub-steps (exact integrals of the
  linear-in-time ``A``: ``Omega = h A(mid) + h^3/12 [A', A(mid)]``, a closed-form 2x2
  exponential). This is more accurate than RK4 on the same sub-steps, exact when the base point
  moves along a fixed direction, and keeps ``|z| = 1`` (the propagators lie in SU(1,1)).
  Reported: ``axle_pos = X_b - d h(phi)``, ``yaw_rate = phi_dot``, ``lateral_slip = 0``.
  Headings are reported wrapped to (-pi, pi], as in the PyBullet backend.
* **Arm.** ``arm_angles`` from :meth:`NominalModel.inverse_kinematics` (elbow +1) with the
  shoulder on X_b; ``joint_vel`` = theta_dot from :meth:`NominalModel.joint_velocities` at that
  configuration (for two-link arms away from singularities the same theta_dot is computed in
  closed form, the exact inverse of the square Jacobian, which is what the model's weighted
  inverse reduces to there; it is several times cheaper). ``singular`` is True for a robot
  whose EE-to-shoulder distance left the arm's well-conditioned reach
  ``robot.reach_interval()`` at any sub-step sample of the period
  (this includes EEs beyond ``robot.max_reach``, where the inverse kinematics clamps the arm
  straight and the reported arm no longer reaches the EE: see :attr:`IdealWorld.out_of_reach`),
  or whose manipulability at the end of the period is below ``robot.singularity_threshold``.
* **Object.** Its pose is the least-squares rigid fit of the grasp points to the EE positions
  (:func:`fit_rigid_2d`) and its twist the least-squares rigid twist of the EE velocities.
* **Grasp and internal force.** There is no physical grasp. The grasp force on EE i is a
  spring pulling the EE towards its grasp point on the fitted object,
  ``k (T(pose) g_i - X_m,i)`` in the plane with ``k = config.grasp_stiffness``, and
  ``-mass g / n`` vertically (the object's weight shared equally; object inertia and the
  disturbance are not part of it). ``internal_force`` is the planar grasp force minus its team
  mean (eq. 22 with c_i = 1/n; for the least-squares fit the mean is zero, so it equals the
  planar grasp force). With ``config.ideal_grasp_breaks`` (off by default) the grasp breaks
  at the end of a period in which any grasp force's norm (3-D, N) exceeds
  ``config.grasp_force_limit``, for good, as in the PyBullet backend: from
  that state on ``grasp_intact`` is False and ``grasp_force`` and ``internal_force`` are zero;
  the object is dropped where it was, its pose frozen at the last fit and its velocity zero
  (the force that broke it is kept in :attr:`IdealWorld.break_force`). The EEs go on as double
  integrators.
* **Contacts** (:mod:`nmm_envs.sim.geometry2d`), from the state at the end of the period: the
  base footprint (an oriented rectangle covering chassis, wheels and caster) against the
  obstacles and the other bases; the arm (capsules shoulder -> elbow -> ... -> EE of radius
  ``link_radius``, plus the EE disc of radius ``ee_radius`` on X_m) against the obstacles that
  are taller than the part's lowest point (``arm_height - radius``); the object's box
  (``ObjectParams.box_center`` / ``box_half_extents`` at its pose) against the obstacles
  taller than its underside (``arm_height + ee_radius``, where the PyBullet object sits), or
  against every obstacle once dropped. Bases touch any obstacle (obstacles stand on the ground).
* ``torque_clipped`` is zero (the ideal model has no torques).

The model is deterministic: identical commands give bitwise-identical trajectories.

Batches: :class:`BatchIdealWorld` is the implementation. It advances B teams (one scenario
family: same robots, team size, control period and disturbance; per-env obstacles, grasp
points and start states) in one pass over all envs (compiled loops: :mod:`.reach`,
:mod:`.heading`, :mod:`.readout_kernel`, :mod:`.ideal_contacts`), each env with its own clock,
and re-places single envs on :meth:`BatchIdealWorld.reset_envs` (auto-reset).
:class:`IdealWorld` is its batch-of-1 view with the :class:`~nmm_envs.sim.world.World`
interface.
"""

from __future__ import annotations

import math
import weakref

import numba
import numpy as np

from .batch_state import BatchState
from .config import TeamInit, WorldConfig, all_finite
from .dynamics import NominalModel
from .geometry2d import base_footprint
from .heading import heading_direction, heading_step, heading_step_with_direction
from .ideal_contacts import PaddedObstacles, contact_geometry
from .ideal_start import Start
from .reach import reach_flags
from .readout_kernel import Lazy, derive
from .rigid_fit import transform_points
from .state import TeamState
from .world import World, place_team

__all__ = ["BatchIdealWorld", "IdealWorld", "heading_step"]

_GRAVITY = 9.81


def _shared_key(cfg: WorldConfig) -> tuple:
    """What every env of a batch must share (the rest may differ per env)."""
    dist = None if cfg.disturbance is None else cfg.disturbance.key()
    return (cfg.robot, cfg.n_robots, cfg.control_period, cfg.physics_hz, cfg.grasp_stiffness,
            cfg.grasp_force_limit, cfg.ideal_grasp_breaks, dist)


_NO_DISTURBANCE = np.zeros((0, 2))


@numba.njit(nogil=True)
def _integrate(x_m, v_m, x_b, v_b, u_t, u_n, T, dx, dv, out):  # pragma: no cover - compiled
    """One period of the double integrators into ``out`` (4, B, n, 2): EE position and velocity
    (plus the disturbance's integrals ``dx``, ``dv`` (B, 2), or (0, 2) for none), base position
    and velocity: ``x + v T + u T^2 / 2``, ``v + u T``."""
    half_T2 = T * T / 2.0
    live = dx.shape[0] > 0
    for b in range(x_m.shape[0]):
        for i in range(x_m.shape[1]):
            for d in range(2):
                xm = x_m[b, i, d] + v_m[b, i, d] * T + u_t[b, i, d] * half_T2
                vm = v_m[b, i, d] + u_t[b, i, d] * T
                if live:
                    xm += dx[b, d]
                    vm += dv[b, d]
                out[0, b, i, d], out[1, b, i, d] = xm, vm
                out[2, b, i, d] = x_b[b, i, d] + v_b[b, i, d] * T + u_n[b, i, d] * half_T2
                out[3, b, i, d] = v_b[b, i, d] + u_n[b, i, d] * T


class BatchIdealWorld:
    """B teams as the paper models them, stepped together (see the module docstring).

    Parameters
    ----------
    configs : sequence of WorldConfig
        One per env. They must agree on the robot, the team size, the control period,
        ``physics_hz``, the grasp stiffness and limit, ``ideal_grasp_breaks`` and the
        disturbance; obstacles and the object (grasp points, mass) may differ.
    inits : sequence of TeamInit
        Requested start states, one per env.
    anchor_grasps_at_start : bool, keyword-only
        See :class:`IdealWorld`.

    Attributes
    ----------
    num_envs : int
    placements : list of InitialPlacement
        The start state actually used by each env.
    grasp_points : ndarray (B, n, 2)
    out_of_reach : ndarray (B, n) of bool
    break_force : ndarray (B, n, 3)
        The grasp forces that broke each env's grasp (zeros while intact).
    """

    backend = "ideal"

    def __init__(self, configs, inits, *, anchor_grasps_at_start: bool = False):
        configs, inits = list(configs), list(inits)
        if not configs:
            raise ValueError("BatchIdealWorld needs at least one env (num_envs >= 1)")
        if len(inits) != len(configs):
            raise ValueError(f"got {len(configs)} configs but {len(inits)} initial states")
        for i, c in enumerate(configs):
            if not isinstance(c, WorldConfig):
                raise TypeError(f"configs[{i}] must be a WorldConfig, got {type(c).__name__}")
        cfg = self.config = configs[0]
        self._key = _shared_key(cfg)
        self.anchor = bool(anchor_grasps_at_start)
        rp = cfg.robot
        B, n = len(configs), cfg.n_robots
        self.num_envs, self.n_robots = B, n
        self.model = NominalModel(rp)
        self._T = cfg.control_period
        self._d, self._S = rp.lookahead, cfg.substeps
        self._samples = np.arange(1, self._S + 1) * (self._T / self._S)  # the reach samples, s
        lo, hi = rp.reach_interval()
        self._reach_sq = (lo * lo, hi * hi)
        self._max_reach = rp.max_reach
        self._fp_center, self._fp_half = base_footprint(rp)
        self._fp_radius = float(np.hypot(*self._fp_half))
        k = rp.n_arm_joints
        self._arm_radii = np.array([rp.link_radius] * k + [rp.ee_radius])
        self._link_lengths = np.array(rp.link_lengths, dtype=float)
        self._closed = False
        z2, zb = np.zeros((B, n, 2)), np.zeros((B, n), dtype=bool)
        self._ee_pos = self._ee_vel = self._base_pos = self._base_vel = z2
        self._heading = np.zeros((B, n))
        self._zeros = np.zeros((B, n))
        self._zeros.flags.writeable = False
        self._reach_flag = self.out_of_reach = zb
        self.grasp_points = z2
        self._weight_share = np.zeros(B)
        self._obj_box_center, self._obj_box_half = np.zeros((B, 2)), np.ones((B, 2))
        self._obj_radius = np.zeros(B)
        self.obstacles = PaddedObstacles(B)
        self._arm_mask = np.zeros((B, k + 1, 0), dtype=bool)
        self._object_mask = np.zeros((B, 0), dtype=bool)
        self._intact = np.ones(B, dtype=bool)
        self._object_pose = np.zeros((B, 3))
        self.break_force = np.zeros((B, n, 3))
        self.steps = np.zeros(B, dtype=np.int64)
        self.placements = [None] * B
        # the WorldConfig each env was last started with, while its caller keeps it (a weak
        # reference: a batch of drawn scenarios does not hold on to their configs)
        self._env_configs = [_DEAD] * B
        self._last_start = None  # the Start of the last placement made (ideal_start)
        self._out = None
        self._geometry = None  # the contacts' static arguments, made when first needed
        self.reset_envs(np.arange(B), configs, inits)

    # -- episodes -----------------------------------------------------------------------------
    @property
    def time(self) -> np.ndarray:
        """Simulated time of every env, s (B,)."""
        return self.steps * self._T

    def reset_envs(self, index, configs, inits) -> BatchState:
        """Start the envs ``index`` (ints) again from the given configs and start states."""
        index = np.asarray(index, dtype=np.int64).ravel()
        configs, inits = list(configs), list(inits)
        if not (len(configs) == len(inits) == len(index)):
            raise ValueError("reset_envs needs one config and one initial state per env index")
        # rows are replaced in copies: read-outs handed out earlier never change; what an
        # env's config alone decides stays as it is where every env restarts with its config
        B = self.num_envs
        same = all(0 <= b < B and self._env_configs[b]() is cfg
                   for b, cfg in zip(index.tolist(), configs, strict=True))
        if not same:
            self._geometry = None  # (the config rows and obstacles are replaced below)
        names = _STATE_ROWS + (("grasp_points",) if self.anchor or not same else ()) + (
            () if same else _CONFIG_ROWS)
        for name in names:
            setattr(self, name, getattr(self, name).copy())
        rp = self.config.robot
        placed, keys, checked = {}, [], set()
        for b, cfg, init in zip(index.tolist(), configs, inits, strict=True):
            if not 0 <= b < self.num_envs:
                raise ValueError(f"env index {b} out of range 0..{self.num_envs - 1}")
            if not isinstance(cfg, WorldConfig):
                raise TypeError(f"config of env {b} must be a WorldConfig")
            if not isinstance(init, TeamInit):
                raise TypeError(f"init of env {b} must be a TeamInit, got {type(init).__name__}")
            if id(cfg) not in checked:
                if _shared_key(cfg) != self._key:
                    raise ValueError(
                        f"env {b}: its WorldConfig differs from the batch's in what all envs "
                        "must share (robot, team size, control period, physics rate, grasp "
                        "stiffness and limit, ideal_grasp_breaks, disturbance)"
                    )
                checked.add(id(cfg))
            key = (id(cfg), id(init))  # envs started alike share one placement
            if key not in placed:
                last = self._last_start  # a fixed scenario starts every episode alike
                if last is None or not last.of(cfg, init):
                    placement = place_team(cfg, init, ees_on_grasp_points=False)
                    last = Start(cfg, init, placement, self._reach_sq, self._max_reach)
                    self._last_start = last
                placed[key] = last
            keys.append(key)
            self.placements[b] = placed[key].placement
            self._env_configs[b] = weakref.ref(cfg)
        groups = {}  # the envs of each start, written together (an env listed twice: its last)
        for b, key in dict(zip(index.tolist(), keys, strict=True)).items():
            groups.setdefault(key, []).append(b)
        for key, envs in groups.items():
            start, rows_of = placed[key], np.array(envs)
            self._start_rows(rows_of, start, same)
        self._intact[index] = True
        self.break_force[index] = 0.0
        self.steps[index] = 0
        if not same:
            self.obstacles.set_many(index, [cfg.obstacles for cfg in configs])
            h, valid = self.obstacles.height, self.obstacles.valid
            self._arm_mask = (h[:, None, :] > rp.arm_height - self._arm_radii[None, :, None]) & (
                valid[:, None, :]
            )
            self._object_mask = (h > rp.arm_height + rp.ee_radius) & valid
        rows = slice(None) if len(index) == self.num_envs or self._out is None else index
        if isinstance(rows, slice):  # cos, sin (B, n, 2), elementwise: the reset rows only
            self._heading_dir = heading_direction(self._heading)
            self._store(rows, self._derive(rows))
            return self.state()
        # envs that restart alike with the config they had: their start's cos, sin and
        # read-out, made at the first such restart of one env (ideal_start)
        alike = next(iter(placed.values())) if same and len(placed) == 1 else None
        self._heading_dir = _set_rows(self._heading_dir, rows, start.heading_dir if alike
                                      else heading_direction(self._heading[rows]))
        out = None if alike is None else alike.readout
        if out is None:
            out = self._derive(rows)
            if alike is not None and len(index) == 1:
                alike.readout = out  # (read by _store, never changed)
        self._store(rows, out)
        return self.state()

    def _start_rows(self, rows: np.ndarray, start: Start, same: bool) -> None:
        """Write the start ``start`` into the (already copied) rows ``rows`` of the state, and
        of what its config decides unless every env keeps its config (``same``)."""
        pl, cfg = start.placement, start.config
        self._ee_pos[rows], self._ee_vel[rows] = pl.ee_pos, pl.ee_vel
        self._base_pos[rows], self._base_vel[rows] = pl.base_pos, pl.base_vel
        self._heading[rows] = start.heading
        if self.anchor:
            self.grasp_points[rows] = transform_points(_inverse(pl.object_pose), pl.ee_pos)
        elif not same:
            self.grasp_points[rows] = cfg.obj.grasp_points
        if not same:
            half = cfg.obj.box_half_extents
            self._weight_share[rows] = cfg.obj.mass * _GRAVITY / self.n_robots
            self._obj_box_center[rows] = cfg.obj.box_center
            self._obj_box_half[rows] = half
            self._obj_radius[rows] = float(np.hypot(*half))
        self._object_pose[rows] = pl.object_pose
        self._reach_flag[rows], self.out_of_reach[rows] = start.reach_flag, start.out_of_reach

    def contact_geometry(self) -> tuple:
        """The contacts kernel's static arguments (:func:`~.ideal_contacts.contact_geometry`),
        made once after each reset."""
        if self._geometry is None:
            self._geometry = contact_geometry(self)
        return self._geometry

    # -- dynamics -----------------------------------------------------------------------------
    def step(self, u_task, u_null) -> BatchState:
        """Hold the commands (B, n, 2) each, m/s^2, for one control period; the new state."""
        self._check_open()
        shape = (self.num_envs, self.n_robots, 2)
        return self._advance(_commands(u_task, shape, "u_task"),
                             _commands(u_null, shape, "u_null"))

    def step_unchecked(self, u_t, u_n) -> BatchState:
        """:meth:`step` for a caller that has validated the commands: float64 arrays (B, n, 2)
        of finite entries (the env core's, made from clipped actions)."""
        self._check_open()
        return self._advance(u_t, u_n)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("step() called on a closed BatchIdealWorld")

    def _advance(self, u_t, u_n) -> BatchState:
        """The period's dynamics for valid commands (either step's)."""
        T, S = self._T, self._S
        B, n = self.num_envs, self.n_robots
        x_m, v_m, x_b, v_b = self._ee_pos, self._ee_vel, self._base_pos, self._base_vel
        # reach check at the sub-step samples (both outputs are quadratic in time)
        s = self._samples
        dist_model = self.config.disturbance
        # the window's integrals of the envs inside it (the others': the formula's zeros)
        dist = None if dist_model is None else dist_model.period(self.time, T, s)
        self._reach_flag, self.out_of_reach = reach_flags(
            x_m, x_b, v_m, v_b, u_t, u_n, None if dist is None else dist[:2], s,
            self._reach_sq, self._max_reach**2)
        # heading over the period (uses the base point's velocity at the start)
        phi, cs = heading_step_with_direction(self._heading.reshape(-1),
                                              self._heading_dir.reshape(-1, 2),
                                              v_b.reshape(-1, 2), u_n.reshape(-1, 2), T, self._d, S)
        self._heading, self._heading_dir = phi.reshape(B, n), cs.reshape(B, n, 2)
        # exact double integrators (new arrays: read-outs handed out earlier never change)
        dv, dx = (_NO_DISTURBANCE,) * 2 if dist is None else dist[2:]
        new = np.empty((4, B, n, 2))
        _integrate(x_m, v_m, x_b, v_b, u_t, u_n, float(T), dx, dv, new)
        self._ee_pos, self._ee_vel, self._base_pos, self._base_vel = new
        self.steps = self.steps + 1
        out = self._derive(slice(None))
        if self.config.ideal_grasp_breaks:
            self._check_breaks(out)
        self._store(slice(None), out)
        return self.state()

    def _check_breaks(self, out: dict) -> None:
        """Break the grasp of every intact env whose grasp force exceeds the limit."""
        norm = out["peak_grasp_force"]  # the grasp forces' norms
        breaking = self._intact & np.any(norm > self.config.grasp_force_limit, axis=1)
        if not breaking.any():
            return
        self.break_force = self.break_force.copy()
        self.break_force[breaking] = out["grasp_force"][breaking]
        self._intact = self._intact & ~breaking
        for key in ("object_vel", "grasp_force", "internal_force"):  # the peak stays
            out[key] = np.where(breaking.reshape((-1,) + (1,) * (out[key].ndim - 1)), 0.0,
                                out[key])

    # -- read-out -----------------------------------------------------------------------------
    def _derive(self, rows) -> dict:
        """Everything read off the state, for the envs ``rows`` (slice or int array)."""
        return derive(self, rows)

    def _store(self, rows, out: dict) -> None:
        self._object_pose = out["object_pose"] if isinstance(rows, slice) else _set_rows(
            self._object_pose, rows, out["object_pose"])
        if isinstance(rows, slice) or self._out is None:
            self._out = out
            return
        old = self._out
        new = {k: _set_rows(old[k], rows, v) for k, v in out.items() if k != "contacts"}
        oc, nc = old["contacts"], out["contacts"]
        new["contacts"] = type(oc)(*(
            _set_rows(getattr(oc, f), rows, getattr(nc, f))
            for f in ("base_obstacle", "base_base", "arm_obstacle", "object_obstacle", "substeps")
        ))
        self._out = new

    def state(self) -> BatchState:
        """The current read-out of every env."""
        o = self._out
        zeros = self._zeros  # lateral slip and torque clipping: none in this model
        return BatchState(
            time=self.time, ee_pos=self._ee_pos, ee_vel=self._ee_vel, base_pos=self._base_pos,
            base_vel=self._base_vel, heading=self._heading, heading_dir=self._heading_dir,
            yaw_rate=o["yaw_rate"],
            axle_pos=o["axle_pos"], lateral_slip=zeros, arm_angles=o["arm_angles"],
            joint_vel=o["joint_vel"], object_pose=o["object_pose"], object_vel=o["object_vel"],
            grasp_force=o["grasp_force"], internal_force=o["internal_force"],
            grasp_intact=self._intact, contacts=o["contacts"], torque_clipped=zeros,
            singular=o["singular"], peak_grasp_force=o["peak_grasp_force"],
        )

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Mark the world closed (nothing to release); idempotent."""
        self._closed = True


def _DEAD():  # noqa: N802 - a dead weak reference's call (no config yet)
    return None


_STATE_ROWS = ("_ee_pos", "_ee_vel", "_base_pos", "_base_vel", "_heading", "_reach_flag",
               "out_of_reach", "_intact", "_object_pose", "break_force", "steps")
"""The per-env arrays a reset rewrites (in copies) for every env it starts."""
_CONFIG_ROWS = ("_weight_share", "_obj_box_center", "_obj_box_half", "_obj_radius")
"""Those an env's WorldConfig alone decides, rewritten only where an env starts with another
config (as are the grasp points, unless anchored at the start, and the obstacles' arrays)."""


def _set_rows(arr, rows, value):
    """``arr`` with the rows ``rows`` replaced by ``value``: an array, or a :class:`Lazy`
    splice where either side is deferred (it stays unevaluated until the field is read)."""
    if isinstance(arr, Lazy) or isinstance(value, Lazy):
        rows = np.array(rows)  # (the caller's index may change after this)
        return Lazy(lambda: _set_rows(arr(), rows, value()))
    out = arr.copy()
    out[rows] = value
    return out


def _inverse(pose: np.ndarray) -> np.ndarray:
    """The pose (3,) of the world frame in the frame ``pose`` (3,)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([-(c * pose[0] + s * pose[1]), s * pose[0] - c * pose[1], -pose[2]])


def _commands(value, shape: tuple, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape {shape}: {exc}") from None
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not all_finite(arr):
        b, i = np.nonzero(~np.isfinite(arr).all(axis=2))
        raise ValueError(f"{name} contains NaN or inf in env {int(b[0])}, robot {int(i[0])}")
    return arr


class IdealWorld(World):
    """The team as the paper models it: exact double integrators plus the disturbance.

    The batch-of-1 view of :class:`BatchIdealWorld` (one implementation).

    Parameters
    ----------
    config : WorldConfig
        Robot, object, obstacles, disturbance and control period. ``physics_hz`` only sets the
        number of heading sub-steps (``config.substeps``).
    init : TeamInit
        Requested start state. The EEs start where asked (they are not moved onto the grasp
        points); bases out of their arm's reach are moved (see ``self.placement``).
    anchor_grasps_at_start : bool, keyword-only
        If False (default), the grasps are the object's grasp points, so EEs that do not start
        in the grasp formation start with a grasp force ``k * residual``. If True, each EE
        grasps the object where it starts: the grasp points used for the fit and for the grasp
        force are the initial EE positions in the initial fitted object frame, so the initial
        internal force is zero and it measures the formation's deformation since the start.

    Attributes
    ----------
    placement : InitialPlacement
        The start state actually used.
    grasp_points : ndarray (n, 2)
        Grasp points used by the fit, object frame, m.
    out_of_reach : ndarray (n,) of bool
        Whether an EE was farther from its shoulder than ``robot.max_reach`` at a sub-step
        sample of the last period (also flagged in ``singular``).
    break_force : ndarray (n, 3) or None
        The grasp forces (N) that broke the grasp, once it is broken.
    batch : BatchIdealWorld
        The implementation (B = 1).
    """

    backend = "ideal"

    def __init__(self, config: WorldConfig, init: TeamInit, *,
                 anchor_grasps_at_start: bool = False):
        super().__init__(config, init)
        self.batch = BatchIdealWorld(
            [config], [init], anchor_grasps_at_start=anchor_grasps_at_start
        )

    @property
    def placement(self):
        return self.batch.placements[0]

    @property
    def grasp_points(self) -> np.ndarray:
        return self.batch.grasp_points[0]

    @property
    def out_of_reach(self) -> np.ndarray:
        return self.batch.out_of_reach[0]

    @property
    def break_force(self):
        return None if self.batch._intact[0] else self.batch.break_force[0]

    def _advance(self, u_task: np.ndarray, u_null: np.ndarray) -> None:
        self.batch.step(u_task[None], u_null[None])

    def state(self) -> TeamState:
        """The current state read-out (see the module docstring for what each field means)."""
        return self.batch.state().env(0)

    def close(self) -> None:
        """Mark the world closed (nothing to release); idempotent."""
        super().close()
        self.batch.close()
