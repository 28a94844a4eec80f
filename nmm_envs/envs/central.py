"""Centralised single-agent view (Gymnasium): joint observation and joint action.

For single-agent RL libraries (stable-baselines3) and centralised controllers: the
observation is every agent's observation concatenated (``n * size``), the action is the flat
``Box(-1, 1, (4 n,))`` of all agents' ``[task x, task y, null x, null y]``, the reward is the
team's mean reward. ``info`` holds the per-agent infos under ``"agents"`` and, at the end,
the episode summary under ``"episode_summary"``.

The registered ids that fix a scenario (``nmm_envs/CentralExampleA-v0`` ...) are made through
:func:`make_pinned` / :func:`make_pinned_vector`, which refuse keyword arguments that
contradict the id (``scenario="example_b"`` on Example A's id).
"""

from __future__ import annotations

import gymnasium
import numpy as np

from .coop_transport import CoopTransportEnv
from .options import check_seed, real_vector

__all__ = ["CentralTransportEnv", "check_pinned", "make_pinned", "make_pinned_vector"]


def _same(key: str, want, got) -> bool:
    if key == "scenario":
        from ..task.library import resolve_scenario

        return resolve_scenario(got).name == resolve_scenario(want).name
    if isinstance(want, bool):
        return isinstance(got, (bool, np.bool_)) and bool(got) == want
    return got == want


def check_pinned(env_id: str, pinned: dict, kwargs: dict) -> dict:
    """``kwargs`` with the id's ``pinned`` values (ValueError if a kwarg contradicts one).

    Parameters
    ----------
    env_id : str
        The registered id (named in the error).
    pinned : dict
        What the id fixes, e.g. ``{"scenario": "example_a"}``.
    kwargs : dict
        The user's keyword arguments.
    """
    for key, want in pinned.items():
        if key in kwargs and not _same(key, want, kwargs[key]):
            raise ValueError(
                f"{env_id} fixes {key}={want!r}, got {key}={kwargs[key]!r}; use "
                "nmm_envs/CoopTransport-v0 (PettingZoo) or nmm_envs/CentralCoopTransport-v0 "
                "(Gymnasium) for any scenario"
            )
    return {**kwargs, **pinned}


def make_pinned(_env_id: str, _pinned: dict, **kwargs) -> CentralTransportEnv:
    """Gymnasium entry point of an id that fixes some arguments (see :func:`check_pinned`)."""
    return CentralTransportEnv(**check_pinned(_env_id, _pinned, kwargs))


def make_pinned_vector(_env_id: str, _pinned: dict, **kwargs):
    """Vector entry point of an id that fixes some arguments (see :func:`check_pinned`)."""
    from .vector import CentralVectorEnv

    return CentralVectorEnv(**check_pinned(_env_id, _pinned, kwargs))


class CentralTransportEnv(gymnasium.Env):
    """Gymnasium wrapper of :class:`CoopTransportEnv` with joint spaces (kwargs pass through)."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs):
        if "action_format" in kwargs:
            raise TypeError("CentralTransportEnv always uses the flat action format")
        self.par_env = CoopTransportEnv(render_mode=render_mode, action_format="flat", **kwargs)
        self.render_mode = render_mode
        self.agents = list(self.par_env.possible_agents)
        n, size = len(self.agents), self.par_env.observation_layout.size
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (n * size,), dtype=np.float32
        )
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (4 * n,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        seed = check_seed(seed)
        super().reset(seed=seed)
        obs, infos = self.par_env.reset(seed=seed, options=options)
        return self._joint(obs), {"agents": infos}

    def _joint(self, obs: dict) -> np.ndarray:
        return np.concatenate([obs[a] for a in self.agents]).astype(np.float32)

    def step(self, action):
        action = real_vector(action, "action", self.action_space.shape)
        per_agent = {a: action[4 * i : 4 * i + 4] for i, a in enumerate(self.agents)}
        obs, rewards, terms, truncs, infos = self.par_env.step(per_agent)
        info = {"agents": infos}
        first = infos[self.agents[0]]
        if "episode_summary" in first:
            info["episode_summary"] = first["episode_summary"]
        return (
            self._joint(obs),
            float(np.mean([rewards[a] for a in self.agents])),
            bool(terms[self.agents[0]]),
            bool(truncs[self.agents[0]]),
            info,
        )

    def render(self):
        return self.par_env.render()

    def close(self):
        self.par_env.close()
