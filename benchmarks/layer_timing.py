"""How the single-env (B = 1) env layer is timed against its world: one home for both scripts.

``bench_env.py`` (both backends, the PettingZoo env) and ``bench_vector.py`` (the ideal backend,
the PettingZoo env and the natively batched env at B = 1) report

    overhead = (env time per step - world time per step) / world time per step

with :func:`layer_overhead`: rounds of one window of env steps and then one window of world
steps (``BatchIdealWorld.step`` / ``BatchPyBulletWorld.step`` alone with the same zero
commands, the world of a separate B = 1 env of the same scenario), both over the same steps of
an episode, so that this shared machine's load swings fall on both alike; the median of the
rounds' ratios. :func:`layer_breakdown` splits the batched env's layer at B = 1 into its parts
(what the remaining overhead is made of).

Run alone: ``OPENBLAS_NUM_THREADS=1 python benchmarks/layer_timing.py [--rounds 9]`` prints
the overheads of both APIs on the ideal backend and the breakdown.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from dataclasses import dataclass

import numba
import numpy as np

import nmm_envs
from nmm_envs.envs.coop_transport import CoopTransportEnv

__all__ = ["LayerTiming", "layer_breakdown", "layer_overhead", "per_step"]

APIS = ("pettingzoo", "batch")


def per_step(step, args: tuple, steps: int, warm: int = 20) -> float:
    """Seconds per call of ``step(*args)`` over ``steps`` calls after ``warm`` untimed ones."""
    for _ in range(warm):  # (the kernels compile at their first call)
        step(*args)
    start = time.perf_counter()
    for _ in range(steps):
        step(*args)
    return (time.perf_counter() - start) / steps


@dataclass(frozen=True)
class LayerTiming:
    """Medians over the rounds: the overhead (a fraction), env and world seconds per step."""

    overhead: float
    env_step: float
    world_step: float


def _env(api: str, backend: str):
    """The env of ``api`` (``APIS``) on ExampleA and its zero action."""
    if api == "pettingzoo":
        env = CoopTransportEnv("example_a", backend=backend, action_format="flat")
        env.reset(seed=0)
        return env, {a: np.zeros(4, np.float32) for a in env.agents}
    if api == "batch":
        env = nmm_envs.make_env("example_a", num_envs=1, backend=backend)
        return env, np.zeros((1, env.n_agents, 4))
    raise ValueError(f"api must be one of {APIS}, got {api!r}")


def layer_overhead(api: str = "pettingzoo", backend: str = "ideal", steps: int = 150,
                   rounds: int = 9) -> LayerTiming:
    """The env layer's overhead over its world at B = 1 (see the module docstring).

    Each window times ``steps`` steps of an episode from step 20 after a reset (the world's
    cost depends on the episode time: ExampleA's disturbance window is at 50-55 s).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (the start state's adjustment, shown once)
        env, action = _env(api, backend)
        bare = nmm_envs.make_env("example_a", num_envs=1, backend=backend)  # its world, B = 1
        u = np.zeros((1, bare.n_agents, 2))
        ratios, t_envs, t_worlds = [], [], []
        try:
            for _ in range(rounds):
                env.reset(seed=0)
                t_env = per_step(env.step, (action,), steps)
                bare.reset(seed=0)  # a new world at the episode's start
                t_world = per_step(bare.core.world.step, (u, u), steps)
                ratios.append((t_env - t_world) / t_world)
                t_envs.append(t_env)
                t_worlds.append(t_world)
        finally:
            env.close()
            bare.close()
    return LayerTiming(statistics.median(ratios), statistics.median(t_envs),
                       statistics.median(t_worlds))


class _Clock:
    """Wraps callables to add their seconds per call to a shared total by name."""

    def __init__(self):
        self.total: dict[str, float] = {}

    def wrap(self, name: str, fn):
        total = self.total
        total.setdefault(name, 0.0)

        def timed(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            total[name] += time.perf_counter() - t
            return out

        return timed


@numba.njit
def _passing(*args):  # pragma: no cover - compiled
    """Nothing, compiled for the arguments given: what passing them costs (numba's dispatch
    and unboxing) without a kernel's arithmetic."""
    return 0


def layer_breakdown(steps: int = 150, rounds: int = 20) -> dict[str, float]:
    """Microseconds per step of the batched env's layer at B = 1, by part (ideal backend).

    The parts are timed by wrapping the calls of one env (each wrap adds ~0.1-0.2 us), and the
    two compiled kernels of the task's step and the observation are also replayed alone with
    their last arguments: in full, and through an empty compiled function of the same
    arguments (what passing them costs). Alone, with the caches hot, a kernel runs faster
    than in the step, where the world's step runs between its calls. Keys: ``step`` (the
    env's step), ``world``, ``task`` (its step), ``observe``, ``action parse``, ``action
    clip``, ``rest`` (the env's step minus world, task, observe, action parse and clip:
    infos, outcome, Python glue), and for K in ``task kernel`` and ``observation kernel``:
    ``K, in the step``, ``K, alone`` and ``K, alone: arguments``.
    """
    from nmm_envs.envs import core as core_m
    from nmm_envs.envs import observation as obs_m
    from nmm_envs.envs import vector as vec_m
    from nmm_envs.sim.ideal_world import BatchIdealWorld
    from nmm_envs.task import step_kernel as sk

    clock, seen = _Clock(), {}
    saved = [(vec_m, "as_batch_actions"), (core_m, "_apply_actions"),
             (obs_m, "_observe_served")]
    originals = {name: getattr(mod, name) for mod, name in saved}
    kernels = dict(sk._KERNELS)
    world_step = BatchIdealWorld.step_unchecked

    def recording(name, fn):
        timed = clock.wrap(f"{name}, in the step", fn)

        def rec(*args):
            seen[name] = (fn, args)
            return timed(*args)
        return rec

    env = nmm_envs.make_env("example_a", num_envs=1)
    core = env.core
    try:
        vec_m.as_batch_actions = clock.wrap("action parse", originals["as_batch_actions"])
        core_m._apply_actions = clock.wrap("action clip", originals["_apply_actions"])
        obs_m._observe_served = recording("observation kernel", originals["_observe_served"])
        for k, fn in kernels.items():
            sk._KERNELS[k] = recording("task kernel", fn)
        step = clock.wrap("step", env.step)
        BatchIdealWorld.step_unchecked = clock.wrap("world", world_step)
        core.task.advance = clock.wrap("task", core.task.advance)
        core.observe = clock.wrap("observe", core.observe)
        action = np.zeros((1, env.n_agents, 4))
        for r in range(rounds + 1):
            # round 0 warms up (compiles); a reset's own calls (its observation) are not a step's
            kept = dict.fromkeys(clock.total, 0.0) if r == 1 else dict(clock.total)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # (the start state's adjustment, shown once)
                env.reset(seed=0)
            clock.total.update(kept)
            for _ in range(steps):
                step(action)
    finally:
        BatchIdealWorld.step_unchecked = world_step
        for mod, name in saved:
            setattr(mod, name, originals[name])
        sk._KERNELS.update(kernels)
        env.close()
    out = {k: 1e6 * v / (steps * rounds) for k, v in clock.total.items()}
    out["rest"] = out["step"] - sum(out[k] for k in ("world", "task", "observe", "action parse",
                                                     "action clip"))
    for name, (fn, args) in seen.items():
        out[f"{name}, alone"] = 1e6 * min(per_step(fn, args, 20000) for _ in range(5))
        out[f"{name}, alone: arguments"] = 1e6 * min(per_step(_passing, args, 20000)
                                                     for _ in range(5))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=9)
    args = p.parse_args(argv)
    for api in APIS:
        t = layer_overhead(api=api, rounds=args.rounds)
        print(f"{api:<11} env {1e6 * t.env_step:6.1f} us/step, world {1e6 * t.world_step:6.1f} "
              f"us/step: env layer +{100 * t.overhead:.0f}%")
    print("\nthe batched env's step at B = 1, us per step (one run; a wrapped call adds ~0.2 us)")
    for name, us in layer_breakdown().items():
        print(f"  {name:<38}{us:8.1f}")


if __name__ == "__main__":
    main()
