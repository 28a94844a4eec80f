"""Remark 5: input bounds derived from the torque limits through the decoupling map."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from nmm_envs.sim.dynamics import NominalModel
from nmm_envs.sim.input_bounds import torque_input_bound
from nmm_envs.task.scenario import example_a, example_b


def _worst_torque_ratio(robot, offsets, headings, u_bar, payload):
    """max_k |tau_k| / tau_max_k over the box corners, from the decoupling layer itself."""
    model = NominalModel(robot)
    c = len(offsets)
    base = np.zeros((c, 2))
    arm = model.inverse_kinematics(base, headings, offsets)
    thd = np.zeros((c, model.m))
    kin = model.kinematics(model.axle_from_base_point(base, headings), headings, arm, thd)
    limits = np.array([np.inf] * model.m)  # read the unclipped torques
    model._limits = limits
    worst = 0.0
    for signs in itertools.product((-1.0, 1.0), repeat=4):
        u = np.tile(np.array(signs) * u_bar, (c, 1))
        # the object's share pushes back on each EE: F_e = -payload u_m
        tau, _, _ = model.decoupling_torques(kin, thd, u[:, :2], u[:, 2:], -payload * u[:, :2])
        worst = max(worst, float((np.abs(tau) / robot.torque_limits).max()))
    return worst


def test_the_bound_is_the_tightest_box_that_keeps_torques_in_their_limits():
    sc = example_b()
    scales, payload = (1.0, 0.9), sc.object_mass / 3
    u_bar = torque_input_bound(sc.robot, sc.ee_offsets, sc.base_offsets, scales, payload)
    assert u_bar > 1.0  # the paper's +-1 is far inside the torque limits
    d = np.concatenate([sc.ee_offsets - s * sc.base_offsets for s in scales])
    phi = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    offsets, headings = np.repeat(d, 24, axis=0), np.tile(phi, len(d))
    ratio = _worst_torque_ratio(sc.robot, offsets, headings, u_bar, payload)
    assert ratio == pytest.approx(1.0, abs=1e-9)  # tight: one torque sits at its limit
    assert _worst_torque_ratio(sc.robot, offsets, headings, 1.05 * u_bar, payload) > 1.04


def test_the_bound_scales_with_the_limits_and_shrinks_with_the_payload():
    sc = example_a()
    args = (sc.ee_offsets, sc.base_offsets)
    u = torque_input_bound(sc.robot, *args)
    weak = dataclasses.replace(
        sc.robot,
        wheel_torque_limit=sc.robot.wheel_torque_limit / 2,
        arm_torque_limits=tuple(t / 2 for t in sc.robot.arm_torque_limits),
    )
    assert torque_input_bound(weak, *args) == pytest.approx(u / 2)
    assert torque_input_bound(sc.robot, *args, payload=5.0) < u
    with pytest.raises(ValueError, match="payload"):
        torque_input_bound(sc.robot, *args, payload=-1.0)
    with pytest.raises(ValueError, match="shape"):
        torque_input_bound(sc.robot, sc.ee_offsets, sc.base_offsets[:2])
    with pytest.raises(ValueError, match="n_headings"):
        torque_input_bound(sc.robot, *args, n_headings=2)


@pytest.mark.parametrize("factory", [example_a, example_b])
def test_scenario_option(factory):
    paper, torque = factory(), factory(input_bounds="torque")
    assert paper.u_max == 1.0
    sc = paper
    a, b = sc.transform.a, sc.transform.b
    expected = torque_input_bound(
        sc.robot, sc.ee_offsets, sc.base_offsets, (a, a * (1 - b)), sc.object_mass / 3
    )
    assert torque.u_max == pytest.approx(expected) and torque.u_max > 5.0
    assert factory(input_bounds="torque", object_mass=20.0).u_max < torque.u_max
    with pytest.raises(ValueError, match="input_bounds"):
        factory(input_bounds="remark5")
    with pytest.raises(ValueError, match="u_max"):
        factory(input_bounds="torque", u_max=2.0)
