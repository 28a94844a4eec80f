"""Procedural scenario family: determinism, variety, geometric guarantees, config validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmm_envs.sim.geometry2d import rect_gap
from nmm_envs.task.geometry import Boxes
from nmm_envs.task.procedural import (
    BASE_RADIUS,
    MAX_TURN_RATIO,
    ProceduralConfig,
    clearances,
    procedural,
    sample_scenario,
)
from nmm_envs.task.scenario import GRAPHS, example_b
from nmm_envs.task.virtual_structure import reference_nodes

ARRAYS = ("ee_offsets", "base_offsets", "ee_init", "base_init", "heading_init", "sigma_ee_init",
          "sigma_base_init", "ee_vel_init", "base_vel_init")


def _same(a, b) -> bool:
    if a.name != b.name or a.graph != b.graph or a.transform != b.transform:
        return False
    if (a.duration, a.sigma_end, len(a.obstacles)) != (b.duration, b.sigma_end, len(b.obstacles)):
        return False
    if not all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ARRAYS):
        return False
    if not (np.array_equal(a.baseline.vertices, b.baseline.vertices)
            and np.array_equal(a.baseline.knots, b.baseline.knots)
            and np.array_equal(a.baseline.blend_widths, b.baseline.blend_widths)):
        return False
    return all(np.array_equal(p.center, q.center) and np.array_equal(p.half_extents, q.half_extents)
               and p.yaw == q.yaw and p.height == q.height
               for p, q in zip(a.obstacles, b.obstacles, strict=True))


def _pairwise_min(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return float(d[np.triu_indices(len(p), 1)].min())


def test_same_seed_same_scenario_and_different_seeds_differ():
    for seed in (0, 7, 123):
        assert _same(procedural(seed), procedural(seed))
    draws = [sample_scenario(np.random.default_rng(5)) for _ in range(2)]
    assert _same(*draws)
    a, b = procedural(1, n_robots=4), procedural(2, n_robots=4)
    assert a.name == "procedural_n4_s1" and b.name == "procedural_n4_s2"
    assert not np.allclose(a.ee_offsets, b.ee_offsets)
    assert a.baseline.vertices.shape != b.baseline.vertices.shape or not np.allclose(
        a.baseline.vertices, b.baseline.vertices)
    # a Generator is consumed: successive draws differ
    rng = np.random.default_rng(3)
    assert not _same(sample_scenario(rng), sample_scenario(rng))


def test_sign_draws_are_choice_draws():
    """The generator's +-1 draws equal ``rng.choice([-1.0, 1.0], size)``'s, values and the
    generator's state after them (seeded scenarios stay the same scenarios)."""
    from nmm_envs.task.procedural import _signs

    for seed in range(300):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        for size in (None, 1, 4, None):
            np.testing.assert_array_equal(_signs(a, size), b.choice([-1.0, 1.0], size))
        assert a.bit_generator.state == b.bit_generator.state


def test_variety_across_seeds():
    scs = [procedural(s) for s in range(30)]
    assert len({sc.n_robots for sc in scs}) >= 5
    assert all(2 <= sc.n_robots <= 8 for sc in scs)
    assert {sc.graph for sc in scs} == set(GRAPHS)
    assert len({len(sc.obstacles) for sc in scs}) >= 4
    assert all(0 <= len(sc.obstacles) <= 4 for sc in scs)
    assert len({len(sc.baseline.vertices) for sc in scs}) >= 3  # 2-5 segments
    speeds = [sc.baseline.speed for sc in scs]
    assert 0.15 <= min(speeds) and max(speeds) <= 0.25 and np.ptp(speeds) > 0.05
    fixed = [procedural(s, n_robots=5, graphs=("ring",), n_obstacles=(2, 2)) for s in range(5)]
    assert all(sc.n_robots == 5 and sc.graph == "ring" and len(sc.obstacles) == 2 for sc in fixed)


def test_every_scenario_meets_the_guarantees():
    n_obstacles = 0
    for seed in range(40):
        sc = procedural(seed, n_robots=2 + seed % 7)
        cfg, n = ProceduralConfig(), sc.n_robots
        assert n == 2 + seed % 7
        shrink = sc.transform.a * (1 - sc.transform.b)
        lo, hi = sc.robot.reach_interval()
        for base in (sc.base_offsets, shrink * sc.base_offsets):
            reach = np.linalg.norm(base - sc.ee_offsets, axis=1)
            assert np.all(reach >= lo + cfg.reach_margin - 1e-9)
            assert np.all(reach <= hi - cfg.reach_margin + 1e-9)
            assert _pairwise_min(base) >= cfg.min_base_separation
        assert _pairwise_min(sc.ee_offsets) >= cfg.min_ee_separation
        # path, duration and start
        assert sc.sigma_end == sc.baseline.sigma_end and sc.duration == sc.sigma_end / sc.v_s
        seg = np.diff(sc.baseline.vertices, axis=0)
        turns = np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(seg[:, 1], seg[:, 0])))))
        assert np.all(np.rad2deg(turns) <= 35.0 + 1e-9) and 2 <= len(seg) <= 5
        kappa = np.abs(sc.baseline.curvature(np.linspace(0, sc.sigma_end, 3000))).max()
        assert kappa * np.linalg.norm(sc.base_offsets, axis=1).max() <= MAX_TURN_RATIO + 0.01
        assert np.all(sc.sigma_ee_init == 0.0) and np.all(sc.sigma_base_init == 0.0)
        phi0 = float(sc.baseline.heading(0.0))
        assert np.all(np.abs(np.angle(np.exp(1j * (sc.heading_init - phi0)))) < 0.3)
        ee0 = reference_nodes(sc.baseline, sc.ee_offsets, 0.0).pos
        base0 = reference_nodes(sc.baseline, sc.base_offsets, 0.0).pos
        assert np.abs(sc.ee_init - ee0).max() < 0.15 and np.abs(sc.base_init - base0).max() < 0.15
        d0 = np.linalg.norm(sc.base_init - sc.ee_init, axis=1)
        assert np.all((d0 > lo) & (d0 < hi))
        if not sc.obstacles:
            continue
        n_obstacles += len(sc.obstacles)
        assert all(o.height == 0.25 < sc.robot.arm_height for o in sc.obstacles)
        # independent check: node discs on a fine sigma grid along the whole path
        sig = np.linspace(0.0, sc.sigma_end, int(sc.baseline.length / 0.05))[:, None]
        boxes = sc.boxes
        sd_path = boxes.signed_distance(sc.baseline.position(sig[:, 0]))
        sd_ee = boxes.signed_distance(reference_nodes(sc.baseline, sc.ee_offsets, sig).pos)
        shrunk = reference_nodes(sc.baseline, sc.base_offsets, sig, scale=shrink).pos
        unshrunk = reference_nodes(sc.baseline, sc.base_offsets, sig).pos
        assert sd_path.min() >= cfg.path_clearance
        assert sd_ee.min() >= cfg.ee_clearance
        assert boxes.signed_distance(shrunk).min() >= BASE_RADIUS
        touched = boxes.signed_distance(unshrunk).min(axis=(0, 1))  # (K,)
        assert np.all(touched < BASE_RADIUS), (seed, touched)  # each obstacle is touched
        # footprint-exact report of the generator's own checker
        c = clearances(sc)
        assert np.all(c.shrunk >= cfg.clear_margin - 1e-6)
        assert np.all(c.unshrunk_depth >= cfg.touch_margin - 1e-6)
        assert np.all(c.object >= cfg.clear_margin - 1e-6)
        assert np.all(c.nominal > 0.0)
    assert n_obstacles >= 30


def test_clearances_reproduce_example_b_design():
    c = clearances(example_b())
    # EXAMPLE_B_OBSTACLES' comment: hit by 5 / 3 cm unshrunk, cleared by 7 / 3 cm shrunk
    np.testing.assert_allclose(c.unshrunk_depth, [0.05, 0.03], atol=2e-3)
    np.testing.assert_allclose(c.shrunk, [0.07, 0.03], atol=2e-3)
    assert np.all(c.nominal > 0.0)
    with pytest.raises(ValueError, match="obstacles"):
        clearances(procedural(0, n_obstacles=(0, 0)))


def testrect_gap():
    h = np.array([1.0, 0.5])
    assert rect_gap([0, 0], 0.0, h, [3, 0], 0.0, h) == pytest.approx(1.0)
    assert rect_gap([0, 0], 0.0, h, [1.5, 0], 0.0, h) == pytest.approx(-0.5)
    # a unit square rotated 45 deg, corner pointing at the other's side 0.1 m away
    sq = np.array([0.5, 0.5])
    gap = rect_gap([0, 0], 0.0, sq, [0.6 + math.sqrt(0.5), 0], math.pi / 4, sq)
    assert gap == pytest.approx(0.1)
    assert Boxes.empty() is not None  # geometry module imports cleanly alongside


def test_options_start_velocity_and_sigma_noise():
    sc = procedural(4, n_robots=3, nominal_start_velocity=True, init_sigma_noise=0.5)
    v = sc.baseline.speed * sc.v_s
    np.testing.assert_allclose(np.linalg.norm(sc.ee_vel_init, axis=1), v)
    np.testing.assert_allclose(sc.base_vel_init, sc.ee_vel_init)
    assert np.all((sc.sigma_ee_init >= 0) & (sc.sigma_ee_init <= 0.5))
    assert np.any(sc.sigma_base_init > 0)
    still = procedural(4, n_robots=3)
    assert np.all(still.ee_vel_init == 0.0) and np.all(still.base_vel_init == 0.0)


@pytest.mark.parametrize("overrides", [
    dict(n_robots=1), dict(n_robots=17), dict(n_robots=(3, 2)), dict(n_robots=2.5),
    dict(speed=(-0.1, 0.2)), dict(speed=(0.3, 0.2)), dict(n_obstacles=(-1, 2)),
    dict(n_segments=(0, 3)), dict(turn_deg=(-5.0, 10.0)), dict(path_length=(5.0, 10.0)),
    dict(graphs=("star",)), dict(graphs=()), dict(graphs=("full", "mesh")),
    dict(transform_b=(0.0, 0.1)), dict(ee_jitter=0.6), dict(clear_margin=-0.01),
    dict(blend_length=5.0), dict(transform_L=0), dict(max_tries=0), dict(ee_radius=0.5),
])
def test_bad_config_raises(overrides):
    with pytest.raises(ValueError):
        ProceduralConfig(**overrides)
    with pytest.raises(ValueError):
        procedural(0, **overrides)


def test_bad_seed_and_rng():
    for seed in (-1, 1.5, "3"):
        with pytest.raises(ValueError):
            procedural(seed)
    with pytest.raises(TypeError):
        sample_scenario(np.random.RandomState(0))
    assert ProceduralConfig(n_robots=4, graphs="line").n_robots == (4, 4)


def test_start_state_needs_no_adjustment_by_the_world():
    from nmm_envs.sim.world import place_team

    for seed in range(6):
        sc = procedural(seed)
        placed = place_team(sc.world_config(), sc.team_init(), True)
        assert not placed.adjustments
        np.testing.assert_allclose(placed.ee_pos, sc.ee_init, atol=1e-9)


@pytest.mark.slow
def test_sixteen_robot_teams_meet_the_guarantees_and_the_dmpc_delivers():
    import warnings

    from nmm_envs.envs.coop_transport import CoopTransportEnv
    from policies.dmpc import DistributedMPC

    for seed in range(3):
        sc = procedural(seed, n_robots=16)
        assert sc.n_robots == 16
        c = clearances(sc)
        assert np.all(c.shrunk >= 0) and np.all(c.ee > 0)
    env = CoopTransportEnv(procedural(0, n_robots=16), backend="ideal")
    obs, _ = env.reset(seed=0)
    pol = DistributedMPC.from_env(env)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while env.agents:
            obs, _, _, _, info = env.step(pol.act(obs))
    summary = info["nmm_0"]["episode_summary"]
    assert summary["delivered"] and summary["collision_steps"] == 0


def test_compiled_rejection_tests_decide_as_the_minima_over_every_point():
    """The sampler's compiled tests (early exit, far points skipped by a bound) decide exactly
    as the minima of ``_measure`` / ``rect_gaps`` / the sampled arm distances over every point,
    margins at the measured minima included (strict vs inclusive comparisons)."""
    from nmm_envs.sim.config import BoxObstacle
    from nmm_envs.sim.geometry2d import rect_gaps
    from nmm_envs.task import clearance as cl
    from nmm_envs.task import procedural as pr
    from nmm_envs.task.procedural_kernel import (
        arms_apart,
        gaps_at_least,
        obstacle_fits,
        rects_clear,
    )

    rng = np.random.default_rng(5)
    sc = procedural(3, n_robots=5)
    shrink = sc.transform.a * (1 - sc.transform.b)
    sweep = cl.path_sweep(sc.baseline, sc.ee_offsets, sc.base_offsets, shrink)
    fit = cl.fit_arrays(sweep)
    anchors = np.concatenate([fit[0], fit[6], fit[8]])  # path points, footprint centres
    outcomes = set()
    for _ in range(300):
        centre = anchors[rng.integers(len(anchors))] + rng.normal(0.0, 0.5, 2)
        half = np.exp(rng.uniform(np.log(0.003), np.log(0.6), 2))  # tiny boxes: tight bounds
        yaw = float(rng.uniform(-np.pi, np.pi))
        ob = BoxObstacle(center=centre, half_extents=half, yaw=yaw)
        m = {k: float(v[0]) for k, v in cl._measure(sweep, [ob]).items()}
        # each margin at its measured minimum, a hair either side of it, or typical
        pick = lambda v, typical: float(rng.choice(  # noqa: E731
            [v, np.nextafter(v, np.inf), np.nextafter(v, -np.inf), typical]))
        margins = (pick(m["path"], 0.3), pick(m["ee"], 0.3), pick(m["object"], 0.05),
                   pick(m["shrunk_node"], BASE_RADIUS), pick(m["unshrunk_depth"], 0.02))
        p, e, c, nd, t = margins
        expected = not (m["path"] < p or m["ee"] < e or m["object"] < c or m["shrunk"] < c
                        or m["shrunk_node"] < nd or m["unshrunk_depth"] < t)
        box = (float(centre[0]), float(centre[1]), float(half[0]), float(half[1]), yaw)
        assert obstacle_fits(box, *fit, margins) == expected
        outcomes.add(expected)
        # the gap to other boxes, against rect_gap's
        others = rng.normal(centre, 1.0, (3, 2))
        other_h, other_y = rng.uniform(0.05, 0.6, (3, 2)), rng.uniform(-3, 3, 3)
        gaps = [float(rect_gap(centre, yaw, half, others[j], other_y[j], other_h[j]))
                for j in range(3)]
        limit = float(rng.choice([min(gaps), 0.2]))
        packed = np.column_stack([others, other_h, other_y])
        assert gaps_at_least(box, packed, limit) == (min(gaps) >= limit)
        # footprints against boxes: every gap > 0
        c_fp, y_fp = anchors[:40] + rng.normal(0.0, 0.3, (40, 2)), rng.uniform(-3, 3, 40)
        clear = rect_gaps(c_fp, y_fp, cl.FOOTPRINT_HALF, others, other_y, other_h).min() > 0.0
        assert rects_clear(c_fp, y_fp, cl.FOOTPRINT_HALF, others, other_y, other_h) == clear
        outcomes.add(("clear", bool(clear)))
    assert outcomes == {True, False, ("clear", True), ("clear", False)}
    # a scenario the sampler accepted: its nominal run clears every obstacle
    assert cl.nominal_run_clear(sc) and np.all(cl._nominal_gap(sc) > 0.0)
    # arm segments: the sampled least distance over the 9 x 9 points of every pair
    for _ in range(100):
        n = int(rng.integers(2, 9))
        ee, base = rng.normal(0.0, 0.6, (n, 2)), rng.normal(0.0, 0.9, (n, 2))
        a = ee[:, None] + pr._SEG_T[:, None] * (base - ee)[:, None]  # (n, 9, 2)
        d = np.linalg.norm(a[:, None, :, None] - a[None, :, None, :], axis=-1).min(axis=(2, 3))
        least = float(d[np.triu_indices(n, 1)].min())
        for limit in (least, np.nextafter(least, np.inf), 0.5):
            assert arms_apart(ee, base, pr._SEG_T, limit) == (least >= limit)
