"""Running leaderboard episodes: the per-episode record, local-process / Ray execution, cache.

One episode is (policy, task, episode seed) -> a record (a flat JSON-able dict): the env's
episode summary (``info[agent]["episode_summary"]``: delivered, RMS EE / base / velocity /
synchronisation / formation errors, peak |u|, saturation fraction, collision steps, peak
internal force, steps, failure), the controller's compute time per step (time spent in
``policy.act``: mean and 95th percentile, seconds), the episode's wall time, and the keys that
identify it (suite version, policy and its fingerprint, task and its fingerprint, seed).

Episodes of ideal-backend tasks run batched: all missing episodes of one (policy, task) in one
:class:`~nmm_envs.envs.vector.BatchTransportEnv` (:mod:`baselines.batch_eval`). Episodes (or
batches) run (:mod:`baselines.executors`) in local processes (``workers`` > 1,
:class:`~concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start method), in this
process (``workers=1``), or as Ray tasks (``ray_address``). The process that runs an episode
writes its record to the cache at once, one JSON file per (policy, task, seed), atomically (temp
file + :func:`os.replace`), so a ``kill -9`` of the parent loses only the episodes in flight;
worker processes end when the parent dies (``PR_SET_PDEATHSIG`` on Linux, plus a thread watching
the parent pid). A rerun, or a run after an interruption, loads finished episodes and computes
only the missing ones. A cache entry is used only if its key matches (suite version, policy
fingerprint, task fingerprint -- which covers episode-length caps and backend -- and a hash of
the ``nmm_envs`` source) and it passes validation and its checksum; an invalid entry is
recomputed with a warning. Episodes are claimed before they run, so concurrent runs on one cache
compute each episode once (one waits for the other's records); the cache folder is checked for
writability before any episode runs. See :mod:`baselines.episode_cache`.

Episodes are deterministic given the seed: the env seeds its initial-state noise from it and
the policy is reset with it, so reruns give the same numbers (timing fields aside:
:data:`TIMING_FIELDS`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .episode_cache import CacheError, Claims, atomic_write, check_writable, read_record, seal
from .executors import EpisodeError, RayUnavailable, execute
from .registry import PolicyError, PolicySpec, PolicyUnavailable
from .stats import METRICS
from .suite import Suite, Task

__all__ = [
    "DEFAULT_CACHE",
    "EPISODE_METRICS",
    "TIMING_FIELDS",
    "Cache",
    "CacheError",
    "EpisodeError",
    "Job",
    "atomic_write",
    "RayUnavailable",
    "default_workers",
    "env_fingerprint",
    "evaluate",
    "run_episode",
]

DEFAULT_CACHE = Path("outputs/leaderboard/cache")
EPISODE_METRICS = ("delivered",) + tuple(m for m in METRICS if not m.startswith("act_time"))
"""Numeric fields copied from the env's episode summary (plus ``failure``, a string or None)."""
TIMING_FIELDS = ("act_time_mean_s", "act_time_p95_s", "wall_time_s")
"""Fields that measure time and so differ between reruns."""


@dataclass(frozen=True)
class Job:
    """One episode to evaluate."""

    policy: PolicySpec
    task: Task
    episode: int
    seed: int


def default_workers() -> int:
    """``min(2, cpu count)``."""
    return max(1, min(2, os.cpu_count() or 1))


def env_fingerprint() -> str:
    """Hash of the ``nmm_envs`` package source (part of every cache key)."""
    import nmm_envs

    root = Path(nmm_envs.__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


@contextlib.contextmanager
def _quiet_stdout():
    """Point file descriptor 1 at /dev/null for the duration (where it is a real fd)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stdout.flush()
    saved, devnull = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def run_episode(spec: PolicySpec, task: Task, seed: int) -> dict:
    """Run one episode and return its measurements (summary metrics and timing).

    Parameters
    ----------
    spec : PolicySpec
        The policy.
    task : Task
        The task (scenario, backend, episode length, initial-state noise).
    seed : int
        Seeds the env (``reset(seed=seed)``) and the policy (``reset(seed=seed)``).

    Returns
    -------
    dict
        :data:`EPISODE_METRICS`, ``failure`` and :data:`TIMING_FIELDS`.
    """
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        env = task.make_env()
        try:
            policy = spec.build(env)
            policy.reset(seed=seed)
            with _quiet_stdout():  # PyBullet's C code prints "argv[0]=" on every connect
                obs, _ = env.reset(seed=seed)
            times, infos = [], {}
            while env.agents:
                t0 = time.perf_counter()
                actions = policy.act(obs)
                times.append(time.perf_counter() - t0)
                obs, _, _, _, infos = env.step(actions)
        finally:
            env.close()
    summary = next(iter(infos.values()))["episode_summary"]
    out = {k: summary[k] for k in EPISODE_METRICS}
    out["delivered"] = bool(out["delivered"])
    out["collision_steps"] = int(out["collision_steps"])
    out["steps"] = int(out["steps"])
    out["failure"] = summary["failure"]
    t = np.asarray(times)
    out["act_time_mean_s"] = float(t.mean()) if t.size else 0.0
    out["act_time_p95_s"] = float(np.percentile(t, 95)) if t.size else 0.0
    out["wall_time_s"] = time.perf_counter() - start
    return out


def _key(job: Job, suite: Suite, env_fp: str) -> dict:
    return {
        "suite_version": suite.version,
        "policy": job.policy.name,
        "policy_fingerprint": job.policy.fingerprint,
        "task": job.task.task_id,
        "task_fingerprint": job.task.fingerprint(),
        "env_fingerprint": env_fp,
        "seed": job.seed,
    }


def _record(job: Job, suite: Suite, key: dict, result: dict, compatible: bool = True) -> dict:
    rec = {
        **key,
        "suite": suite.name,
        "episode": job.episode,
        "backend": job.task.backend,
        "compatible": compatible,
    }
    rec.update(result)
    return rec


def _incompatible_result() -> dict:
    out = {k: None for k in EPISODE_METRICS + TIMING_FIELDS}
    out.update(delivered=False, steps=0, failure="incompatible")
    return out


class Cache:
    """One JSON file per (policy, task, seed) under ``root/<suite version>/<policy slug>/``.

    Records are sealed and validated (:mod:`baselines.episode_cache`); claims keep concurrent
    runs on one cache from computing an episode twice.
    """

    def __init__(self, root):
        self.root = Path(root)

    def path(self, job: Job, suite: Suite) -> Path:
        fname = f"{job.task.task_id}-{job.task.fingerprint()[:8]}__seed{job.seed}.json"
        return self.root / suite.version / job.policy.slug / fname

    def load(self, job: Job, suite: Suite, key: dict) -> dict | None:
        """The cached record of ``job`` if present, readable, keyed by ``key`` and valid
        (:func:`~baselines.episode_cache.validate`; an invalid one warns); else None."""
        return read_record(self.path(job, suite), key)

    def store(self, job: Job, suite: Suite, record: dict) -> Path:
        """Write ``record`` atomically (:func:`atomic_write`)."""
        p = self.path(job, suite)
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(p, lambda f: json.dump(record, f, indent=1, sort_keys=True, allow_nan=False))
        return p


def _run_and_store(runner, jobs, suite: Suite, keys, cache_root, batched: bool) -> list[dict]:
    """Run the episodes ``jobs`` (one, or all of one (policy, task) with ``batched``) and, with
    a cache, write their sealed records there at once (in the worker, so that a killed parent
    loses only the episodes in flight). Returns the records.

    ``runner(spec, task, seed) -> dict``, or with ``batched``
    ``runner(spec, task, seeds) -> list of dict`` (:func:`baselines.batch_eval.run_batch`).
    """
    job0 = jobs[0]
    if batched:
        results = runner(job0.policy, job0.task, [j.seed for j in jobs])
    else:
        results = [runner(j.policy, j.task, j.seed) for j in jobs]
    recs = []
    for job, key, result in zip(jobs, keys, results, strict=True):
        rec = seal(_record(job, suite, key, result), key)
        if cache_root is not None:
            Cache(cache_root).store(job, suite, rec)
        recs.append(rec)
    return recs


def _stamp(path: Path) -> int | None:
    """The file's modification time, ns (None if it does not exist)."""
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


def _check_cache_paths(cache: Cache, jobs, suite: Suite) -> None:
    """Fail before any episode runs if the cache cannot take the records of ``jobs``."""
    check_writable(cache.root, "cache folder")
    for job in jobs:
        p = cache.path(job, suite)
        if p.is_dir():
            raise CacheError(f"cache entry {str(p)!r} is a directory, not a file")
        if p.parent.exists() and not p.parent.is_dir():
            raise CacheError(f"cache folder {str(p.parent)!r} is a file, not a folder")


def _compatibility(specs, suite: Suite) -> dict:
    """{(policy name, task id): error message or None}; builds each policy once per task."""
    out = {}
    envs = {}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        for task in suite.tasks:
            envs[task.task_id] = task.make_env()
        for spec in specs:
            for task in suite.tasks:
                try:
                    spec.build(envs[task.task_id])
                    out[spec.name, task.task_id] = None
                except PolicyError as exc:
                    if spec.kind != "sb3" or isinstance(exc, PolicyUnavailable):
                        raise
                    out[spec.name, task.task_id] = str(exc)
                except Exception as exc:  # noqa: BLE001 - a reference policy that cannot start
                    raise PolicyError(
                        f"policy {spec.name!r} cannot be built for task {task.task_id!r}: "
                        f"{type(exc).__name__}: {exc}"
                    ) from exc
            if all(out[spec.name, t] for t in suite.task_ids):
                raise PolicyError(
                    f"{spec.name} is incompatible with every task of suite {suite.name!r}; "
                    f"first: {out[spec.name, suite.task_ids[0]]}"
                )
    for env in envs.values():
        env.close()
    return out


def evaluate(
    specs,
    suite: Suite,
    *,
    workers: int | None = None,
    cache_dir=DEFAULT_CACHE,
    ray_address: str | None = None,
    progress: bool = True,
    runner=run_episode,
    batch_runner="default",
) -> list[dict]:
    """Evaluate every policy on every episode of ``suite``; the records in a fixed order.

    Parameters
    ----------
    specs : sequence of PolicySpec
        Resolved policies (:func:`baselines.registry.resolve`).
    suite : Suite
        The tasks and their episode seeds.
    workers : int, optional
        Local processes (default :func:`default_workers`); 1 runs in this process.
    cache_dir : path or None
        Cache folder; None disables the cache.
    ray_address : str, optional
        Run episodes as Ray tasks on this cluster (``"auto"``, ``"ray://host:10001"``, or
        ``"local"`` to start a local instance; an already initialised Ray is used as is).
    progress : bool
        Show a tqdm bar.
    runner : callable
        ``runner(spec, task, seed) -> dict`` (default :func:`run_episode`); must be picklable
        for worker processes and Ray.
    batch_runner : callable or None
        ``batch_runner(spec, task, seeds) -> list of dict`` for ideal-backend tasks: all
        missing episodes of one (policy, task) in one batched env (default
        :func:`baselines.batch_eval.run_batch` when ``runner`` is the default; None runs every
        episode on its own).

    Returns
    -------
    list of dict
        One record per (policy, task, seed), in policy, task, seed order. A learned model whose
        spaces do not fit a task gets records with ``compatible=False``, ``failure=
        "incompatible"``, ``delivered=False`` and None metrics for that task.

    Raises
    ------
    PolicyError
        A reference policy cannot be built, or a model fits no task of the suite.
    EpisodeError
        An episode raised (finished episodes stay cached).
    """
    from tqdm.auto import tqdm

    if batch_runner == "default":
        from .batch_eval import run_batch

        batch_runner = run_batch if runner is run_episode else None
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    specs = list(specs)
    cache = Cache(cache_dir) if cache_dir is not None else None
    env_fp = env_fingerprint()
    jobs = [
        Job(s, t, e, seed)
        for s in specs
        for t in suite.tasks
        for e, seed in enumerate(t.episode_seeds)
    ]
    if cache is not None:
        _check_cache_paths(cache, jobs, suite)  # before any episode runs
    compat = _compatibility(specs, suite)
    keys = [_key(job, suite, env_fp) for job in jobs]
    records: dict[int, dict] = {}
    todo = []
    seen: dict[int, int | None] = {}  # each record file's mtime when we looked (None: absent)
    for i, job in enumerate(jobs):
        reason = compat[job.policy.name, job.task.task_id]
        if reason is not None:
            records[i] = _record(job, suite, keys[i], _incompatible_result(), compatible=False)
            records[i]["incompatible_reason"] = reason
            continue
        if cache is not None:
            seen[i] = _stamp(cache.path(job, suite))
        hit = cache.load(job, suite, keys[i]) if cache is not None else None
        if hit is not None:
            records[i] = _unsealed(hit)
        else:
            todo.append(i)
    bar = tqdm(
        total=len(jobs),
        initial=len(jobs) - len(todo),
        disable=not progress,
        desc=f"{suite.name} episodes",
        unit="ep",
    )
    claims = Claims(cache.root) if cache is not None else None
    cache_root = None if cache is None else str(cache.root)
    index = {id(jobs[i]): i for i in todo}

    def done(job: Job, rec: dict) -> None:
        i = index[id(job)]
        records[i] = _unsealed(rec)
        if claims is not None:
            claims.release(cache.path(job, suite))
        bar.update(1)

    try:
        waiting = todo
        while waiting:
            mine, others = [], []
            for i in waiting:
                if cache is not None:
                    path = cache.path(jobs[i], suite)
                    if not claims.try_claim(path):  # another live run holds it now
                        others.append(i)
                        continue
                    # ours now; a record written since we looked comes from a run that
                    # finished it (records are written before claims are released)
                    stamp = _stamp(path)
                    if stamp is not None and stamp != seen[i]:
                        seen[i] = stamp
                        hit = cache.load(jobs[i], suite, keys[i])
                        if hit is not None:
                            claims.release(path)
                            records[i] = _unsealed(hit)
                            bar.update(1)
                            continue
                mine.append(i)
            items = _items(mine, jobs, keys, suite, cache_root, runner, batch_runner)
            execute(items, workers, ray_address, done)
            waiting = others
            if waiting:
                time.sleep(0.2)  # episodes claimed by a concurrent run: wait for its records
    finally:
        if claims is not None:
            claims.release_all()
        bar.close()
    return [records[i] for i in range(len(jobs))]


def _items(todo, jobs, keys, suite, cache_root, runner, batch_runner) -> list:
    """(jobs, args of :func:`_run_and_store`) work items: ideal-backend episodes of one
    (policy, task) together (with a ``batch_runner``), every other episode on its own."""
    groups: dict = {}
    items = []
    for i in todo:
        job = jobs[i]
        if batch_runner is not None and job.task.backend == "ideal":
            groups.setdefault((job.policy.name, job.task.task_id), []).append(i)
        else:
            items.append(([job], (runner, [job], suite, [keys[i]], cache_root, False)))
    for idx in groups.values():
        group = [jobs[i] for i in idx]
        items.append((group, (batch_runner, group, suite, [keys[i] for i in idx], cache_root,
                              True)))
    return items


def _unsealed(record: dict) -> dict:
    """A record without its cache checksum (a storage detail that covers timing fields)."""
    return {k: v for k, v in record.items() if k != "checksum"}
