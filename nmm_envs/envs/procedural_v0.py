"""PettingZoo constructors for ``nmm_envs/Procedural-v0``.

See :class:`nmm_envs.envs.coop_transport.CoopTransportEnv`.
"""

from ._factory import constructors

parallel_env, env, raw_env = constructors("nmm_envs/Procedural-v0", {"procedural": True})

__all__ = ["parallel_env", "env", "raw_env"]
