"""Reference baselines X_r0(sigma): the path of the carried object (paper section III).

A baseline maps the path parameter ``sigma`` (dimensionless; with the nominal rate
``v_s = 1 /s`` of both paper examples, sigma is numerically the nominal time in s) to a planar
position. Every baseline provides, vectorised over an array of sigmas of any shape ``(...,)``:

* ``position``, ``d1``, ``d2``, ``d3``: X_r0 and its first three derivatives with respect to
  sigma, shape ``(..., 2)``, units m, m, m, m (per unit sigma to the power of the order);
* :meth:`Baseline.evaluate`: all of the above plus the tangent angle
  ``phi_r = atan2(y', x')`` (rad) and its first and second sigma derivatives,
  computed from the derivatives of X_r0 (``phi' = (x' y'' - y' x'') / |X'|^2``, and
  ``phi'' = (X' x X''') / |X'|^2 - 2 (X' x X'') (X' . X'') / |X'|^4``).

Baselines are defined for every finite sigma (linearly extrapolated or analytic outside
``[sigma_start, sigma_end]``); ``sigma_end`` says where the path is done (finite for
polylines; ``inf`` unless given for function baselines, whose scenarios carry a duration).

Four kinds:

* :class:`FunctionBaseline` -- analytic callables (any path; evaluated with numpy).
* :class:`SineBaseline` -- a line plus a sine per axis (Example A: :func:`example_a_baseline`).
* :class:`PiecewiseLinearBaseline` -- piecewise linear *in sigma* through knots
  ``(sigma_k, P_k)`` with every interior corner smoothed (Example B:
  :func:`example_b_baseline`).
* :class:`PolylineBaseline` -- a polyline traversed at constant speed (arc-length
  parameterised), the same construction with knots at ``cumulative length / speed``.

Corner smoothing (both piecewise kinds): the sigma-velocity ``V(sigma) = dX_r0/dsigma`` is
piecewise constant on the raw polyline; at each interior knot ``sigma_k`` it is blended from
``V_{k-1}`` to ``V_k`` over a window of width ``w_k`` centred on the knot with the quintic
smootherstep ``h(t) = 6t^5 - 15t^4 + 10t^3``, ``t = (sigma - sigma_k)/w_k + 1/2``. Because
``h(t) + h(1-t) = 1`` the blended path coincides exactly with the raw polyline outside the
windows (it cuts each corner symmetrically and returns onto the next segment), and because
``h', h''`` vanish at both ends, X_r0 is C^3: ``phi_r``, ``phi_r'``, ``phi_r''`` and therefore the
velocity *and* acceleration of every offset node ``X_r0 + R(phi_r) Y l`` are continuous for any
offset. Closed form: ``X(s) = P_0 + V_0 (s - s_0) + sum_k (V_k - V_{k-1}) g_k(s - s_k)`` with the
smoothed ramp ``g(x) = w R(x/w + 1/2)``, ``R(t) = t^6 - 3t^5 + 5t^4/2`` on ``[0, 1]``, 0 before
and ``x`` after. Windows are clipped to the adjacent segments' sigma durations so they never
overlap. Within a window the speed ``|V|`` dips (to ``cos(turn/2) |V|`` at the middle for equal
speeds), so "constant speed" holds exactly on the straight parts only. Corners turning by more
than ``MAX_TURN_DEG`` are rejected (the blended velocity would nearly vanish).
The tangent angle of the piecewise kinds is continuous (unwrapped, it may leave (-pi, pi]);
:class:`FunctionBaseline` returns ``atan2`` in (-pi, pi].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import quad

from .baseline_kernel import (
    POLYLINE,
    SINE,
    baseline_states,
    sine_params,
    sine_terms,
    tangent_rates_array,
)
from .ramp_kernel import polyline_terms

__all__ = [
    "MAX_TURN_DEG",
    "Baseline",
    "BaselineState",
    "FunctionBaseline",
    "PiecewiseLinearBaseline",
    "PolylineBaseline",
    "SineBaseline",
    "example_a_baseline",
    "example_b_baseline",
]

MAX_TURN_DEG = 170.0
"""Largest heading change (deg) allowed at one corner of a piecewise baseline."""


def _as_sigma(sigma) -> np.ndarray:
    s = np.asarray(sigma, dtype=float)
    if not np.all(np.isfinite(s)):
        raise ValueError("sigma must be finite (got NaN or inf)")
    return s


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped to [-pi, pi) (real arithmetic; the segment-heading offsets that it
    wraps are far from +-pi)."""
    return np.remainder(x + np.pi, 2.0 * np.pi) - np.pi


@dataclass(frozen=True, eq=False)
class BaselineState:
    """Baseline quantities at an array of sigmas (shape ``(...,)``).

    Attributes
    ----------
    sigma : ndarray, shape (...,)
    pos, d1, d2 : ndarray, shape (..., 2)
        X_r0 (m) and its first and second sigma derivatives.
    phi, dphi, ddphi : ndarray, shape (...,)
        Tangent angle (rad) and its first and second sigma derivatives.
    """

    sigma: np.ndarray
    pos: np.ndarray
    d1: np.ndarray
    d2: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    ddphi: np.ndarray


def baseline_state(s, x0, x1, x2, x3, heading) -> BaselineState:
    """The :class:`BaselineState` from X_r0 and its first three sigma derivatives (..., 2).

    ``heading()`` returns phi_r (...,), called once the tangent is known to exist. The one home
    of the tangent-angle derivatives (single baselines and batches of them use it).
    """
    dphi, ddphi = tangent_rates_array(x1, x2, x3)  # raises where the velocity vanishes
    return BaselineState(s, x0, x1, x2, heading(), dphi, ddphi)


_ROW0 = np.zeros(1, dtype=np.int64)


def _compiled_evaluate(baseline, sigma) -> BaselineState:
    """:meth:`Baseline.evaluate` of a baseline with ``kernel_kind`` and ``kernel_params()``."""
    s = _as_sigma(sigma)
    out = baseline_states(baseline.kernel_kind, s.reshape(1, -1), _ROW0,
                          baseline.kernel_params())
    vec = s.shape + (2,)
    pos, d1, d2, phi, dphi, ddphi = out
    return BaselineState(s, pos.reshape(vec), d1.reshape(vec), d2.reshape(vec),
                         phi.reshape(s.shape), dphi.reshape(s.shape), ddphi.reshape(s.shape))


class Baseline:
    """Interface of a baseline; subclasses implement ``position``, ``d1``, ``d2``, ``d3``."""

    sigma_start: float = 0.0
    sigma_end: float = np.inf

    def position(self, sigma) -> np.ndarray:  # pragma: no cover - interface
        """X_r0(sigma), shape (..., 2), m."""
        raise NotImplementedError

    def d1(self, sigma) -> np.ndarray:  # pragma: no cover - interface
        """dX_r0/dsigma, shape (..., 2)."""
        raise NotImplementedError

    def d2(self, sigma) -> np.ndarray:  # pragma: no cover - interface
        """d^2 X_r0/dsigma^2, shape (..., 2)."""
        raise NotImplementedError

    def d3(self, sigma) -> np.ndarray:  # pragma: no cover - interface
        """d^3 X_r0/dsigma^3, shape (..., 2)."""
        raise NotImplementedError

    def _raw_heading(self, sigma: np.ndarray, d1: np.ndarray) -> np.ndarray:
        return np.arctan2(d1[..., 1], d1[..., 0])

    def _all(self, s: np.ndarray):
        return self.position(s), self.d1(s), self.d2(s), self.d3(s)

    def heading(self, sigma) -> np.ndarray:
        """Tangent angle phi_r(sigma), shape (...,), rad."""
        return self.evaluate(sigma).phi

    def evaluate(self, sigma) -> BaselineState:
        """All baseline quantities at ``sigma`` (array, shape (...,)).

        Raises
        ------
        ValueError
            If sigma is not finite, or the baseline's velocity vanishes (tangent undefined).
        """
        s = _as_sigma(sigma)
        x0, x1, x2, x3 = self._all(s)
        return baseline_state(s, x0, x1, x2, x3, lambda: self._raw_heading(s, x1))

    def curvature(self, sigma) -> np.ndarray:
        """Signed curvature of the path, shape (...,), 1/m (positive: turning left)."""
        st = self.evaluate(sigma)
        return st.dphi / np.linalg.norm(st.d1, axis=-1)

    def arc_length(self, sigma_a: float, sigma_b: float) -> float:
        """Arc length of the path between two sigmas (signed, m), by adaptive quadrature."""
        a, b = float(_as_sigma(sigma_a)), float(_as_sigma(sigma_b))
        return quad(lambda s: float(np.linalg.norm(self.d1(s))), a, b, limit=200)[0]

    @property
    def length(self) -> float:
        """Arc length from ``sigma_start`` to ``sigma_end``, m (``inf`` for an open end)."""
        if not np.isfinite(self.sigma_end):
            return float("inf")
        return self.arc_length(self.sigma_start, self.sigma_end)


class FunctionBaseline(Baseline):
    """Baseline from analytic callables.

    Parameters
    ----------
    position, d1, d2 : callable
        ``f(sigma: ndarray (...,)) -> ndarray (..., 2)``: X_r0 and its first two derivatives.
    d3 : callable, optional
        Third derivative (needed for phi_r''). If omitted it is the central difference of
        ``d2`` with step ``fd_step``.
    sigma_start, sigma_end : float
        Where the path starts and ends (default 0 and inf).
    fd_step : float
        Step of the finite difference used when ``d3`` is omitted.
    """

    def __init__(
        self,
        position: Callable[[np.ndarray], np.ndarray],
        d1: Callable[[np.ndarray], np.ndarray],
        d2: Callable[[np.ndarray], np.ndarray],
        d3: Callable[[np.ndarray], np.ndarray] | None = None,
        sigma_start: float = 0.0,
        sigma_end: float = np.inf,
        fd_step: float = 1e-4,
    ) -> None:
        for name, f in (("position", position), ("d1", d1), ("d2", d2), ("d3", d3)):
            if f is not None and not callable(f):
                raise ValueError(f"{name} must be callable")
        if not np.isfinite(sigma_start) or np.isnan(sigma_end) or sigma_end <= sigma_start:
            raise ValueError("need finite sigma_start < sigma_end")
        if not fd_step > 0.0:
            raise ValueError("fd_step must be positive")
        self._f = (position, d1, d2, d3)
        self.sigma_start, self.sigma_end, self._h = float(sigma_start), float(sigma_end), fd_step
        probe = np.array([sigma_start, sigma_start + 1.0])
        for f in self._f[:3] if d3 is None else self._f:
            out = np.asarray(f(probe), dtype=float)
            if out.shape != (2, 2):
                raise ValueError(f"baseline callables must map (m,) to (m, 2), got {out.shape}")

    def _call(self, i: int, sigma) -> np.ndarray:
        s = _as_sigma(sigma)
        out = np.asarray(self._f[i](s), dtype=float)
        return np.broadcast_to(out, s.shape + (2,)).copy()

    def _all(self, s: np.ndarray):
        # evaluate() has validated s already: call the functions once each, without re-checks
        shape = s.shape + (2,)

        def call(f, x):
            out = np.asarray(f(x), dtype=float)
            return out if out.shape == shape else np.broadcast_to(out, shape).copy()

        pos, d1, d2 = (call(f, s) for f in self._f[:3])
        if self._f[3] is not None:
            d3 = call(self._f[3], s)
        else:
            d3 = (call(self._f[2], s + self._h) - call(self._f[2], s - self._h)) / (2.0 * self._h)
        return pos, d1, d2, d3

    def position(self, sigma) -> np.ndarray:
        return self._call(0, sigma)

    def d1(self, sigma) -> np.ndarray:
        return self._call(1, sigma)

    def d2(self, sigma) -> np.ndarray:
        return self._call(2, sigma)

    def d3(self, sigma) -> np.ndarray:
        if self._f[3] is not None:
            return self._call(3, sigma)
        s = _as_sigma(sigma)
        return (self.d2(s + self._h) - self.d2(s - self._h)) / (2.0 * self._h)


class SineBaseline(Baseline):
    """A line plus a sine per axis: ``X_c(s) = o_c + v_c s + A_c sin(s / tau_c)`` (c = x, y).

    Its formulas are data, so batches of it are evaluated in one compiled pass
    (:mod:`.baseline_kernel`); the tangent angle is ``atan2(y', x')`` in (-pi, pi].

    Parameters
    ----------
    origin, slope : array_like (2,)
        ``o`` (m) and ``v`` (m per unit sigma).
    amplitude : array_like (2,)
        ``A``, m (default none).
    tau : array_like (2,)
        The sine's sigma scale (one radian of phase per ``tau`` of sigma), > 0; ``inf``: none.
    sigma_start, sigma_end : float
        Where the path starts and ends (default 0 and inf).
    """

    kernel_kind = SINE

    def __init__(self, origin, slope, amplitude=(0.0, 0.0), tau=(np.inf, np.inf),
                 sigma_start: float = 0.0, sigma_end: float = np.inf) -> None:
        parts = {}
        for name, value in (("origin", origin), ("slope", slope), ("amplitude", amplitude),
                            ("tau", tau)):
            a = np.array(value, dtype=float)
            if a.shape != (2,):
                raise ValueError(f"{name} must have shape (2,), got {a.shape}")
            if np.any(np.isnan(a)) or (name != "tau" and not np.all(np.isfinite(a))):
                raise ValueError(f"{name} must be finite, got {a.tolist()}")
            parts[name] = a
        if not np.all(parts["tau"] > 0.0):
            raise ValueError(f"tau must be > 0 (inf for no sine), got {parts['tau'].tolist()}")
        if not np.isfinite(sigma_start) or np.isnan(sigma_end) or sigma_end <= sigma_start:
            raise ValueError("need finite sigma_start < sigma_end")
        self._p = sine_params(parts["origin"], parts["slope"], parts["amplitude"],
                              parts["tau"])
        self._p.flags.writeable = False
        self.sigma_start, self.sigma_end = float(sigma_start), float(sigma_end)

    def kernel_params(self) -> dict:
        """The parameter set of :func:`~.baseline_kernel.baseline_states` (one row)."""
        return {"sine": self._p[None]}

    def _all(self, s: np.ndarray):
        x = sine_terms(np.ravel(s), self._p)
        return tuple(a.reshape(np.shape(s) + (2,)) for a in x)

    def position(self, sigma) -> np.ndarray:
        return self._all(_as_sigma(sigma))[0]

    def d1(self, sigma) -> np.ndarray:
        return self._all(_as_sigma(sigma))[1]

    def d2(self, sigma) -> np.ndarray:
        return self._all(_as_sigma(sigma))[2]

    def d3(self, sigma) -> np.ndarray:
        return self._all(_as_sigma(sigma))[3]

    def evaluate(self, sigma) -> BaselineState:
        return _compiled_evaluate(self, sigma)


def example_a_baseline(sigma_end: float = 100.0) -> SineBaseline:
    """Example A: ``X_r0(s) = [0.2 + 0.2 s, 0.1 + sin(s / 100)]`` m, for s in [0, sigma_end]."""
    return SineBaseline(origin=(0.2, 0.1), slope=(0.2, 0.0), amplitude=(0.0, 1.0),
                        tau=(np.inf, 100.0), sigma_start=0.0, sigma_end=sigma_end)


class PiecewiseLinearBaseline(Baseline):
    """Piecewise linear in sigma through knots, with smoothed corners (see module docstring).

    Parameters
    ----------
    knots : array_like, shape (K,)
        Strictly increasing sigmas of the vertices; ``sigma_start = knots[0]``,
        ``sigma_end = knots[-1]``. Outside this range the end segments are extrapolated.
    vertices : array_like, shape (K, 2)
        ``X_r0(knots[k])`` of the raw polyline, m; K >= 2, consecutive vertices distinct.
    blend : float or array_like, shape (K - 2,)
        Width of each corner's smoothing window, in sigma units (> 0), clipped to the sigma
        durations of the two segments meeting at that corner.

    Raises
    ------
    ValueError
        On bad shapes, non-finite values, non-increasing knots, repeated vertices,
        non-positive blend, or a corner turning by more than ``MAX_TURN_DEG``.
    """

    def __init__(self, knots, vertices, blend=1.0) -> None:
        s = np.array(knots, dtype=float).ravel()
        p = np.array(vertices, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
            raise ValueError(f"vertices must have shape (K, 2) with K >= 2, got {p.shape}")
        if s.shape != (p.shape[0],):
            raise ValueError(f"knots must have shape ({p.shape[0]},), got {np.shape(knots)}")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(p))):
            raise ValueError("knots and vertices must be finite")
        ds = np.diff(s)
        if np.any(ds <= 0.0):
            raise ValueError("knots must be strictly increasing")
        seg = np.diff(p, axis=0)
        if np.any(np.linalg.norm(seg, axis=1) <= 1e-12):
            raise ValueError("consecutive vertices must be distinct (repeated vertex)")
        v = seg / ds[:, None]  # (K-1, 2) sigma-velocities of the segments
        theta = np.arctan2(v[:, 1], v[:, 0])
        turn = np.angle(np.exp(1j * np.diff(theta)))
        if np.any(np.abs(turn) > np.deg2rad(MAX_TURN_DEG)):
            raise ValueError(f"a corner turns by more than {MAX_TURN_DEG} degrees")
        w = np.broadcast_to(np.asarray(blend, dtype=float), (max(len(s) - 2, 0),)).copy()
        if not np.all(np.isfinite(w)) or np.any(w <= 0.0):
            raise ValueError("blend widths must be finite and positive")
        w = np.minimum(w, np.minimum(ds[:-1], ds[1:]))
        self._s, self._p, self._v, self._w = s, p, v, w
        self._dv = np.diff(v, axis=0)  # (K-2, 2)
        self._theta = theta[0] + np.concatenate([[0.0], np.cumsum(turn)])  # unwrapped
        for a in (self._s, self._p, self._v, self._w, self._dv, self._theta):
            a.flags.writeable = False
        self.sigma_start, self.sigma_end = float(s[0]), float(s[-1])

    @property
    def knots(self) -> np.ndarray:
        """Knot sigmas, shape (K,)."""
        return self._s

    @property
    def vertices(self) -> np.ndarray:
        """Raw polyline vertices, shape (K, 2), m."""
        return self._p

    @property
    def blend_widths(self) -> np.ndarray:
        """Effective (clipped) corner window widths, shape (K - 2,), sigma units."""
        return self._w

    def _all(self, sigma):
        s = _as_sigma(sigma)
        x = polyline_terms(s.reshape(1, -1), self._s[:1], self._p[:1], self._v[:1],
                           self._s[None, 1:-1], self._w[None], self._dv[None])
        return tuple(a.reshape(s.shape + (2,)) for a in x)

    def position(self, sigma) -> np.ndarray:
        return self._all(sigma)[0]

    def d1(self, sigma) -> np.ndarray:
        return self._all(sigma)[1]

    def d2(self, sigma) -> np.ndarray:
        return self._all(sigma)[2]

    def d3(self, sigma) -> np.ndarray:
        return self._all(sigma)[3]

    kernel_kind = POLYLINE

    def kernel_params(self) -> dict:
        """The parameter set of :func:`~.baseline_kernel.baseline_states` (one row)."""
        return dict(s0=self._s[:1], p0=self._p[:1], v0=self._v[:1], corners=self._s[None, 1:-1],
                    widths=self._w[None], dv=self._dv[None], theta=self._theta[None])

    def evaluate(self, sigma) -> BaselineState:
        return _compiled_evaluate(self, sigma)

    def arc_length(self, sigma_a: float, sigma_b: float) -> float:
        a, b = float(_as_sigma(sigma_a)), float(_as_sigma(sigma_b))
        lo, hi = min(a, b), max(a, b)
        cuts = np.concatenate([self._s[1:-1] - self._w / 2, self._s[1:-1] + self._w / 2])
        pts = np.unique(np.concatenate([[lo, hi], cuts[(cuts > lo) & (cuts < hi)]]))
        total = sum(
            quad(lambda s: float(np.linalg.norm(self.d1(s))), x0, x1)[0]
            for x0, x1 in zip(pts[:-1], pts[1:], strict=True)
        )
        return total if b >= a else -total


class PolylineBaseline(PiecewiseLinearBaseline):
    """A polyline traversed at constant speed, arc-length parameterised, corners smoothed.

    Parameters
    ----------
    vertices : array_like, shape (K, 2)
        Polyline vertices, m; K >= 2, consecutive vertices distinct.
    speed : float
        Path speed, m per unit sigma (> 0). Knot k sits at
        ``sigma_start + (length of the polyline up to vertex k) / speed``.
    blend_length : float
        Length (m) of path over which each corner is smoothed (window width
        ``blend_length / speed`` in sigma), clipped to the adjacent segments.
    sigma_start : float
        Sigma at the first vertex.
    """

    def __init__(self, vertices, speed: float, blend_length: float = 1.0, sigma_start=0.0):
        p = np.array(vertices, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
            raise ValueError(f"vertices must have shape (K, 2) with K >= 2, got {p.shape}")
        if not (np.isfinite(speed) and speed > 0.0):
            raise ValueError(f"speed must be finite and positive, got {speed}")
        if not (np.isfinite(blend_length) and blend_length > 0.0):
            raise ValueError(f"blend_length must be finite and positive, got {blend_length}")
        if not np.isfinite(sigma_start):
            raise ValueError("sigma_start must be finite")
        if not np.all(np.isfinite(p)):
            raise ValueError("vertices must be finite")
        seg_len = np.linalg.norm(np.diff(p, axis=0), axis=1)
        if np.any(seg_len <= 1e-12):
            raise ValueError("consecutive vertices must be distinct (repeated vertex)")
        knots = sigma_start + np.concatenate([[0.0], np.cumsum(seg_len)]) / speed
        super().__init__(knots, p, blend_length / speed)
        self.speed = float(speed)


def example_b_baseline(blend: float = 6.0, sigma_end: float = 150.0) -> PiecewiseLinearBaseline:
    """Example B: ``[0.2 s + 0.2, 0.1]`` (s < 30), ``[0.2 s + 0.2, 0.07 (s - 30) + 0.1]``
    (30 <= s < 40), ``[0.2 s + 0.2, 0.8]`` (s >= 40), m, corners at s = 30, 40 smoothed.

    Parameters
    ----------
    blend : float
        Corner window width in sigma (default 6: the 19.3 deg corners are then gentle enough
        that nodes offset up to 1.5 m sideways keep moving forward through them).
    sigma_end : float
        End of the path (the scenario's 150 s).
    """
    if not sigma_end > 40.0:
        raise ValueError("sigma_end must exceed the last corner at sigma = 40")
    knots = np.array([0.0, 30.0, 40.0, sigma_end])
    verts = np.stack([0.2 * knots + 0.2, [0.1, 0.1, 0.8, 0.8]], axis=-1)
    return PiecewiseLinearBaseline(knots, verts, blend)
