"""The interface every policy implements (reference, learned, trivial).

A policy is built from the *static* scenario description and the env's observation layout and
acts on observations only: it never sees the simulator. Two calling conventions:

* PettingZoo: ``act({agent: obs}) -> {agent: action}`` over the live agents' dicts;
* stable-baselines3: ``predict(observation, state, episode_start, deterministic)`` with a batch
  of per-agent observations ``(batch, obs_size)``, the team's agents in index order (so the
  batch is a multiple of the team size), returning flat actions ``(batch, 4)`` in [-1, 1];
  also teams ``(B, n, obs_size) -> (B, n, 4)`` and the centralised view's joint observations
  ``(n obs_size,) -> (4 n,)`` and ``(B, n obs_size) -> (B, 4 n)``. Any other shape (one
  agent's observation of a larger team, a transposed batch) raises ``ValueError``.

Actions are normalised accelerations (divide m/s^2 by the scenario's ``u_max``); ``act``
returns them in the env's action format (``"dict"``: ``{"task": (2,), "null": (2,)}``, or
``"flat"``: ``(4,)``).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping

import numpy as np

from nmm_envs.envs.observation import ObservationLayout
from nmm_envs.envs.options import real_vector
from nmm_envs.task.scenario import Scenario

__all__ = ["Policy", "ZeroPolicy", "RandomPolicy", "agent_ids"]


def agent_ids(n: int) -> list[str]:
    """The env's agent ids ``nmm_0 .. nmm_{n-1}``."""
    return [f"nmm_{i}" for i in range(n)]


class Policy(abc.ABC):
    """Base class: subclasses implement :meth:`act_array`.

    Parameters
    ----------
    scenario : Scenario
        The static task description (formations, graph, bounds, obstacles, rates).
    layout : ObservationLayout
        How to read the observation vectors (``env.observation_layout``).
    action_format : {"dict", "flat"}
        The env's action format.
    """

    name = "policy"
    clip_actions = True
    """Whether the policy's actions are clipped to [-1, 1] before they reach the env (a policy
    without input-constraint handling sets False, and the env clips and counts)."""

    def __init__(self, scenario: Scenario, layout: ObservationLayout, action_format: str = "dict"):
        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
        if not isinstance(layout, ObservationLayout):
            raise TypeError(f"layout must be an ObservationLayout, got {type(layout).__name__}")
        if action_format not in ("dict", "flat"):
            raise ValueError(f"unknown action_format {action_format!r}; choose 'dict' or 'flat'")
        if layout.n != scenario.n_robots:
            raise ValueError(
                f"layout is for {layout.n} robots, the scenario has {scenario.n_robots}"
            )
        self.scenario = scenario
        self.layout = layout
        self.action_format = action_format
        self.agents = agent_ids(scenario.n_robots)

    @classmethod
    def from_env(cls, env, **kwargs):
        """Build the policy for a (PettingZoo) env: its scenario, layout and action format."""
        base = getattr(env, "unwrapped", env)
        return cls(base.scenario, base.observation_layout, base.action_format, **kwargs)

    def reset(self, seed: int | None = None) -> None:  # noqa: B027 - optional hook
        """Start a new episode (clear internal state; reseed randomness)."""

    def reset_envs(self, done: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Batched episodes: clear the internal state of the envs where ``done`` (B,) is True.

        Called by batched runners after those envs were reset; stateless policies ignore it.
        """

    @abc.abstractmethod
    def act_array(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 4) in [-1, 1] from the team's observations (n, obs_size)."""

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, n, 4) from a batch of teams' observations (B, n, obs_size).

        Every env of the batch runs the same scenario family and team size (one layout).
        This default calls :meth:`act_array` once per env: right for stateless policies;
        a policy with per-episode state (warm starts, previous plans) keeps that state per env
        and overrides this with one batched computation. Actions are clipped to [-1, 1] when
        :attr:`clip_actions` is set.
        """
        shape = np.shape(obs)
        if len(shape) != 3 or shape[1:] != (self.scenario.n_robots, self.layout.size):
            raise ValueError(
                f"act_batch takes observations (B, {self.scenario.n_robots}, "
                f"{self.layout.size}), got {shape}"
            )
        obs = real_vector(obs, "obs", shape)
        out = np.stack([self.act_array(team) for team in obs])
        return np.clip(out, -1.0, 1.0) if self.clip_actions else out

    # -- the two calling conventions -----------------------------------------------------------
    def act(self, observations: dict) -> dict:
        """PettingZoo dicts: ``{agent: obs}`` of the live agents -> ``{agent: action}``."""
        if not isinstance(observations, Mapping):
            raise TypeError(
                "observations must be a dict {agent id: observation}, got "
                f"{type(observations).__name__}"
            )
        unknown = [a for a in observations if a not in self.agents]
        if unknown:
            raise ValueError(f"unknown agent id(s) {unknown}; the team is {self.agents}")
        if not observations:
            return {}
        missing = [a for a in self.agents if a not in observations]
        if missing:
            raise ValueError(
                f"{type(self).__name__} needs every agent's observation; missing {missing}"
            )
        size = self.layout.size
        for a in self.agents:
            shape = np.shape(observations[a])
            if shape != (size,) and not isinstance(observations[a], (str, bytes)):
                raise ValueError(
                    f"observation of {a} has shape {shape}: {int(np.prod(shape))} entries, the "
                    f"layout has {size}"
                )
        obs = np.stack([real_vector(observations[a], f"observation of {a}", (size,))
                        for a in self.agents])
        actions = self.act_array(obs)
        if self.clip_actions:
            actions = np.clip(actions, -1.0, 1.0)
        return {a: self._format(actions[i]) for i, a in enumerate(self.agents)}

    def _format(self, a: np.ndarray):
        if self.action_format == "flat":
            return a.astype(np.float32)
        return {"task": a[:2].astype(np.float32), "null": a[2:].astype(np.float32)}

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's signature: ``(actions, state)`` for the shapes of the module docstring.

        ``(batch, obs_size)`` per-agent rows (batch a multiple of n) -> ``(batch, 4)``;
        ``(B, n, obs_size)`` -> ``(B, n, 4)``; joint ``(n obs_size,)`` -> ``(4 n,)`` and
        ``(B, n obs_size)`` -> ``(B, 4 n)``. Other shapes raise ``ValueError``.
        """
        obs = real_vector(observation, "observation", np.asarray(observation).shape)
        n, size = self.scenario.n_robots, self.layout.size
        shape = obs.shape
        if obs.ndim == 1 and shape[0] == n * size:
            out_shape = (4 * n,)
        elif obs.ndim == 2 and shape[1] == size and shape[0] % n == 0 and shape[0]:
            out_shape = (shape[0], 4)
        elif obs.ndim == 2 and shape[1] == n * size and shape[0]:
            out_shape = (shape[0], 4 * n)
        elif obs.ndim == 3 and shape[1:] == (n, size) and shape[0]:
            out_shape = (shape[0], n, 4)
        else:
            raise ValueError(
                f"observation of shape {shape} is not a whole number of {n}-robot teams in "
                "any of this policy's inputs: "
                f"(batch, {size}) per-agent rows with batch a multiple of {n}, (B, {n}, {size}) "
                f"teams, or joint ({n * size},) / (B, {n * size}) vectors"
            )
        obs = obs.reshape(-1, n, size)
        if episode_start is not None and np.any(episode_start):
            self.reset()
        out = np.stack([self.act_array(team) for team in obs])
        if self.clip_actions:
            out = np.clip(out, -1.0, 1.0)
        return out.astype(np.float32).reshape(out_shape), state


class ZeroPolicy(Policy):
    """Commands zero acceleration (the floor of the leaderboard)."""

    name = "zero"

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), 4))


class RandomPolicy(Policy):
    """Uniform random actions in [-1, 1], seeded by :meth:`reset`."""

    name = "random"

    def __init__(self, scenario, layout, action_format="dict", seed: int | None = None):
        super().__init__(scenario, layout, action_format)
        self._rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, (len(obs), 4))
