"""The baselines of a batch of envs, evaluated in one call (leading env axis).

A batch of ``ExampleA``/``ExampleB`` envs shares one baseline object and evaluates it directly;
a procedural batch holds a different polyline per env, stacked into padded arrays (corners
padded with zero velocity change, which contribute exactly nothing) so that one compiled
pass evaluates them all. Any other mix falls back to one call per env (documented, slower).
The polyline formulas live in :mod:`.ramp_kernel` (the single :class:`~.baseline.
PiecewiseLinearBaseline` uses the same kernel); the tangent-angle derivatives come from
:func:`~.baseline.baseline_state`, their one home.
"""

from __future__ import annotations

import numpy as np

from .baseline import (
    Baseline,
    BaselineState,
    PiecewiseLinearBaseline,
    baseline_state,
    wrap_angle,
)
from .ramp_kernel import polyline_terms

__all__ = ["BaselineBatch"]

_PAD_KNOT = 1e18  # sigma of a padding corner: never reached, so its ramp is identically zero


class BaselineBatch:
    """Baselines of B envs.

    Parameters
    ----------
    baselines : sequence of Baseline
        One per env (the same object repeated for a shared path).
    """

    def __init__(self, baselines):
        self._items = list(baselines)
        if not self._items:
            raise ValueError("BaselineBatch needs at least one baseline")
        for i, b in enumerate(self._items):
            if not isinstance(b, Baseline):
                raise TypeError(f"baselines[{i}] must be a Baseline, got {type(b).__name__}")
        self._rebuild()

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, b: int) -> Baseline:
        return self._items[b]

    def set(self, index, baselines) -> None:
        """Replace the baselines of the envs ``index`` (auto-reset of procedural envs)."""
        for b, bl in zip(np.atleast_1d(index), baselines, strict=True):
            self._items[int(b)] = bl
        self._rebuild()

    @property
    def mode(self) -> str:
        """``"shared"``, ``"stacked"`` or ``"loop"``: how :meth:`evaluate` works."""
        return self._mode

    def _rebuild(self) -> None:
        first = self._items[0]
        if all(b is first for b in self._items):
            self._mode = "shared"
            return
        if not all(isinstance(b, PiecewiseLinearBaseline) for b in self._items):
            self._mode = "loop"
            return
        self._mode = "stacked"
        B = len(self._items)
        C = max(len(b._w) for b in self._items)
        self._s0 = np.array([b._s[0] for b in self._items])
        self._p0 = np.stack([b._p[0] for b in self._items])
        self._v0 = np.stack([b._v[0] for b in self._items])
        self._cs = np.full((B, C), _PAD_KNOT)
        self._w = np.ones((B, C))
        self._dv = np.zeros((B, C, 2))
        self._theta = np.zeros((B, C + 1))
        for i, b in enumerate(self._items):
            c = len(b._w)
            self._cs[i, :c], self._w[i, :c], self._dv[i, :c] = b._s[1:-1], b._w, b._dv
            self._theta[i, : c + 1] = b._theta
            self._theta[i, c + 1 :] = b._theta[-1]

    def position(self, sigma: np.ndarray, rows=slice(None)) -> np.ndarray:
        """X_r0 (R, ..., 2) at ``sigma`` (R, ...) (env ``rows[r]``'s baseline), m."""
        s = np.asarray(sigma, dtype=float)
        if self._mode == "shared":
            return self._items[0].position(s)
        envs = np.arange(len(self._items))[rows]
        if self._mode == "loop":
            return np.stack([self._items[b].position(s[i]) for i, b in enumerate(envs)])
        return self._terms(s, rows)[0]

    def _terms(self, s: np.ndarray, rows):
        """:func:`~.ramp_kernel.polyline_terms` of the stacked polylines of ``rows``."""
        return polyline_terms(s, self._s0[rows], self._p0[rows], self._v0[rows], self._cs[rows],
                              self._w[rows], self._dv[rows])

    def evaluate(self, sigma: np.ndarray, rows=slice(None)) -> BaselineState:
        """All baseline quantities at ``sigma`` (R, ...): env ``rows[r]``'s at ``sigma[r]``.

        ``rows`` (a slice or int array, default all B envs) says which envs the leading axis
        of ``sigma`` holds.
        """
        s = np.asarray(sigma, dtype=float)
        envs = np.arange(len(self._items))[rows]
        if s.ndim < 1 or s.shape[0] != len(envs):
            raise ValueError(f"sigma must have a leading env axis of {len(envs)}, got {s.shape}")
        if not np.all(np.isfinite(s)):
            raise ValueError("sigma must be finite (got NaN or inf)")
        if self._mode == "shared":
            return self._items[0].evaluate(s)
        if self._mode == "loop":
            parts = [self._items[b].evaluate(s[i]) for i, b in enumerate(envs)]
            return BaselineState(*(np.stack([getattr(p, f) for p in parts]) for f in _FIELDS))
        x0, x1, x2, x3 = self._terms(s, rows)
        cs = self._cs[rows].reshape((len(envs),) + (1,) * (s.ndim - 1) + (-1,))
        theta = self._theta[rows]

        def heading():
            seg = np.sum(s[..., None] >= cs, axis=-1)
            ref = np.take_along_axis(theta, seg.reshape(len(envs), -1), axis=1).reshape(s.shape)
            raw = np.arctan2(x1[..., 1], x1[..., 0])
            return ref + wrap_angle(raw - ref)

        return baseline_state(s, x0, x1, x2, x3, heading)


_FIELDS = ("sigma", "pos", "d1", "d2", "phi", "dphi", "ddphi")
