"""The ideal world's compiled loops against plain reference formulas.

The vectorised heading against the scalar Magnus recursion, the fused two-link read-out against
the numpy read-out (rigid fit, grasp forces, ...), the compiled contacts against a direct
evaluation without broad phase, and the compiled geometry / rigid-fit / inverse-kinematics
routines against their former numpy formulas.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import replace

import numpy as np
import pytest

from nmm_envs.sim import readout_kernel
from nmm_envs.sim.config import BoxObstacle, ObjectParams, TeamInit, WorldConfig
from nmm_envs.sim.geometry2d import (
    capsules_overlap_rects,
    point_rect_distance,
    rect_gap,
    rect_gaps,
    rects_overlap,
    segment_rect_distance,
)
from nmm_envs.sim.heading import (
    heading_direction,
    heading_step,
    heading_step_with_direction,
    wrap_angles,
)
from nmm_envs.sim.ideal_contacts import batch_contacts
from nmm_envs.sim.ideal_world import BatchIdealWorld
from nmm_envs.sim.rigid_fit import fit_rigid_2d, rigid_velocity_2d, transform_points
from nmm_envs.sim.robot import RobotParams
from nmm_envs.sim.two_link import inverse_kinematics

pytestmark = pytest.mark.filterwarnings("ignore:initial state adjusted")

GP = np.array([[0.3, 0.5], [-0.58, 0.0], [0.3, -0.5]])


# -- references ------------------------------------------------------------------------------
def heading_reference(p, v, u, duration, d, S):
    """The fourth-order Magnus recursion of one robot in complex arithmetic (plain Python)."""
    h = duration / S
    k, kc = h / (2.0 * d), h**3 / (24.0 * d * d)
    kappa = kc * (u[1] * v[0] - u[0] * v[1])
    slow = (duration / d) * (math.hypot(*v) + math.hypot(*u) * duration) < 6.0
    pa, pb = 1.0 + 0.0j, 0.0j
    for j in range(S):
        tm = (j + 0.5) * h
        beta = complex(k * (v[0] + tm * u[0]), k * (v[1] + tm * u[1]))
        s2 = beta.real**2 + beta.imag**2 - kappa**2
        r = cmath.sqrt(s2)
        c, g = (cmath.cosh(r).real, (cmath.sinh(r) / r).real) if s2 != 0 else (1.0, 1.0)
        a, b = complex(c, g * kappa), g * beta
        if slow:
            pa, pb = a * pa + b * pb.conjugate(), a * pb + b * pa.conjugate()
        else:
            q = a + b * cmath.exp(-1j * p)
            p = p + 2.0 * math.atan2(q.imag, q.real)
    if slow:
        q = pa + pb * cmath.exp(-1j * p)
        p = p + 2.0 * math.atan2(q.imag, q.real)
    return p


def ik_reference(x, y, l1, l2, elbow):
    cos_q2 = np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
    q2 = elbow * np.arccos(cos_q2)
    q1 = np.arctan2(y, x) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    return np.arctan2(np.sin(q1), np.cos(q1)), q2


def fit_reference(local, world):
    cl, cw = local.mean(axis=-2), world.mean(axis=-2)
    a, b = local - cl[..., None, :], world - cw[..., None, :]
    yaw = np.arctan2(np.sum(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], axis=-1),
                     np.sum(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1], axis=-1))
    if local.shape[-2] == 1:
        yaw = np.zeros_like(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([cw[..., 0] - (c * cl[..., 0] - s * cl[..., 1]),
                     cw[..., 1] - (s * cl[..., 0] + c * cl[..., 1]), yaw], axis=-1)


def transform_reference(pose, local):
    c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])
    return np.stack([c * local[..., 0] - s * local[..., 1] + pose[..., 0:1],
                     s * local[..., 0] + c * local[..., 1] + pose[..., 1:2]], axis=-1)


def twist_reference(pose, local, vel):
    r = transform_reference(pose, local) - pose[..., None, :2]
    rm, vm = r.mean(axis=-2), vel.mean(axis=-2)
    rc, vc = r - rm[..., None, :], vel - vm[..., None, :]
    omega = (np.sum(rc[..., 0] * vc[..., 1] - rc[..., 1] * vc[..., 0], axis=-1)
             / np.sum(rc[..., 0] ** 2 + rc[..., 1] ** 2, axis=-1))
    return np.stack([vm[..., 0] + omega * rm[..., 1], vm[..., 1] - omega * rm[..., 0], omega], -1)


def to_local(p, c, yaw):
    rel = p - c
    cs, sn = np.cos(yaw), np.sin(yaw)
    return np.stack([cs * rel[..., 0] + sn * rel[..., 1], -sn * rel[..., 0] + cs * rel[..., 1]],
                    axis=-1)


def rect_gap_reference(c1, y1, h1, c2, y2, h2):
    d = c2 - c1
    axes = [np.stack([f(y) for f in fs], axis=-1) for y in (y1, y2)
            for fs in ((np.cos, np.sin), (lambda t: -np.sin(t), np.cos))]
    gaps = []
    for a in axes:
        p = [np.abs(a[..., 0] * v[..., 0] + a[..., 1] * v[..., 1]) for v in (d, *axes)]
        gaps.append(p[0] - h1[..., 0] * p[1] - h1[..., 1] * p[2] - h2[..., 0] * p[3]
                    - h2[..., 1] * p[4])
    return np.max(gaps, axis=0)


def segment_rect_reference(start, end, center, half, yaw):
    a, b = to_local(start, center, yaw), to_local(end, center, yaw)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    on_axes = np.all((lo <= half) & (hi >= -half), axis=-1)
    nx, ny = a[..., 1] - b[..., 1], b[..., 0] - a[..., 0]
    on_normal = np.abs(nx * a[..., 0] + ny * a[..., 1]) <= half[..., 0] * np.abs(nx) + half[
        ..., 1] * np.abs(ny)

    def box(p):
        q = np.maximum(np.abs(p) - half, 0.0)
        return np.hypot(q[..., 0], q[..., 1])

    def seg(p):
        ab, ap = b - a, p - a
        den = ab[..., 0] ** 2 + ab[..., 1] ** 2
        num = ap[..., 0] * ab[..., 0] + ap[..., 1] * ab[..., 1]
        t = np.clip(np.divide(num, den, out=np.zeros(num.shape), where=den > 0), 0.0, 1.0)
        diff = ap - t[..., None] * ab
        return np.hypot(diff[..., 0], diff[..., 1])

    corners = [np.stack([sx * half[..., 0], sy * half[..., 1]], axis=-1)
               for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    d = np.minimum(box(a), box(b))
    for q in corners:
        d = np.minimum(d, seg(q))
    return np.where(on_axes & on_normal, 0.0, d)


# -- heading ---------------------------------------------------------------------------------
@pytest.mark.parametrize("scale", [0.02, 0.3, 3.0, 12.0, 60.0])
def test_vectorised_heading_equals_the_scalar_recursion(scale):
    """Slow bases (vectorised, Taylor), fast ones (closed-form cosh/cos branch, |s2| large)
    and very fast ones (sub-steps applied one by one), in blocks of uneven size."""
    rng = np.random.default_rng(int(scale * 100))
    N = 600  # more than two blocks of the vectorised loop, not a multiple of the vector width
    phi = rng.uniform(-4, 4, N)
    v = rng.normal(0, scale, (N, 2)) * rng.uniform(0, 1, (N, 1))
    u = rng.normal(0, scale, (N, 2)) * rng.uniform(0, 1, (N, 1))
    v[:5] = 0.0  # standing bases, and a pure acceleration
    u[:3] = 0.0
    for duration, d, S in ((0.1, 0.25, 24), (0.05, 0.4, 7), (0.2, 0.15, 1)):
        got = heading_step(phi, v, u, duration, d, S)
        ref = np.array([heading_reference(phi[i], v[i], u[i], duration, d, S) for i in range(N)])
        # rounding only (fused multiply-adds; fast bases turn by radians in one sub-step)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(heading_step(phi, v, u, duration, d, S, wrap=True),
                                      wrap_angles(got))
        if scale <= 0.02:
            np.testing.assert_array_equal(got[:3], phi[:3])  # no motion, no turn


@pytest.mark.parametrize("scale", [0.3, 60.0])
def test_heading_with_kept_direction_equals_the_heading_step(scale):
    """A world that keeps cos / sin of its headings gets the same headings, and the cos / sin
    of the new ones exactly as computed from them (slow bases and the scalar path)."""
    rng = np.random.default_rng(7)
    N = 300
    phi = wrap_angles(rng.uniform(-4, 4, N))
    v, u = rng.normal(0, scale, (N, 2)), rng.normal(0, scale, (N, 2))
    got, direction = heading_step_with_direction(phi, heading_direction(phi), v, u, 0.1, 0.25, 24)
    np.testing.assert_array_equal(got, heading_step(phi, v, u, 0.1, 0.25, 24, wrap=True))
    np.testing.assert_array_equal(direction, heading_direction(got))
    np.testing.assert_array_equal(direction[:, 0], [math.cos(x) for x in got])
    np.testing.assert_array_equal(direction[:, 1], [math.sin(x) for x in got])
    with pytest.raises(ValueError, match="direction must have shape"):
        heading_step_with_direction(phi, np.zeros((N, 3)), v, u, 0.1, 0.25, 24)


def test_ideal_world_keeps_the_direction_of_its_headings():
    w, rng = _world(B=6)
    for t in range(40):
        st = w.step(rng.normal(0, 2, (6, 3, 2)), rng.normal(0, 2, (6, 3, 2)))
        if t == 20:
            ee = GP + rng.normal(0, 0.02, (3, 2))
            init = TeamInit(ee, ee + 0.5 * np.array([[0, 1], [-1, 0], [0, -1.0]]),
                            np.array([3.5, -7.0, 0.2]))  # headings outside (-pi, pi] too
            st = w.reset_envs([1, 4], [w.config] * 2, [init] * 2)
    np.testing.assert_array_equal(st.heading_dir, heading_direction(st.heading))
    assert st.env(0).heading.shape == (3,)  # the single-env read-out has no such field


def test_heading_of_a_single_robot_and_of_none():
    out = heading_step([0.3], [[0.2, -0.1]], [[1.0, 0.5]], 0.1, 0.25, 24)
    assert out.shape == (1,)
    assert out[0] == pytest.approx(heading_reference(0.3, (0.2, -0.1), (1.0, 0.5), 0.1, 0.25, 24),
                                   abs=1e-13)
    none = heading_step(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), 0.1, 0.25, 24)
    assert none.shape == (0,)


def test_wrap_angles_matches_the_floor_modulo_formula():
    pi = math.pi
    a = np.concatenate([np.random.default_rng(0).uniform(-40, 40, 2000),
                        [pi, -pi, 3 * pi, -3 * pi, 2 * pi, 0.0, -0.0, np.nextafter(pi, 4),
                         np.nextafter(-pi, -4), 1e6]])
    ref = np.where((a > -pi) & (a <= pi), a, pi - np.mod(pi - a, 2 * pi))
    got = wrap_angles(a)
    np.testing.assert_array_equal(got, ref)
    assert np.all(np.abs(got) <= pi)  # (the formula can round to -pi)
    assert wrap_angles(a.reshape(30, -1)).shape == (30, a.size // 30)


# -- two-link inverse kinematics, rigid fit, geometry ----------------------------------------
@pytest.mark.parametrize("elbow", [1.0, -1.0])
def test_inverse_kinematics_equals_the_closed_form(elbow):
    rng = np.random.default_rng(1)
    l1, l2 = 0.45, 0.35
    x, y = rng.uniform(-1.0, 1.0, (2, 50, 40))  # in reach, beyond it and folded inside it
    q1, q2 = inverse_kinematics(x, y, l1, l2, elbow)
    r1, r2 = ik_reference(x, y, l1, l2, elbow)
    assert q1.shape == x.shape
    np.testing.assert_allclose(q2, r2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (q1 - r1))), 0.0, atol=1e-12)
    assert np.all((q1 > -np.pi) & (q1 <= np.pi))
    rho = np.hypot(x, y)
    inside = (rho < l1 + l2 - 1e-6) & (rho > l1 - l2 + 1e-6)
    tip_x = l1 * np.cos(q1) + l2 * np.cos(q1 + q2)
    tip_y = l1 * np.sin(q1) + l2 * np.sin(q1 + q2)
    np.testing.assert_allclose(tip_x[inside], x[inside], atol=1e-12)
    np.testing.assert_allclose(tip_y[inside], y[inside], atol=1e-12)
    # broadcasting and scalars
    a, b = inverse_kinematics(0.3, np.array([0.1, 0.2]), l1, l2, elbow)
    assert a.shape == b.shape == (2,)


@pytest.mark.parametrize("n", [1, 3, 9])
def test_rigid_fit_transform_and_twist_equal_the_numpy_formulas(n):
    rng = np.random.default_rng(n)
    local = rng.normal(0, 0.5, (4, 5, n, 2))
    world = rng.normal(0, 2.0, (4, 5, n, 2))
    vel = rng.normal(0, 1.0, (4, 5, n, 2))
    pose = fit_rigid_2d(local, world)
    assert pose.shape == (4, 5, 3)
    np.testing.assert_allclose(pose, fit_reference(local, world), rtol=0, atol=1e-13)
    np.testing.assert_allclose(transform_points(pose, local), transform_reference(pose, local),
                               rtol=0, atol=1e-13)
    if n > 1:
        np.testing.assert_allclose(rigid_velocity_2d(pose, local, vel),
                                   twist_reference(pose, local, vel), rtol=1e-12, atol=1e-12)
    else:
        np.testing.assert_array_equal(rigid_velocity_2d(pose, local, vel)[..., :2], vel[..., 0, :])
    # one body frame for a batch of point sets, and a batch of poses for one point set
    np.testing.assert_allclose(fit_rigid_2d(local[0, 0], world),
                               fit_reference(np.broadcast_to(local[0, 0], world.shape), world),
                               rtol=0, atol=1e-13)
    out = transform_points(pose[0], local[0, 0])
    assert out.shape == (5, n, 2)
    np.testing.assert_allclose(out[2], transform_reference(pose[0, 2], local[0, 0]), atol=1e-13)


def test_rigid_fit_recovers_a_rigid_motion():
    pose = np.array([0.7, -1.2, 2.5])
    world = transform_points(pose, GP)
    np.testing.assert_allclose(fit_rigid_2d(GP, world), pose, atol=1e-12)
    w = 0.4
    vel = np.array([0.3, -0.1]) + w * np.stack([-(world[:, 1] - pose[1]), world[:, 0] - pose[0]],
                                               axis=1)
    np.testing.assert_allclose(rigid_velocity_2d(pose, GP, vel), [0.3, -0.1, w], atol=1e-12)


def test_compiled_geometry_equals_the_numpy_formulas():
    rng = np.random.default_rng(4)
    n = 3000
    c1, c2 = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 2))
    h1, h2 = rng.uniform(0.05, 0.6, (n, 2)), rng.uniform(0.05, 0.6, (n, 2))
    y1, y2 = rng.uniform(-4, 4, n), rng.uniform(-4, 4, n)
    np.testing.assert_allclose(rect_gap(c1, y1, h1, c2, y2, h2),
                               rect_gap_reference(c1, y1, h1, c2, y2, h2), rtol=0, atol=1e-14)
    pairs = rect_gap(c1[:7, None], y1[:7, None], h1[:7, None], c2[None, :9], y2[None, :9],
                     h2[None, :9])
    assert pairs.shape == (7, 9)
    assert pairs[3, 5] == pytest.approx(rect_gap(c1[3], y1[3], h1[3], c2[5], y2[5], h2[5]))
    assert isinstance(rect_gap([0, 0], 0.0, [1, 1], [3, 0], 0.0, [1, 1]), float)
    # every rectangle of a set to every one of another: rect_gap's values, bitwise
    grid = rect_gaps(c1[:60].reshape(5, 12, 2), y1[:60].reshape(5, 12), h1[0], c2[:4], y2[:4],
                     h2[:4])
    np.testing.assert_array_equal(grid, rect_gap(c1[:60].reshape(5, 12, 1, 2),
                                                 y1[:60].reshape(5, 12, 1), h1[0], c2[:4], y2[:4],
                                                 h2[:4]))
    assert rect_gaps(c1[:3], y1[:3], h1[:3], np.zeros((0, 2)), [], np.zeros((0, 2))).shape == (
        3, 0)
    assert not rects_overlap([0, 0], [1, 1], 0.0, [2, 0], [1, 1], 0.0)
    a, b = rng.uniform(-2, 2, (n, 2)), rng.uniform(-2, 2, (n, 2))
    b[:20] = a[:20]
    got = segment_rect_distance(a, b, c1, h1, y1)
    np.testing.assert_allclose(got, segment_rect_reference(a, b, c1, h1, y1), rtol=0, atol=1e-14)
    assert (got == 0).sum() > 50
    np.testing.assert_array_equal(capsules_overlap_rects(a, b, 0.1, c1, h1, y1), got < 0.1)
    np.testing.assert_allclose(point_rect_distance(a, c1, h1, y1),
                               segment_rect_reference(a, a, c1, h1, y1), rtol=0, atol=1e-14)
    grid = segment_rect_distance(a[:4, None], b[:4, None], c1[None, :6], h1[None, :6],
                                 y1[None, :6])
    assert grid.shape == (4, 6)


# -- the fused read-out and the compiled contacts --------------------------------------------
def _world(robot=None, B=12, breaks=True, reach=(0.1, 0.7), seed=0):
    """A batch with obstacles of several heights, some envs without; random team states."""
    robot = RobotParams() if robot is None else robot
    rng = np.random.default_rng(seed)
    cfgs, inits = [], []
    for b in range(B):
        obstacles = tuple(BoxObstacle(tuple(rng.uniform(-1.2, 1.2, 2)),
                                      tuple(rng.uniform(0.05, 0.4, 2)), float(rng.uniform(-3, 3)),
                                      float(rng.choice([0.1, 0.3, 1.0])))
                          for _ in range(int(rng.integers(0, 6)) if b % 4 else 0))
        cfgs.append(WorldConfig(robot=robot, obstacles=obstacles, ideal_grasp_breaks=breaks,
                                reach=reach, obj=ObjectParams(GP, mass=float(rng.uniform(1, 9)))))
        ee = GP + rng.normal(0, 0.02, (3, 2))
        inits.append(TeamInit(ee, ee + 0.5 * np.array([[0, 1], [-1, 0], [0, -1.0]]),
                              np.array([-np.pi / 2, 0, np.pi / 2])))
    return BatchIdealWorld(cfgs, inits), rng


def _scramble(w, rng):
    """Random states: EEs near and far from their shoulders (in, out of and inside the reach),
    bases close together, some grasps broken with a frozen object pose."""
    B, n = w.num_envs, w.n_robots
    w._base_pos = rng.uniform(-1.0, 1.0, (B, n, 2))
    w._base_vel = rng.normal(0, 0.5, (B, n, 2))
    w._heading = rng.uniform(-np.pi, np.pi, (B, n))
    w._heading_dir = heading_direction(w._heading)
    w._ee_pos = w._base_pos + rng.uniform(-0.9, 0.9, (B, n, 2))
    w._ee_vel = rng.normal(0, 0.5, (B, n, 2))
    w._reach_flag = rng.uniform(size=(B, n)) < 0.2
    w.out_of_reach = rng.uniform(size=(B, n)) < 0.1
    w._intact = rng.uniform(size=B) < 0.6
    w._intact[:2] = (True, False)
    w._object_pose = rng.normal(0, 1, (B, 3))


def _assert_readouts_equal(got, ref, atol=1e-12):
    for key in ("axle_pos", "yaw_rate", "object_pose", "object_vel", "grasp_force",
                "internal_force", "peak_grasp_force"):
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-12, atol=atol, err_msg=key)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got["arm_angles"] - ref["arm_angles"]))),
                               0.0, atol=1e-12)
    np.testing.assert_array_equal(got["singular"], ref["singular"])
    for f in ("base_obstacle", "base_base", "arm_obstacle", "object_obstacle", "substeps"):
        np.testing.assert_array_equal(getattr(got["contacts"], f), getattr(ref["contacts"], f),
                                      err_msg=f)


@pytest.mark.parametrize("rows", [slice(None), np.array([5, 0, 11, 1, 5]), np.array([3])])
def test_fused_two_link_readout_equals_the_numpy_readout(rows):
    w, rng = _world()
    _scramble(w, rng)
    got = readout_kernel.derive(w, rows)
    ref = readout_kernel._general(w, rows)
    _assert_readouts_equal(got, ref)
    idx = np.arange(w.num_envs)[rows]
    intact = w._intact[idx]
    # the numpy formulas directly: fit, spring force, weight share, internal force, twist
    gp, x_m = w.grasp_points[idx], w._ee_pos[idx]
    pose = np.where(intact[:, None], fit_reference(gp, x_m), w._object_pose[idx])
    np.testing.assert_allclose(got["object_pose"], pose, rtol=0, atol=1e-13)
    planar = w.config.grasp_stiffness * (transform_reference(pose, gp) - x_m)
    keep = intact[:, None, None]
    np.testing.assert_allclose(got["grasp_force"][..., :2], np.where(keep, planar, 0.0),
                               rtol=0, atol=1e-9)
    weight = np.broadcast_to(-w._weight_share[idx][:, None], intact.shape + (3,))
    np.testing.assert_array_equal(got["grasp_force"][..., 2],
                                  np.where(intact[:, None], weight, 0.0))
    np.testing.assert_allclose(got["internal_force"],
                               np.where(keep, planar - planar.mean(axis=1, keepdims=True), 0.0),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        got["object_vel"],
        np.where(intact[:, None], twist_reference(pose, gp, w._ee_vel[idx]), 0.0), atol=1e-12)
    # broken grasps: frozen pose, zero forces and twist, exactly
    broken = ~intact
    assert broken.any() or len(idx) == 1
    np.testing.assert_array_equal(got["object_pose"][broken], w._object_pose[idx][broken])
    for key in ("grasp_force", "internal_force", "object_vel", "peak_grasp_force"):
        assert np.all(got[key][broken] == 0.0), key
    # joint velocities: computed when read, the model's own rates away from singularities
    assert isinstance(got["joint_vel"], readout_kernel.Lazy)
    thd = got["joint_vel"]()
    ok = ~ref["singular"]
    assert ok.sum() > 3 or len(idx) == 1
    np.testing.assert_allclose(thd[ok], ref["joint_vel"][ok], rtol=1e-7, atol=1e-7)


def _contacts_reference(w, rows, st):
    """Every test of the contact read-out done directly (no bounding-circle broad phase)."""
    idx = np.arange(w.num_envs)[rows]
    phi, x_m, x_b = w._heading[idx], w._ee_pos[idx], w._base_pos[idx]
    axle, arm, pose = st["axle_pos"], st["arm_angles"], st["object_pose"]
    R, n = phi.shape
    fc, fh = w._fp_center, w._fp_half
    ob = w.obstacles
    c, s = np.cos(phi), np.sin(phi)
    centres = np.stack([axle[..., 0] + c * fc[0] - s * fc[1], axle[..., 1] + s * fc[0] + c * fc[1]],
                       axis=-1)
    bb = rects_overlap(centres[:, :, None], fh, phi[:, :, None], centres[:, None], fh,
                       phi[:, None])
    bb[:, np.arange(n), np.arange(n)] = False
    valid = ob.valid[idx]
    oc, oh, oy = ob.centre[idx], ob.half[idx], ob.yaw[idx]
    bo = rects_overlap(centres[:, :, None], fh, phi[:, :, None], oc[:, None], oh[:, None],
                       oy[:, None]) & valid[:, None]
    psi = phi[..., None] + np.cumsum(arm, axis=-1)
    steps = w._link_lengths[:, None] * np.stack([np.cos(psi), np.sin(psi)], axis=-1)
    joints = np.concatenate([x_b[:, :, None], x_b[:, :, None] + np.cumsum(steps, axis=2)], 2)
    starts = np.concatenate([joints[:, :, :-1], x_m[:, :, None]], axis=2)
    ends = np.concatenate([joints[:, :, 1:], x_m[:, :, None]], axis=2)
    hit = capsules_overlap_rects(starts[..., None, :], ends[..., None, :], w._arm_radii[:, None],
                                 oc[:, None, None], oh[:, None, None], oy[:, None, None])
    ao = np.any(hit & w._arm_mask[idx][:, None], axis=(2, 3))
    cc, ss = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    bc = w._obj_box_center[idx]
    centre = np.stack([pose[:, 0] + cc * bc[:, 0] - ss * bc[:, 1],
                       pose[:, 1] + ss * bc[:, 0] + cc * bc[:, 1]], axis=-1)
    mask = np.where(w._intact[idx][:, None], w._object_mask[idx], valid)
    oo = np.any(rects_overlap(centre[:, None], w._obj_box_half[idx][:, None], pose[:, 2:3], oc,
                              oh, oy) & mask, axis=1)
    return bo.any(axis=2), bb.any(axis=2), ao, oo


@pytest.mark.parametrize("arm", ["equal", "unequal", "three"])
def test_compiled_contacts_equal_a_direct_evaluation(arm):
    robot, reach = {
        "equal": (RobotParams(), (0.1, 0.7)),
        "unequal": (RobotParams(link_lengths=(0.45, 0.35)), (0.2, 0.7)),
        "three": (RobotParams(link_lengths=(0.4, 0.2, 0.2), link_masses=(1.5, 0.5, 0.5),
                              arm_torque_limits=(60.0, 40.0, 20.0)), (0.45, 0.75)),
    }[arm]
    w, rng = _world(robot, B=40, reach=reach, seed=3)
    found = np.zeros(4, dtype=int)
    for _ in range(4):
        _scramble(w, rng)
        for rows in (slice(None), np.array([7, 3, 3, 39])):
            st = readout_kernel.derive(w, rows)
            ref = _contacts_reference(w, rows, st)
            got = st["contacts"]
            for name, r in zip(("base_obstacle", "base_base", "arm_obstacle", "object_obstacle"),
                               ref, strict=True):
                np.testing.assert_array_equal(getattr(got, name), r, err_msg=name)
            any_ = ref[0].any(1) | ref[1].any(1) | ref[2].any(1) | ref[3]
            np.testing.assert_array_equal(got.substeps, any_.astype(np.int64))
            if isinstance(rows, slice):
                found += [r.sum() for r in ref]
    assert np.all(found > 0)  # every kind of contact occurred
    # no obstacles at all: only the bases can touch
    w.obstacles.__init__(w.num_envs)
    w._arm_mask, w._object_mask = w._arm_mask[..., :0], w._object_mask[:, :0]
    w._geometry = None  # (the contacts' geometry is kept between resets: edited here by hand)
    st = readout_kernel.derive(w, slice(None))
    c = batch_contacts(w, slice(None), st["axle_pos"], w._heading, w._heading_dir,
                       st["arm_angles"], w._ee_pos, w._base_pos, st["object_pose"], w._intact)
    assert not (c.base_obstacle.any() or c.arm_obstacle.any() or c.object_obstacle.any())


def test_stepped_batch_two_link_readout_equals_the_numpy_readout():
    """Along a trajectory (grasps breaking, partial resets), the fused read-out of every state
    equals the general numpy path."""
    w, rng = _world(B=10, seed=5)
    cfg0 = w.config
    for k in range(60):
        u = rng.uniform(-1, 1, (2, 10, 3, 2))
        w.step(u[0], u[1])
        _assert_readouts_equal(readout_kernel.derive(w, slice(None)),
                               readout_kernel._general(w, slice(None)), atol=1e-9)
        if k % 15 == 7:
            idx = np.array([2, 6])
            ee = GP + rng.normal(0, 0.02, (3, 2))
            init = TeamInit(ee, ee + 0.5 * np.array([[0, 1], [-1, 0], [0, -1.0]]),
                            np.array([-np.pi / 2, 0, np.pi / 2]))
            st = w.reset_envs(idx, [replace(cfg0)] * 2, [init] * 2)
            assert st.grasp_intact[idx].all()
    assert not w._intact.all()  # some grasps broke on the way


def test_partial_resets_keep_joint_velocities_deferred_and_equal_to_a_fresh_readout():
    """A partial reset splices the deferred joint_vel without computing it (it costs a numpy
    pass over every env); once read, every state's joint_vel equals a fresh read-out of the
    world as it was, and states handed out earlier keep theirs."""
    w, rng = _world(B=7, seed=11)
    cfg0 = w.config
    states, fresh = [], []
    for k in range(12):
        u = rng.uniform(-1, 1, (2, 7, 3, 2))
        states.append(w.step(u[0], u[1]))
        fresh.append(readout_kernel.derive(w, slice(None))["joint_vel"]())
        for idx in ([1, 5], [5], [0, 2, 6])[: k % 4]:  # 0 to 3 resets after a step
            ee = GP + rng.normal(0, 0.02, (3, 2))
            init = TeamInit(ee, ee + 0.5 * np.array([[0, 1], [-1, 0], [0, -1.0]]),
                            rng.uniform(-3, 3, 3))
            index = np.array(idx)
            states.append(w.reset_envs(index, [replace(cfg0)] * len(idx), [init] * len(idx)))
            index[:] = 3  # the caller's index array changing afterwards changes nothing
            assert isinstance(w._out["joint_vel"], readout_kernel.Lazy)
            assert "joint_vel" not in vars(states[-1])
            fresh.append(readout_kernel.derive(w, slice(None))["joint_vel"]())
        if k == 5:
            states[-1].joint_vel  # noqa: B018 - one read in between
    for st, ref in reversed(list(zip(states, fresh, strict=True))):
        np.testing.assert_array_equal(st.joint_vel, ref)


def test_padded_obstacles_set_many_equals_one_env_at_a_time():
    from nmm_envs.sim.ideal_contacts import PaddedObstacles

    rng = np.random.default_rng(5)
    fields = [tuple(BoxObstacle(tuple(rng.uniform(-2, 2, 2)), tuple(rng.uniform(0.1, 0.5, 2)),
                                float(rng.uniform(-3, 3)), 0.5) for _ in range(k))
              for k in (2, 0, 4, 1)]
    one, many = PaddedObstacles(6), PaddedObstacles(6)
    for b, f in zip((0, 2, 3, 5), fields, strict=True):
        one.set(b, f)
    before = many.centre
    many.set_many((0, 2, 3, 5), fields)
    for name in ("centre", "half", "yaw", "height", "radius", "valid"):
        np.testing.assert_array_equal(getattr(many, name), getattr(one, name), err_msg=name)
    assert many.K == 4 and many.valid.sum() == 7 and before.shape == (6, 0, 2)
    with pytest.raises(ValueError, match="one tuple of obstacles per env index"):
        many.set_many((0, 1), fields[:1])


def test_deferred_joint_velocities_are_computed_once_and_survive_pickling():
    """The ideal backend's joint_vel is computed when first read: the same values whether read
    before or after pickling (and copying), read-only, one array for every later read."""
    import copy
    import dataclasses
    import pickle

    w, rng = _world(B=4, seed=3)
    st = w.step(rng.normal(0, 0.3, (4, 3, 2)), rng.normal(0, 0.3, (4, 3, 2)))
    assert "joint_vel" not in vars(st)  # not computed yet
    restored, copied = pickle.loads(pickle.dumps(st)), copy.deepcopy(st)
    jv = st.joint_vel
    assert jv.shape == (4, 3, 4) and not jv.flags.writeable and st.joint_vel is jv
    for other in (restored, copied, dataclasses.replace(st, time=st.time)):
        np.testing.assert_array_equal(other.joint_vel, jv)
    np.testing.assert_array_equal(st.env(2).joint_vel, jv[2])
    with pytest.raises(AttributeError, match="no attribute 'joint_velocity'"):
        st.joint_velocity  # noqa: B018
