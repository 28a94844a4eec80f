"""Learned baselines: training smoke tests, the SB3 adapter, and LearnedPolicy's bad inputs.

Shared-mode runs are reloaded through the data-only checkpoint (``policy.pt`` +
``policy.json``), SB3 zips (central mode, ``checkpoints/``) through the explicit
``allow_pickle=True`` opt-in. Kept tiny (a few hundred env steps per training, ideal backend,
ExampleA with 20-step episodes) so the file runs in seconds on two cores.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch  # noqa: E402

from baselines.sb3_env import SharedAgentVecEnv, make_shared_vec_env  # noqa: E402
from baselines.train import build_parser, train  # noqa: E402
from nmm_envs.envs.coop_transport import CoopTransportEnv  # noqa: E402
from policies.learned import LearnedPolicy, transform_observation  # noqa: E402

torch.set_num_threads(1)
MAX_CYCLES = 20
TINY = [
    "--scenario",
    "example_a",
    "--backend",
    "ideal",
    "--max-cycles",
    str(MAX_CYCLES),
    "--no-progress",
    "--seed",
    "0",
]


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        warnings.filterwarnings("ignore", message=".*mini-batch size.*")
        yield


def _run_episode(policy, env) -> tuple[float, int]:
    obs, _ = env.reset(seed=1)
    total, steps = 0.0, 0
    while env.agents:
        actions = policy.act(obs)
        for a in actions.values():
            assert np.all(np.abs(a["task"]) <= 1) and np.all(np.abs(a["null"]) <= 1)
        obs, rewards, _, _, _ = env.step(actions)
        total += sum(rewards.values())
        steps += 1
    return total, steps


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Three tiny trainings: PPO shared (normalised, with checkpoints), SAC shared, PPO central."""
    root = tmp_path_factory.mktemp("runs")
    runs = {
        "ppo_shared": [
            "--algo",
            "ppo",
            "--mode",
            "shared",
            "--n-envs",
            "2",
            "--n-steps",
            "32",
            "--total-steps",
            "384",
            "--normalize",
            "--obs-transform",
            "relative",
            "--checkpoint-every",
            "192",
        ],
        "sac_shared": [
            "--algo",
            "sac",
            "--mode",
            "shared",
            "--total-steps",
            "240",
            "--learning-starts",
            "60",
            "--batch-size",
            "32",
        ],
        "ppo_central": [
            "--algo",
            "ppo",
            "--mode",
            "central",
            "--n-envs",
            "2",
            "--n-steps",
            "40",
            "--batch-size",
            "40",
            "--total-steps",
            "160",
        ],
    }
    return {k: train(TINY + v + ["--out", str(root / k)]) for k, v in runs.items()}


@pytest.mark.parametrize("run", ["ppo_shared", "sac_shared", "ppo_central"])
def test_train_save_reload_and_run(trained, run):
    out = trained[run]
    assert (out / "model.zip").is_file()
    config = json.loads((out / "config.json").read_text())
    algo, mode = run.split("_")
    assert config["algo"] == algo and config["mode"] == mode
    assert config["scenario_name"] == "example_a" and config["layout"]["size"] == 117
    assert config["observation_shape"] == ([117] if mode == "shared" else [351])
    assert config["action_shape"] == ([4] if mode == "shared" else [12])
    assert config["num_timesteps"] >= config["total_steps"]
    assert "nmm_envs" in config["versions"]

    env = CoopTransportEnv("example_a", backend="ideal", max_cycles=MAX_CYCLES)
    if mode == "shared":
        assert (out / "policy.pt").is_file() and (out / "policy.json").is_file()
        policy = LearnedPolicy.from_env(env, path=out)
        assert policy.kind == "data"
    else:  # the central view has no data-only export: its zip needs the opt-in
        with pytest.raises(ValueError, match="allow_pickle=True"):
            LearnedPolicy.from_env(env, path=out)
        with pytest.warns(UserWarning, match="arbitrary code"):
            policy = LearnedPolicy.from_env(env, path=out, allow_pickle=True)
        assert policy.kind == "sb3-zip"
    assert (policy.algo, policy.mode) == (algo, mode)
    total, steps = _run_episode(policy, env)
    assert steps == MAX_CYCLES and np.isfinite(total)
    # deterministic: the same episode twice gives the same return
    assert _run_episode(policy, env)[0] == pytest.approx(total)
    # the SB3 calling convention on a batch of two teams
    obs = np.zeros((6, env.observation_layout.size), np.float32)
    actions, state = policy.predict(obs, deterministic=True)
    assert actions.shape == (6, 4) and state is None


def test_flat_format_and_checkpoint_with_obs_norm(trained):
    out = trained["ppo_shared"]
    ckpts = sorted((out / "checkpoints").glob("*.zip"))
    assert ckpts, "no checkpoint written"
    assert all(c.with_name(c.name[:-4] + ".obs_norm.npz").is_file() for c in ckpts)
    env = CoopTransportEnv(
        "example_a", backend="ideal", action_format="flat", max_cycles=MAX_CYCLES
    )
    with pytest.raises(ValueError, match="stable-baselines3 zip"):
        LearnedPolicy.load(ckpts[0], env.scenario, env.observation_layout, "flat")
    with pytest.warns(UserWarning):
        policy = LearnedPolicy.load(ckpts[0], env.scenario, env.observation_layout, "flat",
                                    allow_pickle=True)
    assert policy._norm is not None and policy.obs_transform == "relative"
    obs, _ = env.reset(seed=0)
    actions = policy.act(obs)
    assert all(a.shape == (4,) and a.dtype == np.float32 for a in actions.values())
    team = np.stack([obs[a] for a in env.possible_agents])
    mean, _ = policy.predict(team, deterministic=True)
    sampled, _ = policy.predict(team, deterministic=False)
    assert not np.allclose(mean, sampled)
    np.testing.assert_allclose(policy.predict(team)[0], mean)
    assert policy.deterministic is True


def test_missing_model_file(tmp_path):
    env = CoopTransportEnv("example_a", backend="ideal")
    missing = tmp_path / "nowhere" / "model.zip"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        LearnedPolicy.from_env(env, path=missing)
    with pytest.raises(FileNotFoundError):
        LearnedPolicy.from_env(env, path=tmp_path)  # a dir without model.zip


def test_corrupt_model_file(tmp_path):
    env = CoopTransportEnv("example_a", backend="ideal")
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"this is not a zip archive")
    with pytest.raises(ValueError, match="stable-baselines3 zip"):
        LearnedPolicy.from_env(env, path=bad)  # refused before it is opened
    with pytest.warns(UserWarning), pytest.raises(ValueError, match="cannot load"):
        LearnedPolicy.from_env(env, path=bad, allow_pickle=True)
    (tmp_path / "config.json").write_text(json.dumps({"algo": "ppo", "mode": "shared"}))
    with pytest.warns(UserWarning), pytest.raises(ValueError, match="cannot load"):
        LearnedPolicy.from_env(env, path=bad, allow_pickle=True)


@pytest.mark.parametrize("run", ["ppo_shared", "ppo_central"])
def test_incompatible_spaces(trained, run):
    # procedural:3 has a team of 7: another per-agent layout size and another joint size
    kw = {"allow_pickle": True} if run == "ppo_central" else {}
    env = CoopTransportEnv("procedural:3", backend="ideal")
    assert env.scenario.n_robots != 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        with pytest.raises(ValueError, match="does not fit this env"):
            LearnedPolicy.from_env(env, path=trained[run], **kw)
        # same team, another layout (more preview steps): per-agent size differs
        env = CoopTransportEnv("example_a", backend="ideal", preview_horizon=2)
        with pytest.raises(ValueError, match="does not fit this env"):
            LearnedPolicy.from_env(env, path=trained[run], **kw)


def test_no_path_is_an_error():
    env = CoopTransportEnv("example_a", backend="ideal")
    with pytest.raises(ValueError, match="path="):
        LearnedPolicy.from_env(env)


def test_shared_vec_env_slots_and_auto_reset():
    venv = make_shared_vec_env(2, scenario="example_a", backend="ideal", max_cycles=3)
    assert venv.num_envs == 6 and venv.observation_space.shape == (117,)
    venv.seed(5)
    first = venv.reset()
    # slot e*n + i is agent i of env e; both envs start from the same scenario state
    np.testing.assert_array_equal(first[:3], first[3:])
    zero = np.zeros((6, 4), np.float32)
    for _ in range(3):
        obs, rewards, dones, infos = venv.step(zero)
        assert rewards.shape == (6,) and obs.shape == (6, 117)
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["episode"]["l"] == 3 and np.isfinite(info["episode"]["r"])
        assert "delivered" in info["episode_summary"]
        assert info["terminal_observation"].shape == (117,)
    np.testing.assert_allclose(obs, first)  # auto-reset to the (deterministic) start
    assert venv.get_attr("backend") == ["ideal"] * 6
    venv.close()


def test_shared_vec_env_rejects_mixed_teams():
    a = CoopTransportEnv("example_a", backend="ideal", action_format="flat")
    b = CoopTransportEnv("procedural:3", backend="ideal", action_format="flat")
    with pytest.raises(ValueError, match="same agents"):
        SharedAgentVecEnv([a, b])


def test_cli_rejects_bad_arguments():
    parser = build_parser()
    for bad in (
        ["--algo", "dqn"],
        ["--scenario", "example_c"],
        ["--scenario", "procedural:x"],
        ["--total-steps", "0"],
        ["--net-arch", "a,b"],
    ):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_relative_transform():
    env = CoopTransportEnv("example_a", backend="ideal", max_cycles=30)
    layout = env.observation_layout
    obs, _ = env.reset(seed=0)
    for _ in range(25):
        obs, *_ = env.step({a: {"task": np.ones(2), "null": np.ones(2)} for a in env.agents})
    team = np.stack([obs[a] for a in env.possible_agents])
    assert transform_observation(team, layout, "none") is team
    out = transform_observation(team, layout, "relative")
    assert out.shape == team.shape and out.dtype == np.float32
    o, raw = layout.unpack(out), layout.unpack(team)
    for name in ("ee_pos", "base_pos", "sigma", "time_left"):
        assert not o[name].any()
    np.testing.assert_allclose(o["ee_ref_pos"], raw["ee_ref_pos"])
    rel = raw["neighbours"][..., 9:11] - raw["sigma"][:, None, :]
    np.testing.assert_allclose(o["neighbours"][..., 9:11], rel, atol=1e-5)
    # batches of teams (the central view reshaped) give the same result
    np.testing.assert_allclose(transform_observation(team[None], layout, "relative")[0], out)
    with pytest.raises(ValueError, match="unknown observation transform"):
        transform_observation(team, layout, "polar")
