"""The baselines of a batch of envs, evaluated in one call (leading env axis).

Baselines whose formulas are data (:class:`~.baseline.SineBaseline`, the smoothed polylines of
:class:`~.baseline.PiecewiseLinearBaseline`) are evaluated in one compiled pass over the whole
batch (:func:`~.baseline_kernel.baseline_states`): a batch sharing one baseline (ExampleA,
ExampleB) uses one parameter set, a procedural batch stacks one polyline per env into padded
arrays (corners padded with zero velocity change, which contribute exactly nothing). Any other
baseline (e.g. :class:`~.baseline.FunctionBaseline`) is evaluated directly when shared, and
with one call per env otherwise (documented, slower).
"""

from __future__ import annotations

import numpy as np

from .baseline import Baseline, BaselineState
from .baseline_kernel import POLYLINE, SINE, baseline_states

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
        index, baselines = np.atleast_1d(np.asarray(index, dtype=np.int64)), list(baselines)
        for b, bl in zip(index, baselines, strict=True):
            self._items[int(b)] = bl
        if not (self._mode == "stacked" and self._set_rows(index, baselines)):
            self._rebuild()

    def _set_rows(self, index: np.ndarray, baselines: list) -> bool:
        """Write the stacked parameters of the envs ``index`` only (in copies: arrays handed
        out before never change); False where the parameter set must be rebuilt (another
        kind, or a polyline with more corners than the padding holds)."""
        kind = self._kind
        if not all(getattr(b, "kernel_kind", None) == kind for b in baselines):
            return False
        parts = [b.kernel_params() for b in baselines]
        params = {key: value.copy() for key, value in self._params.items()}
        if kind == SINE:
            params["sine"][index] = np.concatenate([p["sine"] for p in parts])
            self._params = params
            return True
        C = params["corners"].shape[1]
        if any(p["corners"].shape[1] > C for p in parts):
            return False
        for b, p in zip(index, parts, strict=True):
            _put_polyline(params, b, p)
        self._params = params
        return True

    @property
    def mode(self) -> str:
        """How :meth:`evaluate` works: ``"shared"`` (one baseline object), ``"stacked"`` (a
        different compiled baseline per env), ``"loop"`` (one call per env)."""
        return self._mode

    def _rebuild(self) -> None:
        items, first = self._items, self._items[0]
        shared = all(b is first for b in items)
        self._mode = "shared" if shared else "loop"
        kind = getattr(first, "kernel_kind", None)
        self._kind = None
        if kind is None or not all(getattr(b, "kernel_kind", None) == kind for b in items):
            return
        self._kind = kind
        B = len(items)
        if shared:
            self._which, self._params = np.zeros(B, dtype=np.int64), first.kernel_params()
            return
        self._mode = "stacked"
        self._which = np.arange(B, dtype=np.int64)
        if kind == SINE:
            self._params = {"sine": np.concatenate([b.kernel_params()["sine"] for b in items])}
            return
        assert kind == POLYLINE
        parts = [b.kernel_params() for b in items]
        C = max(p["corners"].shape[1] for p in parts)
        out = dict(s0=np.empty(B), p0=np.empty((B, 2)), v0=np.empty((B, 2)),
                   corners=np.empty((B, C)), widths=np.empty((B, C)),
                   dv=np.empty((B, C, 2)), theta=np.empty((B, C + 1)))
        for i, p in enumerate(parts):  # every row written
            _put_polyline(out, i, p)
        self._params = out

    def compiled(self, rows=slice(None)):
        """``(kind, which, params)`` of the compiled pass for the envs ``rows``, or None when
        the baselines are not data (see :func:`~.baseline_kernel.baseline_states`)."""
        if self._kind is None:
            return None
        return self._kind, self._which[rows], self._params

    def position(self, sigma: np.ndarray, rows=slice(None)) -> np.ndarray:
        """X_r0 (R, ..., 2) at ``sigma`` (R, ...) (env ``rows[r]``'s baseline), m."""
        s = np.asarray(sigma, dtype=float)
        if self._kind is not None:
            return baseline_states(self._kind, s, self._which[rows], self._params)[0]
        if self._mode == "shared":
            return self._items[0].position(s)
        envs = np.arange(len(self._items))[rows]
        return np.stack([self._items[b].position(s[i]) for i, b in enumerate(envs)])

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
        if self._kind is not None:
            return BaselineState(s, *baseline_states(self._kind, s, self._which[rows],
                                                     self._params))
        if self._mode == "shared":
            return self._items[0].evaluate(s)
        parts = [self._items[b].evaluate(s[i]) for i, b in enumerate(envs)]
        return BaselineState(*(np.stack([getattr(p, f) for p in parts]) for f in _FIELDS))


def _put_polyline(out: dict, i: int, p: dict) -> None:
    """Row ``i`` of the padded polyline parameters ``out`` from one baseline's ``p``: its
    corners, then padding corners (never reached, no velocity change, the last direction)."""
    c = p["corners"].shape[1]
    out["s0"][i], out["p0"][i], out["v0"][i] = p["s0"][0], p["p0"][0], p["v0"][0]
    out["corners"][i, :c], out["corners"][i, c:] = p["corners"][0], _PAD_KNOT
    out["widths"][i, :c], out["widths"][i, c:] = p["widths"][0], 1.0
    out["dv"][i, :c], out["dv"][i, c:] = p["dv"][0], 0.0
    out["theta"][i, : c + 1], out["theta"][i, c + 1 :] = p["theta"][0], p["theta"][0, -1]


_FIELDS = ("sigma", "pos", "d1", "d2", "phi", "dphi", "ddphi")
