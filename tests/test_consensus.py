"""The consensus reference policy: the law on one step, and Example A closed loop (ideal)."""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.envs.coop_transport import CoopTransportEnv
from policies.consensus import ConsensusPolicy

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_one_step_matches_the_law_computed_by_hand():
    env = CoopTransportEnv("example_b", backend="ideal", action_format="flat")
    obs, _ = env.reset(seed=0)
    pol = ConsensusPolicy.from_env(env, k_p=1.3, k_d=2.1, g=0.7, coupling=0.4)
    act = pol.act(obs)
    s, refs, adj = env.world.state(), env.task.references, env.scenario.adjacency
    for _part, cols, pos, vel, ref in (
        ("ee", slice(0, 2), s.ee_pos, s.ee_vel, refs.ee),
        ("base", slice(2, 4), s.base_pos, s.base_vel, refs.base),
    ):
        e, ev = pos - ref.pos, vel - ref.vel
        for i in range(3):
            u = -1.3 * e[i] - 2.1 * ev[i]
            for j in range(3):
                if adj[i, j]:
                    u -= 0.4 * ((e[i] - e[j]) + 0.7 * (ev[i] - ev[j]))
            np.testing.assert_allclose(
                act[f"nmm_{i}"][cols], u / env.scenario.u_max, rtol=1e-5, atol=1e-6
            )
    env.close()


def test_commands_are_not_clipped_by_the_policy():
    env = CoopTransportEnv("example_a", backend="ideal", action_format="flat")
    obs, _ = env.reset(seed=0)
    act = ConsensusPolicy.from_env(env, k_p=50.0).act(obs)
    assert max(np.abs(a).max() for a in act.values()) > 1.0  # the env clips and counts
    _, _, _, _, info = env.step(act)
    assert sum(info[a]["clipped"] for a in env.possible_agents) > 0
    env.close()


def test_example_a_ideal_delivers_with_a_bounded_formation():
    env = CoopTransportEnv("example_a", backend="ideal")
    obs, _ = env.reset(seed=0)
    pol = ConsensusPolicy.from_env(env)
    formation = []
    while env.agents:
        obs, _, _, _, info = env.step(pol.act(obs))
        formation.append(info["nmm_0"]["formation_error"])
    summary = info["nmm_0"]["episode"]
    assert summary["delivered"]
    assert np.all(np.isfinite(formation)) and max(formation[150:]) < 0.2  # m, no divergence
    env.close()
