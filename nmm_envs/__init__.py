"""nmm_envs: cooperative transport by nonholonomic mobile manipulators (PyBullet, PettingZoo).

Importing the package registers its PettingZoo and Gymnasium ids
(:mod:`nmm_envs.registration`). The simulation layer is :mod:`nmm_envs.sim`, the task layer
:mod:`nmm_envs.task`, the API layer :mod:`nmm_envs.envs`.
"""

from .registration import register_all

__version__ = "0.1.0"

register_all()


def make_env(scenario="example_a", num_envs: int = 1, backend: str = "ideal", **kwargs):
    """B envs in one batch (VMAS-like): :class:`~nmm_envs.envs.vector.BatchTransportEnv`.

    ``scenario`` is a name (``"example_a"``, ``"example_b"``, ``"procedural:SEED"``), a
    Scenario, or ``"procedural"`` (a new procedural scenario per env and reset; pass
    ``procedural_config=`` for another team size); other kwargs as for the PettingZoo env.
    """
    from .envs.vector import BatchTransportEnv

    if scenario == "procedural":
        kwargs["procedural"] = True
        scenario = "example_a"  # unused with procedural=True
    return BatchTransportEnv(num_envs=num_envs, scenario=scenario, backend=backend, **kwargs)


__all__ = ["__version__", "make_env"]
