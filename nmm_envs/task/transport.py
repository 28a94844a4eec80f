"""The cooperative transport task: path parameters, references, rewards, metrics.

:class:`TransportTask` is the part of the environment that is the same for every backend and
every policy. It owns the path parameters sigma of the EE nodes (rigid structure) and of the
base nodes (dynamic structure), updates them with eq. 27 and the base formation's transform with
eq. 26, serves the reference states (current and a preview horizon), and turns each transition
into per-agent rewards, step metrics and an episode summary.

Timing of one control step k -> k+1 (T = control period):

1. the references at step k use ``sigma(k)`` and the formation scale ``Y(k)``;
2. the world advances with the step-k commands;
3. ``sigma(k+1) = sigma(k) + clip(T v_s - gamma Z dl(k))`` with ``dl(k)`` the node-minus-robot
   error at step k (position and velocity), separately for the EE and the base nodes; sigma is
   capped at the scenario's ``sigma_end``, where the reference stops (``sigma_dot = 0``);
4. the transform's count moves up (an obstacle is within the detection range of the unshrunk
   base formation, now or ``lookahead_steps`` ahead) or down;
5. rewards and metrics compare the state at k+1 with the references at k+1.

Rewards (per agent i, all terms <= 0 except the delivery bonus; weights in
:class:`RewardWeights`)::

    r_i = - w_track (|e_m,i|^2 + |e_b,i|^2)               position errors, m^2
          - w_vel   (|ev_m,i|^2 + |ev_b,i|^2)             velocity errors, (m/s)^2
          - w_sync  sum_j a_ij ((sm_i - sm_j)^2 + (sb_i - sb_j)^2)   path-parameter sync
          - w_effort |a_i|^2                              normalised action (in [-1, 1]^4)
          - w_collision [robot i touched an obstacle or another base]
          - w_force (|F_int,i| / F_limit)^2               internal force, eq. 22
          + w_delivery [delivered]  - w_failure [grasp broken or collision-termination]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..sim.rigid_fit import transform_points
from ..sim.state import TeamState
from .baseline import BaselineState
from .geometry import detections_from_positions
from .scenario import Scenario
from .virtual_structure import (
    FormationTransform,
    PathParameterUpdate,
    ReferenceState,
    VirtualStructure,
    compose_nodes,
)

__all__ = ["RewardWeights", "References", "StepOutcome", "TransportTask", "REWARD_TERMS"]

REWARD_TERMS = (
    "tracking",
    "velocity",
    "synchronisation",
    "effort",
    "collision",
    "internal_force",
    "terminal",
)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the module docstring)."""

    tracking: float = 1.0
    velocity: float = 0.1
    synchronisation: float = 0.1
    effort: float = 0.01
    collision: float = 1.0
    internal_force: float = 0.1
    delivery: float = 10.0
    failure: float = 10.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"RewardWeights.{name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class References:
    """Reference states served to the observation (n robots, H preview steps).

    Attributes
    ----------
    ee, base : ReferenceState
        Current references of the EE nodes and the base nodes (arrays (n, 2)).
    ee_preview, base_preview : ReferenceState
        References at steps k+1 .. k+H (arrays (H, n, 2)), assuming sigma advances at v_s and
        the transform follows its predicted schedule.
    scale : ndarray (2, 2)
        Current base formation scale Y.
    sigma_ee, sigma_base : ndarray (n,)
        Current path parameters.
    """

    ee: ReferenceState
    base: ReferenceState
    ee_preview: ReferenceState
    base_preview: ReferenceState
    scale: np.ndarray
    sigma_ee: np.ndarray
    sigma_base: np.ndarray


@dataclass(frozen=True)
class StepOutcome:
    """What one transition produced."""

    rewards: np.ndarray
    reward_terms: dict
    metrics: dict
    terminated: bool
    delivered: bool
    failure: str | None


def _rows(ref: ReferenceState, index) -> ReferenceState:
    return ReferenceState(
        *(getattr(ref, f)[index] for f in ("sigma", "pos", "vel", "acc", "dpos_dsigma", "phi"))
    )


_row = _rows


def _uniform(y: np.ndarray) -> bool:
    """Whether a (2, 2) scale is a multiple of the identity."""
    return y[0, 1] == 0.0 and y[1, 0] == 0.0 and y[0, 0] == y[1, 1]


def _take(b: BaselineState, index) -> BaselineState:
    fields = ("sigma", "pos", "d1", "d2", "phi", "dphi", "ddphi")
    return BaselineState(*(getattr(b, f)[index] for f in fields))


class TransportTask:
    """Task logic of one scenario (backend- and policy-independent).

    Parameters
    ----------
    scenario : Scenario
    preview_horizon : int
        Number of future reference steps served (H >= 1; the MPC's prediction horizon).
    reward_weights : RewardWeights
    grasp_force_limit : float
        The world's grasp-force limit, N (normalises the internal-force penalty).
    terminate_on_collision : bool
        End the episode (as a failure) when a robot touches an obstacle or another base.
    """

    def __init__(
        self,
        scenario: Scenario,
        preview_horizon: int = 5,
        reward_weights: RewardWeights | None = None,
        grasp_force_limit: float = 400.0,
        terminate_on_collision: bool = False,
    ):
        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
        if int(preview_horizon) != preview_horizon or preview_horizon < 1:
            raise ValueError(f"preview_horizon must be a positive int, got {preview_horizon!r}")
        self.scenario = sc = scenario
        self.horizon = int(preview_horizon)
        self.weights = reward_weights or RewardWeights()
        self.grasp_force_limit = float(grasp_force_limit)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.ee_structure = VirtualStructure(sc.baseline, sc.ee_offsets, sc.v_s)
        self.base_structure = VirtualStructure(sc.baseline, sc.base_offsets, sc.v_s)
        tr = sc.transform
        self.transform = FormationTransform(a=tr.a, b=tr.b, L=tr.L)
        law = sc.path_law
        self.path_law = PathParameterUpdate(
            T=sc.control_period, v_s=sc.v_s, gamma=law.gamma, w_pos=law.w_pos, w_vel=law.w_vel
        )
        self.adjacency = sc.adjacency
        iu = np.triu_indices(sc.n_robots, 1)
        keep = self.adjacency[iu]
        self.edges = (iu[0][keep], iu[1][keep])
        self._boxes = sc.boxes
        self._end = sc.baseline.position(np.array(sc.sigma_end))
        self.reset()

    # ------------------------------------------------------------------------------------
    def reset(self) -> References:
        sc = self.scenario
        self.sigma_ee = np.minimum(sc.sigma_ee_init.astype(float), sc.sigma_end)
        self.sigma_base = np.minimum(sc.sigma_base_init.astype(float), sc.sigma_end)
        self.transform.reset(0)
        self.steps = 0
        self._sums = {
            k: 0.0
            for k in (
                "ee_err",
                "base_err",
                "ee_vel_err",
                "base_vel_err",
                "sync_err",
                "formation_err",
            )
        }
        self._count = 0
        self._saturation = 0.0
        self._collision_steps = 0
        self._peak_force = 0.0
        self._peak_u = 0.0
        self._refs = self._references()
        return self._refs

    @property
    def references(self) -> References:
        return self._refs

    def _references(self) -> References:
        """References now and H steps ahead, and this step's detection, from one evaluation."""
        sc, H, T, tr = (
            self.scenario,
            self.horizon,
            self.scenario.control_period,
            self.scenario.transform,
        )
        obstacles = len(self._boxes.centres) > 0
        rows = H + 1 + (H + tr.lookahead_steps if obstacles else 0)
        steps = np.arange(rows)[:, None] * (T * sc.v_s)
        # one baseline evaluation for both structures: sigma (2, rows, n) = [EE, base]
        sig = np.minimum(
            np.stack([self.sigma_ee, self.sigma_base])[:, None, :] + steps, sc.sigma_end
        )
        b = sc.baseline.evaluate(sig)
        if obstacles:  # the unshrunk base formation now and ahead, as predict_detections sees it
            unshrunk = compose_nodes(
                _take(b, 1),
                self.base_structure.offsets,
                0.0,
                0.0,
                self.transform.base_scale,
                0.0,
                0.0,
            ).pos
            near = detections_from_positions(
                unshrunk, self._boxes, tr.detection_range, H + 1, tr.lookahead_steps
            )
        else:
            near = np.zeros(H + 1, dtype=bool)
        self._near_now = bool(near[0])  # this step's detection flag, used by advance()
        _, scales, rates = self.transform.schedule(near, T)  # (H+2, 2, 2), (H+1, 2, 2)
        now = _take(b, (slice(None), slice(0, H + 1)))
        sd = np.where(now.sigma < sc.sigma_end, sc.v_s, 0.0)[..., None]
        ee = compose_nodes(_take(now, 0), self.ee_structure.offsets, sd[0], 0.0, 1.0, 0.0, 0.0)
        if not rates.any() and _uniform(scales[0]):  # steady formation: a scalar scale
            scale, rate = float(scales[0, 0, 0]), 0.0
        else:
            scale, rate = scales[: H + 1], rates[: H + 1]
        base = compose_nodes(
            _take(now, 1), self.base_structure.offsets, sd[1], 0.0, scale, rate, 0.0
        )
        return References(
            _row(ee, 0),
            _row(base, 0),
            _rows(ee, slice(1, None)),
            _rows(base, slice(1, None)),
            scales[0],
            self.sigma_ee.copy(),
            self.sigma_base.copy(),
        )

    # ------------------------------------------------------------------------------------
    def advance(
        self, prev: TeamState, new: TeamState, actions: np.ndarray, clipped: np.ndarray
    ) -> StepOutcome:
        """Account for the transition ``prev -> new`` driven by ``actions``.

        Parameters
        ----------
        prev, new : TeamState
            States at steps k and k+1.
        actions : ndarray (n, 4)
            Applied normalised actions (after clipping to [-1, 1]): task x, y, null x, y.
        clipped : ndarray (n,)
            Number of action components that had to be clipped.
        """
        sc, refs, law = self.scenario, self._refs, self.path_law
        # both structures at once: leading axis [EE, base]
        dl = law.error(
            np.stack([refs.ee.pos, refs.base.pos]),
            np.stack([refs.ee.vel, refs.base.vel]),
            np.stack([prev.ee_pos, prev.base_pos]),
            np.stack([prev.ee_vel, prev.base_vel]),
        )
        sigma = law.step(
            np.stack([self.sigma_ee, self.sigma_base]), dl, np.stack([refs.ee.phi, refs.base.phi])
        )
        self.sigma_ee, self.sigma_base = np.minimum(sigma, sc.sigma_end)
        self.transform.step(self._near_now)
        self.steps += 1
        self._refs = refs = self._references()
        return self._score(new, refs, actions, clipped)

    def _score(
        self, s: TeamState, refs: References, actions: np.ndarray, clipped: np.ndarray
    ) -> StepOutcome:
        sc, w = self.scenario, self.weights
        own = np.stack([s.ee_pos, s.base_pos, s.ee_vel, s.base_vel])
        diff = np.stack([refs.ee.pos, refs.base.pos, refs.ee.vel, refs.base.vel]) - own  # (4, n, 2)
        sq = np.einsum("kni,kni->kn", diff, diff)
        e_m, e_b, ev_m, ev_b = np.sqrt(sq)
        a_ij = self.adjacency
        dsm = refs.sigma_ee[:, None] - refs.sigma_ee[None, :]
        dsb = refs.sigma_base[:, None] - refs.sigma_base[None, :]
        sync_i = np.sum(a_ij * (dsm**2 + dsb**2), axis=1)
        c = s.contacts
        collided = c.base_obstacle | c.base_base | c.arm_obstacle
        force = np.hypot(s.internal_force[:, 0], s.internal_force[:, 1])
        i, j = self.edges
        if len(i):
            sync_edges = np.concatenate([np.abs(dsm[i, j]), np.abs(dsb[i, j])])
            gap = diff[:2, j] - diff[:2, i]  # relative-position errors of both structures
            form = np.sqrt(np.einsum("kei,kei->ke", gap, gap)).ravel()
        else:
            sync_edges = form = np.zeros(1)
        held = transform_points(s.object_pose, sc.ee_offsets).mean(axis=0)
        obj_gap = s.object_pose[:2] - self._end
        object_to_end = math.hypot(obj_gap[0], obj_gap[1])
        delivered = bool(
            s.grasp_intact
            and object_to_end <= sc.delivery_tolerance
            and bool((refs.sigma_ee >= sc.sigma_end).all())
        )
        failure = None
        if not s.grasp_intact:
            failure = "grasp_broken"
        elif self.terminate_on_collision and collided.any():
            failure = "collision"
        rows = np.empty((len(REWARD_TERMS), sc.n_robots))  # one row per term, REWARD_TERMS order
        rows[0] = sq[0] + sq[1]
        rows[0] *= -w.tracking
        rows[1] = sq[2] + sq[3]
        rows[1] *= -w.velocity
        rows[2] = sync_i * -w.synchronisation
        rows[3] = np.einsum("ni,ni->n", actions, actions) * -w.effort
        rows[4] = collided * -w.collision
        rows[5] = (force / self.grasp_force_limit) ** 2 * -w.internal_force
        rows[6] = w.delivery * delivered - w.failure * (failure is not None)
        terms = dict(zip(REWARD_TERMS, rows, strict=True))
        rewards = rows.sum(axis=0)
        sat = clipped / actions.shape[1]
        centroid_gap = held - s.ee_pos.mean(axis=0)
        metrics = {
            "ee_error": e_m,
            "base_error": e_b,
            "ee_velocity_error": ev_m,
            "base_velocity_error": ev_b,
            "sync_error": float(sync_edges.max()),
            "formation_error": float(form.sum() / form.size),
            "saturation": sat,
            "collision": collided,
            "internal_force": force,
            "object_to_end": object_to_end,
            "object_centroid_gap": math.hypot(centroid_gap[0], centroid_gap[1]),
            "formation_scale": float(refs.scale[0, 0]),
            "delivered": delivered,
        }
        mean_sq = sq.sum(axis=1) / sq.shape[1]
        sums = self._sums
        sums["ee_err"] += float(mean_sq[0])
        sums["base_err"] += float(mean_sq[1])
        sums["ee_vel_err"] += float(mean_sq[2])
        sums["base_vel_err"] += float(mean_sq[3])
        sums["sync_err"] += float(sync_edges @ sync_edges) / sync_edges.size
        sums["formation_err"] += float(form @ form) / form.size
        self._count += 1
        self._saturation += float(sat.sum()) / sat.size
        self._collision_steps += int(collided.any())
        self._peak_force = max(self._peak_force, float(force.max()))
        self._peak_u = max(self._peak_u, float(np.abs(actions).max()) * sc.u_max)
        return StepOutcome(
            rewards, terms, metrics, delivered or failure is not None, delivered, failure
        )

    def episode_summary(self, delivered: bool, failure: str | None) -> dict:
        """Aggregates over the episode so far (RMS over steps and robots)."""
        k = max(self._count, 1)
        rms = {f"rms_{name}": float(np.sqrt(v / k)) for name, v in self._sums.items()}
        return {
            **rms,
            "saturation_fraction": self._saturation / k,
            "collision_steps": self._collision_steps,
            "peak_internal_force": self._peak_force,
            "peak_abs_u": self._peak_u,
            "delivered": bool(delivered),
            "failure": failure,
            "steps": self.steps,
        }
