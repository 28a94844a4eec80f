"""Policies behind one interface (:class:`policies.base.Policy`) and the GPNN QP solver.

Imports are lazy (``policies.DistributedMPC`` loads :mod:`policies.dmpc` on first use), so
``import policies`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Policy": "base",
    "ZeroPolicy": "base",
    "RandomPolicy": "base",
    "GPNNSolver": "gpnn",
    "DistributedMPC": "dmpc",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
