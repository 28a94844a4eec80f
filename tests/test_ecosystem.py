"""Issue 13: the ecosystem recipes work as written (no wrapper of ours in between).

SuperSuit + stable-baselines3, TorchRL's ``PettingZooWrapper``, RLlib's
``ParallelPettingZooEnv``, Gymnasium's ``check_env`` and PettingZoo's ``render_test`` on the
PyBullet backend without a display. Each library is skipped with a reason where it is not
installed (``pip install -e ".[dev,rl,ecosystem,rllib]"`` installs them all; CI does).
"""

from __future__ import annotations

import functools
import multiprocessing
import warnings

import gymnasium
import numpy as np
import pytest

import nmm_envs  # noqa: F401  (registers the ids)
from nmm_envs.envs import example_a_v0
from nmm_envs.envs.coop_transport import CoopTransportEnv

pytestmark = [
    pytest.mark.filterwarnings("ignore:initial state adjusted"),
    pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested"),
]


@pytest.fixture
def headless(monkeypatch):
    """No display, as on a CI machine (PyBullet's GUI would kill the interpreter)."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


def _supersuit_ppo(steps: int):
    ss = pytest.importorskip("supersuit", reason="SuperSuit not installed (ecosystem extra)")
    sb3 = pytest.importorskip("stable_baselines3", reason="stable-baselines3 not installed")
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(0)  # not PPO(seed=): SB3 would call ConcatVecEnv.seed (missing upstream)
    env = CoopTransportEnv(backend="ideal", action_format="flat", max_cycles=60)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, 2, num_cpus=0, base_class="stable_baselines3")
    model = sb3.PPO("MlpPolicy", vec, n_steps=128, batch_size=128, n_epochs=1, verbose=0,
                    device="cpu")
    model.learn(steps)
    return model, vec


def test_supersuit_sb3_recipe_trains():
    model, vec = _supersuit_ppo(3000)
    assert model.num_timesteps >= 3000
    # "episode" stays free for SB3's VecMonitor record; ours is "episode_summary"
    assert len(model.ep_info_buffer) == 0
    actions, _ = model.predict(vec.reset(), deterministic=True)
    assert actions.shape == (6, 4) and np.all(np.isfinite(actions))
    with pytest.raises(AttributeError, match="seed"):  # the upstream gap the README names
        vec.reset(seed=0)
    vec.close()
    again, vec = _supersuit_ppo(3000)  # set_random_seed makes the recipe repeatable
    vec.close()
    for p, q in zip(model.policy.parameters(), again.policy.parameters(), strict=True):
        assert bool((p == q).all())


@pytest.fixture
def keep_start_method():
    """Importing TorchRL sets multiprocessing's start method to "spawn"; later tests (which
    fork AsyncVectorEnv workers that inherit the registry) get the default back."""
    before = multiprocessing.get_start_method(allow_none=True)
    yield
    multiprocessing.set_start_method(before, force=True)


@pytest.mark.parametrize("action_format", ["flat", "dict"])
def test_torchrl_wrapper_passes_check_env_specs_and_rolls_out(action_format, keep_start_method):
    pytest.importorskip("torchrl", reason="TorchRL not installed (ecosystem extra)")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = CoopTransportEnv(backend="ideal", action_format=action_format, max_cycles=15)
    wrapped = PettingZooWrapper(env, use_mask=False, categorical_actions=False, seed=0)
    check_env_specs(wrapped)
    td = wrapped.rollout(40, break_when_any_done=False)  # crosses two episode ends
    assert td.batch_size[0] == 40
    obs = td.get(("nmm", "observation"))  # TorchRL groups the agents by name prefix
    assert obs.shape[1:] == (3, env.observation_layout.size) and bool(obs.isfinite().all())
    assert int(td.get(("next", "nmm", "done")).any(-1).any(-1).sum()) >= 2
    wrapped.close()


def test_rllib_parallel_pettingzoo_env_rolls_out():
    try:
        from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    except ImportError as err:  # ray without RLlib's dependencies (see the rllib extra)
        pytest.skip(f"RLlib not importable: {err}")
    env = ParallelPettingZooEnv(CoopTransportEnv(backend="ideal", action_format="flat",
                                                 max_cycles=8))
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(infos) == {"nmm_0", "nmm_1", "nmm_2"}
    rng = np.random.default_rng(0)
    dones = []
    for _ in range(8):
        actions = {a: rng.uniform(-1, 1, 4).astype(np.float32) for a in obs}
        obs, rewards, terms, truncs, infos = env.step(actions)
        assert all(np.isfinite(r) for r in rewards.values())
        dones.append(truncs["__all__"] or terms["__all__"])
    assert dones == [False] * 7 + [True] and truncs["__all__"]
    assert "episode_summary" in infos["nmm_0"]
    env.close()


def test_gymnasium_check_env_with_render_check_on_pybullet(headless):
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("nmm_envs/CentralExampleA-v0", max_cycles=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the headless fallback of the human mode says so
        check_env(env.unwrapped)  # tries every render mode, "human" included
    env.close()


def test_pettingzoo_render_test_on_pybullet(headless):
    from pettingzoo.test import render_test

    env_fn = functools.partial(example_a_v0.env, backend="pybullet", max_cycles=20,
                               render_size=(96, 64))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        render_test(env_fn)


def test_train_progress_bar_ends_at_the_steps_trained():
    sb3 = pytest.importorskip("stable_baselines3", reason="stable-baselines3 not installed")
    from baselines.train import _progress_callback

    env = gymnasium.make("nmm_envs/CentralExampleA-v0", backend="ideal", max_cycles=30)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, verbose=0,
                    device="cpu")
    bar = _progress_callback(100)
    model.learn(100, callback=bar)  # SB3 finishes the second 64-step rollout: 128 steps
    assert bar.bar.n == bar.bar.total == model.num_timesteps == 128
    env.close()
