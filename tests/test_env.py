"""The PettingZoo/Gymnasium API layer: conformance, determinism, spaces, bad input."""

from __future__ import annotations

import functools
import importlib
import pickle
import types
import warnings

import gymnasium
import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test

import nmm_envs  # noqa: F401  (registers the ids)
from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.registration import GYMNASIUM_IDS, PETTINGZOO_IDS

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
BACKENDS = ["ideal", "pybullet"]


def pd_actions(env, obs, kp=2.0, kd=2.5):
    """A PD law on the observation (tests only): track the current references."""
    lay = env.observation_layout
    out = {}
    for agent in env.agents:
        o = lay.unpack(obs[agent])
        u_m = o["ee_ref_acc"] + kp * o["ee_ref_pos"][0] + kd * (o["ee_ref_vel"][0] - o["ee_vel"])
        u_b = (
            o["base_ref_acc"]
            + kp * o["base_ref_pos"][0]
            + kd * (o["base_ref_vel"][0] - o["base_vel"])
        )
        scale = env.scenario.u_max
        out[agent] = {"task": np.clip(u_m / scale, -1, 1), "null": np.clip(u_b / scale, -1, 1)}
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("env_id", sorted(PETTINGZOO_IDS))
def test_parallel_api(env_id, backend):
    env = pettingzoo.make("parallel", env_id, backend=backend)
    parallel_api_test(env, num_cycles=30)
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("env_id", sorted(PETTINGZOO_IDS))
def test_aec_api(env_id, backend):
    env = pettingzoo.make("aec", env_id, backend=backend, max_cycles=20)
    api_test(env, num_cycles=20)
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("env_id", sorted(PETTINGZOO_IDS))
def test_max_cycles(env_id, backend):
    module = importlib.import_module(PETTINGZOO_IDS[env_id])
    bound = types.SimpleNamespace(
        parallel_env=functools.partial(module.parallel_env, backend=backend),
        env=functools.partial(module.env, backend=backend),
    )
    max_cycles_test(bound)


def _rollout(seed: int, backend: str, steps: int = 200):
    env = CoopTransportEnv("example_b", backend=backend)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = []
    for _ in range(steps):
        if not env.agents:
            break
        acts = pd_actions(env, obs)  # PD plus seeded noise: random actions alone break the grasp
        for act in acts.values():
            act["task"] = act["task"] + rng.normal(0, 0.05, 2)
            act["null"] = act["null"] + rng.normal(0, 0.05, 2)
        obs, rew, term, trunc, info = env.step(acts)
        trace.append((obs, rew, term, trunc, info))
    env.close()
    return trace


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_seed_same_episode_for_200_steps(backend):
    a, b = _rollout(3, backend), _rollout(3, backend)
    assert len(a) == len(b) > 20
    for (o1, r1, t1, u1, i1), (o2, r2, t2, u2, i2) in zip(a, b, strict=True):
        assert o1.keys() == o2.keys()
        for agent in o1:
            assert np.array_equal(o1[agent], o2[agent])
        assert r1 == r2 and t1 == t2 and u1 == u2
        assert repr(i1) == repr(i2)
    c = _rollout(4, backend)
    assert not all(np.array_equal(x[0]["nmm_0"], y[0]["nmm_0"]) for x, y in zip(a, c, strict=False))


def test_procedural_draws_a_new_scenario_each_reset_from_the_seed():
    env = CoopTransportEnv(procedural=True, backend="ideal")
    env.reset(seed=1)
    first = env.scenario
    env.reset()
    second = env.scenario
    env.reset(seed=1)
    again = env.scenario
    assert not np.array_equal(first.ee_offsets, second.ee_offsets)
    assert np.array_equal(first.ee_offsets, again.ee_offsets)
    env.close()


def test_spaces_are_built_once_and_documented():
    env = CoopTransportEnv("example_a", backend="ideal")
    assert env.observation_space("nmm_0") is env.observation_space("nmm_0")
    assert env.action_space("nmm_1") is env.action_space("nmm_1")
    obs, _ = env.reset(seed=0)
    lay = env.observation_layout
    assert obs["nmm_0"].shape == (lay.size,) and obs["nmm_0"].dtype == np.float32
    parts = lay.unpack(obs["nmm_0"])
    np.testing.assert_allclose(parts["ee_pos"], env.world.state().ee_pos[0], atol=1e-6)
    assert parts["neighbours"].shape == (2, 11) and np.all(parts["neighbours"][:, 0] == 1.0)
    assert env.state().shape == env.state_space.shape
    env.close()


def test_ring_graph_masks_non_neighbours():
    from nmm_envs.task.scenario import example_a

    sc = example_a(
        ee_offsets=[[0.6, 0], [0.2, 0.6], [-0.5, 0.4], [-0.5, -0.4], [0.2, -0.6]],
        base_offsets=[[1.1, 0], [0.45, 1.05], [-0.95, 0.7], [-0.95, -0.7], [0.45, -1.05]],
        ee_init=[[0.8, 0.1], [0.4, 0.7], [-0.3, 0.5], [-0.3, -0.3], [0.4, -0.5]],
        base_init=[[1.3, 0.1], [0.65, 1.15], [-0.75, 0.8], [-0.75, -0.6], [0.65, -0.95]],
        graph="ring",
    )
    env = CoopTransportEnv(sc, backend="ideal")
    obs, _ = env.reset(seed=0)
    mask = env.observation_layout.unpack(obs["nmm_0"])["neighbours"][:, 0]
    np.testing.assert_array_equal(mask, [1, 0, 0, 1])  # others in order 1, 2, 3, 4
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_pd_tracking_reduces_the_error(backend):
    env = CoopTransportEnv("example_a", backend=backend)
    obs, _ = env.reset(seed=0)
    errors = []
    for _ in range(150):
        obs, _, term, trunc, info = env.step(pd_actions(env, obs))
        errors.append(info["nmm_0"]["ee_error"] + info["nmm_1"]["base_error"])
        assert not any(term.values())
    assert errors[-1] < 0.05 < errors[0]
    env.close()


def test_base_formation_shrinks_near_obstacles_and_restores():
    env = CoopTransportEnv("example_b", backend="ideal")
    obs, _ = env.reset(seed=0)
    scales = []
    for _ in range(750):  # past the obstacles (sigma ~13-20) at v_s = 1/3: ~65 s
        obs, _, term, trunc, info = env.step(pd_actions(env, obs))
        scales.append(info["nmm_0"]["formation_scale"])
    scales = np.array(scales)
    assert scales[0] == 1.0
    assert np.isclose(scales.min(), 0.9)
    first = int(np.argmax(scales < 1.0))
    assert np.all(np.isclose(scales[first + 9 : first + 20], 0.9))  # L = 10 steps to shrink
    assert scales[-1] == 1.0  # restored once past the obstacles
    env.close()


@pytest.mark.parametrize(
    "make_actions, match",
    [
        (lambda env: {a: {"task": [np.nan, 0], "null": [0, 0]} for a in env.agents}, "NaN or inf"),
        (lambda env: {a: {"task": [np.inf, 0], "null": [0, 0]} for a in env.agents}, "NaN or inf"),
        (lambda env: {a: {"task": [0, 0, 0], "null": [0, 0]} for a in env.agents}, r"shape \(2,\)"),
        (lambda env: {a: [0, 0, 0, 0] for a in env.agents}, "keys 'task' and 'null'"),
        (lambda env: {"nmm_0": {"task": [0, 0], "null": [0, 0]}}, "no action for agent"),
        (
            lambda env: {**{a: {"task": [0, 0], "null": [0, 0]} for a in env.agents}, "nmm_9": {}},
            "unknown agent",
        ),
        (lambda env: [0, 0, 0, 0], "dict keyed by agent"),
    ],
)
def test_bad_actions_raise_value_error(make_actions, match):
    env = CoopTransportEnv("example_a", backend="ideal")
    env.reset(seed=0)
    before = env.world.state().ee_pos.copy()
    with pytest.raises(ValueError, match=match):
        env.step(make_actions(env))
    assert np.array_equal(before, env.world.state().ee_pos)  # nothing simulated
    env.close()


def test_flat_actions_wrong_shape():
    env = CoopTransportEnv("example_a", backend="ideal", action_format="flat")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step({a: np.zeros(3) for a in env.agents})
    env.close()


def test_out_of_bound_actions_are_clipped_and_counted():
    env = CoopTransportEnv("example_a", backend="ideal", action_format="flat")
    env.reset(seed=0)
    _, _, _, _, info = env.step({a: np.array([5.0, 0.0, -3.0, 0.5]) for a in env.agents})
    assert info["nmm_0"]["clipped"] == 2
    env.close()


def test_step_infos_hold_the_documented_keys_with_numbers_in_order():
    """Every agent's step info: the keys of ``_INFO_KEYS`` in that order (TorchRL and loggers
    key on them), Python numbers and bools, the reward terms summing to the reward; the last
    step adds the episode summary."""
    from nmm_envs.envs.coop_transport import _INFO_KEYS
    from nmm_envs.task.transport import REWARD_TERMS

    env = CoopTransportEnv("example_b", backend="ideal", action_format="flat", max_cycles=3)
    env.reset(seed=1)
    for k in range(3):
        _, rewards, _, _, info = env.step({a: np.full(4, 0.3 * (i + 1))
                                           for i, a in enumerate(env.agents)})
        for a, inf in info.items():
            keys = list(_INFO_KEYS) + (["episode_summary"] if k == 2 else [])
            assert list(inf) == keys
            assert list(inf["reward_terms"]) == list(REWARD_TERMS)
            assert sum(inf["reward_terms"].values()) == pytest.approx(rewards[a])
            assert all(type(inf[key]) in (float, int, bool) for key in _INFO_KEYS[1:])
            assert type(inf["collision"]) is bool and type(inf["failure"]) is int
        assert len({inf["sync_error"] for inf in info.values()}) == 1  # shared metrics
        assert len({inf["ee_error"] for inf in info.values()}) == 3  # per agent
    env.close()


def test_stepping_a_finished_env_raises():
    env = CoopTransportEnv("example_a", backend="ideal", max_cycles=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    zero = {a: {"task": [0, 0], "null": [0, 0]} for a in env.agents}
    env.step(zero)
    _, _, _, trunc, info = env.step(zero)
    assert all(trunc.values()) and "episode_summary" in info["nmm_0"]
    assert "episode" not in info["nmm_0"]  # SB3's Monitor key stays free
    assert env.agents == []
    with pytest.raises(RuntimeError, match="episode has ended"):
        env.step(zero)
    env.close()


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"scenario": "example_z"}, ValueError, "unknown scenario"),
        ({"backend": "mujoco"}, ValueError, "unknown backend"),
        ({"render_mode": "ansi"}, ValueError, "unknown render_mode"),
        ({"action_format": "tuple"}, ValueError, "unknown action_format"),
        ({"max_cycles": 0}, ValueError, "max_cycles"),
        ({"scenario": 3}, TypeError, "scenario must be"),
        ({"colour": "red"}, TypeError, "colour"),
    ],
)
def test_bad_constructor_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        CoopTransportEnv(**kwargs)


def test_unknown_agent_id_in_space_lookup():
    env = CoopTransportEnv("example_a", backend="ideal")
    with pytest.raises(ValueError, match="unknown agent id"):
        env.observation_space("robot_7")


def test_invalid_scenario_config_is_rejected():
    from nmm_envs.task.scenario import example_a

    with pytest.raises(ValueError, match="reach too short"):
        example_a(base_offsets=[[0.29, 1.9], [-1.18, 0.0], [0.29, -1.1]])
    with pytest.raises(ValueError, match="communication graph"):
        example_a(graph="star")
    with pytest.raises(ValueError, match=r"ee_init must have shape \(2, 2\)"):
        example_a(ee_offsets=[[0, 0], [1, 0]], base_offsets=[[0, 0.5], [1, 0.5]])
    with pytest.raises(ValueError, match="sigma_end"):
        example_a(sigma_ee_init=[0.0, 200.0, 0.0])
    with pytest.raises(ValueError, match="u_max"):
        example_a(u_max=-1.0)


@pytest.mark.parametrize("env_id", sorted(GYMNASIUM_IDS))
def test_gymnasium_env_checker(env_id):
    env = gymnasium.make(env_id, backend="ideal")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gymnasium.utils.env_checker.check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_sb3_env_checker():
    sb3_check = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gymnasium.make("nmm_envs/CentralExampleA-v0", backend="ideal")
    sb3_check.check_env(env.unwrapped, warn=False)
    env.close()


def test_pickle_roundtrip():
    env = CoopTransportEnv("example_b", backend="ideal", max_cycles=7)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.max_cycles == 7 and clone.scenario.name == "example_b"
    o1, _ = env.reset(seed=2)
    o2, _ = clone.reset(seed=2)
    assert np.array_equal(o1["nmm_0"], o2["nmm_0"])
    env.close()
    clone.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_subprocess_vector_env(backend):
    envs = gymnasium.vector.AsyncVectorEnv(
        [lambda: gymnasium.make("nmm_envs/CentralExampleA-v0", backend=backend) for _ in range(2)]
    )
    obs, _ = envs.reset(seed=[0, 1])
    assert obs.shape[0] == 2
    obs, rew, term, trunc, _ = envs.step(np.zeros(envs.action_space.shape))
    assert rew.shape == (2,) and np.all(np.isfinite(obs))
    envs.close()


def _no_gui(env_fn):
    """render_test builds every mode; PyBullet's GUI needs a display, so human mode falls back
    to no rendering here (the rgb_array path is what the test exercises)."""

    def make(render_mode=None):
        return env_fn(render_mode=None if render_mode == "human" else render_mode)

    return make


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("env_id", sorted(PETTINGZOO_IDS))
def test_render_rgb_array(env_id, backend):
    from pettingzoo.test import render_test

    def env_fn(render_mode=None):
        return pettingzoo.make(
            "aec", env_id, backend=backend, render_mode=render_mode, render_size=(160, 120)
        )

    render_test(_no_gui(env_fn))
    env = env_fn(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8 and frame.std() > 1.0
    env.close()
