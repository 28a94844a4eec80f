"""Natively batched envs: B envs in one numpy step (VMAS-like), and their Gymnasium vector view.

:class:`BatchTransportEnv` is the native API: ``reset(seed=)`` gives observations
``(B, n, obs_size)``; ``step(actions)`` takes ``(B, n, 4)`` (or ``{agent: (B, 4)}``) and gives
observations, rewards ``(B, n)``, ``terminated``/``truncated`` ``(B,)`` and infos as arrays.
:class:`CentralVectorEnv` is the centralised view as a :class:`gymnasium.vector.VectorEnv`
(``gymnasium.make_vec("nmm_envs/CentralExampleA-v0", num_envs=B,
vectorization_mode="vector_entry_point", backend="ideal")``).

Auto-reset follows Gymnasium 1.x's ``AutoresetMode.SAME_STEP``: an env that terminates or
truncates is reset inside the same ``step``; the returned observation is its new episode's
first, and ``infos["final_obs"]`` (masked by ``infos["_final_obs"]``, (B,)) holds the last one
(its other rows are zeros).
``infos["episode_summary"]`` (a dict of (B,) arrays, masked by ``infos["_episode_summary"]``)
holds the finished episodes' summaries (keys ``nmm_envs.task.transport.SUMMARY_KEYS``,
``failure`` as an index into ``FAILURES``). Step infos are numeric arrays: every per-agent
metric (B, n), ``reward_terms`` (dict of (B, n)), ``clipped`` (B, n), the shared metrics,
``delivered`` and ``failure`` (B,).

Arguments are those of :class:`~nmm_envs.envs.coop_transport.CoopTransportEnv` plus
``num_envs`` and ``workers`` (PyBullet only: worker processes, 0 = in this process); the
default backend here is ``"ideal"``, the one that batches.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle
from gymnasium.vector import AutoresetMode

from ..task.transport import REWARD_TERMS, SUMMARY_KEYS
from .core import TransportCore
from .options import check_seed, core_config

__all__ = ["BatchTransportEnv", "CentralVectorEnv"]

_REAL = (np.floating, np.integer)


def as_batch_actions(actions, B: int, agents: list[str]) -> np.ndarray:
    """A batch of actions as a real float array (B, n, 4), its type and shape validated.

    ``actions`` is an array (B, n, 4) or a dict ``{agent: (B, 4)}`` naming every agent.
    Raises ``TypeError`` for non-numeric input (strings, bools, objects, complex) and
    ``ValueError`` naming the agent for a wrong shape. NaN and inf entries pass here: the
    core's step refuses them (:meth:`~.core.TransportCore.step`, naming the env index and
    agent) in the pass that clips the actions, before the world moves.
    """
    n = len(agents)
    if type(actions) is np.ndarray and actions.shape == (B, n, 4) and (
            actions.dtype.kind == "f"):  # the common case: nothing to convert here
        return actions
    if isinstance(actions, dict):
        unknown = [a for a in actions if a not in agents]
        if unknown:
            raise ValueError(f"unknown agent id(s) {unknown}; agents are {agents}")
        missing = [a for a in agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent(s) {missing}")
        parts = [_numeric(actions[a], f"actions[{a!r}]") for a in agents]
        for a, p in zip(agents, parts, strict=True):
            if p.shape != (B, 4):
                raise ValueError(f"actions[{a!r}] must have shape ({B}, 4), got {p.shape}")
        arr = np.stack(parts, axis=1)
    else:
        arr = _numeric(actions, "actions")
        if arr.shape != (B, n, 4):
            raise ValueError(f"actions must have shape ({B}, {n}, 4) (envs, agents, 4), "
                             f"got {arr.shape}")
    return arr


def _check_seeds(seed, B: int):
    """A non-negative int, or a sequence of B of them (:func:`~.options.check_seed` each)."""
    if isinstance(seed, (list, tuple, np.ndarray)):
        if len(seed) != B:
            raise ValueError(f"seed must be one int or a sequence of {B} ints, got {len(seed)}")
        return [check_seed(s) for s in seed]
    return check_seed(seed)


def _numeric(value, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if not (arr.dtype.kind in "fiu" and issubclass(arr.dtype.type, _REAL)):
        raise TypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


class BatchTransportEnv(EzPickle):
    """B cooperative-transport envs stepped together (see the module docstring).

    Pickling keeps the constructor's arguments (Gymnasium's ``EzPickle``, as the PettingZoo
    env): the copy is a new batch of the same envs, to be reset.

    Attributes
    ----------
    num_envs, n_agents : int
    agents : list of str
        ``nmm_0 .. nmm_{n-1}``.
    observation_layout : ObservationLayout
    single_observation_space, single_action_space : gymnasium.spaces.Box
        One agent's spaces ((obs_size,), (4,) in [-1, 1]).
    observation_space, action_space : gymnasium.spaces.Box
        The batch's, (B, n, obs_size) and (B, n, 4).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"]}
    action_format = "flat"
    """Actions are arrays (B, n, 4) (or dicts of (B, 4)): what policies built from this env
    return from :meth:`~policies.base.Policy.act_batch`."""

    def __init__(self, num_envs: int = 1, scenario="example_a", backend: str = "ideal",
                 render_mode=None, workers: int = 0, **kwargs):
        EzPickle.__init__(self, num_envs=num_envs, scenario=scenario, backend=backend,
                          render_mode=render_mode, workers=workers, **kwargs)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.core = TransportCore(core_config(scenario=scenario, backend=backend,
                                              workers=workers, **kwargs), num_envs)
        self.num_envs, self.n_agents = self.core.num_envs, self.core.n
        self.backend = backend
        self.agents = [f"nmm_{i}" for i in range(self.n_agents)]
        self.observation_layout = self.core.layout
        size = self.observation_layout.size
        self.single_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)
        B, n = self.num_envs, self.n_agents
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (B, n, size), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (B, n, 4), np.float32)
        self._started = False
        self._closed = False
        self._renderer = None

    @property
    def scenarios(self) -> list:
        """Every env's current scenario."""
        return list(self.core.scenarios)

    @property
    def scenario(self):
        """The first env's scenario (all envs share it unless the family is procedural)."""
        return self.core.scenarios[0]

    def reset(self, seed=None, options=None):
        """Start every env; env b's generator is seeded ``seed + b`` (or ``seed[b]`` for a list
        of B seeds, Gymnasium's vector convention). Returns (obs, infos)."""
        self._check_open()
        if seed is not None:
            self.core.seed(_check_seeds(seed, self.num_envs))
        elif not self._started:
            self.core.seed(None)
        self.core.reset_envs(np.arange(self.num_envs))
        self._started = True
        return self.core.observe(), {}

    def step(self, actions):
        """One step of every env (see the module docstring); auto-resets finished envs."""
        self._check_open()
        if not self._started:
            raise RuntimeError("call reset() before step()")
        raw = as_batch_actions(actions, self.num_envs, self.agents)
        core = self.core
        outcome, truncated, clipped = core.step(raw, self.agents)
        obs = core.observe()
        terminated = outcome.terminated
        infos = dict(outcome.per_agent)
        infos.update(outcome.shared)
        terms = outcome.reward_terms
        infos["reward_terms"] = {key: terms[k] for k, key in enumerate(REWARD_TERMS)}
        infos["clipped"] = clipped
        infos["delivered"], infos["failure"] = outcome.delivered, outcome.failure
        if core.any_ended:
            done = terminated | truncated
            index = np.nonzero(done)[0]
            final = np.zeros(obs.shape, obs.dtype)  # (zero pages: only its done rows are written)
            final[index] = obs[index]
            infos["final_obs"], infos["_final_obs"] = final, done
            block = np.zeros((len(SUMMARY_KEYS), self.num_envs))  # (one row per key)
            block[:, index] = core.task.episode_summaries(index, outcome.delivered[index],
                                                          outcome.failure[index])
            summary = dict(zip(SUMMARY_KEYS, block, strict=True))
            infos["episode_summary"], infos["_episode_summary"] = summary, done
            obs = core.restart(index)  # (obs: made in this step, handed out nowhere)
        return obs, outcome.rewards, terminated, truncated, infos

    def render(self):
        """A frame (H, W, 3) of env 0 (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode")
            return None
        frame, self._renderer = self.core.backend.render(self.core, 0, self._renderer, 480, 360)
        return frame

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this BatchTransportEnv is closed")

    def close(self) -> None:
        """Release the worlds (and worker processes); idempotent."""
        self.core.close()
        self._closed = True


class CentralVectorEnv(gymnasium.vector.VectorEnv, EzPickle):
    """The centralised view of B envs as a Gymnasium vector env (joint observation and action).

    ``observation_space`` (B, n obs_size), ``action_space`` (B, 4 n) in [-1, 1] (agent i's
    ``[task x, task y, null x, null y]`` at columns 4i..4i+3), reward: the team's mean (B,).
    Infos and auto-reset as :class:`BatchTransportEnv` (``final_obs`` joint, (B, n obs_size)).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"]}

    def __init__(self, num_envs: int = 1, render_mode=None, max_episode_steps=None, **kwargs):
        EzPickle.__init__(self, num_envs=num_envs, render_mode=render_mode,
                          max_episode_steps=max_episode_steps, **kwargs)  # (as the batch's)
        kwargs.setdefault("backend", "ideal")
        if max_episode_steps is not None:
            kwargs.setdefault("max_cycles", max_episode_steps)
        self.batch = BatchTransportEnv(num_envs=num_envs, render_mode=render_mode, **kwargs)
        self.render_mode = render_mode
        self.num_envs = self.batch.num_envs
        n, size = self.batch.n_agents, self.batch.observation_layout.size
        self.single_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (n * size,),
                                                             np.float32)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (4 * n,), np.float32)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space,
                                                               self.num_envs)

    def reset(self, *, seed=None, options=None):
        obs, infos = self.batch.reset(seed=seed, options=options)
        return obs.reshape(self.num_envs, -1), infos

    def step(self, actions):
        arr = _numeric(actions, "actions")
        B, n = self.num_envs, self.batch.n_agents
        if arr.shape != (B, 4 * n):
            raise ValueError(f"actions must have shape ({B}, {4 * n}), got {arr.shape}")
        obs, rewards, term, trunc, infos = self.batch.step(arr.reshape(B, n, 4))
        if "final_obs" in infos:
            infos["final_obs"] = infos["final_obs"].reshape(B, -1)
        return obs.reshape(B, -1), rewards.mean(axis=1), term, trunc, infos

    def render(self):
        return self.batch.render()

    def close(self, **kwargs):
        self.batch.close()
