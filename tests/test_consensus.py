"""The consensus reference policies: both laws on one step, Example A closed loop (ideal)."""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.task.virtual_structure import VirtualStructure
from policies.consensus import ConsensusPolicy, FeedforwardConsensusPolicy

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
GAINS = dict(k_p=1.3, k_d=2.1, g=0.7, coupling=0.4)


def _stepped_env(steps=3):
    """Example B (ideal) a few steps in: non-zero velocities and unequal path parameters."""
    env = CoopTransportEnv("example_b", backend="ideal", action_format="flat")
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        obs, *_ = env.step({a: np.array([0.3, -0.2, 0.1, 0.4], np.float32) for a in obs})
    return env, obs


def _hand_law(env, feedforward):
    """The law of DESIGN.md (or its feedforward variant) from the simulator's own state."""
    s, refs, sc = env.world.state(), env.task.references, env.scenario
    adj = sc.adjacency
    k_p, k_d, g, c = GAINS["k_p"], GAINS["k_d"], GAINS["g"], GAINS["coupling"]
    out = np.zeros((3, 4))
    # agent i observes its own served reference velocity, but not a neighbour's path-parameter
    # rate: the feedforward law rebuilds a neighbour's reference velocity at its own rate
    nominal = {
        "ee": VirtualStructure(sc.baseline, sc.ee_offsets, sc.v_s).nodes(refs.sigma_ee).vel,
        "base": VirtualStructure(sc.baseline, sc.base_offsets, sc.v_s).nodes(
            refs.sigma_base, scale=refs.scale).vel,
    }
    for part, cols, pos, vel, ref in (
        ("ee", slice(0, 2), s.ee_pos, s.ee_vel, refs.ee),
        ("base", slice(2, 4), s.base_pos, s.base_vel, refs.base),
    ):
        e = pos - ref.pos
        d = vel - ref.vel if feedforward else vel
        for i in range(3):
            nom = nominal[part]
            ratio = float(ref.vel[i] @ nom[i] / (nom[i] @ nom[i]))  # own rate / v_s
            d_nb = vel - nom * ratio if feedforward else vel
            u = -k_p * e[i] - k_d * d[i]
            for j in range(3):
                if adj[i, j]:
                    u = u - c * ((e[i] - e[j]) + g * (d[i] - d_nb[j]))
            out[i, cols] = u / env.scenario.u_max
    return out


@pytest.mark.parametrize("cls", [ConsensusPolicy, FeedforwardConsensusPolicy])
def test_one_step_matches_the_law_computed_by_hand(cls):
    env, obs = _stepped_env()
    assert np.abs(env.world.state().ee_vel).max() > 0.05  # the velocity terms matter
    act = cls.from_env(env, **GAINS).act(obs)
    expected = _hand_law(env, feedforward=cls is FeedforwardConsensusPolicy)
    for i in range(3):
        np.testing.assert_allclose(act[f"nmm_{i}"], expected[i], rtol=1e-5, atol=1e-6)
    # the two laws differ (the reference velocity is not zero)
    assert np.abs(expected - _hand_law(env, not cls.feedforward)).max() > 1e-2
    env.close()


def test_act_batch_is_the_per_team_law():
    env, obs = _stepped_env(2)
    team_a = np.stack([obs[a] for a in env.possible_agents]).astype(np.float64)
    obs, *_ = env.step({a: np.zeros(4, np.float32) for a in obs})
    team_b = np.stack([obs[a] for a in env.possible_agents]).astype(np.float64)
    pol = ConsensusPolicy.from_env(env, **GAINS)
    batch = pol.act_batch(np.stack([team_a, team_b]))
    assert batch.shape == (2, 3, 4)
    np.testing.assert_allclose(batch[0], pol.act_array(team_a), rtol=1e-12)
    np.testing.assert_allclose(batch[1], pol.act_array(team_b), rtol=1e-12)
    assert np.abs(batch[0] - batch[1]).max() > 1e-4
    with pytest.raises(ValueError, match="obs must have shape"):
        pol.act_batch(team_a)
    env.close()


@pytest.mark.parametrize("field", ["ee_pos", "ee_vel", "ee_ref_pos", "neighbours", "sigma"])
def test_huge_finite_observations_give_finite_commands_or_an_error(field):
    env, obs = _stepped_env(1)
    pol = ConsensusPolicy.from_env(env)
    for value in (1e20, -3e38, 1e300):
        big = {a: o.astype(np.float64) for a, o in obs.items()}
        for o in big.values():
            o[pol.layout.slices[field]] = value
        try:
            act = pol.act(big)  # float32 actions, as the env receives them
        except ValueError as exc:
            assert "obs" in str(exc) and "out of range" in str(exc)
        else:
            assert all(np.isfinite(a).all() for a in act.values()), (field, value)
    env.close()


def test_gains_are_validated():
    env, _ = _stepped_env(0)
    with pytest.raises(ValueError, match="k_d"):
        ConsensusPolicy.from_env(env, k_d=-1.0)
    with pytest.raises(ValueError, match="coupling"):
        FeedforwardConsensusPolicy.from_env(env, coupling=float("nan"))
    with pytest.raises(TypeError, match="k_p"):
        ConsensusPolicy.from_env(env, k_p="1")
    env.close()


def test_commands_are_not_clipped_by_the_policy():
    env = CoopTransportEnv("example_a", backend="ideal", action_format="flat")
    obs, _ = env.reset(seed=0)
    act = ConsensusPolicy.from_env(env, k_p=50.0).act(obs)
    assert max(np.abs(a).max() for a in act.values()) > 1.0  # the env clips and counts
    _, _, _, _, info = env.step(act)
    assert sum(info[a]["clipped"] for a in env.possible_agents) > 0
    env.close()


def _run_example_a(cls, **gains):
    """Closed loop on Example A (ideal): per step (t, EE/base errors (2, n), |v_r| (2, n))."""
    env = CoopTransportEnv("example_a", backend="ideal")
    obs, _ = env.reset(seed=0)
    pol = cls.from_env(env, **gains)
    t, err, vref, formation = [], [], [], []
    while env.agents:
        obs, _, _, _, info = env.step(pol.act(obs))
        s, r = env.world.state(), env.task.references
        t.append(s.time)
        err.append(
            [
                np.linalg.norm(s.ee_pos - r.ee.pos, axis=1),
                np.linalg.norm(s.base_pos - r.base.pos, axis=1),
            ]
        )
        vref.append([np.linalg.norm(r.ee.vel, axis=1), np.linalg.norm(r.base.vel, axis=1)])
        formation.append(info["nmm_0"]["formation_error"])
    summary = info["nmm_0"]["episode_summary"]
    env.close()
    return np.array(t), np.array(err), np.array(vref), np.array(formation), summary, pol


def test_new_law_settles_at_the_predicted_lag_on_example_a():
    t, err, vref, formation, summary, pol = _run_example_a(ConsensusPolicy)
    settled = (t > 20.0) & (t < 50.0)  # transient over, before the disturbance
    lag = pol.k_d * vref[settled] / pol.k_p  # predicted k_d |v_r| / k_p, m
    assert err[settled].min() > 0.1  # a non-zero error, far from converged
    np.testing.assert_allclose(err[settled], lag, rtol=0.10)
    # constant: the settled error hardly moves
    assert np.ptp(err[settled], axis=0).max() < 0.01 * err[settled].mean()
    assert summary["delivered"] and max(formation[150:]) < 0.2  # m, the formation holds


def test_feedforward_law_converges_on_example_a():
    t, err, _, formation, summary, _ = _run_example_a(FeedforwardConsensusPolicy)
    settled = (t > 20.0) & (t < 50.0)
    assert err[settled].max() < 0.005  # m: it feeds v_r forward and converges
    assert summary["delivered"]
    assert np.all(np.isfinite(formation)) and max(formation[150:]) < 0.2


@pytest.mark.parametrize("scenario", ["example_a", "example_b", "procedural:1"])
@pytest.mark.parametrize("cls", [ConsensusPolicy, FeedforwardConsensusPolicy])
def test_batched_actions_equal_single_env_actions_in_closed_loop(cls, scenario):
    import nmm_envs

    env = nmm_envs.make_env(scenario, num_envs=4, init_noise=0.05)
    obs, _ = env.reset(seed=3)
    pol = cls.from_env(env)
    for _ in range(40):
        act = pol.act_batch(obs)
        single = np.stack([pol.act_array(team) for team in obs])
        np.testing.assert_allclose(act, single, rtol=0, atol=1e-9)
        obs, *_ = env.step(np.clip(act, -1, 1))
    env.close()
