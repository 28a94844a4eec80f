"""The env core: B envs of one scenario family stepped together (world batch + task + observation).

:class:`TransportCore` is the one implementation behind every API of the package: the native
batched env (:mod:`~nmm_envs.envs.vector`), the Gymnasium vector env of the centralised view,
the SB3 agent-slot VecEnv (``baselines.sb3_env``) and the PettingZoo env (B = 1). One step of
all B envs is one pass through the world batch (:mod:`~nmm_envs.envs.backends`), the task
(:class:`~nmm_envs.task.transport.TransportTask`) and the observation builder
(:class:`~nmm_envs.envs.observation.ObservationLayout`), with no Python loop over envs or agents
on the ideal backend.

Every env has its own random generator, seeded ``seed + b`` by ``reset(seed=seed)``, which
draws its start perturbation (``init_noise``) and, for the procedural family, its scenario at
every reset: env b of a batch seeded s is the single env seeded s + b, across auto-resets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numba
import numpy as np
from gymnasium.utils import seeding

from ..sim.config import TeamInit
from ..task.scenario import Scenario
from ..task.transport import TransportTask
from .backends import get_backend
from .observation import ObservationLayout

__all__ = ["CoreConfig", "NonFiniteActions", "TransportCore", "check_int"]


class NonFiniteActions(ValueError):
    """:meth:`TransportCore.step`'s refusal of a NaN or inf action (before the world moves)."""


@numba.njit(nogil=True)
def _apply_actions(raw, u_max, applied, clipped, u_task, u_null):  # pragma: no cover - compiled
    """Normalised actions (B, n, 4) clipped to [-1, 1] into ``applied``, the number of clipped
    components per agent into ``clipped`` (B, n), and the commands ``applied * u_max[b]``
    (m/s^2) split into ``u_task`` (components 0, 1) and ``u_null`` (2, 3). Returns
    ``b * n + i`` of the first agent with a NaN or inf component, else -1."""
    bad = -1
    for b in range(raw.shape[0]):
        for i in range(raw.shape[1]):
            c = 0
            for d in range(4):
                x = raw[b, i, d]
                if bad < 0 and not math.isfinite(x):
                    bad = b * raw.shape[1] + i
                y = min(max(x, -1.0), 1.0)
                c += y != x
                applied[b, i, d] = y
                if d < 2:
                    u_task[b, i, d] = y * u_max[b]
                else:
                    u_null[b, i, d - 2] = y * u_max[b]
            clipped[b, i] = c
    return bad


def check_int(name: str, value, low: int, allow_none: bool = False):
    """``value`` as an int >= low (ValueError/TypeError naming ``name`` otherwise)."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class CoreConfig:
    """What the env constructors pass to the core (validated there)."""

    scenario: Scenario | None
    procedural_config: object | None
    backend: str
    preview_horizon: int
    obstacle_slots: int
    neighbour_slots: int | None
    reward_weights: object | None
    terminate_on_collision: bool
    init_noise: float
    max_cycles: int | None
    gui: bool = False
    workers: int = 0


class TransportCore:
    """B envs (see the module docstring).

    Parameters
    ----------
    config : CoreConfig
    num_envs : int
        B >= 1.
    """

    def __init__(self, config: CoreConfig, num_envs: int):
        self.config = config
        self.num_envs = B = check_int("num_envs", num_envs, 1)
        self.backend = get_backend(config.backend)
        self._rngs = [seeding.np_random(None)[0] for _ in range(B)]
        if config.procedural_config is not None:
            from ..task.procedural import sample_scenario

            first = sample_scenario(np.random.default_rng(0), config.procedural_config)
        else:
            first = config.scenario
        self.first_scenario = first
        self.scenarios = [first] * B
        self.n = first.n_robots
        self.layout = ObservationLayout(self.n, first.robot.n_arm_joints, config.preview_horizon,
                                        config.obstacle_slots, config.neighbour_slots)
        self.task = TransportTask(
            self.scenarios, preview_horizon=config.preview_horizon,
            reward_weights=config.reward_weights,
            grasp_force_limit=first.world_config().grasp_force_limit,
            terminate_on_collision=config.terminate_on_collision,
        )
        self.world = None
        self._duration = np.full(B, first.duration)
        self._max_cycles = np.full(B, self._cycles_of(first), dtype=np.int64)
        self._u_max = np.full(B, first.u_max)
        self.state = None
        self.obs = None
        self.any_ended = False  # whether an env terminated or was truncated at the last step
        # a fixed scenario's world config and start state, built once for every reset
        fixed = config.scenario
        self._fixed_config = None if fixed is None else fixed.world_config()
        self._fixed_init = None if fixed is None else fixed.team_init()

    @property
    def cycles(self) -> np.ndarray:
        """Steps of every env's current episode (B,): the task's count."""
        return self.task.steps

    def _cycles_of(self, sc: Scenario) -> int:
        return int(self.config.max_cycles or sc.max_cycles)

    @property
    def max_cycles(self) -> np.ndarray:
        """Episode length of every env, steps (B,)."""
        return self._max_cycles

    def set_max_cycles(self, value: int) -> None:
        """Cap every env's episode at ``value`` steps from now on (an int >= 1)."""
        value = check_int("max_cycles", value, 1)
        self.config = replace(self.config, max_cycles=value)
        self._max_cycles = np.full(self.num_envs, value, dtype=np.int64)

    def seed(self, seed) -> None:
        """Env b's generator from ``seed + b`` (an int), ``seed[b]`` (a sequence of B ints) or
        fresh entropy (None)."""
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + b for b in range(self.num_envs)]
        else:
            seeds = [int(s) for s in seed]
        for b, s in enumerate(seeds):
            self._rngs[b] = seeding.np_random(s)[0]

    def _draw(self, b: int):
        """Env b's next scenario and start state, from its generator."""
        rng = self._rngs[b]
        if self.config.procedural_config is not None:
            from ..task.procedural import sample_scenario

            sc = sample_scenario(rng, self.config.procedural_config)
        else:
            sc = self.config.scenario
        init = self._fixed_init if sc is self.config.scenario else sc.team_init()
        noise = self.config.init_noise
        if noise > 0:
            n = sc.n_robots
            init = TeamInit(
                ee_pos=init.ee_pos + rng.normal(0, noise, (n, 2)),
                base_pos=init.base_pos + rng.normal(0, noise, (n, 2)),
                heading=init.heading, ee_vel=init.ee_vel, base_vel=init.base_vel,
            )
        return sc, init

    def reset_envs(self, index) -> None:
        """Start the envs ``index`` again (drawing from their generators); observations follow.
        ``index``: env indices in 0..B-1 (ValueError otherwise, before any env is touched)."""
        self._reset_envs(self._env_index(index))

    def _reset_envs(self, index: np.ndarray) -> None:
        """:meth:`reset_envs` of validated indices (:meth:`_env_index`)."""
        drawn = [self._draw(int(b)) for b in index]
        scs = [sc for sc, _ in drawn]
        configs = [self._fixed_config if sc is self.config.scenario else sc.world_config()
                   for sc in scs]
        inits = [init for _, init in drawn]
        procedural = self.config.procedural_config is not None
        for b, sc in zip(index, scs, strict=True):
            self.scenarios[b] = sc
        if procedural:
            for name in ("_duration", "_max_cycles", "_u_max"):
                setattr(self, name, getattr(self, name).copy())
            for b, sc in zip(index, scs, strict=True):
                self._duration[b], self._u_max[b] = sc.duration, sc.u_max
                self._max_cycles[b] = self._cycles_of(sc)
        if self.world is None or len(index) == self.num_envs:
            if self.world is not None:
                self.world.close()
            self.world = self.backend.make(configs, inits, gui=self.config.gui,
                                           workers=self.config.workers)
            self.state = self.world.state()
        else:
            self.state = self.world.reset_envs(index, configs, inits)
        self.task.reset_envs(index, scs if procedural else None)

    def restart(self, index) -> np.ndarray:
        """Auto-reset: start the envs ``index`` again and rebuild their rows of the last
        observations in place (:meth:`observe` ``in_place``), for a caller that owns those
        observations (made by its step and handed out nowhere); they are returned."""
        index = self._env_index(index)
        self._reset_envs(index)
        return self.observe(index, in_place=True)

    def _env_index(self, index) -> np.ndarray:
        """``index`` as int64 env indices (m,), each in 0..B-1 (ValueError naming it otherwise)."""
        arr = np.asarray(index).ravel()
        if arr.size and arr.dtype.kind not in "iu":
            raise ValueError(f"index must hold env indices (ints), got {np.asarray(index)!r}")
        arr = arr.astype(np.int64)
        bad = arr[(arr < 0) | (arr >= self.num_envs)]
        if bad.size:
            raise ValueError(f"env index {int(bad[0])} out of range 0..{self.num_envs - 1}")
        return arr

    def observe(self, rows=None, in_place: bool = False) -> np.ndarray:
        """Observations (B, n, size), float32, of the current state (a new array).

        ``rows`` (ints): only these envs changed since the last call (they were reset): the
        result is a copy of the last observations with their rows rebuilt -- or, with
        ``in_place``, the last observations themselves with their rows rebuilt (for a caller
        that owns them: nothing it handed out holds them; no O(B) copy).
        """
        task = self.task
        clock = (self.cycles, float(task.T), self._duration)
        out = None if rows is None else (self.obs if in_place else self.obs.copy())
        served = task.served()  # the references' arrays (compiled baselines), not built
        if served is None:
            self.obs = self.layout.build(self.state, task.references, task.obstacles,
                                         task.adjacency, clock, rows, out)
        else:
            self.obs = self.layout.build_served(self.state, served, task.obstacles,
                                                task.adjacency, clock, rows, out)
        return self.obs

    def step(self, raw: np.ndarray, agents=None):
        """Advance every env with actions (B, n, 4) of a real float dtype (shape and dtype
        checked by the caller); (outcome, truncated, clipped). A NaN or inf action raises
        :class:`NonFiniteActions` (a ValueError) before the world moves, naming the first such
        env index and agent (its id in ``agents``, a list of n names, and its values; else its
        index)."""
        B, n = raw.shape[:2]
        applied, clipped = np.empty((B, n, 4)), np.empty((B, n), dtype=np.int64)
        u_task, u_null = np.empty((B, n, 2)), np.empty((B, n, 2))
        raw = np.ascontiguousarray(raw, dtype=np.float64)
        bad = _apply_actions(raw, self._u_max, applied, clipped, u_task, u_null)
        if bad >= 0:  # (one pass checks and clips: the world steps its commands unchecked)
            b, i = divmod(bad, n)
            agent = i if agents is None else f"{agents[i]!r}: {raw[b, i].tolist()}"
            raise NonFiniteActions(f"actions contain NaN or inf in env {b}, agent {agent}")
        prev = self.state
        self.state = self.world.step_unchecked(u_task, u_null)  # finite, checked above
        outcome = self.task.advance(prev, self.state, applied, clipped, self._max_cycles)
        self.any_ended = outcome.any_ended
        return outcome, outcome.truncated, clipped

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None
