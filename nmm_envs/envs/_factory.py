"""Builds the PettingZoo module-level constructors (``parallel_env``, ``env``, ``raw_env``)."""

from __future__ import annotations

from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from .central import check_pinned
from .coop_transport import CoopTransportEnv


def constructors(env_id: str | None = None, pinned: dict | None = None, **defaults):
    """Return (parallel_env, env, raw_env) for one registered id.

    Parameters
    ----------
    env_id : str, optional
        The id, named in errors.
    pinned : dict, optional
        Arguments the id fixes (``{"scenario": "example_a"}``): a keyword argument that
        contradicts one raises ``ValueError`` instead of silently making another env.
    **defaults
        Default keyword arguments the caller may override.
    """
    pinned = pinned or {}

    def parallel_env(**kwargs) -> CoopTransportEnv:
        return CoopTransportEnv(**check_pinned(env_id, pinned, {**defaults, **kwargs}))

    def raw_env(**kwargs):
        return parallel_to_aec(parallel_env(**kwargs))

    def env(**kwargs):
        return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))

    return parallel_env, env, raw_env
