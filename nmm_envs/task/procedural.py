"""Seeded procedural scenarios: random paths, formations, obstacle fields and graphs.

:func:`procedural` (seed -> fixed :class:`~.scenario.Scenario`, for the leaderboard) and
:func:`sample_scenario` (Generator -> draw, for training); same seed and config, same scenario.
Random (ranges are :class:`ProceduralConfig`'s defaults):

* **team, graph**: n in 2..8 by default, up to 16 on request (or fixed); graph from
  ``("full", "ring", "line")``.
* **baseline**: a :class:`~.baseline.PolylineBaseline` from the origin, first heading uniform in
  [-pi, pi), 2-5 segments (>= 4 m each, 16-36 m in all), corners turning 5-35 deg (random
  sign) smoothed over 3 m; speed 0.15-0.25 m per unit sigma (with ``v_s = 1 /s``, m/s).
  ``sigma_end`` is the polyline's end, ``duration = sigma_end / v_s`` (about 60-240 s).
* **formation**: n grasp points (object frame, centroid at the origin) on a jittered circle of
  radius 0.4-0.8 m (raised for big teams so EEs stay >= 0.5 m and shrunk bases >= 0.8 m apart);
  each base offset is its EE offset pushed radially outward by 0.35-0.6 m.
* **transform**: ``TransformSpec(a=1, b, L=10, detection_range=1)``, b in 0.1-0.15.
* **obstacles**: 0-4 boxes, 0.25 m tall (below the arm plane), beside straight parts of the path.
  As in Example B: on the chosen side the outermost base (lateral offset y) covers ``y + 0.30``
  unshrunk and ``(1 - b) y + 0.30`` shrunk; the obstacle's inner edge is drawn between the two.
* **start**: at sigma = 0 the object pose is perturbed rigidly (2 cm, 0.02 rad std) with the EEs
  on its grasp points; bases at their unshrunk nodes + 2 cm noise, heading along the tangent
  (+ 0.05 rad noise), at rest (or nominal velocity). Path parameters 0 (+ optional noise).

Guarantees (a draw that fails one is rejected and redrawn):

* EE-to-base distances of the unshrunk and shrunk base formations lie in the arm's
  well-conditioned reach with ``reach_margin``; EEs >= 0.5 m apart, base nodes >= 0.8 m, base
  footprints (:data:`FOOTPRINT`) >= 5 cm, arms (EE-to-base segments) >= 0.3 m, at both scales;
  ``|curvature| * |base offset| <= MAX_TURN_RATIO`` (nodes keep moving forward in corners).
* every obstacle is penetrated by an unshrunk base footprint (``touch_margin``) but cleared by
  every shrunk footprint (``clear_margin``) and shrunk node disc (:data:`BASE_RADIUS`), and kept
  off the path, the EE nodes and the object box, on a 5 cm grid along the whole path; following
  the nominal references with the env's detection rule and transform schedule, no footprint
  overlaps an obstacle. :func:`clearances` measures all of this for any scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..sim.config import BoxObstacle
from ..sim.robot import RobotParams
from .baseline import PolylineBaseline
from .clearance import (
    BASE_RADIUS,
    FOOTPRINT,
    FOOTPRINT_HALF,
    Clearances,
    clearances,
    fit_arrays,
    nominal_run_clear,
    path_sweep,
)
from .procedural_kernel import arms_apart, gaps_at_least, obstacle_fits
from .scenario import GRAPHS, Scenario, TransformSpec
from .virtual_structure import reference_nodes

__all__ = ["BASE_RADIUS", "FOOTPRINT", "MAX_ROBOTS", "MAX_TURN_RATIO", "Clearances",
           "ProceduralConfig",
           "clearances", "procedural", "sample_scenario"]

MAX_TURN_RATIO = 0.8
"""Bound on ``|curvature| * |base offset|``: every base node keeps >= 20% of the path speed."""
MAX_ROBOTS = 16
"""Largest team of the family (the default range stays 2..8; ask for up to 16 explicitly)."""


def _pair(name, v, lo=None, hi=None, integer=False):
    """Validate a (low, high) range; returns it as a tuple."""
    try:
        a, b = v
    except (TypeError, ValueError):
        raise ValueError(f"ProceduralConfig.{name} must be a (low, high) pair, got {v!r}") from None
    kind = (int, np.integer) if integer else (int, float, np.number)
    if not all(isinstance(x, kind) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        what = "integers" if integer else "numbers"
        raise ValueError(f"ProceduralConfig.{name} must hold finite {what}, got {v!r}")
    if a > b or (lo is not None and a < lo) or (hi is not None and b > hi):
        raise ValueError(f"ProceduralConfig.{name} must satisfy {lo} <= low <= high <= {hi}, "
                         f"got {v!r}")
    return (int(a), int(b)) if integer else (float(a), float(b))


_PAIRS = (("n_segments", 1, 20, True), ("n_obstacles", 0, 8, True), ("turn_deg", 0, 60, False),
          ("path_length", 1e-9, None, False), ("speed", 1e-9, None, False),
          ("start_heading", None, None, False), ("obstacle_length", 1e-3, None, False),
          ("obstacle_thickness", 1e-3, None, False), ("ee_radius", 1e-3, None, False),
          ("base_push", 1e-3, None, False), ("transform_b", 1e-3, 0.5, False))
_POSITIVE = ("min_segment_length", "blend_length", "obstacle_height", "v_s", "control_period",
             "object_mass", "min_ee_separation", "min_base_separation")
_NON_NEGATIVE = ("obstacle_lead", "touch_margin", "clear_margin", "path_clearance",
                 "ee_clearance", "obstacle_gap", "min_arm_separation", "reach_margin",
                 "detection_range", "init_pos_noise", "init_yaw_noise", "init_heading_noise",
                 "init_sigma_noise")


@dataclass(frozen=True)
class ProceduralConfig:
    """Ranges of the procedural family; ``(low, high)`` pairs are sampled uniformly.

    Parameters
    ----------
    n_robots : int or (int, int)
        Team size, or an inclusive range (within 2..16; default 2..8).
    n_segments, turn_deg : (int, int), (float, float)
        Inclusive range of polyline segment counts; magnitude of each corner's turn (deg,
        0..60, random sign).
    path_length, min_segment_length, blend_length, speed, start_heading
        Total length range (m); shortest segment (m, >= blend_length); path length (m) over
        which each corner is smoothed; speed range (m per unit sigma); first heading (rad).
    n_obstacles, obstacle_length, obstacle_thickness, obstacle_height
        Inclusive count range (0..8); size ranges along / across the path (m); height (m).
    obstacle_lead : float
        Path (m) kept free at the start, beyond the formation's radius.
    touch_margin, clear_margin : float
        Least depth (m) by which an unshrunk footprint penetrates each obstacle; least gap (m)
        of the shrunk footprints and of the object box.
    path_clearance, ee_clearance, obstacle_gap : float
        Least distance (m) of obstacles to the path and to EE nodes, and between obstacles.
    graphs : tuple of str
        Graph choices, a non-empty subset of ``GRAPHS`` (a single name is accepted).
    ee_radius, ee_jitter, base_push
        Grasp-circle radius range (m), relative jitter of radii and angles (in [0, 0.5)),
        range of the bases' radial push beyond their EEs (m).
    min_ee_separation, min_base_separation, min_arm_separation, reach_margin : float
        m; the reach margin applies at both ends of ``robot.reach_interval()``.
    transform_b, transform_L, detection_range, lookahead_steps
        Shrink fraction range (in (0, 0.5], ``a = 1``) and the other
        :class:`~.scenario.TransformSpec` fields.
    init_pos_noise, init_yaw_noise, init_heading_noise, init_sigma_noise : float
        Std of the rigid object offset (m) and yaw (rad) and of each base's position (m) and
        heading (rad); bound of the uniform initial path-parameter offsets.
    nominal_start_velocity : bool
        Start at the nominal velocity (along the tangent) instead of at rest.
    v_s, control_period, object_mass, robot
        As in :class:`~.scenario.Scenario`.
    max_tries : int
        Rejection-sampling budget per stage.
    """

    n_robots: int | tuple[int, int] = (2, 8)
    n_segments: tuple[int, int] = (2, 5)
    turn_deg: tuple[float, float] = (5.0, 35.0)
    path_length: tuple[float, float] = (16.0, 36.0)
    min_segment_length: float = 4.0
    blend_length: float = 3.0
    speed: tuple[float, float] = (0.15, 0.25)
    start_heading: tuple[float, float] = (-math.pi, math.pi)
    n_obstacles: tuple[int, int] = (0, 4)
    obstacle_length: tuple[float, float] = (0.8, 2.0)
    obstacle_thickness: tuple[float, float] = (0.3, 0.6)
    obstacle_height: float = 0.25
    obstacle_lead: float = 1.5
    touch_margin: float = 0.02
    clear_margin: float = 0.03
    path_clearance: float = 0.5
    ee_clearance: float = 0.2
    obstacle_gap: float = 0.2
    graphs: tuple[str, ...] = GRAPHS
    ee_radius: tuple[float, float] = (0.4, 0.8)
    ee_jitter: float = 0.15
    base_push: tuple[float, float] = (0.35, 0.6)
    min_ee_separation: float = 0.5
    min_base_separation: float = 0.8
    min_arm_separation: float = 0.3
    reach_margin: float = 0.05
    transform_b: tuple[float, float] = (0.1, 0.15)
    transform_L: int = 10
    detection_range: float = 1.0
    lookahead_steps: int = 10
    init_pos_noise: float = 0.02
    init_yaw_noise: float = 0.02
    init_heading_noise: float = 0.05
    init_sigma_noise: float = 0.0
    nominal_start_velocity: bool = False
    v_s: float = 1.0
    control_period: float = 0.1
    object_mass: float = 2.0
    robot: RobotParams = field(default_factory=RobotParams)
    max_tries: int = 200

    def __post_init__(self) -> None:
        set_, n = object.__setattr__, self.n_robots
        n = (n, n) if isinstance(n, (int, np.integer)) and not isinstance(n, bool) else n
        set_(self, "n_robots", _pair("n_robots", n, 2, MAX_ROBOTS, integer=True))
        for name, lo, hi, integer in _PAIRS:
            set_(self, name, _pair(name, getattr(self, name), lo, hi, integer))
        g = (self.graphs,) if isinstance(self.graphs, str) else tuple(self.graphs)
        if not g or any(x not in GRAPHS for x in g):
            raise ValueError(f"ProceduralConfig.graphs must be a non-empty subset of {GRAPHS}, "
                             f"got {self.graphs!r}")
        set_(self, "graphs", g)
        for name in _POSITIVE + _NON_NEGATIVE:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)
                    and (v > 0 if name in _POSITIVE else v >= 0)):
                raise ValueError(f"ProceduralConfig.{name} must be finite and "
                                 f"{'> 0' if name in _POSITIVE else '>= 0'}, got {v!r}")
        for name, lo in (("transform_L", 1), ("lookahead_steps", 0), ("max_tries", 1)):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"ProceduralConfig.{name} must be an int >= {lo}, got {v!r}")
        if not 0.0 <= self.ee_jitter < 0.5:
            raise ValueError(f"ProceduralConfig.ee_jitter must lie in [0, 0.5), got "
                             f"{self.ee_jitter!r}")
        if self.min_segment_length < self.blend_length:
            raise ValueError("ProceduralConfig.min_segment_length must be >= blend_length")
        if self.path_length[0] < self.n_segments[0] * self.min_segment_length:
            raise ValueError("ProceduralConfig.path_length[0] is shorter than n_segments[0] "
                             "segments of min_segment_length")
        lo, hi = self.robot.reach_interval()
        if not hi - lo > 2 * self.reach_margin:
            raise ValueError("ProceduralConfig.reach_margin leaves no reachable distance")


# -- sampling -------------------------------------------------------------------------------
_SEG_T = np.linspace(0.0, 1.0, 9)  # the points sampled on an arm segment (fractions)


def _formation_ok(ee, base, shrink, cfg: ProceduralConfig) -> bool:
    lo, hi = cfg.robot.reach_interval()
    n = len(ee)
    iu = np.triu_indices(n, 1)
    if np.linalg.norm(ee[:, None] - ee[None], axis=-1)[iu].min() < cfg.min_ee_separation:
        return False
    for b in (base, shrink * base):
        reach = np.linalg.norm(b - ee, axis=1)
        if np.any(reach < lo + cfg.reach_margin) or np.any(reach > hi - cfg.reach_margin):
            return False
        d = b[:, None] - b[None]
        if np.linalg.norm(d, axis=-1)[iu].min() < cfg.min_base_separation:
            return False
        half = FOOTPRINT_HALF
        sep = np.maximum(np.abs(d[..., 0]) - 2 * half[0], np.abs(d[..., 1]) - 2 * half[1])
        if sep[iu].min() < 0.05:
            return False
        if not arms_apart(ee, np.ascontiguousarray(b), _SEG_T, cfg.min_arm_separation):
            return False
    return True


def _sample_formation(rng, cfg: ProceduralConfig, n: int, shrink: float):
    j, ja = cfg.ee_jitter, cfg.ee_jitter * min(1.0, 3.0 / n)  # angles: less jitter for big n
    for _ in range(cfg.max_tries):
        th = rng.uniform(-np.pi, np.pi) + 2 * np.pi * (np.arange(n) + rng.uniform(-ja, ja, n)) / n
        unit = (1 + rng.uniform(-j, j, n))[:, None] * np.stack([np.cos(th), np.sin(th)], axis=-1)
        unit -= unit.mean(axis=0)
        u_norm = np.linalg.norm(unit, axis=1, keepdims=True)
        a = np.sort(np.arctan2(unit[:, 1], unit[:, 0]))
        gap = np.diff(np.concatenate([a, a[:1] + 2 * np.pi])).min()
        # base radius that spreads the closest shrunk bases min_base_separation apart
        r_b = 1.05 * cfg.min_base_separation / (2 * shrink * math.sin(gap / 2))
        pair = np.linalg.norm(unit[:, None] - unit[None], axis=-1) + 9 * np.eye(n)
        # EE radius: sampled, raised until the closest EEs and bases are far enough apart
        radius = max(rng.uniform(*cfg.ee_radius), 1.02 * cfg.min_ee_separation / pair.min(),
                     (r_b - 0.9 * cfg.base_push[1]) / u_norm.min())
        ee, norm = radius * unit, radius * u_norm
        p_lo = max(cfg.base_push[0], r_b - norm.min())
        if norm.min() < 0.1 or p_lo > cfg.base_push[1]:
            continue
        base = ee + rng.uniform(p_lo, cfg.base_push[1], (n, 1)) * ee / norm
        if _formation_ok(ee, base, shrink, cfg):
            return ee, base
    raise RuntimeError(f"no valid formation of {n} robots in {cfg.max_tries} tries; widen "
                       "ee_radius / base_push or relax the separations")


def _sample_path(rng, cfg: ProceduralConfig):
    length = rng.uniform(*cfg.path_length)
    k_hi = min(cfg.n_segments[1], int(length // cfg.min_segment_length))
    k = int(rng.integers(cfg.n_segments[0], max(k_hi, cfg.n_segments[0]) + 1))
    w = rng.uniform(0.5, 1.5, k)  # uniform draws only: stable across numpy versions
    seg = cfg.min_segment_length + (length - k * cfg.min_segment_length) * w / w.sum()
    turns = np.deg2rad(rng.uniform(*cfg.turn_deg, k - 1)) * _signs(rng, k - 1)
    heads = rng.uniform(*cfg.start_heading) + np.concatenate([[0.0], np.cumsum(turns)])
    dirs = np.stack([np.cos(heads), np.sin(heads)], axis=-1)
    verts = np.concatenate([np.zeros((1, 2)), np.cumsum(seg[:, None] * dirs, axis=0)])
    speed = rng.uniform(*cfg.speed)
    return PolylineBaseline(verts, speed, cfg.blend_length), verts, dirs, seg


_SIGNS = np.array([-1.0, 1.0])


def _signs(rng, size=None):
    """-1 or 1 with equal odds (``size`` of them, or one): the draw of ``rng.choice([-1.0,
    1.0], size)``, values and generator state alike (it draws ``rng.integers(2, size)``),
    without choice's overhead (~20 us a call; the obstacle placement makes many)."""
    return _SIGNS[rng.integers(2, size=size)]


def _place_obstacles(rng, cfg, k, path, base, shrink, sweep):
    """k obstacles beside straight parts of the path, or None if they do not fit."""
    verts, dirs, seg = path[1:]
    r_f = np.linalg.norm(base, axis=1).max() + np.hypot(-FOOTPRINT[0], FOOTPRINT[3])
    h = cfg.blend_length / 2
    fit = fit_arrays(sweep)
    margins = (cfg.path_clearance, cfg.ee_clearance, cfg.clear_margin, BASE_RADIUS,
               cfg.touch_margin)
    placed = []
    for _ in range(k):
        for _ in range(cfg.max_tries):
            j = int(rng.integers(len(seg)))
            side = float(_signs(rng))
            ymax = np.max(side * base[:, 1])
            e_lo = shrink * ymax + max(FOOTPRINT_HALF[1] + cfg.clear_margin, BASE_RADIUS + 1e-3)
            e_hi = ymax + FOOTPRINT_HALF[1] - cfg.touch_margin
            ln = rng.uniform(*cfg.obstacle_length)
            u_lo = (cfg.obstacle_lead if j == 0 else h) + r_f + ln / 2
            u_hi = seg[j] - (0.0 if j == len(seg) - 1 else h) - r_f - ln / 2
            if e_hi <= e_lo or u_hi <= u_lo:
                continue
            th = rng.uniform(*cfg.obstacle_thickness)
            e, u = rng.uniform(e_lo, e_hi), rng.uniform(u_lo, u_hi)
            nrm = np.array([-dirs[j, 1], dirs[j, 0]])
            centre = verts[j] + u * dirs[j] + side * (e + th / 2) * nrm
            box = (float(centre[0]), float(centre[1]), ln / 2, th / 2,
                   float(np.arctan2(*dirs[j, ::-1])))
            if not obstacle_fits(box, *fit, margins):  # _measure's minima vs the margins
                continue
            if not gaps_at_least(box, np.array(placed, dtype=float).reshape(-1, 5),
                                 cfg.obstacle_gap):
                continue
            placed.append(box)
            break
        else:
            return None
    return tuple(BoxObstacle(center=b[:2], half_extents=b[2:4], yaw=b[4],
                             height=cfg.obstacle_height) for b in placed)


def _initial_state(rng, cfg, baseline, ee_off, base_off, speed):
    st = baseline.evaluate(np.array(0.0))
    phi = float(st.phi)
    yaw = phi + rng.normal(0.0, cfg.init_yaw_noise)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    ee = st.pos + rng.normal(0.0, cfg.init_pos_noise, 2) + ee_off @ rot.T
    base = reference_nodes(baseline, base_off, 0.0).pos
    base = base + rng.normal(0.0, cfg.init_pos_noise, base.shape)
    lo, hi = cfg.robot.reach_interval()
    d = base - ee
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    base = ee + d / dist * np.clip(dist, lo + cfg.reach_margin / 2, hi - cfg.reach_margin / 2)
    n = len(ee_off)
    heading = phi + rng.normal(0.0, cfg.init_heading_noise, n)
    vel = np.tile(speed * cfg.v_s * np.array([np.cos(phi), np.sin(phi)]), (n, 1))
    vel = vel if cfg.nominal_start_velocity else np.zeros((n, 2))
    sig = rng.uniform(0.0, cfg.init_sigma_noise, (2, n))
    return dict(ee_init=ee, base_init=base, heading_init=heading, ee_vel_init=vel,
                base_vel_init=vel.copy(), sigma_ee_init=sig[0], sigma_base_init=sig[1])


def _sample(rng: np.random.Generator, cfg: ProceduralConfig, tag: str = "") -> Scenario:
    n = int(rng.integers(cfg.n_robots[0], cfg.n_robots[1] + 1))
    graph = cfg.graphs[int(rng.integers(len(cfg.graphs)))]
    k = int(rng.integers(cfg.n_obstacles[0], cfg.n_obstacles[1] + 1))
    b = float(rng.uniform(*cfg.transform_b))
    spec = TransformSpec(a=1.0, b=b, L=cfg.transform_L, detection_range=cfg.detection_range,
                         lookahead_steps=cfg.lookahead_steps)
    for _ in range(cfg.max_tries):
        ee, base = _sample_formation(rng, cfg, n, 1 - b)
        path = _sample_path(rng, cfg)
        kappa = np.abs(path[0].curvature(np.linspace(0.0, path[0].sigma_end, 2000))).max()
        if kappa * np.linalg.norm(base, axis=1).max() > MAX_TURN_RATIO:
            continue  # an inner base node would nearly stop (or back up) in a corner
        obstacles = ()
        if k:
            sweep = path_sweep(path[0], ee, base, 1 - b)
            obstacles = _place_obstacles(rng, cfg, k, path, base, 1 - b, sweep)
            if obstacles is None:
                continue
        baseline = path[0]
        sc = Scenario(
            name=f"procedural_n{n}{tag}", baseline=baseline, ee_offsets=ee, base_offsets=base,
            duration=baseline.sigma_end / cfg.v_s, sigma_end=baseline.sigma_end,
            obstacles=obstacles, graph=graph, transform=spec, control_period=cfg.control_period,
            v_s=cfg.v_s, object_mass=cfg.object_mass, robot=cfg.robot,
            **_initial_state(rng, cfg, baseline, ee, base, baseline.speed))
        if not k or nominal_run_clear(sc):
            return sc
    raise RuntimeError(f"no valid scenario with n={n} and {k} obstacles in {cfg.max_tries} "
                       "tries; loosen the config (turns vs blend_length, path and segment "
                       "lengths, obstacle count and size)")


def sample_scenario(rng: np.random.Generator, config: ProceduralConfig | None = None
                    ) -> Scenario:
    """Draw one scenario of the procedural family (see the module docstring).

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (consumed).
    config : ProceduralConfig, optional
        Ranges (default ``ProceduralConfig()``).

    Returns
    -------
    Scenario
        Named ``procedural_n{n}``.

    Raises
    ------
    RuntimeError
        If rejection sampling exhausts ``config.max_tries`` (config too tight).
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return _sample(rng, ProceduralConfig() if config is None else config)


def procedural(seed: int, config: ProceduralConfig | None = None, **overrides) -> Scenario:
    """The fixed procedural scenario of ``seed``, named ``procedural_n{n}_s{seed}``.

    Parameters
    ----------
    seed : int
        Non-negative seed of ``numpy.random.default_rng``.
    config : ProceduralConfig, optional
        Base config (default ``ProceduralConfig()``).
    **overrides
        Config fields to replace, e.g. ``procedural(3, n_robots=4, n_obstacles=(2, 2))``.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    cfg = replace(ProceduralConfig() if config is None else config, **overrides)
    return _sample(np.random.default_rng(int(seed)), cfg, f"_s{int(seed)}")
