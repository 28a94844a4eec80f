"""Throughput of the natively batched env (ideal backend) against VMAS, in the same run.

Random actions (drawn every step on both sides); observations, rewards and auto-reset included. For each batch size B:
agent-steps per second of ExampleA (3 agents) and of the procedural family with 5 and 16
agents (a different instance per env; up to ``--max-procedural`` envs, since the reset draws
every instance), bytes of env state per env (traced with ``tracemalloc`` after one step, at
``min(B, 256)`` envs), and, when ``vmas`` is installed (``pip install vmas``),
VMAS's ``transport`` scenario with 3 agents at the same B (``torch.set_num_threads(1)``,
CPU). Also the single-env (B = 1) overhead of the env layer over its world: PettingZoo
``ExampleA-v0`` step time vs ``BatchIdealWorld.step`` alone with the same commands.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_vector.py [--runs 5] [--batches 1 64 1024 4096]

Medians over ``--runs`` timing windows of ``--seconds`` each, on one env per (kind, B) after a
warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc
import warnings

import numpy as np
from tqdm import tqdm

import nmm_envs
from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.task.procedural import ProceduralConfig

warnings.filterwarnings("ignore")


def _ours(kind: str, B: int):
    if kind == "example_a":
        return nmm_envs.make_env("example_a", num_envs=B)
    n = int(kind.split("_n")[1])
    cfg = ProceduralConfig(n_robots=n, n_obstacles=(0, 4))
    return nmm_envs.make_env("procedural", num_envs=B, procedural_config=cfg)


def time_ours(kind: str, B: int, seconds: float, runs: int) -> list[float]:
    """Agent-steps/s of ``runs`` timing windows of ``seconds`` on one env (built once: a
    procedural batch draws B scenarios at its reset, which is not what is timed)."""
    env = _ours(kind, B)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    shape = (B, env.n_agents, 4)
    for _ in range(3):
        env.step(rng.uniform(-1, 1, shape))
    out = []
    for _ in range(runs):
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds or steps < 3:
            # fresh actions every step (as VMAS's side draws them): a random walk, not the
            # drift a short cycle of action sets would give the bases
            env.step(rng.uniform(-1, 1, shape))
            steps += 1
        out.append(steps * B * env.n_agents / (time.perf_counter() - start))
    env.close()
    return out


def bytes_per_env(kind: str, B: int) -> float:
    """Traced bytes per env of a batch of ``min(B, 256)`` envs after one step."""
    B = min(B, 256)
    tracemalloc.start()
    env = _ours(kind, B)
    env.reset(seed=0)
    env.step(np.zeros((B, env.n_agents, 4)))
    size = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    env.close()
    return size / B


def time_vmas(B: int, seconds: float) -> float | None:
    try:
        import torch
        import vmas
    except ImportError:
        return None
    torch.set_num_threads(1)
    env = vmas.make_env("transport", num_envs=B, device="cpu", continuous_actions=True,
                        n_agents=3, seed=0)
    env.reset()
    gen = torch.Generator().manual_seed(0)

    def actions():
        return [torch.rand((B, 2), generator=gen) * 2 - 1 for _ in env.agents]

    for _ in range(3):
        env.step(actions())
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or steps < 3:
        _, _, dones, _ = env.step(actions())
        if dones.any():
            for i in torch.nonzero(dones).flatten().tolist():
                env.reset_at(i)
        steps += 1
    return steps * B * 3 / (time.perf_counter() - start)


def single_env_overhead(steps: int = 300) -> float:
    env = CoopTransportEnv("example_a", backend="ideal", action_format="flat")
    env.reset(seed=0)
    zero = {a: np.zeros(4, np.float32) for a in env.agents}
    start = time.perf_counter()
    for _ in range(steps):
        env.step(zero)
    t_env = (time.perf_counter() - start) / steps
    world = env.core.world
    u = np.zeros((1, 3, 2))
    start = time.perf_counter()
    for _ in range(steps):
        world.step(u, u)
    t_world = (time.perf_counter() - start) / steps
    env.close()
    return (t_env - t_world) / t_world


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--kinds", nargs="+", default=["example_a", "procedural_n5", "procedural_n16"])
    p.add_argument("--max-procedural", type=int, default=1024,
                   help="largest procedural batch (its reset draws B scenarios, ~20-70 ms each)")
    args = p.parse_args(argv)
    rows = []
    jobs = [(k, B) for B in args.batches for k in args.kinds + ["vmas"]]
    for kind, B in tqdm(jobs, desc="bench_vector"):
        if kind == "vmas":
            vals = [time_vmas(B, args.seconds) for _ in range(args.runs)]
            if vals[0] is None:
                continue
            rows.append((kind, B, statistics.median(vals), None))
            continue
        if kind.startswith("procedural") and B > args.max_procedural:
            continue
        vals = time_ours(kind, B, args.seconds, args.runs)
        rows.append((kind, B, statistics.median(vals), bytes_per_env(kind, B)))
    print(f"\n{'env':<16}{'B':>6}{'agent-steps/s':>16}{'bytes/env':>12}{'vs VMAS':>10}")
    vmas_at = {B: v for k, B, v, _ in rows if k == "vmas"}
    for kind, B, v, mem in rows:
        ratio = f"{v / vmas_at[B]:.2f}x" if B in vmas_at and kind != "vmas" else ""
        mem_s = f"{mem:,.0f}" if mem is not None else "-"
        print(f"{kind:<16}{B:>6}{v:>16,.0f}{mem_s:>12}{ratio:>10}")
    over = statistics.median(single_env_overhead() for _ in range(args.runs))
    print(f"\nsingle env (B=1) env-layer overhead over its world: {100 * over:.0f}%")


if __name__ == "__main__":
    main()
