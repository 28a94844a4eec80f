"""nmm_envs: cooperative transport by nonholonomic mobile manipulators (PyBullet, PettingZoo).

Importing the package registers its PettingZoo and Gymnasium ids
(:mod:`nmm_envs.registration`). The simulation layer is :mod:`nmm_envs.sim`, the task layer
:mod:`nmm_envs.task`, the API layer :mod:`nmm_envs.envs`.
"""

from .registration import register_all

__version__ = "0.1.0"

register_all()

__all__ = ["__version__"]
