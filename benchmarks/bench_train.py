"""Training throughput: PPO (parameter sharing) on the batched ideal env vs the per-env adapter.

Both runs train the same PPO (MLP [64, 64], one torch thread, ``n_steps`` per slot, 4 epochs
of 4096-sample minibatches, VecNormalize) on ExampleA with the ideal backend and 300-step
episodes, in the same process one after the other:

* ``batched``: :func:`baselines.sb3_env.make_shared_vec_env` — ``--batched-envs`` envs in one
  :class:`~nmm_envs.envs.vector.BatchTransportEnv` (one numpy step for all of them);
* ``per-env``: :func:`baselines.sb3_env.make_pettingzoo_vec_env` — ``--per-env-envs``
  separate PettingZoo envs stepped in a Python loop (the adapter before the batched core).

Each run is timed over ``--rollouts`` PPO iterations (rollout + update) after one warm-up
iteration; the figure is agent transitions per second *including the updates*, and the
ratio of the two. Also timed: the default training mixture (``baselines.mixture``)::

    python benchmarks/bench_train.py [--rollouts 3] [--batched-envs 256] [--per-env-envs 16]
"""

from __future__ import annotations

import argparse
import time
import warnings

from tqdm.auto import tqdm


def _ppo(venv, n_steps: int):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(venv, gamma=0.97)
    return PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=4096, n_epochs=4, seed=0,
               device="cpu", policy_kwargs=dict(net_arch=[64, 64], log_std_init=-1.0))


def time_ppo(venv, n_steps: int, rollouts: int) -> tuple[float, int]:
    """(agent transitions per second including updates, transitions timed) of PPO on venv."""
    model = _ppo(venv, n_steps)
    per_iter = n_steps * venv.num_envs
    model.learn(total_timesteps=per_iter)  # warm-up: first reset, allocations
    start = time.perf_counter()
    model.learn(total_timesteps=per_iter * rollouts, reset_num_timesteps=False)
    wall = time.perf_counter() - start
    steps = per_iter * rollouts
    venv.close()
    return steps / wall, steps


def main(argv=None) -> dict:
    """Run the benchmark, print a table, return the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=3, help="timed PPO iterations")
    parser.add_argument("--batched-envs", type=int, default=256)
    parser.add_argument("--per-env-envs", type=int, default=16)
    parser.add_argument("--n-steps", type=int, default=32, help="rollout length per slot")
    parser.add_argument("--no-mixture", action="store_true", help="skip the mixture run")
    args = parser.parse_args(argv)
    import torch

    from baselines.mixture import DEFAULT_MIXTURE, make_mixture_vec_env
    from baselines.sb3_env import make_pettingzoo_vec_env, make_shared_vec_env

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    kw = dict(scenario="example_a", backend="ideal", max_cycles=300)
    runs = [
        ("batched", f"{args.batched_envs} envs", lambda: make_shared_vec_env(args.batched_envs,
                                                                           **kw)),
        ("per-env", f"{args.per_env_envs} envs",
         lambda: make_pettingzoo_vec_env(args.per_env_envs, **kw)),
    ]
    if not args.no_mixture:
        runs.append(("mixture", "default", lambda: make_mixture_vec_env(
            DEFAULT_MIXTURE, neighbour_slots=4, backend="ideal", max_cycles=300)))
    out = {}
    for name, size, make in tqdm(runs, desc="bench_train", leave=False):
        rate, steps = time_ppo(make(), args.n_steps, args.rollouts)
        out[name] = {"agent_steps_per_s": rate, "timed_steps": steps, "size": size}
    print(f"PPO (shared, MLP [64, 64], 1 torch thread, n_steps {args.n_steps}), ideal backend, "
          f"{args.rollouts} timed iterations")
    print(f"{'run':8s} {'envs':>14s} {'agent st/s (incl. updates)':>28s} {'timed steps':>12s}")
    for name, r in out.items():
        print(f"{name:8s} {r['size']:>14s} {r['agent_steps_per_s']:28.0f} {r['timed_steps']:12d}")
    ratio = out["batched"]["agent_steps_per_s"] / out["per-env"]["agent_steps_per_s"]
    print(f"batched / per-env: {ratio:.1f}x")
    out["ratio"] = ratio
    return out


if __name__ == "__main__":
    main()
