"""Sensitivity of the B3 claim (path-parameter synchronisation) to gains the paper omits.

Example B's EE path parameters start at 4, 2 and 0. Two terms pull them together: eq. 27's
correction (gain gamma; it acts on each robot's own error only, so it synchronises only as far
as the robots track their nodes) and the DMPC's synchronisation weight W (the paper's 0.1). The
paper gives neither gamma nor Z, so the claim "the path parameters synchronise within about
10 s" is reported here over a grid instead of being tuned to hold: the B3 gap (the largest EE
``|sigma_i - sigma_j|`` on a graph edge after 10 s) of DMPC on Example B for every
``gamma`` in :data:`GAMMAS` and ``W`` in :data:`WEIGHTS`, on each backend.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from nmm_envs.task.scenario import PathLawSpec, example_b

from .repro_runs import run_episode

__all__ = ["GAMMAS", "WEIGHTS", "SYNC_AFTER", "b3_gap", "sensitivity", "sensitivity_table"]

GAMMAS = (0.5, 1.5, 5.0)
"""Eq. 27 gains gamma (the scenario default is :class:`PathLawSpec`'s 0.5)."""
WEIGHTS = (0.0, 0.1, 1.0)
"""DMPC synchronisation weights W (the paper's 0.1 is the default)."""
SYNC_AFTER = 10.0
"""s: the B3 gap is the largest EE sigma disagreement after this time."""


def b3_gap(trace) -> float:
    """Largest EE ``|sigma_i - sigma_j|`` over the graph's edges after :data:`SYNC_AFTER` s.

    NaN when the trace ends before then.
    """
    late = trace.t > SYNC_AFTER
    if not late.any():
        return float("nan")
    return float(np.abs(trace.sync_errors("ee")[late]).max())


def sensitivity(backends, duration: float | None = None, progress: bool = True) -> list[dict]:
    """B3 gaps of DMPC on Example B over the (gamma, W) grid.

    Parameters
    ----------
    backends : sequence of str
        ``"ideal"`` and/or ``"pybullet"``.
    duration : float, optional
        Simulated seconds per run (default: the whole episode).
    progress : bool
        Show a tqdm bar over the runs.

    Returns
    -------
    list of dict
        One row per run: ``backend``, ``gamma``, ``W``, ``gap`` (sigma units; NaN if the run
        is shorter than :data:`SYNC_AFTER`), ``delivered`` and ``duration`` (s).
    """
    w_pos, w_vel = PathLawSpec().w_pos, PathLawSpec().w_vel
    grid = [(b, g, w) for b in backends for g in GAMMAS for w in WEIGHTS]
    rows = []
    for backend, gamma, W in tqdm(grid, desc="B3 sensitivity", unit="run", disable=not progress):
        law = PathLawSpec(gamma=gamma, w_pos=w_pos, w_vel=w_vel)
        tr = run_episode(
            "example_b",
            "dmpc",
            backend,
            duration=duration,
            progress=False,
            overrides={"path_law": law},
            policy_kwargs={"W": W},
        )
        rows.append(
            {
                "backend": backend,
                "gamma": gamma,
                "W": W,
                "gap": b3_gap(tr),
                "delivered": bool(tr.summary.get("delivered")),
                "duration": float(tr.t[-1]),
            }
        )
    return rows


def sensitivity_table(rows: list[dict]) -> str:
    """Markdown: one row per (backend, gamma), one column per W; the defaults marked ``*``."""
    sc = example_b()
    default_gamma, default_w, full = sc.path_law.gamma, 0.1, sc.duration
    weights = sorted({r["W"] for r in rows})
    head = "| backend | gamma | " + " | ".join(f"W = {w:g}" for w in weights) + " |"
    out = [head, "|" + " --- |" * (2 + len(weights))]
    for backend in dict.fromkeys(r["backend"] for r in rows):
        for gamma in sorted({r["gamma"] for r in rows if r["backend"] == backend}):
            cells = []
            for w in weights:
                hit = [
                    r
                    for r in rows
                    if r["backend"] == backend and r["gamma"] == gamma and r["W"] == w
                ]
                if not hit:
                    cells.append("-")
                    continue
                r = hit[0]
                cell = "n/a" if not np.isfinite(r["gap"]) else f"{r['gap']:.3f}"
                if not r["delivered"] and r["duration"] >= full:
                    cell += " (not delivered)"
                if gamma == default_gamma and w == default_w:
                    cell += " *"
                cells.append(cell)
            out.append(f"| {backend} | {gamma:g} | " + " | ".join(cells) + " |")
    return "\n".join(out)
