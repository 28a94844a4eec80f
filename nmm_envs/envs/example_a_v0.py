"""PettingZoo constructors for ``nmm_envs/ExampleA-v0``.

See :class:`nmm_envs.envs.coop_transport.CoopTransportEnv`.
"""

from ._factory import constructors

parallel_env, env, raw_env = constructors("nmm_envs/ExampleA-v0", {"scenario": "example_a"})

__all__ = ["parallel_env", "env", "raw_env"]
