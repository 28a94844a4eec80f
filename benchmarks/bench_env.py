"""Speed of the environment layer: ExampleA-v0 with zero actions, both backends.

Reports env steps per second, the real-time factor, and the overhead of the env layer (task
logic, observations, rewards, metrics, action checks) over the bare simulation core stepped
with the same commands in the same run:

    overhead = (env time per step - world time per step) / world time per step

timed in alternating windows of env and world steps (``layer_timing.py``, which
``bench_vector.py`` shares): medians over ``--runs`` rounds of ``--steps`` steps each.

    python benchmarks/bench_env.py [--runs 5] [--steps 300]
"""

from __future__ import annotations

import argparse

from layer_timing import layer_overhead


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args(argv)
    T = 0.1
    print(f"ExampleA-v0, zero actions, {args.runs} rounds of {args.steps} steps (medians)")
    head = ("backend", "env steps/s", "real-time", "world steps/s", "overhead")
    print(f"{head[0]:9s} {head[1]:>12s} {head[2]:>10s} {head[3]:>14s} {head[4]:>9s}")
    for backend in ("pybullet", "ideal"):
        t = layer_overhead("pettingzoo", backend, steps=args.steps, rounds=args.runs)
        e, w = t.env_step, t.world_step
        print(f"{backend:9s} {1 / e:12.1f} {T / e:9.1f}x {1 / w:14.1f} {100 * t.overhead:8.1f}%")


if __name__ == "__main__":
    main()
