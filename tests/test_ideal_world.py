"""Tests of the ideal backend (exact double integrators) and its planar collision geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

from nmm_envs.sim.config import BoxObstacle, Disturbance, TeamInit, WorldConfig
from nmm_envs.sim.geometry2d import (
    base_footprint,
    capsules_overlap_rects,
    point_rect_distance,
    rect_corners,
    rects_overlap,
    segment_rect_distance,
)
from nmm_envs.sim.ideal_world import IdealWorld, heading_step
from nmm_envs.sim.rigid_fit import fit_rigid_2d, transform_points

GP = np.array([[0.3, 0.5], [-0.58, 0.0], [0.3, -0.5]])
# each base 0.5 m from its EE, facing it
BASE_OFFSET = np.array([[0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])
HEADING = np.array([-math.pi / 2, 0.0, math.pi / 2])


def make_init(pose=(0.0, 0.0, 0.0), ee_vel=None, base_vel=None, heading=None) -> TeamInit:
    """EEs on the grasp points of an object at ``pose``, bases 0.5 m out, facing their EEs."""
    pose = np.asarray(pose, dtype=float)
    ee = transform_points(pose, GP)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    off = BASE_OFFSET @ np.array([[c, s], [-s, c]])
    head = HEADING + pose[2] if heading is None else heading
    return TeamInit(ee, ee + off, head, ee_vel=ee_vel, base_vel=base_vel)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# -- double integrators ----------------------------------------------------------------------
def test_constant_commands_match_closed_form():
    cfg = WorldConfig()
    assert cfg.n_robots == 3
    rng = np.random.default_rng(1)
    ve, vb = rng.normal(0, 0.2, (3, 2)), rng.normal(0, 0.2, (3, 2))
    world = IdealWorld(cfg, make_init(ee_vel=ve, base_vel=vb))
    assert world.backend == "ideal"
    x_e0, x_b0 = world.state().ee_pos.copy(), world.state().base_pos.copy()
    ue, ub = rng.uniform(-0.5, 0.5, (3, 2)), rng.uniform(-0.5, 0.5, (3, 2))
    for k in range(1, 101):
        st = world.step(ue, ub)
        t = k * cfg.control_period
        assert st.time == pytest.approx(t, abs=1e-12)
        np.testing.assert_allclose(st.ee_pos, x_e0 + ve * t + ue * t**2 / 2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(st.ee_vel, ve + ue * t, rtol=0, atol=1e-9)
        np.testing.assert_allclose(st.base_pos, x_b0 + vb * t + ub * t**2 / 2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(st.base_vel, vb + ub * t, rtol=0, atol=1e-9)


def test_piecewise_constant_commands_match_exact_recursion():
    cfg = WorldConfig()
    T = cfg.control_period
    rng = np.random.default_rng(2)
    ve = rng.normal(0, 0.1, (3, 2))
    world = IdealWorld(cfg, make_init(ee_vel=ve, base_vel=ve))
    s0 = world.state()
    U = rng.uniform(-1, 1, (80, 3, 2))
    for n_steps in range(1, 81):
        st = world.step(U[n_steps - 1], U[n_steps - 1] * 0.5)
        # x_N = x_0 + v_0 N T + T^2 sum_k u_k (N - k - 1/2),  v_N = v_0 + T sum_k u_k
        k = np.arange(n_steps)[:, None, None]
        w = (n_steps - k - 0.5) * T**2
        x_ref = s0.ee_pos + s0.ee_vel * n_steps * T + (w * U[:n_steps]).sum(axis=0)
        v_ref = s0.ee_vel + T * U[:n_steps].sum(axis=0)
        np.testing.assert_allclose(st.ee_pos, x_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(st.ee_vel, v_ref, rtol=0, atol=1e-9)
        xb_ref = s0.base_pos + s0.base_vel * n_steps * T + 0.5 * (w * U[:n_steps]).sum(axis=0)
        np.testing.assert_allclose(st.base_pos, xb_ref, rtol=0, atol=1e-9)


def test_disturbance_integrated_exactly_across_the_window_edges():
    dist = Disturbance(amplitude=(0.5, 0.2), omega=1.3, phase=0.4, t_start=0.25, t_end=0.93)
    cfg = WorldConfig(disturbance=dist)
    world = IdealWorld(cfg, make_init())
    s0 = world.state()

    def w(s, axis):
        return float(dist.value(s)[axis])

    zero = np.zeros((3, 2))
    for k in range(1, 13):
        st = world.step(zero, zero)
        t = k * cfg.control_period
        for ax in range(2):
            dv = quad(w, 0, t, args=(ax,), points=[0.25, 0.93], epsabs=1e-14, limit=200)[0]
            dx = quad(
                lambda s, ax=ax, t=t: (t - s) * w(s, ax), 0, t, points=[0.25, 0.93],
                epsabs=1e-14, limit=200,
            )[0]
            np.testing.assert_allclose(st.ee_vel[:, ax], dv, rtol=0, atol=1e-12)
            np.testing.assert_allclose(st.ee_pos[:, ax], s0.ee_pos[:, ax] + dx, rtol=0, atol=1e-12)
        # the disturbance acts on the EEs only
        np.testing.assert_array_equal(st.base_pos, s0.base_pos)
        np.testing.assert_array_equal(st.base_vel, 0.0)
    assert np.abs(world.state().ee_vel).max() > 0.05


@pytest.mark.parametrize("omega", [1.3, 0.0])
def test_a_batch_period_of_the_disturbance_is_each_env_own_integrals(omega):
    # envs before, inside (some sharing a time, some crossing an edge) and after the window
    dist = Disturbance(amplitude=(0.5, -0.2), omega=omega, phase=0.4, t_start=1.0, t_end=1.55)
    T, samples = 0.1, np.arange(1, 5) * 0.025
    t0 = np.array([0.0, 0.95, 1.2, 1.2, 1.2, 0.3, 1.5, 1.55, 1.45, 1.45, 2.0])
    at, live, dv, dx = dist.period(t0, T, samples)
    inside = (t0 + T > 1.0) & (t0 < 1.55)
    np.testing.assert_array_equal(live, np.flatnonzero(inside))
    assert at.shape == (len(live), len(samples), 2) and at.flags.c_contiguous
    for b in range(len(t0)):
        v, x = dist.integrals(t0[b], T)
        np.testing.assert_array_equal(dv[b], v)
        np.testing.assert_array_equal(dx[b], x)
        if not inside[b]:
            np.testing.assert_array_equal(dv[b], 0.0)
    for k, b in enumerate(live):
        np.testing.assert_array_equal(at[k], dist.integrals(t0[b], samples)[1])
    # the formula itself, against quadrature (incl. the window's edges)
    for b in range(len(t0)):
        def w(s, ax):
            return float(dist.value(s)[ax])

        for ax in range(2):
            pts = [p for p in (1.0, 1.55) if t0[b] < p < t0[b] + T]
            ref_v = quad(w, t0[b], t0[b] + T, args=(ax,), points=pts or None, epsabs=1e-15)[0]
            ref_x = quad(lambda s, ax=ax, b=b: (t0[b] + T - s) * w(s, ax), t0[b], t0[b] + T,
                         points=pts or None, epsabs=1e-15)[0]
            assert abs(dv[b, ax] - ref_v) < 1e-13 and abs(dx[b, ax] - ref_x) < 1e-13
    assert dist.period(np.array([0.0, 0.5, 2.0]), T, samples) is None


@pytest.mark.parametrize("kwargs, match", [
    (dict(amplitude=(np.nan, 0.0)), "Disturbance.amplitude contains NaN"),
    (dict(amplitude=(1.0, 0.0, 0.0)), r"Disturbance.amplitude must have shape \(2,\)"),
    (dict(amplitude=(1.0, 0.0), omega=math.inf), "omega and phase must be finite"),
    (dict(amplitude=(1.0, 0.0), phase=math.nan), "omega and phase must be finite"),
    (dict(amplitude=(1.0, 0.0), t_start=2.0, t_end=1.0), r"window \[2.0, 1.0\) is invalid"),
    (dict(amplitude=(1.0, 0.0), t_start=math.nan), "window .* is invalid"),
])
def test_a_bad_disturbance_is_refused_naming_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Disturbance(**kwargs)


def test_single_step_crossing_the_window_start_against_quad():
    dist = Disturbance(amplitude=(1.0, -0.7), omega=2.0, t_start=0.04, t_end=10.0)
    world = IdealWorld(WorldConfig(disturbance=dist), make_init(ee_vel=np.full((3, 2), 0.3)))
    s0 = world.state()
    u = np.full((3, 2), 0.2)
    st = world.step(u, u)
    T = 0.1
    for ax in range(2):
        a = dist.amplitude[ax]
        dv = quad(lambda s, a=a: a * math.sin(2 * s), 0.04, T, epsabs=1e-15)[0]
        dx = quad(lambda s, a=a: (T - s) * a * math.sin(2 * s), 0.04, T, epsabs=1e-15)[0]
        np.testing.assert_allclose(st.ee_vel[:, ax], 0.3 + 0.2 * T + dv, rtol=0, atol=1e-14)
        np.testing.assert_allclose(
            st.ee_pos[:, ax], s0.ee_pos[:, ax] + 0.3 * T + 0.1 * T**2 + dx, rtol=0, atol=1e-14
        )


def test_identical_commands_give_bitwise_identical_trajectories():
    cfg = WorldConfig(
        obstacles=(BoxObstacle((2.0, 0.3), (0.3, 0.2), yaw=0.4),),
        disturbance=Disturbance((0.5, 0.2), t_start=1.0, t_end=3.0),
    )
    rng = np.random.default_rng(3)
    U = rng.uniform(-1, 1, (120, 2, 3, 2))
    worlds = [IdealWorld(cfg, make_init(heading=[0.3, -0.2, 0.1])) for _ in range(2)]
    for k in range(120):
        a, b = (w.step(U[k, 0], U[k, 1]) for w in worlds)
        for name in ("ee_pos", "ee_vel", "base_pos", "base_vel", "heading", "yaw_rate",
                     "axle_pos", "arm_angles", "joint_vel", "object_pose", "object_vel",
                     "grasp_force", "internal_force", "singular"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
        assert a.grasp_intact == b.grasp_intact
        assert a.contacts.base_obstacle.tobytes() == b.contacts.base_obstacle.tobytes()


# -- heading --------------------------------------------------------------------------------
def test_heading_on_a_straight_line_matches_the_exact_solution():
    cfg = WorldConfig()
    d = cfg.robot.lookahead
    a, speed = 0.3, 0.5
    vel = np.tile(speed * np.array([math.cos(a), math.sin(a)]), (3, 1))
    phi0 = np.array([a + 1.0, a - 2.0, a + 0.2])
    world = IdealWorld(cfg, make_init(ee_vel=vel, base_vel=vel, heading=phi0))
    zero = np.zeros((3, 2))
    prev_axle = world.state().axle_pos
    for k in range(1, 51):
        st = world.step(zero, zero)
        t = k * cfg.control_period
        # tan((a - phi) / 2) = tan((a - phi0) / 2) exp(-speed t / d)
        ref = a - 2 * np.arctan(np.tan((a - phi0) / 2) * math.exp(-speed * t / d))
        np.testing.assert_allclose(wrap(st.heading - ref), 0.0, atol=1e-9)
        np.testing.assert_array_equal(st.lateral_slip, 0.0)
        h = np.stack([np.cos(st.heading), np.sin(st.heading)], axis=1)
        np.testing.assert_allclose(st.axle_pos, st.base_pos - d * h, atol=1e-12)
        # the axle moves along the heading (no lateral slip, to first order over the step)
        step = st.axle_pos - prev_axle
        mid = st.heading - 0.5 * st.yaw_rate * cfg.control_period
        nrm = np.stack([-np.sin(mid), np.cos(mid)], axis=1)
        assert np.all(np.abs((step * nrm).sum(axis=1)) < 2e-3)
        prev_axle = st.axle_pos
    np.testing.assert_allclose(wrap(st.heading - a), 0.0, atol=1e-3)
    np.testing.assert_allclose(st.yaw_rate, 0.0, atol=1e-3)


def test_heading_on_a_circle_trails_the_tangent_by_asin_d_over_r():
    cfg = WorldConfig()
    d = cfg.robot.lookahead
    R, speed = 1.5, 0.4
    omega = speed / R
    centre = np.array([0.0, 0.0])
    base0 = np.array([R, 0.0])
    ee0 = base0 + np.array([-0.5, 0.0])
    # three robots far apart on parallel circles (the arms do not matter for the heading)
    shifts = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    init = TeamInit(
        ee0 + shifts, base0 + shifts, np.full(3, math.pi / 2 - 0.5),
        ee_vel=np.tile([0.0, speed], (3, 1)), base_vel=np.tile([0.0, speed], (3, 1)),
    )
    world = IdealWorld(cfg, init)
    st = world.state()
    for _ in range(300):
        r = st.base_pos - shifts - centre
        rad = np.linalg.norm(r, axis=1, keepdims=True)
        rh = r / rad
        th = np.stack([-rh[:, 1], rh[:, 0]], axis=1)
        v = st.base_vel
        vr = (v * rh).sum(axis=1, keepdims=True)
        vt = (v * th).sum(axis=1, keepdims=True)
        # mid-step centripetal feedforward plus radial/tangential feedback
        u = (-(vt**2) / rad + 4.0 * (R - rad) - 4.0 * vr) * rh + 2.0 * (speed - vt) * th
        st = world.step(u, u)
    r = st.base_pos - shifts - centre
    assert np.allclose(np.linalg.norm(r, axis=1), R, atol=5e-3)
    tangent = np.arctan2(st.base_vel[:, 1], st.base_vel[:, 0])
    np.testing.assert_allclose(wrap(tangent - st.heading), math.asin(d / R), atol=5e-3)
    np.testing.assert_allclose(st.yaw_rate, omega, atol=5e-3)


def test_heading_step_against_a_reference_ode_solver():
    rng = np.random.default_rng(4)
    n, d, T = 12, 0.25, 0.1
    phi = rng.uniform(-3, 3, n)
    v, u = rng.normal(0, 0.6, (n, 2)), rng.normal(0, 1.0, (n, 2))
    out = heading_step(phi, v, u, T, d, 24)
    for i in range(n):
        def f(t, p, i=i):
            vx, vy = v[i] + u[i] * t
            return [(-math.sin(p[0]) * vx + math.cos(p[0]) * vy) / d]

        ref = solve_ivp(f, (0, T), [phi[i]], method="DOP853", rtol=1e-13, atol=1e-14).y[0, -1]
        assert abs(out[i] - ref) < 1e-8
    # and the world uses it, wrapped to (-pi, pi]
    cfg = WorldConfig()
    world = IdealWorld(cfg, make_init(base_vel=v[:3], heading=phi[:3]))
    st = world.step(np.zeros((3, 2)), u[:3])
    np.testing.assert_allclose(wrap(st.heading - out[:3]), 0.0, atol=1e-12)
    assert np.all((st.heading > -math.pi) & (st.heading <= math.pi))


def test_very_fast_base_uses_substep_application():
    # bound of int |V| / d above 6 rad: the sub-steps are applied one by one
    phi = np.array([0.5])
    v, u = np.array([[0.0, 20.0]]), np.array([[3.0, 0.0]])
    out = heading_step(phi, v, u, 0.1, 0.25, 48)

    def f(t, p):
        vx, vy = v[0] + u[0] * t
        return [(-math.sin(p[0]) * vx + math.cos(p[0]) * vy) / 0.25]

    ref = solve_ivp(f, (0, 0.1), [0.5], method="DOP853", rtol=1e-12, atol=1e-13).y[0, -1]
    assert abs(out[0] - ref) < 1e-6


# -- arm ------------------------------------------------------------------------------------
def test_arm_read_out_is_consistent_with_the_nominal_model():
    cfg = WorldConfig()
    rng = np.random.default_rng(5)
    world = IdealWorld(cfg, make_init(pose=(1.0, -0.5, 0.7)))
    for _ in range(20):
        st = world.step(rng.uniform(-0.3, 0.3, (3, 2)), rng.uniform(-0.3, 0.3, (3, 2)))
    kin = world.model.kinematics(st.axle_pos, st.heading, st.arm_angles, st.joint_vel)
    np.testing.assert_allclose(kin.ee_pos, st.ee_pos, atol=1e-9)
    np.testing.assert_allclose(kin.base_pos, st.base_pos, atol=1e-9)
    np.testing.assert_allclose(kin.ee_vel, st.ee_vel, atol=1e-9)
    np.testing.assert_allclose(kin.base_vel, st.base_vel, atol=1e-9)
    assert st.arm_angles.shape == (3, 2) and st.joint_vel.shape == (3, 4)
    assert not st.singular.any()
    np.testing.assert_array_equal(st.torque_clipped, 0.0)


def test_closed_form_arm_rates_equal_the_nominal_model():
    cfg = WorldConfig()
    rng = np.random.default_rng(9)
    v = rng.normal(0, 0.3, (3, 2))
    world = IdealWorld(cfg, make_init(pose=(1, 2, 0.5), ee_vel=v + 0.1, base_vel=v))
    for _ in range(30):
        u = rng.normal(0, 0.3, (3, 2))
        st = world.step(u + rng.normal(0, 0.1, (3, 2)), u)
        kin = world.model.kinematics(st.axle_pos, st.heading, st.arm_angles, np.zeros((3, 4)))
        ref = world.model.joint_velocities(kin, st.ee_vel, st.base_vel)
        np.testing.assert_allclose(st.joint_vel, ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(
            st.singular, kin.manipulability < cfg.robot.singularity_threshold
        )


def test_three_link_arm_uses_the_nominal_model():
    from nmm_envs.sim.robot import RobotParams

    rp = RobotParams(
        link_lengths=(0.25, 0.15, 0.4), link_masses=(1.5, 1.0, 0.5), arm_torque_limits=(40, 25, 10)
    )
    cfg = WorldConfig(robot=rp)
    world = IdealWorld(cfg, make_init())
    u = np.full((3, 2), 0.2)
    for _ in range(10):
        st = world.step(u, u)
    assert st.arm_angles.shape == (3, 3) and st.joint_vel.shape == (3, 5)
    kin = world.model.kinematics(st.axle_pos, st.heading, st.arm_angles, st.joint_vel)
    np.testing.assert_allclose(kin.ee_pos, st.ee_pos, atol=1e-9)
    np.testing.assert_allclose(kin.ee_vel, st.ee_vel, atol=1e-9)
    np.testing.assert_allclose(kin.base_vel, st.base_vel, atol=1e-9)


def test_ee_leaving_the_reach_is_flagged_singular():
    cfg = WorldConfig()
    world = IdealWorld(cfg, make_init())
    assert not world.state().singular.any()
    # push EE 1 along +x, away from its base (0.5 m behind it at -x)
    u_t = np.zeros((3, 2))
    u_t[1] = (2.0, 0.0)
    flagged = None
    for k in range(30):
        st = world.step(u_t, np.zeros((3, 2)))
        dist = np.linalg.norm(st.ee_pos - st.base_pos, axis=1)
        if st.singular[1] and flagged is None:
            flagged = k
            assert dist[1] > cfg.robot.reach_interval()[1] - 1e-9
        assert not st.singular[[0, 2]].any()
    assert flagged is not None
    assert world.out_of_reach[1]  # far beyond the stretched arm by now
    assert st.singular[1]


# -- object, grasp, internal force ----------------------------------------------------------
def test_object_pose_follows_a_rigidly_moving_formation():
    cfg = WorldConfig()
    T = cfg.control_period
    rate = np.array([0.2, 0.1, 0.3])
    pose0 = np.array([0.7, -0.4, 2.0])
    c0, s0_ = math.cos(pose0[2]), math.sin(pose0[2])

    def twist_vel(pose, local):
        r = transform_points(pose, local) - pose[:2]
        return rate[:2] + rate[2] * np.stack([-r[:, 1], r[:, 0]], axis=1)

    base_local = GP + BASE_OFFSET
    init = TeamInit(
        transform_points(pose0, GP), transform_points(pose0, base_local), HEADING + pose0[2],
        ee_vel=twist_vel(pose0, GP), base_vel=twist_vel(pose0, base_local),
    )
    world = IdealWorld(cfg, init)
    st = world.state()
    np.testing.assert_allclose(st.object_pose, pose0, atol=1e-12)
    np.testing.assert_allclose(world.placement.object_pose, pose0, atol=1e-12)
    np.testing.assert_allclose(st.object_vel, rate, atol=1e-12)
    np.testing.assert_allclose(st.internal_force, 0.0, atol=1e-8)
    assert (c0, s0_) != (1.0, 0.0)
    for k in range(1, 61):
        target = pose0 + rate * k * T
        # dead-beat commands that land every point exactly on the rigid formation
        u_t = 2 * (transform_points(target, GP) - st.ee_pos - st.ee_vel * T) / T**2
        u_n = 2 * (transform_points(target, base_local) - st.base_pos - st.base_vel * T) / T**2
        st = world.step(u_t, u_n)
        assert st.grasp_intact
        np.testing.assert_allclose(st.object_pose[:2], target[:2], atol=1e-9)
        assert abs(wrap(st.object_pose[2] - target[2])) < 1e-9
        np.testing.assert_allclose(st.internal_force, 0.0, atol=1e-5)
        np.testing.assert_allclose(st.object_vel, rate, atol=0.02)
        np.testing.assert_allclose(st.grasp_force[:, 2], -cfg.obj.mass * 9.81 / 3)


def test_grasp_does_not_break_by_default():
    world = IdealWorld(WorldConfig(grasp_force_limit=1.0), make_init())
    u = np.zeros((3, 2))
    u[0] = (0.0, 1.0)
    for _ in range(10):
        st = world.step(u, u)
    assert st.grasp_intact
    assert st.peak_internal_force > 1.0


def test_internal_force_grows_and_the_grasp_breaks_when_ees_are_pulled_apart():
    cfg = WorldConfig(ideal_grasp_breaks=True)
    world = IdealWorld(cfg, make_init())
    st = world.state()
    np.testing.assert_allclose(st.internal_force, 0.0, atol=1e-9)
    u = np.zeros((3, 2))
    u[0] = (0.0, 1.0)  # EE 0 (and its base, to keep the arm in reach) moves away
    seen_nonzero = False
    history = []
    for _ in range(40):
        st = world.step(u, u)
        history.append(st)
        if not st.grasp_intact:
            break
        fit = fit_rigid_2d(GP, st.ee_pos)
        expected = cfg.grasp_stiffness * (transform_points(fit, GP) - st.ee_pos)
        np.testing.assert_allclose(st.grasp_force[:, :2], expected, atol=1e-9)
        np.testing.assert_allclose(st.internal_force, expected - expected.mean(axis=0), atol=1e-9)
        np.testing.assert_allclose(st.internal_force.sum(axis=0), 0.0, atol=1e-8)
        if st.peak_internal_force > 1.0:
            seen_nonzero = True
        assert np.linalg.norm(st.grasp_force, axis=1).max() <= cfg.grasp_force_limit
    assert seen_nonzero
    assert not st.grasp_intact
    assert np.linalg.norm(world.break_force, axis=1).max() > cfg.grasp_force_limit
    np.testing.assert_array_equal(st.grasp_force, 0.0)
    np.testing.assert_array_equal(st.internal_force, 0.0)
    frozen = st.object_pose.copy()
    # dropped at the pose of the last fit (the one whose forces broke the grasp)
    np.testing.assert_allclose(frozen, fit_rigid_2d(GP, st.ee_pos), atol=1e-12)
    assert np.linalg.norm(frozen - history[-2].object_pose) > 0
    # the break is permanent, the object stays where it was dropped
    for _ in range(10):
        st = world.step(-u, -u)
        assert not st.grasp_intact
        np.testing.assert_array_equal(st.object_pose, frozen)
        np.testing.assert_array_equal(st.object_vel, 0.0)


def test_anchor_grasps_at_start_removes_the_initial_internal_force():
    cfg = WorldConfig()
    init = make_init()
    ee = init.ee_pos + np.array([[0.05, 0.02], [-0.03, 0.0], [0.0, -0.06]])
    off_init = TeamInit(ee, init.base_pos, init.heading)
    plain = IdealWorld(cfg, off_init)
    assert plain.state().peak_internal_force > 10.0
    np.testing.assert_array_equal(plain.placement.ee_pos, ee)  # the EEs start where asked
    anchored = IdealWorld(cfg, off_init, anchor_grasps_at_start=True)
    st = anchored.state()
    np.testing.assert_allclose(st.internal_force, 0.0, atol=1e-8)
    np.testing.assert_allclose(st.object_pose, plain.placement.object_pose, atol=1e-12)


# -- contacts -------------------------------------------------------------------------------
def _translating_team(obstacles, steps=80, speed=0.5):
    cfg = WorldConfig(obstacles=tuple(obstacles))
    vel = np.tile([speed, 0.0], (3, 1))
    init = make_init(ee_vel=vel, base_vel=vel, heading=np.zeros(3))
    world = IdealWorld(cfg, init)
    zero = np.zeros((3, 2))
    return cfg, world, [world.step(zero, zero) for _ in range(steps)]


def test_no_contacts_without_obstacles():
    _, _, states = _translating_team([])
    assert not any(st.contacts.any for st in states)


def test_base_driven_into_a_low_box_touches_only_with_its_base():
    box = BoxObstacle((2.5, 1.0), (0.2, 0.2), height=0.2)  # below the arm plane
    cfg, world, states = _translating_team([box])
    fp_c, fp_h = base_footprint(cfg.robot)
    d = cfg.robot.lookahead
    touched = False
    for st in states:
        xb = st.base_pos[0, 0]
        front, back = xb - d + fp_c[0] + fp_h[0], xb - d + fp_c[0] - fp_h[0]
        if abs(front - 2.3) < 1e-6 or abs(back - 2.7) < 1e-6:
            continue
        expected = front > 2.3 and back < 2.7
        assert st.contacts.base_obstacle[0] == expected, st.time
        touched |= expected
        assert not st.contacts.base_obstacle[1:].any()
        assert not st.contacts.arm_obstacle.any() and not st.contacts.object_obstacle
        assert not st.contacts.base_base.any()
    assert touched
    np.testing.assert_array_equal(world.state().heading, 0.0)


def test_tall_box_is_hit_by_the_object_then_the_arm_then_the_base():
    box = BoxObstacle((2.0, 0.0), (0.1, 0.1))
    cfg, _, states = _translating_team([box], steps=80)
    first = {}
    for st in states:
        x = st.ee_pos[0, 0] - GP[0, 0]  # translation of the team
        for name, flag in (("object", st.contacts.object_obstacle),
                           ("arm", st.contacts.arm_obstacle[1]),
                           ("base", st.contacts.base_obstacle[1])):
            if flag and name not in first:
                first[name] = x
        assert not st.contacts.arm_obstacle[[0, 2]].any()
    he = cfg.obj.box_half_extents
    front = cfg.obj.box_center[0] + he[0]
    assert first["object"] == pytest.approx(1.9 - front, abs=0.051)
    assert first["arm"] == pytest.approx(1.9 - (GP[1, 0] + cfg.robot.ee_radius), abs=0.051)
    fp_c, fp_h = base_footprint(cfg.robot)
    base_front = GP[1, 0] - 0.5 - cfg.robot.lookahead + fp_c[0] + fp_h[0]
    assert first["base"] == pytest.approx(1.9 - base_front, abs=0.051)


def test_bases_touching_each_other():
    ee = GP.copy()
    base = np.array([[0.8, 0.15], [-1.08, 0.0], [0.8, -0.15]])
    world = IdealWorld(WorldConfig(), TeamInit(ee, base, [math.pi, 0.0, math.pi]))
    np.testing.assert_array_equal(world.state().contacts.base_base, [True, False, True])
    far = np.array([[0.8, 0.6], [-1.08, 0.0], [0.8, -0.6]])
    world = IdealWorld(WorldConfig(), TeamInit(ee, far, [math.pi, 0.0, math.pi]))
    assert not world.state().contacts.base_base.any()


# -- geometry -------------------------------------------------------------------------------
def _polygons_overlap_bruteforce(p, q) -> bool:
    """Convex quads overlap iff a vertex lies strictly inside the other or edges cross."""

    def inside(pt, poly):
        e = np.roll(poly, -1, axis=0) - poly
        r = pt - poly
        return np.all(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0] > 0)

    def cross(a, b, c, d):
        def orient(p1, p2, p3):
            return (p2[0] - p1[0]) * (p3[1] - p1[1]) - (p2[1] - p1[1]) * (p3[0] - p1[0])

        return orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0

    if any(inside(v, q) for v in p) or any(inside(v, p) for v in q):
        return True
    edges = [(i, j) for i in range(4) for j in range(4)]
    return any(cross(p[i], p[(i + 1) % 4], q[j], q[(j + 1) % 4]) for i, j in edges)


def test_rects_overlap_agrees_with_a_bruteforce_polygon_test():
    rng = np.random.default_rng(6)
    n = 400
    c1, c2 = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 2))
    h1, h2 = rng.uniform(0.05, 0.6, (n, 2)), rng.uniform(0.05, 0.6, (n, 2))
    y1, y2 = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    got = rects_overlap(c1, h1, y1, c2, h2, y2)
    p, q = rect_corners(c1, h1, y1), rect_corners(c2, h2, y2)
    ref = np.array([_polygons_overlap_bruteforce(p[i], q[i]) for i in range(n)])
    assert got.shape == (n,)
    np.testing.assert_array_equal(got, ref)
    assert 50 < ref.sum() < n - 50
    # broadcasting: all pairs at once
    pairs = rects_overlap(c1[:20, None], h1[:20, None], y1[:20, None], c2[None, :30],
                          h2[None, :30], y2[None, :30])
    assert pairs.shape == (20, 30)
    assert pairs[3, 7] == _polygons_overlap_bruteforce(p[3], q[7])
    # touching is not an overlap
    assert not rects_overlap([0, 0], [1, 1], 0.0, [2, 0], [1, 1], 0.0)


def test_segment_rect_distance_against_dense_sampling():
    rng = np.random.default_rng(7)
    n = 200
    a, b = rng.uniform(-2, 2, (n, 2)), rng.uniform(-2, 2, (n, 2))
    b[:10] = a[:10]  # degenerate segments (discs)
    c, h, yaw = rng.uniform(-1, 1, (n, 2)), rng.uniform(0.1, 0.8, (n, 2)), rng.uniform(-3, 3, n)
    got = segment_rect_distance(a, b, c, h, yaw)
    t = np.linspace(0, 1, 4001)[:, None, None]
    samples = a + t * (b - a)  # (m, n, 2)
    ref = point_rect_distance(samples, c, h, yaw).min(axis=0)
    # sampling overestimates by at most half the sample spacing
    spacing = np.linalg.norm(b - a, axis=1) / 4000
    assert np.all(got <= ref + 1e-12)
    assert np.all(ref - got <= spacing + 1e-12)
    assert (got == 0).sum() > 10
    r = rng.uniform(0.0, 0.3, n)
    np.testing.assert_array_equal(capsules_overlap_rects(a, b, r, c, h, yaw), got < r)


def test_base_footprint_covers_chassis_wheels_and_caster():
    cfg = WorldConfig()
    rp = cfg.robot
    c, h = base_footprint(rp)
    hx, hy, _ = rp.chassis_half_extents
    lo, hi = c - h, c + h
    assert lo[0] <= rp.chassis_com_x - hx and hi[0] >= rp.chassis_com_x + hx
    assert lo[0] <= -rp.wheel_radius
    assert hi[0] >= max(rp.wheel_radius, rp.caster_x + rp.caster_radius)
    wheel_out = rp.half_track + rp.wheel_width / 2
    assert hi[1] >= wheel_out and lo[1] <= -wheel_out
    np.testing.assert_allclose(c, [0.12, 0.0])
    np.testing.assert_allclose(h, [0.28, 0.22])


# -- interface ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.full((3, 2), np.nan), "NaN or inf"),
        (np.array([[0, 0], [np.inf, 0], [0, 0]]), r"NaN or inf for robot\(s\) \[1\]"),
        (np.zeros((2, 2)), "shape"),
        (np.zeros(6), "shape"),
        ({0: [0, 0], 1: [0, 0], 2: [0, 0], 7: [0, 0]}, "unknown robot"),
        ({0: [0, 0], 2: [0, 0]}, r"no command for robot\(s\) \[1\]"),
        ({0: [0, 0], 1: [0, 0, 0], 2: [0, 0]}, "shape"),
        ("fast", "numeric"),
    ],
)
def test_bad_commands_raise_value_error(bad, match):
    world = IdealWorld(WorldConfig(), make_init())
    ok = np.zeros((3, 2))
    with pytest.raises(ValueError, match=match):
        world.step(bad, ok)
    with pytest.raises(ValueError, match="u_null"):
        world.step(ok, bad)
    assert world.time == 0.0  # nothing was advanced


def test_dict_commands_are_accepted():
    a, b = IdealWorld(WorldConfig(), make_init()), IdealWorld(WorldConfig(), make_init())
    u = np.array([[0.1, 0.2], [0.3, -0.1], [0.0, 0.5]])
    sa = a.step(u, u)
    sb = b.step({i: u[i] for i in (2, 0, 1)}, u)
    np.testing.assert_array_equal(sa.ee_pos, sb.ee_pos)


def test_close_is_idempotent_and_stepping_a_closed_world_raises():
    world = IdealWorld(WorldConfig(), make_init())
    world.step(np.zeros((3, 2)), np.zeros((3, 2)))
    world.close()
    world.close()
    assert world.closed
    with pytest.raises(RuntimeError, match="closed"):
        world.step(np.zeros((3, 2)), np.zeros((3, 2)))
    with IdealWorld(WorldConfig(), make_init()) as w2:
        w2.step(np.zeros((3, 2)), np.zeros((3, 2)))
    assert w2.closed


def test_wrong_team_size_and_out_of_reach_start():
    with pytest.raises(ValueError, match="grasp points"):
        IdealWorld(WorldConfig(), TeamInit(np.zeros((2, 2)), np.ones((2, 2)), np.zeros(2)))
    init = make_init()
    base = init.base_pos.copy()
    base[1] = (-2.0, 0.0)  # 1.42 m from its EE
    with pytest.warns(UserWarning, match="reach"):
        world = IdealWorld(WorldConfig(), TeamInit(init.ee_pos, base, init.heading))
    assert world.placement.adjustments
    dist = np.linalg.norm(world.state().ee_pos - world.state().base_pos, axis=1)
    assert dist[1] <= WorldConfig().robot.reach_interval()[1]


def test_state_shapes():
    world = IdealWorld(WorldConfig(), make_init())
    st = world.state()
    assert st.time == 0.0 and st.grasp_intact
    for name, shape in (("ee_pos", (3, 2)), ("heading", (3,)), ("object_pose", (3,)),
                        ("grasp_force", (3, 3)), ("internal_force", (3, 2)),
                        ("torque_clipped", (3,)), ("singular", (3,))):
        assert getattr(st, name).shape == shape, name
    rng = np.random.default_rng(8)
    for u in rng.uniform(-0.2, 0.2, (20, 3, 2)):
        st = world.step(u, u)
    assert st.time == pytest.approx(20 * world.config.control_period)


@pytest.mark.filterwarnings("ignore:initial state adjusted")
def test_partial_resets_place_each_start_state_as_a_fresh_world_does(team_config, team_init):
    """Resetting envs with the start state of the last reset again (a fixed scenario) reuses
    its placement; any other start state is placed anew: the reset rows equal a fresh world's
    (one base out of reach, so the placement moves it)."""
    from nmm_envs.sim.heading import heading_direction
    from nmm_envs.sim.ideal_world import BatchIdealWorld

    far = TeamInit(ee_pos=team_init.ee_pos, base_pos=team_init.base_pos + [[0.0, 0.9], [0, 0],
                                                                            [0, 0]],
                   heading=team_init.heading)
    w = BatchIdealWorld([team_config] * 3, [team_init] * 3)
    u = np.full((3, 3, 2), 0.2)
    for init in (team_init, team_init, far, far, team_init):
        w.step(u, u)
        s = w.reset_envs([1], [team_config], [init])
        fresh = BatchIdealWorld([team_config], [init]).state()
        for f in ("ee_pos", "base_pos", "heading", "heading_dir", "object_pose", "arm_angles"):
            np.testing.assert_array_equal(getattr(s, f)[1], getattr(fresh, f)[0], err_msg=f)
        assert bool(w.placements[1].adjustments) == (init is far)
        np.testing.assert_array_equal(s.heading_dir, heading_direction(s.heading))  # every row
    placed = w.placements[1]
    w.reset_envs([1], [team_config], [team_init])
    assert w.placements[1] is placed  # the same start state: placed once


@pytest.mark.parametrize("anchor", [False, True])
def test_an_env_restarted_alone_reads_out_as_a_fresh_world(anchor, team_config, team_init):
    """A fixed start's read-out is made once, at the first restart of one env alone, and kept:
    every field of a restarted env (one env, again, and two at once) equals a fresh world's
    start, bitwise (a box touches robot 0's base there: the contacts are part of it); the other
    envs' rows and the states handed out before stay as they were."""
    from dataclasses import fields, replace

    from nmm_envs.sim.ideal_world import BatchIdealWorld

    box = BoxObstacle(tuple(team_init.base_pos[0]), (0.1, 0.1), height=0.2)
    cfg = replace(team_config, obstacles=(box,))
    w = BatchIdealWorld([cfg] * 4, [team_init] * 4, anchor_grasps_at_start=anchor)
    start = BatchIdealWorld([cfg], [team_init], anchor_grasps_at_start=anchor).state()
    assert start.contacts.base_obstacle[0, 0]
    rng = np.random.default_rng(4)

    def values(s, b):
        out = {f.name: getattr(s, f.name)[b] for f in fields(s) if f.name != "contacts"}
        out.update({f.name: getattr(s.contacts, f.name)[b] for f in fields(s.contacts)})
        return out

    for index in ([2], [2], [0], [1, 3], [3]):
        s0 = w.step(*rng.uniform(-0.4, 0.4, (2, 4, 3, 2)))
        kept = {b: {k: v.copy() for k, v in values(s0, b).items()} for b in range(4)}
        s = w.reset_envs(index, [cfg] * len(index), [team_init] * len(index))
        assert w._last_start.readout is not None  # (kept from the first: read from here on)
        for b in range(4):
            want = values(start, 0) if b in index else kept[b]
            for name, got in values(s, b).items():
                np.testing.assert_array_equal(got, want[name], err_msg=f"{name}, env {b}")
            for name, got in values(s0, b).items():  # (handed out: unchanged)
                np.testing.assert_array_equal(got, kept[b][name], err_msg=f"{name}, env {b}")


def test_a_kept_placement_cannot_be_changed(team_config, team_init):
    """A world starts every episode of a fixed start state from the placement it kept: the
    placement's arrays are read-only (also after pickling), its adjustments a tuple, so no
    caller can change where later episodes start."""
    import pickle

    from nmm_envs.sim.ideal_world import BatchIdealWorld

    w = BatchIdealWorld([team_config] * 2, [team_init] * 2)
    first = w.state().ee_pos.copy()
    pl = w.placements[0]
    for p in (pl, pickle.loads(pickle.dumps(pl))):
        for name in ("ee_pos", "base_pos", "heading", "ee_vel", "base_vel", "object_pose"):
            with pytest.raises(ValueError, match="read-only"):
                getattr(p, name)[0] = 1.0
        assert isinstance(p.adjustments, tuple)
        with pytest.raises(AttributeError):
            p.ee_pos = np.zeros((3, 2))
    u = np.full((2, 3, 2), 0.3)
    w.step(u, u)
    np.testing.assert_array_equal(w.reset_envs([0, 1], [team_config] * 2,
                                               [team_init] * 2).ee_pos, first)


def test_unchecked_step_is_the_step(team_config, team_init):
    """``step_unchecked`` (the env core's, for commands it has validated) gives the states
    ``step`` gives for the same commands; ``step`` names what is wrong with bad ones."""
    from nmm_envs.sim.ideal_world import BatchIdealWorld

    worlds = [BatchIdealWorld([team_config] * 2, [team_init] * 2) for _ in range(2)]
    rng = np.random.default_rng(3)
    for _ in range(15):
        ut, un = rng.uniform(-0.5, 0.5, (2, 2, 3, 2))
        a, b = worlds[0].step(ut, un), worlds[1].step_unchecked(ut, un)
        for f in ("ee_pos", "ee_vel", "base_pos", "base_vel", "heading", "object_pose",
                  "grasp_force", "internal_force", "arm_angles"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    bad = np.zeros((2, 3, 2))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="u_null contains NaN or inf in env 1, robot 2"):
        worlds[0].step(np.zeros((2, 3, 2)), bad)
    with pytest.raises(ValueError, match=r"u_task must have shape \(2, 3, 2\)"):
        worlds[0].step(np.zeros((3, 2)), bad)
    for w in worlds:
        w.close()
        for step in (w.step, w.step_unchecked):
            with pytest.raises(RuntimeError, match="closed BatchIdealWorld"):
                step(ut, un)


@pytest.mark.parametrize("anchor", [False, True])
def test_a_reset_with_another_config_rebuilds_what_the_config_decides(anchor, team_init):
    """A reset keeps what an env's config alone decides (object, grasp points, obstacles)
    only where the env restarts with the same config: an env restarted with another one, and
    then with the first again, steps exactly as a fresh world of that config (contacts with its
    obstacles, object read-out, grasp forces)."""
    from nmm_envs.sim.config import ObjectParams
    from nmm_envs.sim.ideal_world import BatchIdealWorld

    low = BoxObstacle((2.5, 1.0), (0.2, 0.2), height=0.2)  # in robot 0's base's way
    tall = BoxObstacle((2.5, -1.0), (0.2, 0.2), height=1.5)  # in robot 2's
    gp = team_init.ee_pos - team_init.ee_pos.mean(axis=0)  # the fixtures' grasp triangle
    cfgs = [WorldConfig(obj=ObjectParams(gp, mass=2.0), obstacles=(low,)),
            WorldConfig(obj=ObjectParams(1.05 * gp, mass=3.0), obstacles=(tall,))]
    init = team_init  # EEs around (1, 0), bases 0.5 m out: robot 0's at y = 1, robot 2's at -1
    w = BatchIdealWorld([cfgs[0]] * 3, [init] * 3, anchor_grasps_at_start=anchor)
    u = np.zeros((3, 3, 2))
    u[..., 0] = 0.5  # the whole team accelerates along +x into the boxes
    touched = set()
    for k in (0, 1, 1, 0):
        for _ in range(3):
            w.step(u, u)
        w.reset_envs([1], [cfgs[k]], [init])
        fresh = BatchIdealWorld([cfgs[k]], [init], anchor_grasps_at_start=anchor)
        np.testing.assert_array_equal(w.grasp_points[1], fresh.grasp_points[0])
        for _ in range(30):
            s, f = w.step(u, u), fresh.step(u[:1], u[:1])
            for name in ("base_pos", "heading", "object_pose", "grasp_force", "internal_force",
                         "arm_angles"):
                np.testing.assert_array_equal(getattr(s, name)[1], getattr(f, name)[0],
                                              err_msg=name)
            for name in ("base_obstacle", "arm_obstacle", "object_obstacle", "substeps"):
                np.testing.assert_array_equal(getattr(s.contacts, name)[1],
                                              getattr(f.contacts, name)[0], err_msg=name)
            touched.update((k, i) for i in np.nonzero(f.contacts.base_obstacle[0]
                                                      | f.contacts.arm_obstacle[0])[0])
    assert {(0, 0), (1, 2)} <= touched  # each config's box was met by the robot in its way


def test_envs_at_different_times_cross_the_disturbance_window_as_single_worlds():
    """A batch whose envs were started at different steps (so that only some are inside the
    disturbance window at a time, each at its own time) gives every env bitwise the states of a
    single world stepped alike: the window's integrals are those of each env's own time, and
    zero outside it (the reach check's samples included)."""
    from nmm_envs.sim.ideal_world import BatchIdealWorld

    dist = Disturbance(amplitude=(0.5, -0.2), omega=1.3, phase=0.4, t_start=0.25, t_end=0.93)
    cfg, init = WorldConfig(disturbance=dist), make_init()
    B, starts = 4, (0, 3, 5, 11)  # env b restarts at step starts[b]
    batch = BatchIdealWorld([cfg] * B, [init] * B)
    singles = [None] * B
    rng = np.random.default_rng(6)
    live_counts = set()
    for k in range(30):
        for b, k0 in enumerate(starts):
            if k == k0:
                batch.reset_envs([b], [cfg], [init])
                singles[b] = BatchIdealWorld([cfg], [init])
        t = batch.time
        live_counts.add(int(((t + cfg.control_period > 0.25) & (t < 0.93)).sum()))
        ut, un = rng.uniform(-0.3, 0.3, (2, B, 3, 2))
        s = batch.step(ut, un)
        for b in range(B):
            if singles[b] is None:
                continue
            one = singles[b].step(ut[b : b + 1], un[b : b + 1])
            for name in ("ee_pos", "ee_vel", "base_pos", "base_vel", "heading", "singular"):
                np.testing.assert_array_equal(getattr(s, name)[b], getattr(one, name)[0],
                                              err_msg=f"{name}, env {b}, step {k}")
    assert {1, 2, 3} <= live_counts  # some envs inside the window, others not
