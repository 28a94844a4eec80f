"""Training rewards: the env's own reward, or a bounded positive tracking reward.

The env's reward (:mod:`nmm_envs.task.transport`) is a sum of penalties (squared errors in
m^2) plus a terminal +-10. Trained on it, an agent that is still far from its reference
gains by *ending* the episode: breaking the grasp costs 10 once, staying costs every step
(observed: the first trainings learnt to diverge). Near the reference its squared errors also
give almost no gradient. ``"bounded"`` rewards staying alive and on track instead: per agent

    r_i = s(|e_m,i|) + s(|e_b,i|) + BOUNDED_VELOCITY_WEIGHT (s(|ev_m,i|) + s(|ev_b,i|))
          + r_sync + r_effort + r_force + r_collision + r_terminal,
    s(e) = 0.5 exp(-e / 0.05) + 0.5 exp(-e / 0.5)      (in (0, 1], slopes at cm and dm scale)

with the env's own synchronisation, effort, internal-force, collision and terminal terms
(:class:`~nmm_envs.task.transport.RewardWeights`). A failure then forfeits every later step's
positive reward. Only training uses it; evaluation and the leaderboard measure the env's
metrics.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BOUNDED_VELOCITY_WEIGHT", "TRAINING_REWARDS", "bounded_tracking_reward",
           "closeness"]

BOUNDED_VELOCITY_WEIGHT = 0.3
SCALES = (0.05, 0.5)
"""Error scales (m, m/s) of the two exponentials of :func:`closeness`."""


def closeness(err: np.ndarray) -> np.ndarray:
    """``s(e)`` of the module docstring: 1 at zero error, towards 0 for large errors."""
    return 0.5 * np.exp(-err / SCALES[0]) + 0.5 * np.exp(-err / SCALES[1])


def bounded_tracking_reward(reward: np.ndarray, info: dict) -> np.ndarray:
    """The ``"bounded"`` reward (B, n) from a batched step's reward and infos."""
    terms = info["reward_terms"]
    out = closeness(info["ee_error"]) + closeness(info["base_error"])
    out = out + BOUNDED_VELOCITY_WEIGHT * (closeness(info["ee_velocity_error"])
                                           + closeness(info["base_velocity_error"]))
    for name in ("synchronisation", "effort", "internal_force", "collision", "terminal"):
        out = out + terms[name]
    return out


TRAINING_REWARDS = {"env": None, "bounded": bounded_tracking_reward}
"""Name -> function ``(reward (B, n), infos) -> reward (B, n)`` (None: the env's reward)."""
