"""Builds the PettingZoo module-level constructors (``parallel_env``, ``env``, ``raw_env``)."""

from __future__ import annotations

from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from .coop_transport import CoopTransportEnv


def constructors(**defaults):
    """Return (parallel_env, env, raw_env) with ``defaults`` as default keyword arguments."""

    def parallel_env(**kwargs) -> CoopTransportEnv:
        return CoopTransportEnv(**{**defaults, **kwargs})

    def raw_env(**kwargs):
        return parallel_to_aec(parallel_env(**kwargs))

    def env(**kwargs):
        return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))

    return parallel_env, env, raw_env
