"""Aggregation of leaderboard episodes: IQM, bootstrap confidence intervals, ranking.

For each policy, over all its episodes of the suite (``"overall"``) and per task:

* **metrics** (:data:`METRICS`): the interquartile mean (IQM, ``scipy.stats.trim_mean(x, 0.25)``:
  the mean of the middle 50% of episodes, robust to outliers yet using more data than the
  median) with a 95% percentile bootstrap confidence interval (``scipy.stats.bootstrap``, i.i.d.
  resampling of episodes, :data:`N_RESAMPLES` resamples, fixed seed :data:`BOOTSTRAP_SEED`, so
  intervals are reproducible). Episodes a learned model cannot run (incompatible spaces) are
  left out of the metrics. Fewer than 2 episodes: no interval (None).
* **success rate**: the fraction of episodes that delivered the object (incompatible episodes
  count as failures), with the Wilson score 95% interval (``scipy.stats.binomtest``; unlike a
  bootstrap it does not collapse to a point at 0% or 100%).
* **score**: the normalised tracking score of each episode, IQM + bootstrap CI (higher is
  better)::

      score = 0                                          if the episode failed (grasp broken,
                                                          collision stop, incompatible model)
      score = max(0, 1 - rms_ee_err / EE_ERROR_SCALE)    otherwise (delivered or truncated)

  with ``EE_ERROR_SCALE = 0.1`` m (the scenarios' delivery tolerance): 1 is perfect EE
  tracking, 0 an RMS EE error of 10 cm or more (or a failure). Every task has the same number
  of episodes, so pooling episodes weighs the tasks equally.

**Ranking**: by success rate, then by score IQM (both descending); equal pairs share a rank.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats as sps

__all__ = [
    "BOOTSTRAP_SEED",
    "EE_ERROR_SCALE",
    "LOWER_IS_BETTER",
    "METRICS",
    "N_RESAMPLES",
    "aggregate",
    "bootstrap_ci",
    "episode_score",
    "iqm",
    "rank",
    "success_ci",
]

METRICS = (
    "rms_ee_err",
    "rms_base_err",
    "rms_ee_vel_err",
    "rms_base_vel_err",
    "rms_sync_err",
    "rms_formation_err",
    "peak_abs_u",
    "saturation_fraction",
    "collision_steps",
    "peak_internal_force",
    "steps",
    "act_time_mean_s",
    "act_time_p95_s",
)
"""Per-episode numbers aggregated by IQM (all lower-is-better except ``steps``, neutral)."""
LOWER_IS_BETTER = frozenset(METRICS) - {"steps"}
EE_ERROR_SCALE = 0.1
"""RMS EE error (m) at which the normalised score reaches 0."""
N_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def iqm(x) -> float | None:
    """Interquartile mean ``scipy.stats.trim_mean(x, 0.25)``; None for no data."""
    x = np.asarray(x, dtype=float)
    return float(sps.trim_mean(x, 0.25)) if x.size else None


def _iqm_stat(x, axis=-1):
    return sps.trim_mean(x, 0.25, axis=axis)


def bootstrap_ci(x, n_resamples: int = N_RESAMPLES, seed: int = BOOTSTRAP_SEED):
    """95% percentile bootstrap interval of the IQM of ``x``: ``[low, high]`` or None (n < 2)."""
    x = np.asarray(x, dtype=float)
    if x.size < 2:
        return None
    if np.all(x == x[0]):
        return [float(x[0]), float(x[0])]
    kw = dict(
        n_resamples=n_resamples, vectorized=True, confidence_level=CONFIDENCE, method="percentile"
    )
    try:
        res = sps.bootstrap((x,), _iqm_stat, rng=np.random.default_rng(seed), **kw)
    except TypeError:  # scipy < 1.15 calls it random_state
        res = sps.bootstrap((x,), _iqm_stat, random_state=np.random.default_rng(seed), **kw)
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def success_ci(delivered) -> dict:
    """Success rate and its Wilson 95% interval: ``{"value", "ci", "n"}``."""
    d = np.asarray(delivered, dtype=bool)
    if not d.size:
        return {"value": None, "ci": None, "n": 0}
    k = int(d.sum())
    ci = sps.binomtest(k, d.size).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
    return {"value": k / d.size, "ci": [float(ci.low), float(ci.high)], "n": int(d.size)}


def episode_score(record: dict) -> float:
    """The normalised tracking score of one episode record (see the module docstring)."""
    if record.get("failure") is not None or not record.get("compatible", True):
        return 0.0
    return max(0.0, 1.0 - float(record["rms_ee_err"]) / EE_ERROR_SCALE)


def _estimate(values, n_resamples: int) -> dict:
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    return {"iqm": iqm(x), "ci": bootstrap_ci(x, n_resamples), "n": int(x.size)}


def _summarise(records: list[dict], n_resamples: int) -> dict:
    ok = [r for r in records if r.get("compatible", True)]
    out = {
        "success_rate": success_ci([r["delivered"] for r in records]),
        "score": _estimate([episode_score(r) for r in records], n_resamples),
        "episodes": len(records),
        "compatible_episodes": len(ok),
    }
    for m in METRICS:
        out[m] = _estimate([r.get(m) for r in ok], n_resamples)
    return out


def aggregate(records, n_resamples: int = N_RESAMPLES) -> dict:
    """Per-policy aggregates and the ranking.

    Parameters
    ----------
    records : sequence of dict
        Episode records (:func:`baselines.evaluate.evaluate`).
    n_resamples : int
        Bootstrap resamples per interval.

    Returns
    -------
    dict
        ``{"policies": {policy: {"overall": summary, "per_task": {task: summary},
        "tasks_compatible": k, "tasks": n}}, "ranking": [...], "definitions": {...}}`` where a
        summary maps ``success_rate`` to ``{"value", "ci", "n"}`` and ``score`` and every
        metric of :data:`METRICS` to ``{"iqm", "ci", "n"}``.
    """
    policies: dict[str, dict] = {}
    by_policy: dict[str, list[dict]] = {}
    for r in records:
        by_policy.setdefault(r["policy"], []).append(r)
    for name, recs in by_policy.items():
        tasks: dict[str, list[dict]] = {}
        for r in recs:
            tasks.setdefault(r["task"], []).append(r)
        per_task = {t: _summarise(rs, n_resamples) for t, rs in tasks.items()}
        policies[name] = {
            "overall": _summarise(recs, n_resamples),
            "per_task": per_task,
            "tasks": len(tasks),
            "tasks_compatible": sum(
                1 for rs in tasks.values() if any(r.get("compatible", True) for r in rs)
            ),
        }
    return {
        "policies": policies,
        "ranking": rank(policies),
        "definitions": {
            "iqm": "scipy.stats.trim_mean(x, 0.25) over episodes",
            "ci": f"{CONFIDENCE:.0%} percentile bootstrap of the IQM, {n_resamples} resamples, "
            f"seed {BOOTSTRAP_SEED}",
            "success_rate": "fraction of episodes delivered; Wilson score interval",
            "score": f"0 if failed, else max(0, 1 - rms_ee_err / {EE_ERROR_SCALE} m); IQM",
            "ranking": "success rate, then score IQM, both descending",
        },
    }


def rank(policies: dict) -> list[dict]:
    """Rows ``{"rank", "policy", "success_rate", "score_iqm"}``, best first."""
    rows = []
    for name, agg in policies.items():
        sr = agg["overall"]["success_rate"]["value"]
        sc = agg["overall"]["score"]["iqm"]
        rows.append({"policy": name, "success_rate": sr or 0.0, "score_iqm": sc or 0.0})
    rows.sort(key=lambda r: (-r["success_rate"], -r["score_iqm"], r["policy"]))
    prev, rank_ = None, 0
    for i, r in enumerate(rows, 1):
        key = (r["success_rate"], r["score_iqm"])
        if key != prev:
            rank_, prev = i, key
        r["rank"] = rank_
    return [
        {"rank": r["rank"], **{k: r[k] for k in ("policy", "success_rate", "score_iqm")}}
        for r in rows
    ]
