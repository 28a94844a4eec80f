"""Evaluation during training: success rate and RMS EE error on the suite's tasks (ideal).

:func:`evaluate_batched` runs one full-length episode in each of ``episodes`` batched envs of
every task of the leaderboard's default suite (:mod:`baselines.suite`), on the ``ideal``
backend, with the suite's episode seeds, ``init_noise`` and ``max_cycles``, and reports per
task the fraction delivered and the mean of the episodes' RMS EE tracking error
(``rms_ee_err`` of the episode summary). :class:`EvalCallback` calls it every
``eval_every`` agent steps during SB3 training with the current deterministic policy (the
same observation transform and normalisation as in training) and appends a row per
evaluation to ``eval.csv``: ``agent_steps, wall_s, success, rms_ee, <task>_success,
<task>_rms_ee ...``.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["EvalCallback", "evaluate_batched", "suite_tasks"]


def suite_tasks(suite: str = "default", backend: str = "ideal") -> list:
    """The suite's tasks, moved to ``backend`` (default: the ideal one)."""
    from dataclasses import replace

    from baselines.suite import get_suite

    return [replace(t, backend=backend) for t in get_suite(suite).tasks]


def evaluate_batched(act: Callable[[np.ndarray], np.ndarray], tasks, neighbour_slots=None,
                     episodes: int | None = None, max_cycles: int | None = None) -> dict:
    """Deterministic episodes of every task on batched ideal envs.

    Parameters
    ----------
    act : callable
        ``(N, size) observations -> (N, 4)`` actions, in the layout of ``neighbour_slots``.
    tasks : list of baselines.suite.Task
        Ideal-backend tasks (see :func:`suite_tasks`).
    neighbour_slots : int, optional
        The envs' K (None: the full per-team layout).
    episodes : int, optional
        Episodes per task (default: the task's ``n_episodes``); episode e uses seed
        ``first_seed + e``.
    max_cycles : int, optional
        Cap on the episode length (default: the task's).

    Returns
    -------
    dict
        ``{task_id: {"episodes", "success", "rms_ee", "failures"}}``.
    """
    from nmm_envs.envs.vector import BatchTransportEnv

    out = {}
    for task in tasks:
        B = int(episodes or task.n_episodes)
        cap = max_cycles if max_cycles is not None else task.max_cycles
        env = BatchTransportEnv(num_envs=B, scenario=task.build_scenario(), backend="ideal",
                                max_cycles=cap, init_noise=task.init_noise,
                                neighbour_slots=neighbour_slots)
        obs, _ = env.reset(seed=task.first_seed)
        n = env.n_agents
        done = np.zeros(B, bool)
        delivered = np.zeros(B, bool)
        failed = np.zeros(B, bool)
        rms = np.zeros(B)
        while not done.all():
            a = act(obs.reshape(B * n, -1)).reshape(B, n, 4)
            obs, _, term, trunc, info = env.step(a)
            new = (term | trunc) & ~done
            if new.any():
                s = info["episode_summary"]
                delivered[new] = s["delivered"][new] > 0
                failed[new] = s["failure"][new] > 0
                rms[new] = s["rms_ee_err"][new]
                done |= new
        env.close()
        out[task.task_id] = {"episodes": B, "success": float(delivered.mean()),
                             "rms_ee": float(rms.mean()), "failures": int(failed.sum())}
    return out


def _eval_callback_base():
    from stable_baselines3.common.callbacks import BaseCallback

    return BaseCallback


class EvalCallback(_eval_callback_base()):
    """Evaluate the training policy every ``eval_every`` agent steps (see the module docstring).

    Parameters
    ----------
    eval_every : int
        Agent steps between evaluations (checked at the end of each rollout); one more at
        the end of training.
    csv_path : Path
        Where rows are appended (header written first).
    layout : ObservationLayout
        The training layout (for the observation transform).
    obs_transform : str
        The training observation transform.
    neighbour_slots : int or None
    episodes, max_cycles : int, optional
        See :func:`evaluate_batched`.
    on_eval : callable, optional
        Called with ``(callback, results)`` after each evaluation (e.g. to save the best).
    """

    def __init__(self, eval_every: int, csv_path, layout, obs_transform: str = "none",
                 neighbour_slots=None, episodes=None, max_cycles=None, on_eval=None):
        super().__init__()
        self.eval_every = int(eval_every)
        self.csv_path = Path(csv_path)
        self.layout, self.obs_transform = layout, obs_transform
        self.neighbour_slots = neighbour_slots
        self.episodes, self.max_cycles = episodes, max_cycles
        self.on_eval = on_eval
        self.tasks = suite_tasks()
        self.history: list[dict] = []
        self._next = 0
        self._t0 = time.perf_counter()

    def _act(self, obs: np.ndarray) -> np.ndarray:
        from policies.learned import transform_observation

        x = transform_observation(obs, self.layout, self.obs_transform)
        norm = self.model.get_vec_normalize_env()
        if norm is not None:
            x = norm.normalize_obs(x)
        a, _ = self.model.predict(np.asarray(x, np.float32), deterministic=True)
        return np.asarray(a, np.float64)

    def evaluate(self) -> dict:
        """Run one evaluation now, record and return it."""
        res = evaluate_batched(self._act, self.tasks, self.neighbour_slots, self.episodes,
                               self.max_cycles)
        row = {"agent_steps": int(self.num_timesteps),
               "wall_s": round(time.perf_counter() - self._t0, 1),
               "success": float(np.mean([r["success"] for r in res.values()])),
               "rms_ee": float(np.mean([r["rms_ee"] for r in res.values()]))}
        for tid, r in res.items():
            row[f"{tid}_success"] = r["success"]
            row[f"{tid}_rms_ee"] = round(r["rms_ee"], 5)
        new = not self.csv_path.exists() or not self.history
        with self.csv_path.open("w" if new else "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)
        self.history.append(row)
        if self.logger is not None:
            self.logger.record("eval/success", row["success"])
            self.logger.record("eval/rms_ee", row["rms_ee"])
        if self.on_eval is not None:
            self.on_eval(self, res)
        return row

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        self._next = self.num_timesteps + self.eval_every

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.num_timesteps >= self._next:
            self._next = self.num_timesteps + self.eval_every
            row = self.evaluate()
            print(f"[eval] {row['agent_steps']:>10d} agent steps  success {row['success']:.2f}  "
                  f"rms_ee {row['rms_ee']:.4f} m  ({row['wall_s']:.0f} s)", flush=True)

    def _on_training_end(self) -> None:
        if not self.history or self.history[-1]["agent_steps"] != self.num_timesteps:
            self.evaluate()
