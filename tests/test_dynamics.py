"""The nominal model: kinematics, inertia against PyBullet's plant, the fast decoupling path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmm_envs.sim.config import ObjectParams, TeamInit, WorldConfig
from nmm_envs.sim.dynamics import NominalModel
from nmm_envs.sim.fast_decoupling import TwoLinkDecoupler
from nmm_envs.sim.pybullet_world import PyBulletWorld
from nmm_envs.sim.robot import RobotParams

MODEL = NominalModel(RobotParams())
R, B = MODEL.params.wheel_radius, MODEL.params.half_track


def random_state(rng, n=20):
    return (
        rng.normal(size=(n, 2)),
        rng.uniform(-np.pi, np.pi, n),
        rng.uniform(-2.5, 2.5, (n, 2)),
        rng.normal(size=(n, 4)),
    )


def configuration_rate(heading, thd):
    v = R * (thd[:, 0] + thd[:, 1]) / 2
    w = R * (thd[:, 0] - thd[:, 1]) / (2 * B)
    return np.stack([v * np.cos(heading), v * np.sin(heading)], 1), w, thd[:, 2:]


def test_jacobian_and_jdot_match_finite_differences():
    rng = np.random.default_rng(0)
    axle, heading, arm, thd = random_state(rng)
    kin = MODEL.kinematics(axle, heading, arm, thd)
    dp, dh, dq = configuration_rate(heading, thd)
    eps = 1e-6

    def outputs(a, h, q):
        k = MODEL.kinematics(a, h, q, thd)
        return np.concatenate([k.ee_pos, k.base_pos], 1), np.einsum("nij,nj->ni", k.jacobian, thd)

    (p_hi, v_hi), (p_lo, v_lo) = (
        outputs(axle + s * eps * dp, heading + s * eps * dh, arm + s * eps * dq) for s in (1, -1)
    )
    vel = np.einsum("nij,nj->ni", kin.jacobian, thd)
    np.testing.assert_allclose((p_hi - p_lo) / (2 * eps), vel, atol=1e-7)
    np.testing.assert_allclose((v_hi - v_lo) / (2 * eps), kin.jdot_thetadot, atol=1e-7)


def test_decoupling_realises_the_commanded_accelerations_in_the_model():
    rng = np.random.default_rng(1)
    axle, heading, arm, thd = random_state(rng)
    kin = MODEL.kinematics(axle, heading, arm, thd)
    u_m, u_b, f = rng.normal(size=(20, 2)), rng.normal(size=(20, 2)), rng.normal(size=(20, 2))
    tau, clipped, singular = MODEL.decoupling_torques(kin, thd, u_m, u_b, ee_force=f)
    ok = ~clipped & ~singular
    assert ok.sum() > 10
    # forward dynamics of the model: M theta_ddot + c = tau + J_m^T F
    rhs = tau + np.einsum("nci,nc->ni", kin.jacobian[:, :2], f) - kin.bias
    acc = np.linalg.solve(kin.mass_matrix, rhs[..., None])[..., 0]
    out = np.einsum("nij,nj->ni", kin.jacobian, acc) + kin.jdot_thetadot
    np.testing.assert_allclose(out[ok], np.concatenate([u_m, u_b], 1)[ok], atol=1e-9)


def test_fast_two_link_path_equals_the_generic_model():
    rng = np.random.default_rng(2)
    axle, heading, arm, thd = random_state(rng, 60)
    arm[:6, 1] = rng.uniform(-0.05, 0.05, 6)  # some near the fold/stretch singularity
    u_m, u_b, f, g = (rng.normal(size=(60, 2)) for _ in range(4))
    g_world = np.stack(
        [
            np.cos(heading) * g[:, 0] - np.sin(heading) * g[:, 1],
            np.sin(heading) * g[:, 0] + np.cos(heading) * g[:, 1],
        ],
        1,
    )
    kin = MODEL.kinematics(axle, heading, arm, thd)
    tau, clipped, singular = MODEL.decoupling_torques(kin, thd, u_m, u_b, f, g_world)
    fast = TwoLinkDecoupler(MODEL)
    assert singular.sum() >= 3
    for i in range(60):
        t, c, s = fast.torques(
            math.cos(heading[i]),
            math.sin(heading[i]),
            arm[i, 0],
            arm[i, 1],
            *thd[i],
            u_m[i],
            u_b[i],
            f[i],
            g[i],
        )
        np.testing.assert_allclose(t, tau[i], atol=1e-9)
        assert c == clipped[i] and s == singular[i]


def test_mass_matrix_matches_pybullet_kinetic_energy():
    """1/2 theta_dot' M theta_dot equals the kinetic energy of PyBullet's links."""
    cfg = WorldConfig(obj=ObjectParams(np.zeros((1, 2))), carry_object=False)
    init = TeamInit(
        ee_pos=[[0.4, 0.3]],
        base_pos=[[0.0, 0.0]],
        heading=[0.3],
        ee_vel=[[0.2, -0.1]],
        base_vel=[[0.25, 0.1]],
    )
    with PyBulletWorld(cfg, init) as world:
        c, body = world.client, world._robots[0]
        s = world.state()
        kin = MODEL.kinematics(s.axle_pos, s.heading, s.arm_angles, s.joint_vel)
        model_ke = 0.5 * s.joint_vel[0] @ kin.mass_matrix[0] @ s.joint_vel[0]
        ke = 0.0
        for link in range(-1, c.getNumJoints(body)):
            info = c.getDynamicsInfo(body, link)
            mass, inertia = info[0], np.array(info[2])
            if link == -1:
                _, orn = c.getBasePositionAndOrientation(body)
                v, w = c.getBaseVelocity(body)
            else:
                ls = c.getLinkState(body, link, computeLinkVelocity=1)
                orn, v, w = ls[1], ls[6], ls[7]
            rot = np.array(c.getMatrixFromQuaternion(orn)).reshape(3, 3)
            w_body = rot.T @ np.array(w)
            ke += 0.5 * mass * np.dot(v, v) + 0.5 * w_body @ (inertia * w_body)
    assert model_ke == pytest.approx(ke, rel=1e-4)


def test_urdf_and_model_share_the_robot_parameters():
    rp = RobotParams(link_lengths=(0.42, 0.38), link_masses=(2.0, 1.2), lookahead=0.3)
    model = NominalModel(rp)
    cfg = WorldConfig(robot=rp, obj=ObjectParams(np.zeros((1, 2))), carry_object=False)
    init = TeamInit(ee_pos=[[0.7, 0.2]], base_pos=[[0.0, 0.0]], heading=[0.0])
    with PyBulletWorld(cfg, init) as world:
        s = world.state()
        kin = model.kinematics(s.axle_pos, s.heading, s.arm_angles, s.joint_vel)
        np.testing.assert_allclose(kin.ee_pos, s.ee_pos, atol=1e-6)
        np.testing.assert_allclose(kin.base_pos, s.base_pos, atol=1e-6)
        c, body = world.client, world._robots[0]
        masses = [c.getDynamicsInfo(body, j)[0] for j in range(-1, c.getNumJoints(body))]
    assert masses[4:6] == [2.0, 1.2]


def test_inverse_kinematics_round_trip():
    rng = np.random.default_rng(3)
    base = rng.normal(size=(30, 2))
    heading = rng.uniform(-np.pi, np.pi, 30)
    dist = rng.uniform(0.1, 0.75, 30)
    ang = rng.uniform(-np.pi, np.pi, 30)
    ee = base + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    q = MODEL.inverse_kinematics(base, heading, ee)
    axle = MODEL.axle_from_base_point(base, heading)
    kin = MODEL.kinematics(axle, heading, q, np.zeros((30, 4)))
    np.testing.assert_allclose(kin.ee_pos, ee, atol=1e-9)
    assert np.all((q[:, 1] > 0) & (q[:, 1] < np.pi))  # the elbow=+1 side, inside the limits
