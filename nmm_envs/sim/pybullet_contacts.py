"""Contacts of a PyBullet team accumulated over the physics substeps of a control period.

PyBullet reports the contact points of the last ``stepSimulation`` only, so a collision that
begins and ends between two control-period read-outs is invisible to a once-per-period query.
:class:`ContactAccumulator` takes every substep's contact points (one world-wide
``getContactPoints()`` call: measured at about 6 us with a 3-robot team, against about 1.5 us
for each body-pair query, of which a team with K obstacles needs n K + n (n - 1) / 2 + K), drops
the ground contacts (wheels and caster on the plane, the object after it fell) and classifies
the rest into the flags of :class:`~nmm_envs.sim.state.Contacts`, which then mean "at any
substep of the period", and counts the substeps that had any of them.
"""

from __future__ import annotations

import numpy as np

from .state import Contacts

__all__ = ["ContactAccumulator"]


class ContactAccumulator:
    """Per-period contact flags and substep count from PyBullet contact points.

    Parameters
    ----------
    n : int
        Team size.
    ground : int
        Body id of the ground plane (its contacts are ignored).
    robots : sequence of int
        Body ids of the robots, in team order.
    obstacles : sequence of int
        Body ids of the obstacles.
    obj : int or None
        Body id of the carried object (None: no object).
    arm_links : set of int
        Link indices of a robot that belong to its arm or EE; every other link (chassis -1,
        wheels, caster) is its base.
    """

    def __init__(self, n: int, ground: int, robots, obstacles, obj, arm_links):
        self.n = int(n)
        self._ground = int(ground)
        self._robot = {int(b): i for i, b in enumerate(robots)}
        self._obstacles = frozenset(int(b) for b in obstacles)
        self._obj = None if obj is None else int(obj)
        self._arm = frozenset(int(k) for k in arm_links)
        self.reset()

    def reset(self) -> None:
        """Start a new control period: no contact, no substep counted."""
        self._base_obstacle = [False] * self.n
        self._base_base = [False] * self.n
        self._arm_obstacle = [False] * self.n
        self._object_obstacle = False
        self.substeps = 0

    def add(self, points) -> bool:
        """Account for one substep's contact points (``getContactPoints()`` tuples).

        Returns whether the substep had a contact of one of the reported kinds.
        """
        ground, hit = self._ground, False
        for pt in points:
            a, b = pt[1], pt[2]
            if a == ground or b == ground:
                continue
            hit |= self._classify(a, pt[3], b, pt[4])
        if hit:
            self.substeps += 1
        return hit

    def _classify(self, a: int, link_a: int, b: int, link_b: int) -> bool:
        robot, obstacles = self._robot, self._obstacles
        if a in obstacles:  # put the obstacle (if any) second
            a, link_a, b, link_b = b, link_b, a, link_a
        if b in obstacles:
            if a in robot:
                flags = self._arm_obstacle if link_a in self._arm else self._base_obstacle
                flags[robot[a]] = True
                return True
            if a == self._obj:
                self._object_obstacle = True
                return True
            return False
        if a in robot and b in robot and link_a not in self._arm and link_b not in self._arm:
            self._base_base[robot[a]] = self._base_base[robot[b]] = True
            return True
        return False  # arm on another robot, object on a robot (filtered anyway): not reported

    def result(self) -> Contacts:
        """The period's :class:`~nmm_envs.sim.state.Contacts`."""
        return Contacts(
            np.array(self._base_obstacle),
            np.array(self._base_base),
            np.array(self._arm_obstacle),
            bool(self._object_obstacle),
            substeps=self.substeps,
        )
