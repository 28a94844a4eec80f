"""Learning-curve plot of a training run: success rate and RMS EE error vs agent steps.

Reads the ``eval.csv`` that ``python -m baselines.train --eval-every K`` writes (one row per
evaluation on the suite's tasks, ideal backend) and draws two panels: the mean success rate
over the tasks (and each task's, thin) and the mean RMS EE tracking error (log scale)::

    python -m baselines.learning_curve RUN/eval.csv --out docs/figures/learning_curve.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

__all__ = ["plot_learning_curve", "read_eval_csv"]


def read_eval_csv(path) -> list[dict]:
    """The rows of an ``eval.csv`` as dicts of floats."""
    with Path(path).open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def plot_learning_curve(rows: list[dict], out, title: str = "") -> Path:
    """Draw the two panels into ``out`` (PNG); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no evaluation rows to plot")
    x = [r["agent_steps"] / 1e6 for r in rows]
    tasks = [k[: -len("_success")] for k in rows[0] if k.endswith("_success")]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for t in tasks:
        ax1.plot(x, [r[f"{t}_success"] for r in rows], lw=0.8, alpha=0.5, label=t)
        ax2.plot(x, [r[f"{t}_rms_ee"] for r in rows], lw=0.8, alpha=0.5, label=t)
    ax1.plot(x, [r["success"] for r in rows], "k-o", ms=3, lw=2, label="mean")
    ax2.plot(x, [r["rms_ee"] for r in rows], "k-o", ms=3, lw=2, label="mean")
    ax1.set(xlabel="agent steps (millions)", ylabel="success rate", ylim=(-0.03, 1.03),
            title="delivered (ideal backend, suite tasks)")
    ax2.set(xlabel="agent steps (millions)", ylabel="RMS EE error (m)", yscale="log",
            title="RMS EE tracking error")
    ax2.legend(fontsize=7, loc="upper right")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    """CLI: ``eval.csv`` -> PNG."""
    p = argparse.ArgumentParser(prog="python -m baselines.learning_curve",
                                description=__doc__.splitlines()[0])
    p.add_argument("csv", type=Path)
    p.add_argument("--out", type=Path, default=Path("docs/figures/learning_curve.png"))
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    print(plot_learning_curve(read_eval_csv(args.csv), args.out, args.title))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
