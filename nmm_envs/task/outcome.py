"""What the transport task serves and reports: reward terms, metric names, references, outcomes.

The data types and names of :mod:`nmm_envs.task.transport` (which re-exports them): the reward
terms and their weights, the per-agent and shared step metrics, the episode summary's keys, the
failure codes, the batched :class:`References` (whose preview is a :class:`PreviewState`, its
fields read at the first access), the references of a compiled served pass before they are built
(:class:`UnbuiltReferences`) and :class:`StepOutcome`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np

from .reference_kernel import served_references
from .virtual_structure import ReferenceState

__all__ = [
    "FAILURES",
    "PER_AGENT_METRICS",
    "PreviewState",
    "REWARD_TERMS",
    "SHARED_METRICS",
    "SUMMARY_KEYS",
    "References",
    "RewardWeights",
    "StepOutcome",
    "with_scale_matrix",
]

REWARD_TERMS = (
    "tracking",
    "velocity",
    "synchronisation",
    "effort",
    "collision",
    "internal_force",
    "terminal",
)
FAILURES = (None, "grasp_broken", "collision")
"""Failure codes: index 0 is no failure."""
PER_AGENT_METRICS = (
    "ee_error",
    "base_error",
    "ee_velocity_error",
    "base_velocity_error",
    "internal_force",
    "collision",
    "saturation",
)
"""Step metrics with one value per agent, (B, n); m, m/s, N, bool, fraction."""
SHARED_METRICS = (
    "sync_error",
    "formation_error",
    "formation_scale",
    "object_to_end",
    "object_centroid_gap",
)
"""Step metrics with one value per env, (B,)."""
_SUMS = ("ee_err", "base_err", "ee_vel_err", "base_vel_err", "sync_err", "formation_err")
SUMMARY_KEYS = tuple(f"rms_{k}" for k in _SUMS) + (
    "saturation_fraction",
    "collision_steps",
    "collision_substeps",
    "peak_internal_force",
    "peak_grasp_force",
    "peak_abs_u",
    "delivered",
    "failure",
    "steps",
)
"""Keys of an episode summary (:meth:`TransportTask.episode_summary`)."""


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
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise TypeError(f"RewardWeights.{name} must be a number, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"RewardWeights.{name} must be finite and >= 0, got {value!r}")


class Deferred:
    """The deferred fields of a :class:`PreviewState`: ``compute()`` returns the full served
    pass ``(sig, phi, nodes)`` (:func:`~.reference_kernel.served_references`, computed once
    and kept by ``compute``) and ``k`` says which structure (0: EE, 1: base) is this one's."""

    __slots__ = ("compute", "k")

    def __init__(self, compute, k: int):
        self.compute, self.k = compute, k

    def fields(self) -> dict:
        sig, phi, nodes = self.compute()
        k, ahead = self.k, slice(1, None)
        return dict(sigma=sig[:, k, ahead], acc=nodes[2][:, k, ahead],
                    dpos_dsigma=nodes[3][:, k, ahead], phi=phi[:, k, ahead])


@dataclass(frozen=True, eq=False)
class PreviewState(ReferenceState):
    """The preview's :class:`ReferenceState`, whose ``sigma``, ``acc``, ``dpos_dsigma`` and
    ``phi`` may be :class:`Deferred`: they are computed (all four at once) when one of them is
    first read, so that steps whose readers take only the preview's positions and velocities
    (the observation) do not pay for them. Reading gives the same arrays either way."""

    def __getattribute__(self, name):
        value = object.__getattribute__(self, name)
        if type(value) is Deferred:
            for key, arr in value.fields().items():
                object.__setattr__(self, key, arr)
            value = object.__getattribute__(self, name)
        return value


@dataclass(frozen=True, eq=False)
class References:
    """Reference states served to the observation (B envs, n robots, H preview steps).

    Attributes
    ----------
    ee, base : ReferenceState
        Current references of the EE nodes and the base nodes (arrays (B, n, ...)).
    ee_preview, base_preview : ReferenceState
        References at steps k+1 .. k+H (arrays (B, H, n, ...)), assuming sigma advances at v_s
        and the transform follows its predicted schedule.
    scale : ndarray (B,)
        Current (uniform) base formation scale Y.
    sigma_ee, sigma_base : ndarray (B, n)
        Current path parameters.
    """

    ee: ReferenceState
    base: ReferenceState
    ee_preview: ReferenceState
    base_preview: ReferenceState
    scale: np.ndarray
    sigma_ee: np.ndarray
    sigma_base: np.ndarray

    def env(self, b: int) -> References:
        """The references of env ``b`` (leading axis dropped)."""
        return _map(self, lambda a: a[b])


class _FullPass:
    """One step's served pass with every field of the preview (run when a deferred preview
    field is first read; the inputs are the task's arrays of that step, which the task
    replaces, never mutates)."""

    def __init__(self, args: tuple):
        self.args, self.result = args, None

    def __call__(self):
        if self.result is None:
            self.result, self.args = served_references(*self.args), None
        return self.result


class UnbuiltReferences(NamedTuple):
    """:class:`References` not built yet: a served pass with ``full=False``
    (:func:`~.reference_kernel.served_references`) of compiled baselines, its inputs ``args``
    (kept for the preview's other fields) and its outputs. :meth:`build` makes them."""

    args: tuple
    sig: np.ndarray  # (B, 2, H + 1, n)
    phi: np.ndarray  # (B, 2, H + 1, n)
    nodes: np.ndarray  # (4, B, 2, H + 1, n, 2)
    scales: np.ndarray  # (B, H + 1)
    sigma: np.ndarray  # (B, 2, n)

    def build(self) -> References:
        """The references (views of these arrays; the preview's other fields from the full
        pass when first read)."""
        sig, phi, nodes, scales, sigma = self.sig, self.phi, self.nodes, self.scales, self.sigma
        full = _FullPass(self.args)
        ee, base = (ReferenceState(sig[:, k, 0], nodes[0, :, k, 0], nodes[1, :, k, 0],
                                   nodes[2, :, k, 0], nodes[3, :, k, 0], phi[:, k, 0])
                    for k in (0, 1))
        deferred = [Deferred(full, k) for k in (0, 1)]  # each structure's, read at once
        ee_ahead, base_ahead = (PreviewState(d, nodes[0, :, k, 1:], nodes[1, :, k, 1:], d, d, d)
                                for k, d in enumerate(deferred))
        return References(ee, base, ee_ahead, base_ahead, scales[:, 0], sigma[:, 0].copy(),
                          sigma[:, 1].copy())


def _map(obj, f):
    """Apply ``f`` to every array of a (nested) frozen dataclass of arrays."""
    kw = {}
    for fl in fields(obj):
        v = getattr(obj, fl.name)
        kw[fl.name] = _map(v, f) if hasattr(v, "__dataclass_fields__") else f(v)
    return type(obj)(**kw)


def _splice(old, rows, new):
    """A copy of ``old`` with the envs ``rows`` replaced by ``new`` (same dataclass type)."""
    kw = {}
    for fl in fields(old):
        a, b = getattr(old, fl.name), getattr(new, fl.name)
        if hasattr(a, "__dataclass_fields__"):
            kw[fl.name] = _splice(a, rows, b)
        else:
            out = np.array(a, copy=True)
            out[rows] = b
            kw[fl.name] = out
    return type(old)(**kw)


class StepOutcome(NamedTuple):
    """What one transition produced, per env (immutable: a named tuple, built every step).

    Attributes
    ----------
    rewards : ndarray (B, n)
    reward_terms : ndarray (len(REWARD_TERMS), B, n)
        The terms, in ``REWARD_TERMS`` order; they sum to ``rewards``.
    per_agent : dict of str to ndarray (B, n)
        ``PER_AGENT_METRICS``.
    shared : dict of str to ndarray (B,)
        ``SHARED_METRICS``.
    terminated, delivered : ndarray (B,) of bool
    failure : ndarray (B,) of int
        Index into ``FAILURES`` (0: none).
    truncated : ndarray (B,) of bool
        The env reached its episode length (``max_cycles`` steps) without terminating.
    any_ended : bool
        Whether any env terminated or was truncated.
    """

    rewards: np.ndarray
    reward_terms: np.ndarray
    per_agent: dict
    shared: dict
    terminated: np.ndarray
    delivered: np.ndarray
    failure: np.ndarray
    truncated: np.ndarray
    any_ended: bool


def with_scale_matrix(refs: References) -> References:
    """Single-env references whose ``scale`` is the (2, 2) matrix ``Y`` (older interface)."""
    return replace(refs, scale=float(refs.scale) * np.eye(2))
