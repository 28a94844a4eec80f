"""Constructor options shared by every env API: validation into one :class:`CoreConfig`."""

from __future__ import annotations

import math

import numpy as np

from ..task.library import resolve_scenario
from ..task.transport import RewardWeights
from .backends import get_backend
from .core import CoreConfig, check_int

__all__ = [
    "ACTION_FORMATS", "MAX_RENDER_SIZE", "check_choice", "check_render_size", "check_seed",
    "core_config", "real_vector",
]

ACTION_FORMATS = ("dict", "flat")
MAX_RENDER_SIZE = 4096
"""Largest frame side (pixels) either renderer is asked for (PyBullet's TinyRenderer crashes
the process on huge frames)."""
LIMITS = {
    "max_cycles": 10**9, "preview_horizon": 1000, "obstacle_slots": 256, "neighbour_slots": 256,
    "workers": 1024,
}
"""Upper bounds of the integer arguments (they size the observation and the episode)."""


def check_choice(name: str, value, choices, allow_none: bool = False):
    """``value`` if it is one of the strings ``choices`` (or None when allowed).

    Raises
    ------
    TypeError
        ``value`` is not a string (arrays included).
    ValueError
        An unknown string.
    """
    if value is None and allow_none:
        return None
    allowed = tuple(choices) + ((None,) if allow_none else ())
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {allowed}, got {type(value).__name__} {value!r}")
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; choose one of {allowed}")
    return value


def check_render_size(value) -> tuple[int, int]:
    """``(width, height)`` in pixels, each an int in [32, :data:`MAX_RENDER_SIZE`]."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise TypeError(f"render_size must be a (width, height) pair of ints, got {value!r}")
    out = []
    for side, v in zip(("width", "height"), value, strict=True):
        v = check_int(f"render_size {side}", v, 32)
        if v > MAX_RENDER_SIZE:
            raise ValueError(
                f"render_size {side} must be <= {MAX_RENDER_SIZE} pixels, got {v}"
            )
        out.append(v)
    return out[0], out[1]


def check_seed(seed) -> int | None:
    """A reset seed as a Python int >= 0 (numpy integers accepted; bools rejected) or None."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be a non-negative int or None, got {seed!r}")
    if seed < 0:
        raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
    return int(seed)


def real_vector(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (an action, an observation).

    Real numbers only: Python/numpy ints and floats, or arrays (anything with ``__array__``) of
    integer or float dtype. Strings, bytes, bools, complex numbers, ``Decimal`` and other
    objects are rejected rather than coerced.

    Raises
    ------
    TypeError
        Not an array of real numbers (``name`` says which one).
    ValueError
        Wrong shape, NaN/inf, or an integer too large for a float.
    """
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be an array of real numbers, got {type(value).__name__}")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as err:  # ragged nesting, unconvertible objects
        raise ValueError(f"{name} must be an array of shape {shape}, got {value!r}") from err
    if not isinstance(value, np.ndarray) and arr.dtype == object and arr.size and all(
        isinstance(v, int) and not isinstance(v, bool) for v in arr.ravel()
    ):
        raise ValueError(f"{name} contains integers too large for a float: {value!r}")
    if arr.dtype.kind not in "iuf":
        raise TypeError(
            f"{name} must hold real numbers (int or float), got dtype {arr.dtype} from {value!r}"
        )
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


def _flag(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def _bounded(name: str, value, low: int, allow_none: bool = False):
    value = check_int(name, value, low, allow_none=allow_none)
    if value is not None and value > LIMITS[name]:
        raise ValueError(f"{name} must be in [{low}, {LIMITS[name]}], got {value}")
    return value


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

    With ``procedural``, ``scenario`` must be None or its default ``"example_a"`` (which is
    then unused): another scenario raises. Integers are ints (numpy ints too, never bools or
    floats) within :data:`LIMITS`; flags are bools; ``init_noise`` a real number in [0, 1] m.

    Returns
    -------
    CoreConfig

    Raises
    ------
    ValueError, TypeError
        Naming the argument and what is allowed.
    """
    get_backend(backend)
    max_cycles = _bounded("max_cycles", max_cycles, 1, allow_none=True)
    preview_horizon = _bounded("preview_horizon", preview_horizon, 1)
    obstacle_slots = _bounded("obstacle_slots", obstacle_slots, 0)
    neighbour_slots = _bounded("neighbour_slots", neighbour_slots, 1, allow_none=True)
    workers = _bounded("workers", workers, 0)
    gui = _flag("gui", gui)
    if reward_weights is not None and not isinstance(reward_weights, RewardWeights):
        raise TypeError(
            f"reward_weights must be a RewardWeights or None, got {type(reward_weights).__name__}"
        )
    terminate_on_collision = _flag("terminate_on_collision", terminate_on_collision)
    procedural = _flag("procedural", procedural)
    if isinstance(init_noise, bool) or not isinstance(
        init_noise, (int, float, np.integer, np.floating)
    ):
        raise TypeError(f"init_noise must be a real number (m), got {init_noise!r}")
    if not (0 <= init_noise <= 1.0 and math.isfinite(init_noise)):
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
        if scenario is not None and not (isinstance(scenario, str) and scenario == "example_a"):
            raise ValueError(
                f"scenario={scenario!r} is not used with procedural=True (every reset draws a "
                "scenario of procedural_config); pass one or the other"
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
        max_cycles=max_cycles, gui=gui, workers=workers,
    )
