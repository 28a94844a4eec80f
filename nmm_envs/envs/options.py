"""Constructor options shared by every env API: validation into one :class:`CoreConfig`."""

from __future__ import annotations

import math

import numpy as np

from ..task.library import resolve_scenario
from ..task.transport import RewardWeights
from .backends import get_backend
from .core import CoreConfig, check_int

__all__ = ["ACTION_FORMATS", "core_config"]

ACTION_FORMATS = ("dict", "flat")


def _flag(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def core_config(
    scenario="example_a",
    backend: str = "pybullet",
    max_cycles=None,
    preview_horizon=5,
    obstacle_slots=4,
    reward_weights=None,
    terminate_on_collision=False,
    procedural=False,
    procedural_config=None,
    init_noise=0.0,
    neighbour_slots=None,
    gui: bool = False,
    workers: int = 0,
) -> CoreConfig:
    """Validate the env arguments (see :class:`~nmm_envs.envs.coop_transport.CoopTransportEnv`).

    Raises ``ValueError``/``TypeError`` naming the argument and what is allowed.
    """
    get_backend(backend)
    max_cycles = check_int("max_cycles", max_cycles, 1, allow_none=True)
    preview_horizon = check_int("preview_horizon", preview_horizon, 1)
    obstacle_slots = check_int("obstacle_slots", obstacle_slots, 0)
    neighbour_slots = check_int("neighbour_slots", neighbour_slots, 1, allow_none=True)
    workers = check_int("workers", workers, 0)
    if reward_weights is not None and not isinstance(reward_weights, RewardWeights):
        raise TypeError(
            f"reward_weights must be a RewardWeights or None, got {type(reward_weights).__name__}"
        )
    terminate_on_collision = _flag("terminate_on_collision", terminate_on_collision)
    procedural = _flag("procedural", procedural)
    if isinstance(init_noise, bool) or not isinstance(init_noise, (int, float, np.floating)):
        raise TypeError(f"init_noise must be a number (m), got {init_noise!r}")
    if not (math.isfinite(init_noise) and 0 <= init_noise <= 1.0):
        raise ValueError(f"init_noise must be in [0, 1] m, got {init_noise!r}")
    if procedural:
        from ..task.procedural import ProceduralConfig

        if procedural_config is None:
            procedural_config = ProceduralConfig(n_robots=3)
        elif not isinstance(procedural_config, ProceduralConfig):
            raise TypeError("procedural_config must be a ProceduralConfig")
        lo, hi = procedural_config.n_robots
        if lo != hi:
            raise ValueError(
                "procedural_config.n_robots must be one team size for fixed spaces, "
                f"got {lo}..{hi}; make one env per team size"
            )
        sc = None
    else:
        if procedural_config is not None:
            raise ValueError("procedural_config is only used with procedural=True")
        sc = resolve_scenario(scenario)
    return CoreConfig(
        scenario=sc, procedural_config=procedural_config, backend=backend,
        preview_horizon=preview_horizon, obstacle_slots=obstacle_slots,
        neighbour_slots=neighbour_slots, reward_weights=reward_weights,
        terminate_on_collision=terminate_on_collision, init_noise=float(init_noise),
        max_cycles=max_cycles, gui=bool(gui), workers=workers,
    )
