"""The leaderboard: evaluate policies on the benchmark suite, aggregate, rank, report.

Usage::

    python -m baselines.leaderboard                          # every available policy, default suite
    python -m baselines.leaderboard --policies zero random consensus dmpc \\
        sb3:baselines/checkpoints/ppo_shared_mixture --suite default --workers 2
    python -m baselines.leaderboard --suite pybullet           # the same tasks on PyBullet
    python -m baselines.leaderboard --quick                  # 150-step episodes, 1 per task
    python -m baselines.leaderboard --ray auto               # episodes as Ray tasks
    python -m baselines.leaderboard --list                   # suites, tasks, policies

Writes to ``--out`` (default ``outputs/leaderboard``): ``results.json`` (marl-eval style:
``{suite key: {task: {policy: {metric: [per-episode values]}}}}`` plus ``"aggregate"`` (IQM,
bootstrap CIs, success rates, ranking: :mod:`baselines.stats`) and ``"meta"``),
``leaderboard.md`` (also printed), ``aggregate.png`` (IQM and 95% CI of every metric per
policy) and ``per_task.png`` (success rate and score per task). Episodes are cached under
``--cache`` (default ``OUT/cache``): rerunning, or resuming an interrupted run, only computes
missing episodes (:mod:`baselines.evaluate`).

The default run (reference policies and the shipped checkpoint, 2 workers) takes about
2.5 minutes on 2 cores, a rerun a few seconds (all cached); see :mod:`baselines.suite`.

Bad input (unknown policy, suite or task, missing or incompatible model file, Ray not
installed, an output or cache folder that cannot be written: checked before any episode runs)
exits with status 2 and a one-line message; a failing episode exits with status 1.

Faults: every worker writes the episodes it finished to the cache itself, atomically, so a
``kill -9`` of the leaderboard loses only the episodes in flight, and the workers end with
their parent; two runs on one cache claim episodes and never compute one twice; every cached
record is validated and checksummed, and one that fails is recomputed with a warning
(:mod:`baselines.episode_cache`). A run capped before any episode can deliver (``--quick``)
says so in the table instead of ranking by a success rate that is 0 for all.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .episode_cache import CacheError, check_writable
from .evaluate import (
    EPISODE_METRICS,
    TIMING_FIELDS,
    EpisodeError,
    atomic_write,
    default_workers,
    evaluate,
)
from .registry import REFERENCE_POLICIES, PolicyError, default_policies, resolve
from .stats import METRICS, N_RESAMPLES, aggregate
from .suite import QUICK_EPISODES, QUICK_MAX_CYCLES, SUITES, TaskError, get_suite

__all__ = ["build_results", "capped_no_delivery", "main", "markdown", "plot", "run"]

PER_EPISODE = (
    ("seed", "delivered", "failure", "compatible")
    + tuple(m for m in EPISODE_METRICS if m != "delivered")
    + TIMING_FIELDS
)
TABLE = (  # (metric, header, scale, format, with CI)
    ("rms_ee_err", "RMS EE err (m)", 1.0, "{:.3f}", True),
    ("rms_base_err", "RMS base err (m)", 1.0, "{:.3f}", False),
    ("rms_sync_err", "RMS sync err", 1.0, "{:.3f}", False),
    ("rms_formation_err", "RMS formation err (m)", 1.0, "{:.3f}", False),
    ("peak_abs_u", "peak abs u", 1.0, "{:.2f}", False),
    ("saturation_fraction", "saturation (%)", 100.0, "{:.1f}", False),
    ("collision_steps", "collision steps", 1.0, "{:.1f}", False),
    ("peak_internal_force", "peak int. force (N)", 1.0, "{:.1f}", False),
    ("act_time_mean_s", "act (ms/step)", 1e3, "{:.2f}", False),
)


def build_results(suite, specs, records, agg, meta=None) -> dict:
    """The marl-eval-style results document (see the module docstring)."""
    tasks: dict = {}
    for t in suite.tasks:
        tasks[t.task_id] = {}
        for s in specs:
            recs = [r for r in records if r["policy"] == s.name and r["task"] == t.task_id]
            tasks[t.task_id][s.name] = {f: [r.get(f) for r in recs] for f in PER_EPISODE}
    policies = {
        s.name: {"kind": s.kind, "target": s.target, "fingerprint": s.fingerprint} for s in specs
    }
    return {
        suite.key: tasks,
        "aggregate": agg,
        "meta": {"suite": suite.spec(), "policies": policies, **(meta or {})},
    }


def capped_no_delivery(suite, records) -> bool:
    """True for a run whose episode cap (``--quick``, ``--max-cycles``) left no episode of any
    policy delivering: its success rates are 0 by construction and are not a ranking."""
    return bool(suite.capped.get("max_cycles")) and not any(r["delivered"] for r in records)


def _cell(est: dict, fmt: str, scale: float, ci: bool) -> str:
    if est.get("iqm", est.get("value")) is None:
        return "n/a"
    v = est.get("iqm", est.get("value")) * scale
    s = fmt.format(v)
    if ci and est.get("ci") is not None:
        lo, hi = (c * scale for c in est["ci"])
        s += f" [{fmt.format(lo)}, {fmt.format(hi)}]"
    return s


def markdown(results: dict, suite) -> str:
    """The Markdown leaderboard: the overall table, then success rate and score per task."""
    agg = results["aggregate"]
    pol = agg["policies"]
    head = (
        ["rank", "policy", "success [95% CI]", "score IQM [95% CI]"]
        + [h for _, h, *_ in TABLE]
        + ["tasks"]
    )
    lines = [
        f"## Leaderboard: suite `{suite.name}` {suite.version}"
        + (f" (capped: {suite.capped})" if suite.capped else ""),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    no_delivery = results["meta"].get("capped_no_delivery", False)
    if no_delivery:
        lines[1:1] = [
            "",
            f"**Capped run** ({suite.capped}): the episodes stop before any policy can deliver "
            "the object, so the success rate is 0 for every policy and says nothing; the "
            "order below is by score only. Use capped runs to check that policies run, not to "
            "rank them.",
        ]
    for row in agg["ranking"]:
        o = pol[row["policy"]]["overall"]
        cells = [
            str(row["rank"]),
            f"`{row['policy']}`",
            "n/a (capped)" if no_delivery else _cell(o["success_rate"], "{:.0f}%", 100.0, True),
            _cell(o["score"], "{:.3f}", 1.0, True),
        ]
        cells += [_cell(o[m], fmt, sc, ci) for m, _, sc, fmt, ci in TABLE]
        cells.append(f"{pol[row['policy']]['tasks_compatible']}/{pol[row['policy']]['tasks']}")
        lines.append("| " + " | ".join(cells) + " |")
    n_ep = sorted({t.n_episodes for t in suite.tasks})
    lines += [
        "",
        f"IQM over all episodes ({len(suite.tasks)} tasks x {'/'.join(map(str, n_ep))}"
        " episodes); score = 0 if failed else max(0, 1 - RMS EE err / 0.1 m); ranked by "
        "success rate, then score. See baselines/stats.py.",
        "",
        "### Per task: success rate / score IQM",
        "",
        "| policy | " + " | ".join(f"`{t}`" for t in suite.task_ids) + " |",
        "|" + "---|" * (len(suite.tasks) + 1),
    ]
    for row in agg["ranking"]:
        per = pol[row["policy"]]["per_task"]
        cells = []
        for t in suite.task_ids:
            s = per[t]
            if not s["compatible_episodes"]:
                cells.append("incompatible")
                continue
            cells.append(f"{s['success_rate']['value']:.0%} / {s['score']['iqm']:.3f}")
        lines.append(f"| `{row['policy']}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict, out_dir) -> list[Path]:
    """``aggregate.png`` and ``per_task.png`` under ``out_dir``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import MaxNLocator

    agg = results["aggregate"]
    names = [r["policy"] for r in agg["ranking"]]
    panels = (
        [("success_rate", "success rate")]
        + [("score", "score (higher is better)")]
        + [(m, m) for m in METRICS if m != "act_time_p95_s"]
    )
    ncol = 4
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(
        nrow,
        ncol,
        figsize=(4 * ncol, 0.5 * len(names) * nrow + 2 * nrow),
        squeeze=False,
        layout="constrained",
    )
    y = np.arange(len(names))
    for ax, (m, title) in zip(axes.flat, panels, strict=False):
        for i, n in enumerate(names):
            est = agg["policies"][n]["overall"][m]
            v = est.get("iqm", est.get("value"))
            if v is None:
                continue
            lo, hi = est["ci"] if est.get("ci") else (v, v)
            ax.errorbar(v, i, xerr=[[v - lo], [hi - v]], fmt="o", capsize=4, color=f"C{i}")
        ax.set_yticks(y, names if ax in axes[:, 0] else [""] * len(names))
        ax.set_title(title, fontsize=9)
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
        ax.invert_yaxis()
        ax.grid(axis="x", alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_axis_off()
    fig.suptitle("IQM (success: rate) with 95% CI per policy")
    out = [Path(out_dir) / "aggregate.png", Path(out_dir) / "per_task.png"]
    fig.savefig(out[0], dpi=100)
    plt.close(fig)

    tasks = list(next(iter(agg["policies"].values()))["per_task"]) if names else []
    fig, axes = plt.subplots(1, 2, figsize=(13, 4), squeeze=False, layout="constrained")
    width = 0.8 / max(len(names), 1)
    x = np.arange(len(tasks))
    for ax, (m, key) in zip(axes[0], (("success_rate", "value"), ("score", "iqm")), strict=True):
        for i, n in enumerate(names):
            per = agg["policies"][n]["per_task"]
            vals = [per[t][m][key] or 0.0 for t in tasks]
            ax.bar(x + (i - (len(names) - 1) / 2) * width, vals, width, label=n, color=f"C{i}")
        ax.set_xticks(x, tasks, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{m} per task")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside right upper", fontsize=8)
    fig.savefig(out[1], dpi=100)
    plt.close(fig)
    return out


def _write_atomic(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text))


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nmm-leaderboard",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--policies",
        nargs="+",
        metavar="NAME",
        help=f"policy names: {', '.join(REFERENCE_POLICIES)}, sb3:PATH (a data-only checkpoint "
        "folder) or sb3-unsafe:PATH (an SB3 .zip: WARNING, loading it unpickles and can run any "
        "code the file carries; only for files you trust) (default: "
        "every available reference policy and shipped checkpoint)",
    )
    p.add_argument("--suite", default="default", help=f"one of {sorted(SUITES)}")
    p.add_argument("--tasks", nargs="+", metavar="ID", help="only these task ids of the suite")
    p.add_argument(
        "--workers",
        type=_positive,
        default=None,
        help=f"local worker processes (default {default_workers()})",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run episodes on a Ray cluster ('auto', 'ray://host:port', 'local')",
    )
    p.add_argument("--out", default="outputs/leaderboard", help="output folder")
    p.add_argument("--cache", default=None, help="episode cache folder (default OUT/cache)")
    p.add_argument("--no-cache", action="store_true", help="recompute every episode")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"cap episodes at {QUICK_MAX_CYCLES} steps, {QUICK_EPISODES} per task",
    )
    p.add_argument("--max-cycles", type=_positive, default=None, help="cap every episode's length")
    p.add_argument("--episodes", type=_positive, default=None, help="episodes per task (cap)")
    p.add_argument("--bootstrap", type=_positive, default=N_RESAMPLES, help="bootstrap resamples")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--list", action="store_true", help="list suites, tasks and policies")
    return p


def run(args) -> dict:
    """Evaluate, aggregate and write the outputs for parsed CLI ``args``; the results dict."""
    suite = get_suite(args.suite).select(args.tasks)
    max_cycles, episodes = args.max_cycles, args.episodes
    if args.quick:
        max_cycles = max_cycles or QUICK_MAX_CYCLES
        episodes = episodes or QUICK_EPISODES
    if max_cycles is not None or episodes is not None:
        suite = suite.cap(max_cycles, episodes)
    names = args.policies or default_policies()
    if len(set(names)) != len(names):
        raise PolicyError(f"policy names repeat: {names}")
    specs = [resolve(n) for n in names]
    out = check_writable(args.out, "output folder")  # before any episode runs
    cache = None if args.no_cache else Path(args.cache) if args.cache else out / "cache"
    if cache is not None:
        check_writable(cache, "cache folder")
    t0 = time.perf_counter()
    records = evaluate(
        specs,
        suite,
        workers=args.workers,
        cache_dir=cache,
        ray_address=args.ray,
        progress=not args.no_progress,
    )
    wall = time.perf_counter() - t0
    agg = aggregate(records, n_resamples=args.bootstrap)
    env_fps = sorted({r["env_fingerprint"] for r in records})
    meta = {
        "env_fingerprint": env_fps[0] if len(env_fps) == 1 else env_fps,
        "wall_time_s": wall,
        "workers": args.workers or default_workers(),
        "ray": args.ray,
        "capped_no_delivery": capped_no_delivery(suite, records),
    }
    results = build_results(suite, specs, records, agg, meta)
    out.mkdir(parents=True, exist_ok=True)
    _write_atomic(out / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
    table = markdown(results, suite)
    _write_atomic(out / "leaderboard.md", table)
    print(table)
    written = [out / "results.json", out / "leaderboard.md"]
    if not args.no_plots:
        written += plot(results, out)
    print(f"wrote {', '.join(map(str, written))} ({wall:.1f} s)", file=sys.stderr)
    return results


def _list() -> str:
    lines = ["suites:"]
    for name in sorted(SUITES):
        s = get_suite(name)
        lines.append(f"  {name} ({s.version}):")
        lines += [
            f"    {t.task_id}: {t.scenario}{'' if t.seed is None else f' seed {t.seed}'}"
            f" {dict(t.overrides) or ''} backend={t.backend} episodes={t.n_episodes}"
            f" max_cycles={t.max_cycles or 'scenario default'}"
            for t in s.tasks
        ]
    lines.append(f"policies: {', '.join(REFERENCE_POLICIES)}, sb3:PATH (data-only checkpoint), "
                 "sb3-unsafe:PATH (SB3 .zip; runs code from the file)")
    lines.append(f"default policies here: {', '.join(default_policies())}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Console entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    if args.list:
        print(_list())
        return 0
    try:
        run(args)
    except (PolicyError, TaskError, ImportError, CacheError) as exc:
        print(f"nmm-leaderboard: error: {exc}", file=sys.stderr)
        return 2
    except EpisodeError as exc:
        print(f"nmm-leaderboard: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "nmm-leaderboard: interrupted; finished episodes are cached, rerun to resume",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
