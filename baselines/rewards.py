"""Training rewards: the env's own reward, or a bounded positive tracking reward.

The env's reward (:mod:`nmm_envs.task.transport`) is a sum of unbounded penalties (squared
errors in m^2; on the ideal backend the internal-force estimate also grows with the square of
the robots' drift) plus a terminal +-10. Early in training a drifting policy's returns reached
-1e7 and swamped the reward normalisation, while near the reference (errors of a few cm) the
squared errors give almost no gradient; the first trainings on it learnt nothing useful.
``"bounded"`` is per agent

    r_i = g(|e_m,i|) + g(|e_b,i|) + BOUNDED_VELOCITY_WEIGHT (g(|ev_m,i|) + g(|ev_b,i|))
          + max(r_sync, -FLOOR) + max(r_force, -FLOOR) + r_effort + r_collision + r_terminal,
    g(e) = s(e) - LINEAR_WEIGHT min(e, 2),
    s(e) = 0.4 exp(-e / 0.05) + 0.4 exp(-e / 0.5) + 0.2 exp(-e / 5)
           (in (0, 1], slopes at cm, dm and m scale)

so every term is bounded and has a slope from cm errors up to 2 m (a purely exponential
reward is flat once an early policy has drifted metres away, and learning stalled there).
The env's own synchronisation and internal-force terms (floored at -FLOOR), effort,
collision and terminal terms (:class:`~nmm_envs.task.transport.RewardWeights`) are kept. The
tracking part is positive near the reference, so a failure (a broken grasp ends the episode)
forfeits later reward. Only training uses it; evaluation and the leaderboard measure the
env's metrics.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BOUNDED_VELOCITY_WEIGHT", "FLOOR", "LINEAR_WEIGHT", "TRAINING_REWARDS",
           "bounded_tracking_reward", "closeness"]

BOUNDED_VELOCITY_WEIGHT = 0.3
LINEAR_WEIGHT = 0.5
FLOOR = 0.2
SCALES = ((0.4, 0.05), (0.4, 0.5), (0.2, 5.0))
"""(weight, error scale in m or m/s) of the exponentials of :func:`closeness`."""


def closeness(err: np.ndarray) -> np.ndarray:
    """``s(e)`` of the module docstring: 1 at zero error, towards 0 for large errors."""
    return sum(w * np.exp(-err / scale) for w, scale in SCALES)


def bounded_tracking_reward(reward: np.ndarray, info: dict) -> np.ndarray:
    """The ``"bounded"`` reward (B, n) from a batched step's reward and infos."""
    terms = info["reward_terms"]
    def g(err):
        return closeness(err) - LINEAR_WEIGHT * np.minimum(err, 2.0)

    out = g(info["ee_error"]) + g(info["base_error"])
    out = out + BOUNDED_VELOCITY_WEIGHT * (g(info["ee_velocity_error"])
                                           + g(info["base_velocity_error"]))
    for name in ("synchronisation", "internal_force"):
        out = out + np.maximum(terms[name], -FLOOR)
    for name in ("effort", "collision", "terminal"):
        out = out + terms[name]
    return out


TRAINING_REWARDS = {"env": None, "bounded": bounded_tracking_reward}
"""Name -> function ``(reward (B, n), infos) -> reward (B, n)`` (None: the env's reward)."""
