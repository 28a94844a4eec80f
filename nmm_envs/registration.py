"""Registration of every id in PettingZoo's and Gymnasium's registries (on ``import nmm_envs``).

PettingZoo (``pettingzoo.make("parallel" | "aec", id, **kwargs)``):

* ``nmm_envs/CoopTransport-v0`` -- any scenario (``scenario=`` name or Scenario; default A)
* ``nmm_envs/ExampleA-v0``, ``nmm_envs/ExampleB-v0`` -- the paper's scenarios
* ``nmm_envs/Procedural-v0`` -- a new procedural scenario at every reset

Gymnasium (``gymnasium.make(id, **kwargs)``), the centralised view with joint spaces:
``nmm_envs/CentralCoopTransport-v0``, ``nmm_envs/CentralExampleA-v0``,
``nmm_envs/CentralExampleB-v0``, ``nmm_envs/CentralProcedural-v0``. Each also has a vector
entry point, the natively batched :class:`~nmm_envs.envs.vector.CentralVectorEnv`:
``gymnasium.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point", backend="ideal")``.
"""

from __future__ import annotations

import gymnasium
import pettingzoo

PETTINGZOO_IDS = {
    "nmm_envs/CoopTransport-v0": "nmm_envs.envs.coop_transport_v0",
    "nmm_envs/ExampleA-v0": "nmm_envs.envs.example_a_v0",
    "nmm_envs/ExampleB-v0": "nmm_envs.envs.example_b_v0",
    "nmm_envs/Procedural-v0": "nmm_envs.envs.procedural_v0",
}
GYMNASIUM_IDS = {
    "nmm_envs/CentralCoopTransport-v0": {"scenario": "example_a"},
    "nmm_envs/CentralExampleA-v0": {"scenario": "example_a"},
    "nmm_envs/CentralExampleB-v0": {"scenario": "example_b"},
    "nmm_envs/CentralProcedural-v0": {"procedural": True},
}
"""Each Gymnasium id's keyword arguments: defaults for CentralCoopTransport-v0, fixed by the
others (a contradicting keyword argument raises ``ValueError``)."""


def register_all() -> None:
    """Register all ids (idempotent)."""
    for env_id, module in PETTINGZOO_IDS.items():
        for kind, attr in (("parallel", "parallel_env"), ("aec", "env")):
            registry = (
                pettingzoo.parallel_registry if kind == "parallel" else pettingzoo.aec_registry
            )
            if env_id not in registry:
                pettingzoo.register(kind, env_id, entry_point=f"{module}:{attr}")
    for env_id, kwargs in GYMNASIUM_IDS.items():
        if env_id in gymnasium.registry:
            continue
        if env_id == "nmm_envs/CentralCoopTransport-v0":
            gymnasium.register(
                env_id,
                entry_point="nmm_envs.envs.central:CentralTransportEnv",
                vector_entry_point="nmm_envs.envs.vector:CentralVectorEnv",
                kwargs=kwargs,
            )
        else:
            gymnasium.register(
                env_id,
                entry_point="nmm_envs.envs.central:make_pinned",
                vector_entry_point="nmm_envs.envs.central:make_pinned_vector",
                kwargs={"_env_id": env_id, "_pinned": kwargs},
            )
