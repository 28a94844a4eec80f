"""The shared policy interface: both calling conventions and their input checks."""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.envs.coop_transport import CoopTransportEnv
from policies.base import RandomPolicy, ZeroPolicy

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture
def env():
    e = CoopTransportEnv("example_a", backend="ideal")
    yield e
    e.close()


def test_act_and_predict_agree(env):
    obs, _ = env.reset(seed=0)
    pol = RandomPolicy.from_env(env, seed=3)
    acts = pol.act(obs)
    pol.reset(seed=3)
    batch, state = pol.predict(np.stack([obs[a] for a in env.possible_agents]))
    assert state is None and batch.shape == (3, 4)
    np.testing.assert_allclose(
        np.concatenate([acts["nmm_0"]["task"], acts["nmm_0"]["null"]]), batch[0]
    )
    env.step(acts)  # the dict format is what the env takes


def test_random_policy_is_seeded(env):
    obs, _ = env.reset(seed=0)
    a, b = RandomPolicy.from_env(env, seed=5), RandomPolicy.from_env(env, seed=5)
    assert np.array_equal(a.act_array(np.zeros((3, 117))), b.act_array(np.zeros((3, 117))))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda obs: {**obs, "nmm_9": obs["nmm_0"]}, "unknown agent"),
        (lambda obs: {"nmm_0": obs["nmm_0"]}, "missing"),
        (lambda obs: {a: o[:-1] for a, o in obs.items()}, "entries"),
        (
            lambda obs: {a: np.where(np.arange(o.size) == 3, np.nan, o) for a, o in obs.items()},
            "NaN",
        ),
    ],
)
def test_bad_observations_raise(env, make, match):
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        ZeroPolicy.from_env(env).act(make(obs))


def test_predict_needs_whole_teams(env):
    with pytest.raises(ValueError, match="whole number"):
        ZeroPolicy.from_env(env).predict(np.zeros((4, env.observation_layout.size)))
