"""ContactAccumulator: classification of contact points and the per-period substep count."""

from __future__ import annotations

import numpy as np

from nmm_envs.sim.pybullet_contacts import ContactAccumulator

GROUND, ROBOTS, OBSTACLES, OBJ, ARM = 0, (1, 2, 3), (7, 8), 9, {3, 4, 5}


def pt(a, b, link_a=-1, link_b=-1):
    """A getContactPoints tuple: only fields 1-4 (bodies and links) matter here."""
    return (0, a, b, link_a, link_b, (0, 0, 0), (0, 0, 0), (0, 0, 1), -0.001, 1.0)


def test_points_are_classified_and_substeps_counted():
    acc = ContactAccumulator(3, GROUND, ROBOTS, OBSTACLES, OBJ, ARM)
    wheels = [pt(r, GROUND, link) for r in ROBOTS for link in (0, 1, 2)]
    assert not acc.add(wheels)  # ground contacts only
    assert acc.add(wheels + [pt(7, 1, -1, 0)])  # obstacle on robot 0's wheel (either order)
    assert acc.add([pt(3, 8, 4, -1)])  # robot 2's arm on an obstacle
    assert acc.add([pt(OBJ, 7)])  # the object on an obstacle
    assert acc.add([pt(1, 2, 1, -1)])  # bases of robots 0 and 1
    assert not acc.add([pt(1, 3, 4, -1), pt(OBJ, GROUND)])  # an arm on a base; object dropped
    assert not acc.add([])
    c = acc.result()
    np.testing.assert_array_equal(c.base_obstacle, [True, False, False])
    np.testing.assert_array_equal(c.arm_obstacle, [False, False, True])
    np.testing.assert_array_equal(c.base_base, [True, True, False])
    assert c.object_obstacle and c.substeps == 4 and c.any
    acc.reset()
    c = acc.result()
    assert not c.any and c.substeps == 0


def test_no_object():
    acc = ContactAccumulator(2, GROUND, (1, 2), (7,), None, ARM)
    assert not acc.add([pt(9, 7)])  # an unknown body on an obstacle is not a team contact
    assert not acc.result().object_obstacle
