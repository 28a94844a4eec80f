"""Second-order leader-following formation consensus (the paper's comparison, its ref. [20]).

Two laws, applied in each space (task: the EEs; null: the base points). With
``e_i = x_i - x_ri`` agent i's position error to its reference node (the "leader" is the
virtual structure), ``v_i`` its velocity, ``v_ri`` its node's velocity and ``a_ij`` the
communication graph scaled by ``coupling``:

* :class:`ConsensusPolicy` (``"consensus"``), DESIGN.md's law, without reference feedforward::

      u_i = -k_p e_i - k_d v_i - sum_j a_ij [ (e_i - e_j) + g (v_i - v_j) ]

  It damps the *absolute* velocity. On a reference moving at a constant velocity ``v_r`` the
  team settles at the constant lag ``e = -(k_d / k_p) v_r`` (every robot the same, so the
  consensus term vanishes): the non-zero steady error the paper describes for it.
* :class:`FeedforwardConsensusPolicy` (``"consensus_ff"``) damps the velocity *error*::

      u_i = -k_p e_i - k_d ev_i - sum_j a_ij [ (e_i - e_j) + g (ev_i - ev_j) ],  ev_i = v_i - v_ri

  which feeds the reference velocity forward and converges exactly on a constant-velocity
  reference: a stronger baseline, kept under its own name.

Neither feeds the reference acceleration forward nor handles input constraints: the command
goes to the env unclipped, and the env clips it to ``u_max`` and counts the saturation. The
gains are ours (the paper gives none), documented on the classes.

Agent i reads its own errors from its observation and rebuilds its neighbours' errors from
what it observes of them (the :data:`~nmm_envs.envs.observation.NEIGHBOUR_FIELDS` slots: their
EE/base positions relative to its own, velocities, and path parameters) and the static
scenario: ``x_rj = Gamma_j(sigma_j)`` on the EE structure, and on the base structure scaled by
the formation scale it observes. Both laws are stateless; :meth:`act_batch` computes a batch
of teams in one vectorised pass. Observations so large (finite, but far outside any
physical range) that a command would not fit the float32 action raise ``ValueError``.
"""

from __future__ import annotations

import numpy as np

from nmm_envs.envs.observation import NEIGHBOUR_FIELDS
from nmm_envs.envs.options import real_vector
from nmm_envs.task.virtual_structure import VirtualStructure

from .base import Policy

__all__ = ["ConsensusPolicy", "FeedforwardConsensusPolicy"]

_NB = {name: k for k, name in enumerate(NEIGHBOUR_FIELDS)}
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _neighbour_pair(nb: np.ndarray, prefix: str) -> np.ndarray:
    """The (x, y) pair ``prefix + "x"``, ``prefix + "y"`` of the neighbour slots (..., 2)."""
    return np.stack([nb[..., _NB[prefix + "x"]], nb[..., _NB[prefix + "y"]]], axis=-1)


class ConsensusPolicy(Policy):
    """Formation consensus in task and null space, absolute velocity damping (DESIGN.md).

    Parameters
    ----------
    scenario, layout, action_format
        See :class:`~policies.base.Policy`.
    k_p : float
        Position gain on the own error, 1/s^2 (default 1.0).
    k_d : float
        Velocity gain, 1/s (default 2.0: critically damped with k_p = 1). With
        :attr:`feedforward` False it damps the absolute velocity, so the steady lag behind a
        reference moving at ``v_r`` (m/s) is ``k_d |v_r| / k_p`` (m).
    g : float
        Weight of the velocity disagreement in the consensus term, s (default 1.0).
    coupling : float
        Gain of the consensus term, 1/s^2 (default 1.0; ``a_ij = coupling`` on every edge of
        the scenario's graph).

    Raises
    ------
    ValueError
        A gain that is negative or not finite (the message names it).
    """

    name = "consensus"
    clip_actions = False
    feedforward = False
    """Whether the reference velocity is fed forward (velocity errors are damped)."""

    def __init__(
        self,
        scenario,
        layout,
        action_format="dict",
        k_p: float = 1.0,
        k_d: float = 2.0,
        g: float = 1.0,
        coupling: float = 1.0,
    ):
        super().__init__(scenario, layout, action_format)
        for key, value in (("k_p", k_p), ("k_d", k_d), ("g", g), ("coupling", coupling)):
            if not isinstance(value, (int, float, np.integer, np.floating)) or isinstance(
                value, bool
            ):
                raise TypeError(f"{key} must be a real number, got {type(value).__name__}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be finite and >= 0, got {value!r}")
        self.k_p, self.k_d = float(k_p), float(k_d)
        self.g, self.coupling = float(g), float(coupling)
        self._ee = VirtualStructure(scenario.baseline, scenario.ee_offsets, scenario.v_s)
        self._base = VirtualStructure(scenario.baseline, scenario.base_offsets, scenario.v_s)
        n = scenario.n_robots
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)]).reshape(
            n, n - 1
        )

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 4), normalised by ``u_max`` and not clipped, from obs (n, obs_size)."""
        return self._commands(np.asarray(obs, dtype=np.float64)[None])[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, n, 4) from a batch of teams' observations (B, n, obs_size), vectorised."""
        n, shape = self.scenario.n_robots, np.shape(obs)
        if len(shape) != 3 or shape[1:] != (n, self.layout.size):
            raise ValueError(f"obs must have shape (B, {n}, {self.layout.size}), got {shape}")
        obs = real_vector(obs, "obs", shape)
        return self._commands(obs)

    # -- the law ------------------------------------------------------------------------------
    def _commands(self, obs: np.ndarray) -> np.ndarray:
        """The law on a batch (B, n, obs_size) -> (B, n, 4) normalised commands."""
        o = self.layout.unpack(obs)
        B, n = obs.shape[:2]
        out = np.empty((B, n, 4))
        with np.errstate(over="ignore", invalid="ignore"):
            for cols, part in ((slice(0, 2), "ee"), (slice(2, 4), "base")):
                out[..., cols] = self._space(o, part, B, n) / self.scenario.u_max
        # actions travel as float32: a command beyond its range would turn into inf
        bad = ~(np.abs(out) <= _FLOAT32_MAX)
        if bad.any():
            agents = sorted(set(np.nonzero(bad)[1].tolist()))
            raise ValueError(
                f"obs: the {self.name} law gives commands beyond the float32 range (or NaN) "
                f"for agent(s) {agents}; observation magnitudes up to {np.abs(obs).max():.3g} "
                "are out of range"
            )
        return out

    def _space(self, o: dict, part: str, B: int, n: int) -> np.ndarray:
        """Commands (B, n, 2) in m/s^2 of one space (``"ee"`` or ``"base"``)."""
        vel = o[f"{part}_vel"]  # (B, n, 2)
        e = -o[f"{part}_ref_pos"][:, :, 0]  # x_i - x_ri (the reference is stored minus x_i)
        damped = vel - o[f"{part}_ref_vel"][:, :, 0] if self.feedforward else vel
        u = -self.k_p * e - self.k_d * damped
        if n == 1:
            return u
        nb = o["neighbours"]  # (B, n, n-1, fields)
        i_idx = np.arange(n)
        # sigma of every robot as agent i sees it: (B, n, n), own on the diagonal
        col = 0 if part == "ee" else 1
        sig = np.empty((B, n, n))
        sig[:, i_idx[:, None], self._others] = nb[..., _NB[f"sigma_{part}"]]
        sig[:, i_idx, i_idx] = o["sigma"][..., col]
        if part == "base":
            scale = o["formation_scale"][..., 0][..., None, None] * np.eye(2)  # (B, n, 2, 2)
            refs = self._base.nodes(sig, scale=scale)
        else:
            refs = self._ee.nodes(sig)
        rows, others = i_idx[:, None], self._others
        x_j = o[f"{part}_pos"][:, :, None] + _neighbour_pair(nb, f"{part}_d")  # (B, n, n-1, 2)
        v_j = _neighbour_pair(nb, f"{part}_v")
        e_j = x_j - refs.pos[:, rows, others]
        if self.feedforward:
            # a neighbour's path-parameter rate is not observed: assume it equals one's own,
            # read off one's own served reference velocity along dGamma/dsigma (refs are built
            # at v_s, so refs.vel / v_s is dGamma/dsigma)
            own = refs.vel[:, i_idx, i_idx]  # (B, n, 2) at v_s
            served = o[f"{part}_ref_vel"][:, :, 0]
            norm2 = np.sum(own * own, axis=-1)
            ratio = np.where(norm2 > 0, np.sum(served * own, axis=-1) / np.where(
                norm2 > 0, norm2, 1.0), 1.0)  # own rate / v_s
            d_j = v_j - refs.vel[:, rows, others] * ratio[..., None, None]
        else:
            d_j = v_j
        disagreement = (e[:, :, None] - e_j) + self.g * (damped[:, :, None] - d_j)
        mask = nb[..., _NB["mask"]][..., None]  # (B, n, n-1, 1): 1 on the graph's edges
        return u - self.coupling * np.sum(mask * disagreement, axis=2)


class FeedforwardConsensusPolicy(ConsensusPolicy):
    """Formation consensus damping velocity *errors* (reference velocity fed forward).

    The law of the module docstring's second item: converges exactly on a constant-velocity
    reference. Same parameters and defaults as :class:`ConsensusPolicy`; its ``k_d`` (1/s)
    multiplies ``v_i - v_ri``.

    Agent i observes its own served reference velocity (the derivative of its node's position,
    eq. 27's correction included) but not a neighbour's path-parameter rate, so a neighbour's
    reference velocity is rebuilt as ``v_rj = dGamma_j/dsigma * sigma_dot_i``: at the agent's
    own rate (read off its served reference velocity along ``dGamma_i/dsigma``), exact wherever
    eq. 27's correction is off (Example A's default: every rate is ``v_s``) and a good guess
    where the path parameters move together.
    """

    name = "consensus_ff"
    feedforward = True
