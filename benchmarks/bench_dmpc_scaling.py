"""DMPC act time per agent-step vs team size and graph, and the batched DMPC vs a DAQP loop.

1. **Scaling**: ``DistributedMPC.act_array`` on the ideal backend in closed loop, teams of
   n = 3, 8, 16, 32 robots on the full and the ring graph (a hand-built circular team: the
   procedural generator stops at 8 robots), median time per step divided by n.
2. **Batch**: ``act_batch`` on B envs of Example A (and B) in one call, against a DAQP loop over
   the very QPs of that call (``record_qps``): ``--envs`` real closed-loop envs are replayed
   and tiled to B with small observation noise, so the QPs differ and warm starts follow a
   real trajectory.

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_dmpc_scaling.py            # both parts
    python benchmarks/bench_dmpc_scaling.py --part scaling --sizes 3 8 16 32 --steps 60
    python benchmarks/bench_dmpc_scaling.py --part batch --batch 1024 --replay 20
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nmm_envs.envs.coop_transport import CoopTransportEnv  # noqa: E402
from nmm_envs.task.scenario import example_a  # noqa: E402
from policies.dmpc import DistributedMPC, _daqp  # noqa: E402


def circle_team(n: int, graph: str):
    """Example A's reference with ``n`` robots on a circle, bases 0.5 m outside their EEs."""
    ang = 2 * np.pi * np.arange(n) / n
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    r_b = max(1.1, 0.22 * n)  # bases about 1.4 m apart
    r_e = r_b - 0.5  # within the arm's reach
    return example_a(
        ee_offsets=r_e * u,
        base_offsets=r_b * u,
        ee_init=r_e * u + [0.2, 0.05],
        base_init=r_b * u + [0.2, 0.05],
        graph=graph,
    )


def _env(scenario, seed=0, noise=0.0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CoopTransportEnv(scenario, backend="ideal", init_noise=noise)
        obs, _ = env.reset(seed=seed)
    return env, obs


def _stack(env, obs):
    return np.stack([obs[a] for a in env.possible_agents]).astype(np.float64)


def _fmt(env, a):
    return {
        ag: {"task": a[i, :2].astype(np.float32), "null": a[i, 2:].astype(np.float32)}
        for i, ag in enumerate(env.possible_agents)
    }


def scaling(sizes, steps: int) -> None:
    print(f"1. act time per agent-step, ideal backend, closed loop, median of {steps} steps")
    print(f"{'n':>4} {'graph':>6} {'step ms':>9} {'build ms':>9} {'solve ms':>9} {'us/agent':>9}")
    for n in sizes:
        for graph in ("full", "ring"):
            env, obs = _env(circle_team(n, graph))
            pol = DistributedMPC.from_env(env)
            t, b, s = [], [], []
            for k in range(steps + 5):
                a = pol.act_array(_stack(env, obs))
                if k >= 5:  # after the first preparations
                    i = pol.last_info
                    t.append(i["step_time"])
                    b.append(i["build_time"])
                    s.append(i["solve_time"])
                obs, *_ = env.step(_fmt(env, a))
                if not env.agents:
                    break
            env.close()
            mt, mb, ms = (1e3 * float(np.median(x)) for x in (t, b, s))
            print(f"{n:>4} {graph:>6} {mt:9.3f} {mb:9.3f} {ms:9.3f} {1e3 * mt / n:9.1f}")


def batch(scenario: str, B: int, n_real: int, replay: int, seed: int = 0) -> None:
    envs = [_env(scenario, seed=s, noise=0.02) for s in range(n_real)]
    pol_real = [DistributedMPC.from_env(e) for e, _ in envs]
    traj = []
    for _ in range(replay):
        O = np.stack([_stack(e, o) for e, o in envs])
        traj.append(O)
        acts = [p.act_array(O[b]) for b, p in enumerate(pol_real)]
        envs = [(e, e.step(_fmt(e, acts[b]))[0]) for b, (e, _) in enumerate(envs)]
    for e, _ in envs:
        e.close()
    rng = np.random.default_rng(seed)
    reps = -(-B // n_real)
    jitter = 1e-3 * rng.standard_normal((B,) + traj[0].shape[1:])
    pol = DistributedMPC.from_env(envs[0][0], record_qps=True)
    t_gpnn, t_daqp, worst = [], [], 0.0
    for k, O in enumerate(traj):
        batch_obs = np.tile(O, (reps, 1, 1))[:B] + jitter
        pol.clear_records()
        t0 = time.perf_counter()
        act = pol.act_batch(batch_obs)
        t1 = time.perf_counter()
        q = pol.recorded_qps()
        t2 = time.perf_counter()
        U = np.array([_daqp(q["B"][i], q["c"][i], q["A"], q["l"][i], q["h"][i])[0]
                      for i in range(len(q["c"]))])
        t3 = time.perf_counter()
        u = pol.last_info["u"].reshape(-1, 2)  # first inputs, one row per QP
        ok = np.array([s == "solved" for s in pol.last_info["status"]])
        worst = max(worst, float(np.abs(u[ok] - U[ok, :2]).max()))
        if k >= 2:  # after the first steps (no warm start yet, preparations)
            t_gpnn.append(t1 - t0)
            t_daqp.append(t3 - t2)
        assert act.shape[0] == B
    g, d = 1e3 * np.median(t_gpnn), 1e3 * np.median(t_daqp)
    K = len(q["c"])
    print(f"2. {scenario}: B = {B} envs ({K} QPs a step), median over {len(t_gpnn)} steps:"
          f" act_batch {g:.1f} ms (whole DMPC step), DAQP loop over the same QPs {d:.1f} ms"
          f" (solve only) -> {d / g:.1f}x; max |u_gpnn - u_daqp| {worst:.1e}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=("scaling", "batch", "both"), default="both")
    p.add_argument("--sizes", type=int, nargs="+", default=[3, 8, 16, 32])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--envs", type=int, default=8, help="real envs replayed in the batch")
    p.add_argument("--replay", type=int, default=12, help="steps replayed")
    args = p.parse_args(argv)
    if args.part in ("scaling", "both"):
        scaling(args.sizes, args.steps)
    if args.part in ("batch", "both"):
        for sc in ("example_a", "example_b"):
            batch(sc, args.batch, args.envs, args.replay)


if __name__ == "__main__":
    main()
