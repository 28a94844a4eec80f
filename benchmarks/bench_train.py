"""Training throughput: PPO with parameter sharing on ExampleA, ideal and PyBullet backends.

For each backend, one short fixed PPO run (``--team-steps`` env steps, default 2048, i.e.
``2048 * 3`` agent transitions, MLP [64, 64], ``n_steps`` 256 per slot, one env, one torch
thread) and, for reference, the same number of steps of the bare vector env with random
actions. Prints env (team) steps per second and agent transitions per second:

    python benchmarks/bench_train.py [--team-steps 2048] [--n-envs 1] [--central]

``train`` includes PPO's updates; ``env only`` is the rollout side alone, so the difference is
the learner's share.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np


def _venv(mode: str, backend: str, n_envs: int, max_cycles: int):
    from baselines.sb3_env import make_central_vec_env, make_shared_vec_env

    make = make_shared_vec_env if mode == "shared" else make_central_vec_env
    return make(n_envs, scenario="example_a", backend=backend, max_cycles=max_cycles)


def time_env_only(mode: str, backend: str, team_steps: int, n_envs: int) -> float:
    """Seconds to step the vector env ``team_steps`` times per env with random actions."""
    venv = _venv(mode, backend, n_envs, max_cycles=200)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    shape = (venv.num_envs, *venv.action_space.shape)
    start = time.perf_counter()
    for _ in range(team_steps // n_envs):
        venv.step(rng.uniform(-1, 1, shape).astype(np.float32))
    wall = time.perf_counter() - start
    venv.close()
    return wall


def time_train(mode: str, backend: str, team_steps: int, n_envs: int) -> tuple[float, int]:
    """Seconds of ``PPO.learn`` over ``team_steps`` env steps; returns (wall, timesteps)."""
    from stable_baselines3 import PPO

    venv = _venv(mode, backend, n_envs, max_cycles=200)
    slots_per_env = venv.num_envs // n_envs
    n_steps = 256
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=64,
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[64, 64]),
    )
    total = team_steps * slots_per_env
    start = time.perf_counter()
    model.learn(total_timesteps=total)
    wall = time.perf_counter() - start
    steps = model.num_timesteps
    venv.close()
    return wall, steps


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--team-steps", type=int, default=2048, help="env steps per run")
    parser.add_argument("--n-envs", type=int, default=1)
    parser.add_argument("--central", action="store_true", help="also time the central mode")
    parser.add_argument("--backends", default="ideal,pybullet")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    modes = ["shared", "central"] if args.central else ["shared"]
    print(
        f"PPO on ExampleA, {args.team_steps} env steps per run, n_envs={args.n_envs}, "
        "MLP [64, 64], n_steps 256, 1 torch thread"
    )
    head = ("backend", "mode", "train env st/s", "train agent st/s", "env-only env st/s")
    print(f"{head[0]:9s} {head[1]:8s} {head[2]:>15s} {head[3]:>17s} {head[4]:>18s}")
    for backend in args.backends.split(","):
        for mode in modes:
            wall, steps = time_train(mode, backend, args.team_steps, args.n_envs)
            per_team = steps // (3 if mode == "shared" else 1)
            env_wall = time_env_only(mode, backend, args.team_steps, args.n_envs)
            print(
                f"{backend:9s} {mode:8s} {per_team / wall:15.0f} {steps / wall:17.0f} "
                f"{args.team_steps / env_wall:18.0f}"
            )


if __name__ == "__main__":
    main()
