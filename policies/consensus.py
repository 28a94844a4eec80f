"""Second-order leader-following formation consensus (the paper's comparison, its ref. [20]).

In each space (task: the EEs; null: the base points), agent i applies

    u_i = -k_p e_i - k_d ev_i - sum_j a_ij [ (e_i - e_j) + g (ev_i - ev_j) ]

with ``e_i = x_i - x_ri`` and ``ev_i = v_i - v_ri`` its position and velocity errors to its
reference node (the "leader" is the virtual structure), ``a_ij`` the communication graph. There
is no feedforward of the reference acceleration and no input-constraint handling: the command
goes to the env unclipped, and the env clips it to ``u_max`` and counts the saturation.

Agent i reads its own errors from its observation and rebuilds its neighbours' errors from
what it observes of them (their EE/base positions relative to its own, velocities, and path
parameters) and the static scenario: ``x_rj = Gamma_j(sigma_j)`` on the EE structure, and on the
base structure scaled by the formation scale it observes.
"""

from __future__ import annotations

import numpy as np

from nmm_envs.task.virtual_structure import VirtualStructure

from .base import Policy

__all__ = ["ConsensusPolicy"]


class ConsensusPolicy(Policy):
    """Formation consensus in task and null space.

    Parameters
    ----------
    scenario, layout, action_format
        See :class:`~policies.base.Policy`.
    k_p : float
        Position gain on the own error, 1/s^2 (default 1.0).
    k_d : float
        Velocity gain on the own error, 1/s (default 2.0: critically damped with k_p = 1).
    g : float
        Weight of the velocity disagreement in the consensus term, s (default 1.0).
    coupling : float
        Gain of the consensus term, 1/s^2 (default 1.0; multiplies a_ij).
    """

    name = "consensus"
    clip_actions = False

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
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be finite and >= 0, got {value!r}")
        self.k_p, self.k_d, self.g, self.coupling = (
            float(k_p),
            float(k_d),
            float(g),
            float(coupling),
        )
        self._ee = VirtualStructure(scenario.baseline, scenario.ee_offsets, scenario.v_s)
        self._base = VirtualStructure(scenario.baseline, scenario.base_offsets, scenario.v_s)
        n = scenario.n_robots
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)]).reshape(
            n, n - 1
        )

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        o = self.layout.unpack(obs)
        n = len(obs)
        i_idx = np.arange(n)
        mask = o["neighbours"][..., 0] if n > 1 else np.zeros((n, 0))  # (n, n-1)
        out = np.zeros((n, 4))
        for part, structure, sig_col, pos_cols, vel_cols in (
            ("ee", self._ee, 0, slice(1, 3), slice(3, 5)),
            ("base", self._base, 1, slice(5, 7), slice(7, 9)),
        ):
            own_pos, own_vel = o[f"{part}_pos"], o[f"{part}_vel"]
            e = -o[f"{part}_ref_pos"][:, 0]  # x_i - x_ri  (the reference is stored minus x_i)
            ev = own_vel - o[f"{part}_ref_vel"][:, 0]
            u = -self.k_p * e - self.k_d * ev
            if n > 1:
                # sigma of every robot as agent i sees it: (n, n), own on the diagonal
                sig = np.zeros((n, n))
                sig[i_idx[:, None], self._others] = o["neighbours"][..., 9 + sig_col]
                sig[i_idx, i_idx] = o["sigma"][:, sig_col]
                scale = o["formation_scale"][:, 0, None, None] if part == "base" else 1.0
                refs = structure.nodes(sig, scale=scale * np.eye(2) if part == "base" else 1.0)
                nb = self._others
                x_j = own_pos[:, None] + o["neighbours"][..., pos_cols]  # (n, n-1, 2)
                v_j = o["neighbours"][..., vel_cols]
                e_j = x_j - refs.pos[i_idx[:, None], nb]
                ev_j = v_j - refs.vel[i_idx[:, None], nb]
                disagreement = (e[:, None] - e_j) + self.g * (ev[:, None] - ev_j)
                u = u - self.coupling * np.sum(mask[..., None] * disagreement, axis=1)
            cols = slice(0, 2) if part == "ee" else slice(2, 4)
            out[:, cols] = u / self.scenario.u_max
        return out
