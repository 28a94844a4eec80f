"""Throughput of the natively batched env (ideal backend) against VMAS, in the same run.

Random actions (drawn every step on both sides); observations, rewards and auto-reset
included. For each batch size B: agent-steps per second of ExampleA (3 agents) and of the
procedural family with 5 and 16 agents (a different instance per env; up to
``--max-procedural`` envs, since the reset draws every instance), bytes of env state per env
(traced with ``tracemalloc`` after one step, at ``min(B, 256)`` envs), and, when ``vmas`` is
installed (``pip install vmas``), VMAS's ``transport`` scenario with 3 agents at the same B
(``torch.set_num_threads(1)``, CPU). Also the single-env (B = 1) overhead of the env layer
over its world, for the PettingZoo env (``ExampleA-v0``: per-agent dicts in and out) and for the
natively batched env at B = 1 (arrays in and out): the env's step time vs its
``BatchIdealWorld.step`` alone with the same (zero) commands, timed in alternating windows
(``layer_timing.py``, which ``bench_env.py`` shares).

The windows start with every env at the start of an episode, so few of them end inside a
window; the ``steady-state`` column adds what a long run pays on top: one auto-reset per env
per episode (random actions end an episode at its ``max_cycles``), from the measured cost of
one env's reset in that batch (a procedural reset draws a new instance: tens of ms). That
model leaves out what envs at different points of their episodes cost (the branches of the
per-env loops differ from env to env; ExampleA's disturbance window is crossed by some env at
every step): the ``example_a_desync`` row measures it, ExampleA after one episode of warm-up
that spreads the envs' episodes evenly (~B / L of them auto-reset at every step).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_vector.py [--runs 5] [--batches 1 64 1024 4096]

Medians over ``--runs`` rounds; a round times one window of ``--seconds`` on every env of that B
in turn (ours and VMAS interleaved, so a ratio compares windows a few seconds apart on this
shared machine), each env built once and warmed up.
"""

from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc
import warnings

import numpy as np
from layer_timing import APIS, layer_overhead
from tqdm import tqdm

import nmm_envs
from nmm_envs.task.procedural import ProceduralConfig

warnings.filterwarnings("ignore")


def _ours(kind: str, B: int):
    if kind.startswith("example_a"):  # (and example_a_desync)
        return nmm_envs.make_env("example_a", num_envs=B)
    n = int(kind.split("_n")[1])
    cfg = ProceduralConfig(n_robots=n, n_obstacles=(0, 4))
    return nmm_envs.make_env("procedural", num_envs=B, procedural_config=cfg)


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


def reset_cost(env, repeats: int = 11, seed: int = 0) -> tuple[float, int, int]:
    """(seconds to auto-reset one env, its episode length in steps, its agents) of a built
    batch: the median of ``repeats`` single-env auto-resets (``TransportCore.restart``: the
    reset and the env's rows of the observation), each right after a step (untimed; a
    procedural reset draws a new instance), and the episode's ``max_cycles`` (where random
    actions end it)."""
    times, rng = [], np.random.default_rng(seed)
    shape = (env.num_envs, env.n_agents, 4)
    for r in range(repeats):
        env.step(rng.uniform(-1, 1, shape))
        index = [r % env.num_envs]
        start = time.perf_counter()
        env.core.restart(index)
        times.append(time.perf_counter() - start)
    return statistics.median(times), int(env.core.max_cycles[0]), env.n_agents


def steady_state(speed: float, cost: tuple[float, int, int]) -> float:
    """Agent-steps/s with every env auto-resetting once per episode (``cost`` from
    :func:`reset_cost`): ``1 / (1 / speed + reset_s / (length n))``."""
    reset_s, length, n_agents = cost
    return 1.0 / (1.0 / speed + reset_s / (length * n_agents))


class _Ours:
    """One of our batched envs with fresh random actions per step (a random walk, as VMAS's
    side draws them; a short cycle of action sets would drive the bases ever faster)."""

    def __init__(self, kind: str, B: int):
        self.env = _ours(kind, B)  # built once: a procedural batch draws B scenarios at reset
        self.env.reset(seed=0)
        self.rng = np.random.default_rng(0)
        self.shape = (B, self.env.n_agents, 4)
        self.per_step = B * self.env.n_agents
        if kind.endswith("_desync"):
            self._desynchronise()
        self.window(0.0)  # warm-up

    def _desynchronise(self) -> None:
        """One episode of warm-up in which env b is restarted at step ``b L / B``: the envs'
        episodes are then spread evenly over its L steps, and ~B / L of them end (and
        auto-reset) at every step, as in a long training run."""
        core = self.env.core
        B, L = self.env.num_envs, int(core.max_cycles[0])
        for k in range(L):
            self.env.step(self.rng.uniform(-1, 1, self.shape))
            lo, hi = k * B // L, (k + 1) * B // L
            if hi > lo:
                core.restart(np.arange(lo, hi))

    def window(self, seconds: float) -> float:
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds or steps < 3:
            self.env.step(self.rng.uniform(-1, 1, self.shape))
            steps += 1
        return steps * self.per_step / (time.perf_counter() - start)

    def close(self) -> None:
        self.env.close()


class _Vmas:
    """VMAS ``transport`` with 3 agents on the CPU, one thread, random actions."""

    def __init__(self, B: int):
        import torch
        import vmas

        torch.set_num_threads(1)
        self.torch, self.B = torch, B
        self.env = vmas.make_env("transport", num_envs=B, device="cpu", continuous_actions=True,
                                 n_agents=3, seed=0)
        self.env.reset()
        self.gen = torch.Generator().manual_seed(0)
        self.window(0.0)

    def window(self, seconds: float) -> float:
        env, torch = self.env, self.torch
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds or steps < 3:
            acts = [torch.rand((self.B, 2), generator=self.gen) * 2 - 1 for _ in env.agents]
            _, _, dones, _ = env.step(acts)
            if dones.any():
                for i in torch.nonzero(dones).flatten().tolist():
                    env.reset_at(i)
            steps += 1
        return steps * self.B * 3 / (time.perf_counter() - start)


def _has_vmas() -> bool:
    try:
        import torch  # noqa: F401
        import vmas  # noqa: F401
    except ImportError:
        return False
    return True


def time_batch(kinds, B: int, seconds: float, runs: int, max_procedural: int
               ) -> tuple[dict, dict]:
    """Agent-steps/s of every kind (and VMAS when installed) at batch size B: ``runs`` rounds,
    each timing one window of ``seconds`` per env in turn, so that all of them share the
    machine's state at that moment (medians over the rounds); and our kinds' reset costs at B
    (:func:`reset_cost`)."""
    envs = {k: _Ours(k, B) for k in kinds if not (k.startswith("procedural")
                                                   and B > max_procedural)}
    if _has_vmas():
        envs["vmas"] = _Vmas(B)
    vals = {k: [] for k in envs}
    for _ in range(runs):
        for k, env in envs.items():
            vals[k].append(env.window(seconds))
    costs = {}
    for k, env in envs.items():
        if k != "vmas":
            if not k.endswith("_desync"):  # (measured in its windows)
                costs[k] = reset_cost(env.env)
            env.close()
    return {k: statistics.median(v) for k, v in vals.items()}, costs


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--kinds", nargs="+",
                   default=["example_a", "example_a_desync", "procedural_n5", "procedural_n16"])
    p.add_argument("--max-procedural", type=int, default=1024,
                   help="largest procedural batch (its reset draws B scenarios, ~15-35 ms each)")
    args = p.parse_args(argv)
    rows, costs = [], {}
    for B in tqdm(args.batches, desc="bench_vector"):
        speeds, cost = time_batch(args.kinds, B, args.seconds, args.runs, args.max_procedural)
        costs.update({(kind, B): c for kind, c in cost.items()})
        for kind, v in speeds.items():
            rows.append((kind, B, v, None if kind == "vmas" else bytes_per_env(kind, B)))
    print(f"\n{'env':<16}{'B':>6}{'agent-steps/s':>16}{'bytes/env':>12}{'vs VMAS':>10}"
          f"{'steady-state':>15}")
    vmas_at = {B: v for k, B, v, _ in rows if k == "vmas"}
    for kind, B, v, mem in rows:
        ratio = f"{v / vmas_at[B]:.2f}x" if B in vmas_at and kind != "vmas" else ""
        mem_s = f"{mem:,.0f}" if mem is not None else "-"
        steady = f"{steady_state(v, costs[kind, B]):,.0f}" if (kind, B) in costs else ""
        print(f"{kind:<16}{B:>6}{v:>16,.0f}{mem_s:>12}{ratio:>10}{steady:>15}")
    print()
    for (kind, B), (reset_s, length, _) in costs.items():
        print(f"{kind} B={B}: one env's auto-reset {1e3 * reset_s:.1f} ms, episodes of {length} "
              "steps (steady-state: every env resetting once per episode)")
    print()
    for api in APIS:
        over = statistics.median(layer_overhead(api=api).overhead for _ in range(args.runs))
        print(f"single env (B=1) env-layer overhead over its world, {api} API: {100 * over:.0f}%")


if __name__ == "__main__":
    main()
