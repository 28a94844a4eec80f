"""MAPPO (baselines.mappo): a tiny TorchRL training run, its data-only export and reload.

Kept to seconds: two envs per component, 20-step episodes, one PPO iteration or two.
"""

from __future__ import annotations

import json
import multiprocessing
import warnings
from pathlib import Path

import numpy as np
import pytest

_START_METHOD = multiprocessing.get_start_method(allow_none=True)
pytest.importorskip("torchrl")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from baselines.mappo import build_parser, export_mappo_actor, make_modules, train  # noqa: E402
from nmm_envs.envs.coop_transport import CoopTransportEnv  # noqa: E402
from nmm_envs.envs.observation import ObservationLayout  # noqa: E402
from nmm_envs.task.procedural import ProceduralConfig  # noqa: E402
from policies.learned import LearnedPolicy  # noqa: E402
from policies.learned_format import load_data_policy  # noqa: E402

# importing TorchRL switches multiprocessing to "spawn" for the whole process; collecting this
# file must not change how the other test files' subprocess envs start
if multiprocessing.get_start_method(allow_none=True) != _START_METHOD:
    multiprocessing.set_start_method(_START_METHOD, force=True)

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        yield


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("mappo")
    args = build_parser().parse_args([
        "--total-steps", "600", "--envs", "2", "--n-steps", "8", "--epochs", "2",
        "--minibatch", "16", "--max-cycles", "20", "--out", str(out), "--seed", "0",
        "--no-progress",
    ])
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        config = train(args)
    return out, config


def test_training_writes_a_data_checkpoint(trained):
    out, config = trained
    assert (out / "policy.pt").is_file() and (out / "policy.json").is_file()
    meta = json.loads((out / "policy.json").read_text())
    assert meta["algo"] == "mappo" and meta["head"] == "tanh"
    assert meta["obs_transform"] == "tracking_scaled" and meta["obs_norm"] is None
    assert meta["layout"]["neighbour_slots"] == 4 and meta["layout"]["n"] == 3
    assert config["agent_steps"] >= 600 and config["n_robots"] == 3
    assert json.loads((out / "config.json").read_text())["algo"] == "mappo"


@pytest.mark.parametrize("n_robots", [3, 5])
def test_reloads_and_acts_on_any_team_size(trained, n_robots):
    out, _ = trained
    env = CoopTransportEnv(backend="ideal", procedural=True, max_cycles=5,
                           procedural_config=ProceduralConfig(n_robots=n_robots))
    policy = LearnedPolicy.from_env(env, path=out)
    assert policy.kind == "data" and policy.algo == "mappo"
    obs, _ = env.reset(seed=3)
    steps = 0
    while env.agents:
        actions = policy.act(obs)
        assert len(actions) == n_robots
        for a in actions.values():
            assert np.all(np.abs(a["task"]) <= 1) and np.all(np.abs(a["null"]) <= 1)
        obs, *_ = env.step(actions)
        steps += 1
    assert steps == 5


def test_export_equals_the_torch_actor(tmp_path):
    layout = ObservationLayout(3, 2, 5, 4, neighbour_slots=4)
    actor, mlp, _ = make_modules(layout.size, 3, hidden=(16, 8))
    with torch.no_grad():  # make the head non-trivial (it starts near zero)
        for v in mlp.params.values(True, True):
            v.normal_(0.0, 0.5)
    export_mappo_actor(mlp, tmp_path, layout)
    net = load_data_policy(tmp_path)
    assert net.meta["hidden"] == [16, 8]
    obs = torch.randn(7, 3, layout.size)
    td = TensorDict({"agents": TensorDict({"observation": obs}, batch_size=(7, 3))},
                    batch_size=(7,))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        want = actor(td).get(("agents", "action")).numpy()
    got = net(obs.numpy().reshape(-1, layout.size)).reshape(7, 3, 4)
    assert np.abs(want).max() > 0.1  # not a trivial comparison of zeros
    np.testing.assert_allclose(got, want, atol=1e-5)


SHIPPED = Path(__file__).resolve().parents[1] / "baselines" / "checkpoints" / "mappo_tracking"


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED / "policy.json").is_file(), reason="no shipped MAPPO checkpoint")
# RMS EE error bounds (m): the shipped seed tracks Example A's path 6 cm off on average (the
# score's zero point is 10 cm), Example B to 1.4 cm, the procedural tasks to a few mm
@pytest.mark.parametrize("task_id, bound", [("ExampleA-v0", 0.08), ("ExampleB-v0", 0.03),
                                            ("Procedural-n5-s2-v0", 0.01)])
def test_shipped_mappo_delivers_on_the_ideal_backend(task_id, bound):
    from baselines import registry
    from baselines.batch_eval import run_batch
    from baselines.suite import get_suite

    task = get_suite("default").task(task_id)
    seeds = task.episode_seeds[:2]
    for seed, r in zip(seeds, run_batch(registry.resolve(f"sb3:{SHIPPED}"), task, seeds),
                       strict=True):
        assert r["delivered"] and r["failure"] is None, (task_id, seed, r["failure"])
        assert r["rms_ee_err"] < bound, (task_id, seed, r["rms_ee_err"])


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED / "policy.json").is_file(), reason="no shipped MAPPO checkpoint")
def test_shipped_mappo_delivers_example_b_on_pybullet():
    from baselines import registry
    from baselines.evaluate import run_episode
    from baselines.suite import get_suite

    task = get_suite("pybullet").task("ExampleB-v0")
    assert task.backend == "pybullet"
    r = run_episode(registry.resolve(f"sb3:{SHIPPED}"), task, seed=0)
    assert r["delivered"] and r["failure"] is None, r["failure"]
    assert r["rms_ee_err"] < 0.06
