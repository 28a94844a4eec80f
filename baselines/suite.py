"""The versioned benchmark suites of the leaderboard: fixed lists of tasks and episode seeds.

Suite ``default`` (``SUITE_VERSION = "v1"``), on the ``ideal`` backend, full-length episodes
(the scenario's ``max_cycles``: 10% beyond its nominal duration), 30 episodes per task (seeds
0..29), each episode's initial EE and base positions perturbed by ``init_noise = 0.02`` m drawn
from the episode seed (``env.reset(seed=...)``), so episodes differ. A task's episodes run as
one batched env (:mod:`baselines.batch_eval`). Suite ``pybullet`` holds the same tasks on the
PyBullet backend (the product's physics) with 5 episodes each: the sim-to-sim check of a policy
trained on the ideal model, run episode by episode in worker processes.

========================  ======  =========  ========  ========  ==================================
task id                   robots  obstacles  graph     duration  scenario
========================  ======  =========  ========  ========  ==================================
``ExampleA-v0``           3       0          full      100 s     the paper's Example A
``ExampleB-v0``           3       2          full      150 s     the paper's Example B
``Procedural-n2-s7-v0``   2       3          line       89 s     ``procedural(7, n_robots=2)``
``Procedural-n3-s0-v0``   3       3          line      108 s     ``procedural(0, n_robots=3)``
``Procedural-n4-s1-v0``   4       2          ring       84 s     ``procedural(1, n_robots=4)``
``Procedural-n5-s2-v0``   5       4          full       81 s     ``procedural(2, n_robots=5,
                                                                 graphs="full")``
========================  ======  =========  ========  ========  ==================================

The procedural seeds were picked for short paths and varied team size, obstacle count and graph;
each passes :func:`~nmm_envs.task.procedural.clearances`.

Cost: one episode of every task is at most 6,731 control steps. The default suite (30 episodes
per task, batched) is 6 batched runs of at most 1,650 steps per policy; the ``pybullet`` suite
runs 3-6 ms per PyBullet step plus the policy's own time per episode. ``--quick`` caps every
episode at ``QUICK_MAX_CYCLES`` steps and runs ``QUICK_EPISODES`` per task (no delivery is
possible in a capped episode: use it to check a policy runs, not to rank).

Suite ``mini`` (for tests): two of the tasks on the ``ideal`` backend, 2 episodes each,
40 steps.

A change to the tasks, the episode seeds or the environment's behaviour bumps
``SUITE_VERSION``; results of different versions never share a cache entry.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace

__all__ = [
    "QUICK_EPISODES",
    "QUICK_MAX_CYCLES",
    "SUITES",
    "SUITE_VERSION",
    "Suite",
    "Task",
    "TaskError",
    "get_suite",
]

SUITE_VERSION = "v1"
QUICK_MAX_CYCLES = 150
"""Step cap of ``--quick`` runs."""
QUICK_EPISODES = 1
"""Episodes per task of ``--quick`` runs."""


class TaskError(ValueError):
    """An unknown suite or task name, or an invalid task definition."""


@dataclass(frozen=True)
class Task:
    """One benchmark task: a fixed scenario, backend, episode count and episode length.

    Parameters
    ----------
    task_id : str
        Name on the leaderboard, e.g. ``"ExampleA-v0"``.
    scenario : str
        ``"example_a"``, ``"example_b"`` or ``"procedural"``.
    seed : int, optional
        Seed of :func:`~nmm_envs.task.procedural.procedural` (procedural tasks only).
    overrides : tuple of (str, value)
        :class:`~nmm_envs.task.procedural.ProceduralConfig` fields to replace (procedural only).
    backend : {"pybullet", "ideal"}
        Physics backend.
    n_episodes : int
        Episodes per policy; episode e uses env seed ``first_seed + e``.
    max_cycles : int, optional
        Episode length cap in control steps (default: the scenario's ``max_cycles``).
    init_noise : float
        Std (m) of the per-episode perturbation of the initial EE and base positions.
    first_seed : int
        Seed of the first episode.
    """

    task_id: str
    scenario: str
    seed: int | None = None
    overrides: tuple = ()
    backend: str = "pybullet"
    n_episodes: int = 3
    max_cycles: int | None = None
    init_noise: float = 0.02
    first_seed: int = 0

    def __post_init__(self) -> None:
        if self.scenario not in ("example_a", "example_b", "procedural"):
            raise TaskError(f"task {self.task_id!r}: unknown scenario {self.scenario!r}")
        if (self.scenario == "procedural") != (self.seed is not None):
            raise TaskError(f"task {self.task_id!r}: a seed is given iff the task is procedural")
        if self.backend not in ("pybullet", "ideal"):
            raise TaskError(f"task {self.task_id!r}: unknown backend {self.backend!r}")
        if int(self.n_episodes) != self.n_episodes or self.n_episodes < 1:
            raise TaskError(f"task {self.task_id!r}: n_episodes must be a positive int")
        if self.max_cycles is not None and (
            int(self.max_cycles) != self.max_cycles or self.max_cycles < 1
        ):
            raise TaskError(f"task {self.task_id!r}: max_cycles must be a positive int or None")

    @property
    def episode_seeds(self) -> list[int]:
        """The env seeds of this task's episodes."""
        return [self.first_seed + e for e in range(self.n_episodes)]

    def build_scenario(self):
        """The task's :class:`~nmm_envs.task.scenario.Scenario` (deterministic)."""
        if self.scenario == "procedural":
            from nmm_envs.task.procedural import procedural

            return procedural(self.seed, **dict(self.overrides))
        from nmm_envs.task.library import resolve_scenario

        return resolve_scenario(self.scenario)

    def make_env(self, scenario=None):
        """A fresh (not yet reset) :class:`~nmm_envs.envs.coop_transport.CoopTransportEnv`."""
        from nmm_envs.envs.coop_transport import CoopTransportEnv

        return CoopTransportEnv(
            self.build_scenario() if scenario is None else scenario,
            backend=self.backend,
            max_cycles=self.max_cycles,
            init_noise=self.init_noise,
        )

    def make_batch_env(self, num_envs: int):
        """A fresh :class:`~nmm_envs.envs.vector.BatchTransportEnv` of ``num_envs`` copies of
        this task (one per episode; reset with the episode seeds)."""
        from nmm_envs.envs.vector import BatchTransportEnv

        return BatchTransportEnv(
            num_envs=num_envs,
            scenario=self.build_scenario(),
            backend=self.backend,
            max_cycles=self.max_cycles,
            init_noise=self.init_noise,
        )

    def spec(self) -> dict:
        """A JSON-able description (part of every cache key)."""
        d = asdict(self)
        d["overrides"] = [list(kv) for kv in self.overrides]
        return d

    def fingerprint(self) -> str:
        """Short hash of :meth:`spec`."""
        blob = json.dumps(self.spec(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class Suite:
    """A named, versioned, ordered set of tasks."""

    name: str
    tasks: tuple[Task, ...]
    version: str = SUITE_VERSION
    capped: dict = field(default_factory=dict, compare=False)
    """How the suite was shortened (``{"max_cycles": .., "n_episodes": ..}``), empty if not."""

    @property
    def key(self) -> str:
        """The suite's name in the results JSON, e.g. ``"nmm_envs-default-v0"``."""
        return f"nmm_envs-{self.name}-{self.version}"

    @property
    def task_ids(self) -> list[str]:
        return [t.task_id for t in self.tasks]

    def task(self, task_id: str) -> Task:
        """The task named ``task_id`` (raises :class:`TaskError` with the valid names)."""
        for t in self.tasks:
            if t.task_id == task_id:
                return t
        raise TaskError(
            f"unknown task {task_id!r} in suite {self.name!r}; choose from {self.task_ids}"
        )

    def select(self, task_ids) -> Suite:
        """The sub-suite of the named tasks (in the given order)."""
        if not task_ids:
            return self
        return replace(self, tasks=tuple(self.task(t) for t in task_ids))

    def cap(self, max_cycles: int | None = None, n_episodes: int | None = None) -> Suite:
        """A shortened copy: at most ``max_cycles`` steps and ``n_episodes`` per task."""
        if max_cycles is not None and (int(max_cycles) != max_cycles or max_cycles < 1):
            raise TaskError(f"max_cycles must be a positive int, got {max_cycles!r}")
        if n_episodes is not None and (int(n_episodes) != n_episodes or n_episodes < 1):
            raise TaskError(f"episodes must be a positive int, got {n_episodes!r}")
        tasks = []
        for t in self.tasks:
            mc = t.max_cycles
            if max_cycles is not None:
                full = t.build_scenario().max_cycles if mc is None else mc
                mc = min(full, int(max_cycles))
            ne = t.n_episodes if n_episodes is None else int(n_episodes)
            tasks.append(replace(t, max_cycles=mc, n_episodes=ne))
        capped = {**self.capped}
        if max_cycles is not None:
            capped["max_cycles"] = int(max_cycles)
        if n_episodes is not None:
            capped["n_episodes"] = int(n_episodes)
        return replace(self, tasks=tuple(tasks), capped=capped)

    def spec(self) -> dict:
        return {
            "name": self.name,
            "version": self.version,
            "capped": dict(self.capped),
            "tasks": [t.spec() for t in self.tasks],
        }


def _tasks(**kw) -> tuple[Task, ...]:
    return (
        Task("ExampleA-v0", "example_a", **kw),
        Task("ExampleB-v0", "example_b", **kw),
        Task("Procedural-n2-s7-v0", "procedural", 7, (("n_robots", 2),), **kw),
        Task("Procedural-n3-s0-v0", "procedural", 0, (("n_robots", 3),), **kw),
        Task("Procedural-n4-s1-v0", "procedural", 1, (("n_robots", 4),), **kw),
        Task("Procedural-n5-s2-v0", "procedural", 2, (("n_robots", 5), ("graphs", "full")), **kw),
    )


def _default() -> Suite:
    return Suite("default", _tasks(backend="ideal", n_episodes=30))


def _pybullet() -> Suite:
    return Suite("pybullet", _tasks(backend="pybullet", n_episodes=5))


def _mini() -> Suite:
    kw = dict(backend="ideal", n_episodes=2, max_cycles=40)
    return Suite(
        "mini",
        (
            Task("ExampleA-ideal-v0", "example_a", **kw),
            Task("Procedural-n2-s7-ideal-v0", "procedural", 7, (("n_robots", 2),), **kw),
        ),
    )


SUITES = {"default": _default, "pybullet": _pybullet, "mini": _mini}


def get_suite(name: str) -> Suite:
    """The suite called ``name`` (``"default"``, ``"pybullet"`` or ``"mini"``)."""
    if name not in SUITES:
        raise TaskError(f"unknown suite {name!r}; choose from {sorted(SUITES)}")
    return SUITES[name]()
