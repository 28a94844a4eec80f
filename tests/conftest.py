"""Shared fixtures: the simulation tests' team, the leaderboard tests' mini suite and policies."""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.sim.config import ObjectParams, TeamInit, WorldConfig

TRIANGLE = np.array([[0.3, 0.5], [-0.58, 0.0], [0.3, -0.5]])
BASE_OFFSETS = np.array([[0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])  # base point minus EE


@pytest.fixture
def team_config() -> WorldConfig:
    return WorldConfig(obj=ObjectParams(TRIANGLE, mass=2.0))


@pytest.fixture
def team_init() -> TeamInit:
    ee = TRIANGLE + np.array([1.0, 0.0])
    return TeamInit(ee_pos=ee, base_pos=ee + BASE_OFFSETS, heading=np.zeros(3))


@pytest.fixture(autouse=True)
def _fresh_placement_warnings():
    """Each test sees the once-per-scenario placement warning afresh."""
    from nmm_envs.sim import world

    world.reset_placement_warnings()
    yield


@pytest.fixture(scope="module")
def mini():
    """The leaderboard's test suite (two ideal-backend tasks, 2 short episodes each)."""
    from baselines.suite import get_suite

    return get_suite("mini")


@pytest.fixture(scope="module")
def specs():
    """Two resolved leaderboard policies: ``zero`` and ``consensus``."""
    from baselines.registry import resolve

    return [resolve("zero"), resolve("consensus")]
