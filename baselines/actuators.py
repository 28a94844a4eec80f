"""Training-time actuator randomisation: the commands a policy learns with are not applied
exactly, so that a policy trained on the ideal backend survives a plant that is not ideal.

The ideal backend's EEs and bases are exact, independent double integrators. On PyBullet the
decoupling holds only approximately: the EEs hold one rigid object (a command that moves one
EE away from the others is partly shared by the team and partly fought as internal force),
the torque controller lags and its gain is not one. A policy trained on the exact model with
high feedback gains went unstable there (grasp broken within 25 steps of Example A; measured
on the first ``tracking_scaled`` training). Per env and episode, :class:`ActuatorModel` draws

* ``gain`` g: the command is scaled by g;
* ``coupling`` c: each EE command is mixed with its team's mean, ``(1 - c) a_i + c mean(a)``
  (task part only; the bases are not coupled);
* ``lag`` alpha: the applied command moves towards the new one by the fraction alpha per
  step, ``applied = prev + alpha (target - prev)`` (alpha = 1: no lag);

uniformly in the configured ranges (:class:`ActuatorRandomisation`). Only training uses it
(``baselines.train --actuators``); evaluation and the leaderboard apply commands as given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ActuatorModel", "ActuatorRandomisation", "ACTUATOR_PRESETS"]


@dataclass(frozen=True)
class ActuatorRandomisation:
    """Ranges ``(low, high)`` of the per-episode actuator parameters (see the module docstring).

    Parameters
    ----------
    gain : (float, float)
        Command scale, > 0.
    coupling : (float, float)
        Share of the team-mean EE command, in [0, 1].
    lag : (float, float)
        Fraction of the command change applied per step, in (0, 1].
    """

    gain: tuple[float, float] = (1.0, 1.0)
    coupling: tuple[float, float] = (0.0, 0.0)
    lag: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        for name, allowed, inside in (("gain", "(0, inf)", lambda lo, hi: lo > 0),
                                      ("coupling", "[0, 1]", lambda lo, hi: lo >= 0 and hi <= 1),
                                      ("lag", "(0, 1]", lambda lo, hi: lo > 0 and hi <= 1)):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"{name}: need finite low <= high, got {(lo, hi)}")
            if not inside(lo, hi):
                raise ValueError(f"{name} must lie in {allowed}, got {(lo, hi)}")


ACTUATOR_PRESETS = {
    "none": None,
    "robust": ActuatorRandomisation(gain=(0.7, 1.3), coupling=(0.0, 0.8), lag=(0.5, 1.0)),
}
"""Named randomisations for ``baselines.train --actuators``."""


class ActuatorModel:
    """Per-env actuator parameters and command memory of B teams of n agents.

    Parameters
    ----------
    spec : ActuatorRandomisation
    num_envs, n_agents : int
    rng : numpy.random.Generator
    """

    def __init__(self, spec: ActuatorRandomisation, num_envs: int, n_agents: int, rng):
        self.spec, self.rng = spec, rng
        self.gain = np.ones(num_envs)
        self.coupling = np.zeros(num_envs)
        self.lag = np.ones(num_envs)
        self.prev = np.zeros((num_envs, n_agents, 4))
        self.redraw(np.arange(num_envs))

    def redraw(self, envs) -> None:
        """New parameters and a zero command memory for the envs ``envs`` (new episodes)."""
        envs = np.asarray(envs, dtype=np.intp)
        k = len(envs)
        for name in ("gain", "coupling", "lag"):
            lo, hi = getattr(self.spec, name)
            getattr(self, name)[envs] = self.rng.uniform(lo, hi, k)
        self.prev[envs] = 0.0

    def apply(self, actions: np.ndarray) -> np.ndarray:
        """The applied commands (B, n, 4) for the policy's ``actions`` (B, n, 4)."""
        target = np.array(actions, dtype=np.float64, copy=True)
        c = self.coupling[:, None, None]
        task = target[..., :2]
        target[..., :2] = (1.0 - c) * task + c * task.mean(axis=1, keepdims=True)
        target *= self.gain[:, None, None]
        self.prev = self.prev + self.lag[:, None, None] * (target - self.prev)
        return self.prev.copy()
