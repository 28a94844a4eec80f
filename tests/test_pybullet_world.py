"""The PyBullet plant: decoupling, carrying, determinism, input checks, resource hygiene."""

from __future__ import annotations

import gc
import resource

import numpy as np
import pybullet
import pytest

from nmm_envs.sim.config import BoxObstacle, Disturbance, ObjectParams, TeamInit, WorldConfig
from nmm_envs.sim.pybullet_world import PyBulletWorld
from nmm_envs.sim.rigid_fit import transform_points
from nmm_envs.sim.robot import RobotParams

KP, KD = 4.0, 4.0


def pd(ref_pos, ref_vel, ref_acc, pos, vel):
    return ref_acc + KP * (ref_pos - pos) + KD * (ref_vel - vel)


def test_single_nmm_tracks_circle_with_ee_and_line_with_base():
    omega, radius, center = 0.4, 0.15, np.array([0.6, 0.15])

    def ee_ref(t):
        c, s = np.cos(omega * t), np.sin(omega * t)
        pos = center + radius * np.array([c, s])
        vel = radius * omega * np.array([-s, c])
        acc = -radius * omega**2 * np.array([c, s])
        return pos, vel, acc

    def base_ref(t):
        return np.array([0.3 + 0.02 * t, -0.2]), np.array([0.02, 0.0]), np.zeros(2)

    cfg = WorldConfig(obj=ObjectParams(np.zeros((1, 2))), carry_object=False)
    e0, b0 = ee_ref(0.0), base_ref(0.0)
    init = TeamInit(
        ee_pos=[e0[0]], base_pos=[b0[0]], heading=[0.0], ee_vel=[e0[1]], base_vel=[b0[1]]
    )
    ee_err, base_err, slip = [], [], []
    with PyBulletWorld(cfg, init) as world:
        state = world.state()
        for _ in range(200):
            t = world.time
            e, b = ee_ref(t), base_ref(t)
            u_m = pd(*e, state.ee_pos[0], state.ee_vel[0])
            u_b = pd(*b, state.base_pos[0], state.base_vel[0])
            state = world.step(u_m[None], u_b[None])
            if state.time > 5.0:
                ee_err.append(np.linalg.norm(state.ee_pos[0] - ee_ref(state.time)[0]))
                base_err.append(np.linalg.norm(state.base_pos[0] - base_ref(state.time)[0]))
            slip.append(abs(state.lateral_slip[0]))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    assert rms(ee_err) < 0.02, rms(ee_err)
    assert rms(base_err) < 0.02, rms(base_err)
    assert max(slip) < 1e-3  # m/s: the axle does not skid sideways
    assert not state.torque_clipped.any()


def smooth_profile(t, length, duration):
    """Quintic smoothstep from 0 to ``length`` over ``duration``: position, velocity, accel."""
    s = np.clip(t / duration, 0.0, 1.0)
    inside = 0.0 < t / duration < 1.0
    pos = length * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vel = length / duration * (30 * s**2 - 60 * s**3 + 30 * s**4) if inside else 0.0
    acc = length / duration**2 * (60 * s - 180 * s**2 + 120 * s**3) if inside else 0.0
    return pos, vel, acc


def test_three_nmms_carry_object_along_5m_line(team_config, team_init):
    ee_offsets = team_init.ee_pos - np.array([1.0, 0.0])
    base_offsets = team_init.base_pos - np.array([1.0, 0.0])
    origin = np.array([1.0, 0.0])
    follow, peak_force = [], 0.0
    with PyBulletWorld(team_config, team_init) as world:
        state = world.state()
        for _ in range(270):
            x, v, a = smooth_profile(world.time, 5.0, 25.0)
            ref = origin + np.array([x, 0.0])
            vel, acc = np.array([v, 0.0]), np.array([a, 0.0])
            u_m = pd(ref + ee_offsets, vel, acc, state.ee_pos, state.ee_vel)
            u_b = pd(ref + base_offsets, vel, acc, state.base_pos, state.base_vel)
            state = world.step(u_m, u_b)
            held = transform_points(state.object_pose, team_config.obj.grasp_points).mean(axis=0)
            follow.append(np.linalg.norm(held - state.ee_pos.mean(axis=0)))
            peak_force = max(peak_force, state.peak_internal_force)
            assert state.grasp_intact
    assert np.linalg.norm(state.object_pose[:2] - (origin + [5.0, 0.0])) < 0.02
    assert max(follow) < 0.02
    assert peak_force < 20.0  # N, far below the 400 N grasp limit


def _run(cfg, init, steps=30, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    with PyBulletWorld(cfg, init) as world:
        for _ in range(steps):
            s = world.step(rng.uniform(-0.5, 0.5, (3, 2)), rng.uniform(-0.5, 0.5, (3, 2)))
            out.append(
                np.concatenate(
                    [
                        s.ee_pos.ravel(),
                        s.ee_vel.ravel(),
                        s.base_pos.ravel(),
                        s.joint_vel.ravel(),
                        s.object_pose,
                        s.grasp_force.ravel(),
                    ]
                )
            )
    return np.array(out)


def test_same_commands_give_bitwise_identical_trajectories(team_config, team_init):
    a = _run(team_config, team_init)
    b = _run(team_config, team_init)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _run(team_config, team_init, seed=1))


@pytest.mark.parametrize(
    "u_task, match",
    [
        (np.full((3, 2), np.nan), "NaN or inf"),
        (np.array([[np.inf, 0.0], [0, 0], [0, 0]]), r"NaN or inf for robot\(s\) \[0\]"),
        (np.zeros((2, 2)), r"shape \(3, 2\)"),
        (np.zeros(6), r"shape \(3, 2\)"),
        ({0: [0, 0], 1: [0, 0], 2: [0, 0], 7: [0, 0]}, "unknown robot"),
        ({0: [0, 0], 1: [0, 0]}, "no command for robot"),
        ({0: [0, 0], 1: [0, 0], 2: [0, 0, 0]}, r"u_task\[2\]"),
        ("fast", "numeric array"),
    ],
)
def test_bad_commands_raise_value_error(team_config, team_init, u_task, match):
    with PyBulletWorld(team_config, team_init) as world:
        before = world.state()
        with pytest.raises(ValueError, match=match):
            world.step(u_task, np.zeros((3, 2)))
        after = world.state()
        assert world.time == 0.0
        assert np.array_equal(before.ee_pos, after.ee_pos)  # nothing was simulated


def test_commands_as_mapping_match_arrays(team_config, team_init):
    with PyBulletWorld(team_config, team_init) as w1, PyBulletWorld(team_config, team_init) as w2:
        u = np.array([[0.1, 0.2], [0.0, -0.3], [0.5, 0.0]])
        s1 = w1.step(u, -u)
        s2 = w2.step({i: u[i] for i in (2, 0, 1)}, {i: -u[i] for i in range(3)})
        assert np.array_equal(s1.ee_pos, s2.ee_pos)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: RobotParams(chassis_mass=0.0), "chassis_mass must be a positive"),
        (lambda: RobotParams(link_masses=(1.0, -1.0)), "link_masses"),
        (lambda: ObjectParams(np.zeros((3, 2)) + [[0, 0], [1, 0], [2, 0]], mass=0.0), "mass"),
        (lambda: WorldConfig(robot=RobotParams(link_lengths=(0.3, 0.3))), "reach too short"),
        (lambda: WorldConfig(control_period=0.1, physics_hz=235.0), "whole multiple"),
        (lambda: WorldConfig(force_feedforward="magic"), "force_feedforward"),
        (lambda: RobotParams(lookahead=0.0), "lookahead"),
        (lambda: BoxObstacle([0, 0], [0.1, -0.1]), "half_extents"),
        (lambda: Disturbance([0.5, 0.2], t_start=5, t_end=1), "window"),
    ],
)
def test_bad_parameters_rejected_at_construction(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_team_size_mismatch_rejected(team_config):
    init = TeamInit(ee_pos=[[0, 0], [1, 0]], base_pos=[[0, 0.5], [1, 0.5]], heading=[0, 0])
    with pytest.raises(ValueError, match="2 robots but the object has 3"):
        PyBulletWorld(team_config, init)


def test_step_after_close_raises(team_config, team_init):
    world = PyBulletWorld(team_config, team_init)
    world.close()
    world.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        world.step(np.zeros((3, 2)), np.zeros((3, 2)))


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize() / 2**20


def test_creating_and_closing_100_worlds_leaks_nothing(team_config, team_init):
    for _ in range(5):  # warm-up: let allocator pools settle
        PyBulletWorld(team_config, team_init).close()
    gc.collect()
    before = _rss_mb()
    ids = []
    for _ in range(100):
        world = PyBulletWorld(team_config, team_init)
        ids.append(world.client._client)
        world.step(np.zeros((3, 2)), np.zeros((3, 2)))
        world.close()
    gc.collect()
    assert not any(pybullet.isConnected(physicsClientId=cid) for cid in ids)
    assert _rss_mb() - before < 30.0


def test_worlds_coexist_independently(team_config, team_init):
    with PyBulletWorld(team_config, team_init) as w1, PyBulletWorld(team_config, team_init) as w2:
        w1.step(np.full((3, 2), 0.5), np.full((3, 2), 0.5))
        assert w2.state().ee_vel.max() < 1e-6
        assert w1.state().ee_vel.min() > 0.01


def test_grasp_breaks_when_the_robots_pull_apart(team_config, team_init):
    cfg = WorldConfig(obj=team_config.obj, grasp_force_limit=60.0)
    outward = team_init.ee_pos - team_init.ee_pos.mean(axis=0)
    with PyBulletWorld(cfg, team_init) as world:
        for _ in range(20):
            s = world.step(outward, outward)
            if not s.grasp_intact:
                break
        assert not s.grasp_intact
        assert np.all(s.internal_force == 0.0)
        # the force that broke it is reported (read at the substep it happened), not the zero
        # force of the released grasps at the period's end
        assert s.peak_grasp_force.max() >= cfg.grasp_force_limit
        assert np.all(np.linalg.norm(s.grasp_force, axis=1) == 0.0)
        s = world.step(outward, outward)  # the next period: nothing is held any more
        assert np.all(s.peak_grasp_force == 0.0)


def test_peak_grasp_force_bounds_the_last_substeps_force(team_config, team_init):
    with PyBulletWorld(team_config, team_init) as world:
        s = world.state()
        np.testing.assert_allclose(s.peak_grasp_force, np.linalg.norm(s.grasp_force, axis=1))
        above = []
        for k in range(10):
            gap = 0.8 if k % 2 else -0.8  # a shaking team: the force varies within periods
            s = world.step(np.array([[gap, 0.0], [-gap, 0.0], [0.0, gap]]), np.zeros((3, 2)))
            last = np.linalg.norm(s.grasp_force, axis=1)
            assert s.grasp_intact and np.all(s.peak_grasp_force >= last - 1e-9)
            above.append((s.peak_grasp_force - last).max())
        assert max(above) > 0.1  # N: it is a peak over the substeps, not the last sample


def test_a_collision_shorter_than_a_control_period_is_counted(team_config, team_init):
    """An obstacle is put onto robot 0's chassis for 3 of the period's substeps, then removed."""
    far = [20.0, 20.0, 0.1]
    box = BoxObstacle(center=far[:2], half_extents=[0.1, 0.1], height=0.2)
    cfg = WorldConfig(obj=team_config.obj, obstacles=(box,))
    with PyBulletWorld(cfg, team_init) as world:
        c, robot, obstacle = world.client, world._robots[0], world._obstacles[0]
        chassis = c.getBasePositionAndOrientation(robot)[0]
        step, calls = world._pb_step, []

        def step_with_a_visitor():
            k = len(calls)
            if k == 5:  # onto the chassis (below the arm plane)
                c.resetBasePositionAndOrientation(obstacle, [chassis[0], chassis[1], 0.1],
                                                  [0, 0, 0, 1])
            elif k == 8:
                c.resetBasePositionAndOrientation(obstacle, far, [0, 0, 0, 1])
            calls.append(k)
            step()

        world._pb_step = step_with_a_visitor
        s = world.step(np.zeros((3, 2)), np.zeros((3, 2)))
        assert len(calls) == cfg.substeps > 8
        # at the period's end nothing touches: a once-per-period read-out would miss it
        assert c.getContactPoints(bodyA=robot, bodyB=obstacle) == ()
        assert s.contacts.base_obstacle[0] and not s.contacts.base_obstacle[1:].any()
        assert not s.contacts.arm_obstacle.any() and not s.contacts.object_obstacle
        assert 1 <= s.contacts.substeps <= 4 < cfg.substeps
        s = world.step(np.zeros((3, 2)), np.zeros((3, 2)))
        assert not s.contacts.any and s.contacts.substeps == 0


def test_internal_force_grows_with_disagreement(team_config, team_init):
    peaks = []
    for gap in (0.0, 0.3, 1.0):
        with PyBulletWorld(team_config, team_init) as world:
            s = world.step(np.array([[gap, 0.0], [-gap, 0.0], [0.0, 0.0]]), np.zeros((3, 2)))
            assert s.grasp_intact
            np.testing.assert_allclose(s.internal_force.sum(axis=0), 0.0, atol=1e-9)
            peaks.append(s.peak_internal_force)
    assert peaks[0] < 0.01 < peaks[1] < peaks[2]
    assert peaks[2] > 2.5 * peaks[1]  # roughly proportional: the arms push harder


def test_disturbance_pushes_the_object(team_config, team_init):
    dist = Disturbance([0.5, 0.2], omega=1.0, t_start=0.0, t_end=5.0, phase=np.pi / 2)
    cfg = WorldConfig(obj=team_config.obj, disturbance=dist)
    with PyBulletWorld(team_config, team_init) as calm, PyBulletWorld(cfg, team_init) as pushed:
        for _ in range(10):
            a = calm.step(np.zeros((3, 2)), np.zeros((3, 2)))
            b = pushed.step(np.zeros((3, 2)), np.zeros((3, 2)))
    shift = b.object_pose[:2] - a.object_pose[:2]
    assert shift[0] > 1e-3 and shift[1] > 0.3e-3  # along +x and +y, as w(t) at phase pi/2


def test_base_contact_with_obstacle_is_reported(team_config, team_init):
    box = BoxObstacle(center=[1.0, 1.25], half_extents=[0.3, 0.2])  # just left of robot 0's base
    cfg = WorldConfig(obj=team_config.obj, obstacles=(box,))
    with PyBulletWorld(cfg, team_init) as world:
        s = world.state()
        assert not s.contacts.any
        push = np.array([[0.0, 0.8], [0.0, 0.0], [0.0, 0.0]])
        for _ in range(15):
            s = world.step(push * 0, push)
            if s.contacts.base_obstacle[0]:
                break
        assert s.contacts.base_obstacle[0]
        assert not s.contacts.base_obstacle[1:].any()
        assert 1 <= s.contacts.substeps <= cfg.substeps


def test_start_out_of_reach_is_moved_and_reported(team_config):
    ee = team_config.obj.grasp_points + [1.0, 0.0]
    base = ee + np.array([[0.0, 1.5], [-0.5, 0.0], [0.0, -0.5]])  # robot 0's base 1.5 m away
    init = TeamInit(ee_pos=ee, base_pos=base, heading=np.zeros(3))
    with pytest.warns(UserWarning, match="robot 0: base point"):
        world = PyBulletWorld(team_config, init)
    with world:
        s = world.state()
        assert np.linalg.norm(s.ee_pos[0] - s.base_pos[0]) < team_config.robot.max_reach
        assert any("robot 0" in line for line in world.placement.adjustments)


def test_initial_ees_sit_on_the_fitted_grasp_points(team_config):
    rng = np.random.default_rng(3)
    ee = team_config.obj.grasp_points + [1.0, 0.0] + rng.normal(0, 0.05, (3, 2))
    init = TeamInit(ee_pos=ee, base_pos=ee + [[0, 0.5], [-0.5, 0], [0, -0.5]], heading=np.zeros(3))
    with pytest.warns(UserWarning, match="onto its grasp point"):
        world = PyBulletWorld(team_config, init)
    with world:
        s = world.state()
        grasp = transform_points(s.object_pose, team_config.obj.grasp_points)
        np.testing.assert_allclose(s.ee_pos, grasp, atol=1e-6)
