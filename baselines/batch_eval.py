"""Batched leaderboard episodes: every episode of one (policy, task) as one batched env.

On the ideal backend a task's episodes run together: one
:class:`~nmm_envs.envs.vector.BatchTransportEnv` with an env per episode seed, and the policy's
:meth:`~policies.base.Policy.act_batch` acting for all of them in one call per step. Each env
keeps stepping (and auto-resets) until every episode has finished once; an episode's record is
its env's summary at its first end, so it is the episode a single env seeded with the same seed
would run (to rounding: ``tests/test_vector.py``). The controller's time per step is the
batched call's time divided by the number of envs.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from nmm_envs.task.transport import FAILURES

__all__ = ["run_batch"]


def run_batch(spec, task, seeds) -> list[dict]:
    """Run the episodes ``seeds`` of ``task`` with policy ``spec`` in one batch.

    Parameters
    ----------
    spec : PolicySpec
    task : Task
        An ideal-backend task.
    seeds : sequence of int
        Episode seeds (env b is reset with ``seeds[b]``; the policy with ``seeds[0]``).

    Returns
    -------
    list of dict
        One result per seed, with the fields of :func:`baselines.evaluate.run_episode`.
    """
    from .evaluate import EPISODE_METRICS

    seeds = [int(s) for s in seeds]
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        env = task.make_batch_env(len(seeds))
        try:
            policy = spec.build(env)
            policy.reset(seed=seeds[0])
            obs, _ = env.reset(seed=seeds)
            B = len(seeds)
            finished = np.zeros(B, dtype=bool)
            summaries: list[dict | None] = [None] * B
            times = []
            while not finished.all():
                t0 = time.perf_counter()
                # float32, the action space's dtype: what ``Policy.act`` hands a single env
                actions = np.asarray(policy.act_batch(obs), dtype=np.float32)
                times.append((time.perf_counter() - t0) / B)
                obs, _, term, trunc, info = env.step(actions)
                done = term | trunc
                if done.any():
                    table = info["episode_summary"]
                    for b in np.nonzero(done & ~finished)[0]:
                        summaries[b] = {k: v[b] for k, v in table.items()}
                    finished |= done
                    policy.reset_envs(done)  # those envs start their next episode
        finally:
            env.close()
    wall = (time.perf_counter() - start) / len(seeds)
    t = np.asarray(times)
    out = []
    for s in summaries:
        rec = {k: float(s[k]) for k in EPISODE_METRICS}
        rec["delivered"] = bool(s["delivered"])
        rec["collision_steps"] = int(s["collision_steps"])
        rec["steps"] = int(s["steps"])
        rec["failure"] = FAILURES[int(s["failure"])]
        rec["act_time_mean_s"] = float(t.mean())
        rec["act_time_p95_s"] = float(np.percentile(t, 95))
        rec["wall_time_s"] = wall
        out.append(rec)
    return out
