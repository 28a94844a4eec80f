"""The ideal world's start of an env: a placement and what it alone decides, made once per start.

A fixed scenario starts every episode from the same config and start state, so its
:class:`~nmm_envs.sim.world.InitialPlacement` is made once (:func:`~.world.place_team`) and with
it what the world's reset would otherwise compute again at every auto-reset: the wrapped
headings, their cos and sin, the reach flags and, where an env restarts alone with the config
it had, its whole read-out (:func:`~.readout_kernel.derive` of that one env: a pure function of
the config and the placement, since every input of the read-out is then one of the two).
:class:`Start` holds them for :class:`~.ideal_world.BatchIdealWorld`.
"""

from __future__ import annotations

import numpy as np

from .config import TeamInit, WorldConfig
from .heading import heading_direction, wrap_angles
from .world import InitialPlacement

__all__ = ["Start"]


class Start:
    """One start: its ``config``, requested ``init`` and the ``placement`` made from them
    (:func:`~.world.place_team`).

    Attributes
    ----------
    heading : ndarray (n,)
        The placement's headings wrapped to (-pi, pi], rad.
    heading_dir : ndarray (1, n, 2)
        Their cos and sin (:func:`~.heading.heading_direction`).
    reach_flag, out_of_reach : ndarray (n,) of bool
        The start's reach flags: the EE-to-shoulder distance outside the well-conditioned reach
        ``reach_sq`` (squared bounds, m^2), and beyond ``max_reach`` (m).
    readout : dict or None
        The read-out of one env started here alone with this config (rows of length 1), kept
        by the world after the first such reset (:meth:`~.ideal_world.BatchIdealWorld.reset_envs`);
        read, never changed.
    """

    __slots__ = ("config", "init", "placement", "heading", "heading_dir", "reach_flag",
                 "out_of_reach", "readout")

    def __init__(self, config: WorldConfig, init: TeamInit, placement: InitialPlacement,
                 reach_sq: tuple, max_reach: float):
        self.config, self.init = config, init
        pl = self.placement = placement
        self.heading = wrap_angles(pl.heading)
        self.heading_dir = heading_direction(self.heading[None])
        dist_sq = np.sum((pl.ee_pos - pl.base_pos) ** 2, axis=1)
        self.reach_flag = (dist_sq < reach_sq[0]) | (dist_sq > reach_sq[1])
        self.out_of_reach = dist_sq > max_reach**2
        self.readout = None

    def of(self, config: WorldConfig, init: TeamInit) -> bool:
        """Whether this is the start of ``config`` and ``init`` (the same objects: both are
        frozen)."""
        return self.config is config and self.init is init
