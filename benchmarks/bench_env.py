"""Speed of the environment layer: ExampleA-v0 with zero actions, both backends.

Reports env steps per second, the real-time factor, and the overhead of the env layer (task
logic, observations, rewards, metrics, action checks) over the bare simulation core stepped
with the same commands in the same run:

    overhead = (env time per step - world time per step) / world time per step

    python benchmarks/bench_env.py [--runs 5] [--steps 300]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np

from nmm_envs.envs.coop_transport import CoopTransportEnv


def time_env(backend: str, steps: int) -> float:
    env = CoopTransportEnv("example_a", backend=backend, action_format="flat")
    env.reset(seed=0)
    zero = {a: np.zeros(4, dtype=np.float32) for a in env.agents}
    start = time.perf_counter()
    for _ in range(steps):
        env.step(zero)
    wall = time.perf_counter() - start
    env.close()
    return wall / steps


def time_world(backend: str, steps: int) -> float:
    env = CoopTransportEnv("example_a", backend=backend)
    env.reset(seed=0)
    world = env.core.world  # the same world batch (B = 1) the env steps, stepped directly
    u = np.zeros((1, env.scenario.n_robots, 2))
    start = time.perf_counter()
    for _ in range(steps):
        world.step(u, u)
    wall = time.perf_counter() - start
    env.close()
    return wall / steps


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    T = 0.1
    print(f"ExampleA-v0, zero actions, {args.runs} runs of {args.steps} steps (medians)")
    head = ("backend", "env steps/s", "real-time", "world steps/s", "overhead")
    print(f"{head[0]:9s} {head[1]:>12s} {head[2]:>10s} {head[3]:>14s} {head[4]:>9s}")
    for backend in ("pybullet", "ideal"):
        env_t, world_t = [], []
        for _ in range(args.runs):  # interleaved: both see the same load
            env_t.append(time_env(backend, args.steps))
            world_t.append(time_world(backend, args.steps))
        e, w = statistics.median(env_t), statistics.median(world_t)
        print(f"{backend:9s} {1 / e:12.1f} {T / e:9.1f}x {1 / w:14.1f} {100 * (e - w) / w:8.1f}%")


if __name__ == "__main__":
    main()
