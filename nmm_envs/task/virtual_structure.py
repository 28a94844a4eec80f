"""Modified virtual structure (paper section III): reference nodes, formation transform and
the path-parameter update (obstacle detection for the transform: :mod:`.geometry`).

Reference nodes (eq. 23)
------------------------
Node i of a structure with Frenet-frame offsets ``l_i`` (shape (n, 2), m; x along the path
tangent, y to its left) follows

    Gamma_i(sigma_i, t) = X_r0(sigma_i) + R(phi_r(sigma_i)) Y(t) l_i,

with ``R`` the rotation by the baseline's tangent angle and ``Y`` the formation scale (a scalar,
a (2,) diagonal or a (2, 2) matrix; eq. 26 makes it ``diag(a1, a2) (1 - b s/L)``). With the
rate ``sigma_dot`` and ``S = [[0, -1], [1, 0]]``, ``q = R Y l``, ``qd = R Ydot l``:

    vel = (X' + phi' S q) sigma_dot + qd
    acc = (X'' + phi'' S q - phi'^2 q) sigma_dot^2 + (X' + phi' S q) sigma_ddot
          + 2 phi' sigma_dot S qd + R Yddot l.

:func:`reference_nodes` computes these vectorised over any leading shape; :class:`VirtualStructure`
bundles a baseline, offsets and ``v_s`` and adds an MPC preview.

Timing convention (formation transform)
---------------------------------------
At control step k (time ``t_k = k T``) the transform holds the count ``s_k`` and
``Y_k = Y(s_k)``. The detection flag ``near_k`` (computed from the state at step k) gives
``s_{k+1} = clip(s_k + 1 if near_k else s_k - 1, 0, L)``. Y is linear in time between steps, so
the rate reported at step k is the forward difference ``(Y(s_{k+1}) - Y(s_k)) / T`` (the rate on
``[t_k, t_{k+1})``) and ``Yddot = 0`` there. An env step: ``near = geometry.detect_obstacles(...)``,
reference with ``scale=ft.scale, scale_rate=ft.rate(near, T)``, then ``ft.step(near)``.
To predict: ``near = geometry.predict_detections(..., horizon=H + 1)``,
``counts, scales, rates = ft.schedule(near, T)`` and
``vs.preview(sigma, T, H, scales[1:H + 1], rates[1:H + 1])``.

Path-parameter update (eq. 27, as DESIGN.md builds it): see :class:`PathParameterUpdate`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .baseline import Baseline, BaselineState, _as_sigma
from .node_kernel import node_formulas
from .path_kernel import increments
from .reference_kernel import count_sequence, next_count

__all__ = [
    "FormationTransform",
    "PathParameterUpdate",
    "ReferenceState",
    "VirtualStructure",
    "as_scale_matrix",
    "compose_nodes",
    "reference_nodes",
    "rotation",
    "transform_scale",
    "path_increment",
    "update_path_parameter",
]


def rotation(phi) -> np.ndarray:
    """Rotation matrices R(phi), shape (..., 2, 2), for angles phi (...,) in rad."""
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def as_scale_matrix(y) -> np.ndarray:
    """Formation scale as matrices, shape (..., 2, 2).

    ``y`` is a scalar / (...,) array (uniform scale), or a (..., 2, 2) matrix. A plain (2,)
    vector is read as the diagonal ``diag(y)``.
    """
    y = np.asarray(y, dtype=float)
    if not np.all(np.isfinite(y)):
        raise ValueError("formation scale must be finite")
    if y.shape == (2,):
        return np.diag(y)
    if y.ndim >= 2 and y.shape[-2:] == (2, 2):
        return y
    return y[..., None, None] * np.eye(2)


def _drop_last(x) -> np.ndarray:
    """A rate with its trailing axis of length 1 dropped (scalars pass)."""
    x = np.asarray(x, dtype=float)
    return x[..., 0] if x.ndim else x


def _check_T(T: float) -> float:
    if not (np.isfinite(T) and T > 0.0):
        raise ValueError(f"T must be finite and positive, got {T}")
    return float(T)


def _as_offsets(offsets) -> np.ndarray:
    l = np.array(offsets, dtype=float)
    if l.ndim != 2 or l.shape[1] != 2 or l.shape[0] < 1:
        raise ValueError(f"offsets must have shape (n, 2) with n >= 1, got {l.shape}")
    if not np.all(np.isfinite(l)):
        raise ValueError("offsets must be finite")
    return l


@dataclass(frozen=True, eq=False)
class ReferenceState:
    """Reference nodes, leading shape ``(..., n)``.

    Attributes
    ----------
    sigma : ndarray (..., n)
        Path parameters of the nodes.
    pos, vel, acc : ndarray (..., n, 2)
        Node position (m), velocity (m/s), acceleration (m/s^2).
    dpos_dsigma : ndarray (..., n, 2)
        ``dGamma/dsigma`` (m per unit sigma) at fixed Y: the sensitivity of the node to its
        path parameter (for linearising predictions, eq. 33).
    phi : ndarray (..., n)
        Baseline tangent angle at each node's sigma, rad.
    """

    sigma: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    dpos_dsigma: np.ndarray
    phi: np.ndarray


def reference_nodes(baseline: Baseline, offsets, sigma, sigma_dot=1.0, scale=1.0, scale_rate=0.0,
                    scale_accel=0.0, sigma_ddot=0.0) -> ReferenceState:
    """Reference position, velocity and acceleration of every node (eq. 23).

    Parameters
    ----------
    baseline : Baseline
    offsets : array_like (n, 2)
        Frenet-frame offsets l_i, m.
    sigma : array_like (..., n) or scalar
        Path parameter of each node (a scalar is shared by all nodes).
    sigma_dot, sigma_ddot : array_like broadcastable to (..., n)
        Path-parameter rate (1/s, default the nominal ``v_s = 1``) and its derivative (1/s^2).
    scale, scale_rate, scale_accel : see :func:`as_scale_matrix`, broadcastable to (..., 2, 2)
        Y, Ydot (1/s) and Yddot (1/s^2); shared by the nodes.

    Returns
    -------
    ReferenceState
    """
    l = _as_offsets(offsets)
    s = _as_sigma(sigma)
    if s.ndim and s.shape[-1] not in (1, len(l)):
        raise ValueError(f"sigma must have shape (..., {len(l)}) or be scalar, got {s.shape}")
    s = np.broadcast_to(s, s.shape[:-1] + (len(l),))
    sd = np.asarray(sigma_dot, dtype=float)[..., None]
    sdd = np.asarray(sigma_ddot, dtype=float)[..., None]
    if not (np.all(np.isfinite(sd)) and np.all(np.isfinite(sdd))):
        raise ValueError("sigma_dot and sigma_ddot must be finite")
    return compose_nodes(baseline.evaluate(s), l, sd, sdd, scale, scale_rate, scale_accel)


def compose_nodes(b: BaselineState, offsets: np.ndarray, sd, sdd, scale, scale_rate, scale_accel,
                  uniform: bool = False) -> ReferenceState:
    """The node formulas of :func:`reference_nodes` on an evaluated baseline (no checks).

    ``b`` holds the baseline at the nodes' sigmas (leading shape (..., n)), ``offsets`` is a
    validated (n, 2) array (or (..., n, 2), broadcasting against ``b``: per-env formations of a
    batch) and ``sd``, ``sdd`` are sigma_dot and sigma_ddot with a trailing axis of length 1.
    With ``uniform`` the scale, its rate and its acceleration are arrays of uniform (scalar)
    scales broadcasting against ``b.phi`` (e.g. (B, rows, 1): one per env and step) instead of
    :func:`as_scale_matrix` inputs. Callers that evaluate one baseline for several structures
    at once (the env does, every step) use this to skip the repeated evaluation and validation.
    """
    l = offsets

    def scaled(scale_like):
        # Y l per node (before the rotation); a zero rate or acceleration stays a scalar zero,
        # which node_formulas skips instead of reading a full array of zeros
        if not np.any(scale_like):
            return 0.0
        if np.ndim(scale_like) == 0 or uniform:  # uniform scale: the common case, kept cheap
            return np.asarray(scale_like, dtype=float)[..., None] * l
        y = as_scale_matrix(scale_like)[..., None, :, :]  # (..., 1, 2, 2)
        return np.stack([y[..., 0, 0] * l[:, 0] + y[..., 0, 1] * l[:, 1],
                         y[..., 1, 0] * l[:, 0] + y[..., 1, 1] * l[:, 1]], axis=-1)

    pos, vel, acc, dgds = node_formulas(
        b.phi, b.dphi, b.ddphi, b.pos, b.d1, b.d2, scaled(scale), scaled(scale_rate),
        scaled(scale_accel), _drop_last(sd), _drop_last(sdd))
    return ReferenceState(b.sigma, pos, vel, acc, dgds, b.phi)


@dataclass(frozen=True, eq=False)
class VirtualStructure:
    """A baseline plus node offsets: one virtual structure (rigid for EEs, dynamic for bases).

    Parameters
    ----------
    baseline : Baseline
    offsets : array_like (n, 2)
        Frenet-frame node offsets, m.
    v_s : float
        Nominal path-parameter rate, 1/s (> 0).
    """

    baseline: Baseline
    offsets: np.ndarray
    v_s: float = 1.0

    def __post_init__(self) -> None:
        l = _as_offsets(self.offsets)
        l.flags.writeable = False
        object.__setattr__(self, "offsets", l)
        if not (np.isfinite(self.v_s) and self.v_s > 0.0):
            raise ValueError(f"v_s must be finite and positive, got {self.v_s}")

    @property
    def n(self) -> int:
        """Number of nodes."""
        return len(self.offsets)

    def positions(self, sigma, scale=1.0) -> np.ndarray:
        """Node positions (..., n, 2), m, for sigma (..., n) or scalar."""
        return self.nodes(sigma, scale=scale).pos

    def nodes(self, sigma, sigma_dot=None, scale=1.0, scale_rate=0.0, scale_accel=0.0,
              sigma_ddot=0.0) -> ReferenceState:
        """:func:`reference_nodes` of this structure (``sigma_dot`` defaults to ``v_s``)."""
        sd = self.v_s if sigma_dot is None else sigma_dot
        return reference_nodes(self.baseline, self.offsets, sigma, sd, scale, scale_rate,
                               scale_accel, sigma_ddot)

    def preview(self, sigma, T: float, horizon: int, scales=1.0, scale_rates=0.0
                ) -> ReferenceState:
        """References at the next ``horizon`` steps ``k+1 .. k+H``.

        Assumes every sigma advances at exactly ``v_s`` (``sigma_{k+j} = sigma_k + j T v_s``,
        ``sigma_dot = v_s``) and the scale follows the given schedule.

        Parameters
        ----------
        sigma : array_like (n,)
            Current path parameters.
        T : float
            Sampling period, s.
        horizon : int
            Number of future steps H >= 1.
        scales, scale_rates : scalar, (H,), (2, 2) or (H, 2, 2)
            Y and Ydot at steps k+1 .. k+H (e.g. ``FormationTransform.schedule`` outputs
            ``[1:H + 1]``).

        Returns
        -------
        ReferenceState with leading shape (H, n).
        """
        _check_T(T)
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon}")
        s0 = np.broadcast_to(_as_sigma(sigma), (self.n,))
        steps = np.arange(1, int(horizon) + 1, dtype=float)
        sig = s0[None, :] + steps[:, None] * (T * self.v_s)
        y = np.broadcast_to(as_scale_matrix(scales), (int(horizon), 2, 2))
        yd = np.broadcast_to(as_scale_matrix(scale_rates), (int(horizon), 2, 2))
        return self.nodes(sig, scale=y, scale_rate=yd)


def transform_scale(count, a=1.0, b: float = 0.1, L: int = 10) -> np.ndarray:
    """Eq. 26: ``Y = diag(a1, a2) (1 - b clip(count, 0, L) / L)``, shape (..., 2, 2).

    ``count`` (array (...,)) is the number of steps since the transformation began; ``a`` a
    scalar or (a1, a2).
    """
    c = np.clip(np.asarray(count, dtype=float), 0.0, float(L))
    f = 1.0 - b * c / L
    return f[..., None, None] * np.diag(np.broadcast_to(np.asarray(a, dtype=float), (2,)))


@dataclass(eq=False)
class FormationTransform:
    """Eq. 26 as a state machine: the count s rises while obstacles are near, falls after.

    Parameters
    ----------
    a : float or (2,)
        Scale of the untransformed formation (``alpha_1, alpha_2``; > 0).
    b : float
        Fraction removed at full transformation, in [0, 1) (Example B: 0.1).
    L : int
        Steps to complete the transformation (> 0; Example B: 10).
    count : int
        Initial count in [0, L].
    """

    a: float | tuple[float, float] = 1.0
    b: float = 0.1
    L: int = 10
    count: int = field(default=0)

    def __post_init__(self) -> None:
        a = np.broadcast_to(np.asarray(self.a, dtype=float), (2,))
        if not (np.all(np.isfinite(a)) and np.all(a > 0.0)):
            raise ValueError(f"a must be finite and positive, got {self.a}")
        if not (np.isfinite(self.b) and 0.0 <= self.b < 1.0):
            raise ValueError(f"b must lie in [0, 1), got {self.b}")
        if isinstance(self.L, bool) or int(self.L) != self.L or self.L <= 0:
            raise ValueError(f"L must be a positive integer number of steps, got {self.L}")
        self.L = int(self.L)
        self.reset(self.count)

    def reset(self, count: int = 0) -> None:
        """Set the count (default 0: untransformed)."""
        if int(count) != count or not 0 <= count <= self.L:
            raise ValueError(f"count must be an integer in [0, {self.L}], got {count}")
        self.count = int(count)

    def next_count(self, near: bool, count: int | None = None) -> int:
        """Pure transition: ``clip(count + 1 if near else count - 1, 0, L)``."""
        return int(next_count(self.count if count is None else int(count), bool(near), self.L))

    def scale_at(self, count) -> np.ndarray:
        """Y at the given count(s), shape (..., 2, 2)."""
        return transform_scale(count, self.a, self.b, self.L)

    @property
    def base_scale(self) -> np.ndarray:
        """Y of the untransformed formation, ``diag(a)``, (2, 2)."""
        return self.scale_at(0)

    @property
    def scale(self) -> np.ndarray:
        """Current Y, (2, 2)."""
        return self.scale_at(self.count)

    def rate(self, near: bool, T: float) -> np.ndarray:
        """Forward rate ``(Y(next) - Y(now)) / T`` (1/s, (2, 2)) given this step's detection."""
        return (self.scale_at(self.next_count(near)) - self.scale) / _check_T(T)

    def step(self, near: bool) -> int:
        """Advance one control step; returns the new count."""
        self.count = self.next_count(near)
        return self.count

    def schedule(self, near, T: float, count: int | None = None):
        """Predict without changing state.

        Parameters
        ----------
        near : array_like of bool, shape (J,)
            Detection flags at steps k .. k+J-1.
        T : float
            Sampling period, s.
        count : int, optional
            Count at step k (default: the current one).

        Returns
        -------
        counts : ndarray (J + 1,) of int
            Counts at steps k .. k+J.
        scales : ndarray (J + 1, 2, 2)
            Y at those steps.
        rates : ndarray (J, 2, 2)
            Forward rates on each interval, 1/s.
        """
        counts = count_sequence(self.count if count is None else int(count),
                                np.ascontiguousarray(near, dtype=bool).ravel(), self.L)
        scales = self.scale_at(counts)
        return counts, scales, np.diff(scales, axis=0) / _check_T(T)


@dataclass(frozen=True)
class PathParameterUpdate:
    """Eq. 27 as built here: ``sigma_i(k+1) = sigma_i(k) + clip(T v_s - gamma_i Z_i dl_i, lo, hi)``.

    Signs: ``dl_i = [Gamma_i - X_i; Gamma_dot_i - X_dot_i]`` (4,), *node minus robot*, in m and
    m/s. ``Z_i = [w_pos t_i', w_vel t_i']`` (1 x 4) projects both errors on the unit baseline
    tangent ``t_i = (cos phi_r, sin phi_r)`` at the node's sigma (the baseline's tangent is used,
    not the offset node's, because it is always defined). A node ahead of its robot along the
    tangent gives ``Z_i dl_i > 0`` and is slowed; one behind is sped up. The increment is clipped
    to ``[min_rate T v_s, max_rate T v_s]`` (default [0, 2 T v_s]) so sigma never runs backwards.
    Units: ``gamma * w_pos`` is sigma per m, ``gamma * w_vel`` sigma per (m/s).

    Parameters
    ----------
    T : float
        Sampling period, s.
    v_s : float
        Nominal rate, 1/s.
    gamma : float
        Gain gamma_i (>= 0; a per-agent (n,) array may be passed to the methods instead).
    w_pos, w_vel : float
        Position and velocity weights of Z_i (>= 0).
    min_rate, max_rate : float
        Bounds on the increment as multiples of ``T v_s`` (0 <= min_rate <= 1 <= max_rate).
    """

    T: float = 0.1
    v_s: float = 1.0
    gamma: float = 0.5
    w_pos: float = 1.0
    w_vel: float = 0.5
    min_rate: float = 0.0
    max_rate: float = 2.0

    def __post_init__(self) -> None:
        for name in ("T", "v_s"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0.0):
                raise ValueError(f"{name} must be finite and positive")
        for name in ("gamma", "w_pos", "w_vel"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"{name} must be finite and non-negative")
        if not 0.0 <= self.min_rate <= 1.0 <= self.max_rate < np.inf:
            raise ValueError("need 0 <= min_rate <= 1 <= max_rate < inf")

    def weights(self, phi) -> np.ndarray:
        """Z_i rows, shape (..., 4), from tangent angles phi (...,)."""
        t = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        return np.concatenate([self.w_pos * t, self.w_vel * t], axis=-1)

    def gradient(self, phi, gamma=None) -> np.ndarray:
        """d(increment)/d(dl) = ``-gamma_i Z_i``, shape (..., 4), valid where unclipped."""
        g = np.asarray(self.gamma if gamma is None else gamma, dtype=float)
        if not np.all(np.isfinite(g)) or np.any(g < 0.0):
            raise ValueError("gamma must be finite and non-negative")
        return -g[..., None] * self.weights(phi)

    @staticmethod
    def error(node_pos, node_vel, robot_pos, robot_vel) -> np.ndarray:
        """``dl = [node_pos - robot_pos, node_vel - robot_vel]``, (..., 4) from (..., 2) inputs."""
        arrs = [np.asarray(a, dtype=float) for a in (node_pos, node_vel, robot_pos, robot_vel)]
        return np.concatenate([arrs[0] - arrs[2], arrs[1] - arrs[3]], axis=-1)

    def increment(self, dl, phi, gamma=None):
        """Clipped increment (..., ) and a bool mask (...,) of agents where the clip is active."""
        dl = np.asarray(dl, dtype=float)
        if dl.shape[-1:] != (4,) or not np.all(np.isfinite(dl)):
            raise ValueError(f"dl must be finite with shape (..., 4), got {dl.shape}")
        g = np.asarray(self.gamma if gamma is None else gamma, dtype=float)
        if not np.all(np.isfinite(g)) or np.any(g < 0.0):
            raise ValueError("gamma must be finite and non-negative")
        return path_increment(dl, phi, self.T * self.v_s, g, self.w_pos, self.w_vel,
                              self.min_rate, self.max_rate)

    def step(self, sigma, dl, phi, gamma=None) -> np.ndarray:
        """``sigma(k+1)`` (...,) from ``sigma(k)`` (...,), ``dl`` (..., 4) and ``phi`` (...,)."""
        return _as_sigma(sigma) + self.increment(dl, phi, gamma)[0]


def path_increment(dl, phi, nominal, gamma, w_pos, w_vel, min_rate=0.0, max_rate=2.0):
    """Eq. 27's clipped increment (array form of :mod:`.path_kernel`; no checks).

    ``clip(nominal - gamma Z dl, min_rate nominal, max_rate nominal)`` with
    ``Z dl = w_pos t . dl[:2] + w_vel t . dl[2:]`` and ``t = (cos phi, sin phi)``.

    Parameters
    ----------
    dl : ndarray (..., 4)
        Node-minus-robot position and velocity errors, m and m/s.
    phi : ndarray (...,)
        Baseline tangent angles at the nodes, rad.
    nominal, gamma, w_pos, w_vel : float or ndarray broadcasting to (...,)
        ``T v_s`` (sigma per step), the gain and the weights (per env in a batch).
    min_rate, max_rate : float
        Bounds as multiples of ``nominal``.

    Returns
    -------
    increment : ndarray (...,)
    clipped : ndarray (...,) of bool
        Where the bound is active.
    """
    return increments(dl, phi, nominal, gamma, w_pos, w_vel, min_rate, max_rate)


def update_path_parameter(sigma, dl, phi, law: PathParameterUpdate | None = None, gamma=None
                          ) -> np.ndarray:
    """Pure form of eq. 27: :meth:`PathParameterUpdate.step` (default law: T = 0.1 s, v_s = 1,
    gamma = 0.5, w_pos = 1, w_vel = 0.5, increment in [0, 2 T v_s])."""
    return (PathParameterUpdate() if law is None else law).step(sigma, dl, phi, gamma)
