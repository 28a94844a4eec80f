"""Figures of the paper reproduction (matplotlib, Agg), from recorded :class:`Trace` objects."""

from __future__ import annotations

import pathlib

from nmm_envs.render.episode import EpisodeLog, plot_episode
from nmm_envs.sim.robot import ROBOT_COLORS

__all__ = ["trajectory_figure", "error_figure", "neighbour_figure", "sync_figure", "input_figure"]

STYLE = {"dmpc": "-", "consensus": ":", "consensus_ff": "--"}
LABEL = {"dmpc": "DNMM", "consensus": "CNMM", "consensus_ff": "CNMM-ff"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: pathlib.Path) -> pathlib.Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def trajectory_figure(trace, scenario, path) -> pathlib.Path:
    """Figs. 1 / 8: top-down paths of EEs, bases and the object, with snapshots."""
    log = EpisodeLog(
        t=trace.t,
        ee_pos=trace.ee_pos,
        base_pos=trace.base_pos,
        object_pose=trace.object_pose,
        heading=trace.heading,
        arm_angles=trace.arm_angles,
    )
    title = f"{scenario.name}: {LABEL[trace.controller]} trajectories ({trace.backend})"
    return plot_episode(log.as_arrays(), scenario, path, title=title, snapshots=4)


def _per_robot(ax, traces, series, ylabel):
    for tr in traces:
        values = series(tr)
        for i in range(values.shape[1]):
            ax.plot(
                tr.t,
                values[:, i],
                STYLE[tr.controller],
                color=ROBOT_COLORS[i % 8],
                lw=1.0,
                label=f"{LABEL[tr.controller]} {i + 1}",
            )
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def error_figure(traces, kind: str, path) -> pathlib.Path:
    """Figs. 2-3 / 9-10: tracking (``kind="position"``) or velocity errors of EEs and bases."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    idx = 0 if kind == "position" else 1
    unit = "m" if kind == "position" else "m/s"
    for ax, part, name in zip(axes, ("ee", "base"), ("end effectors", "bases"), strict=True):
        _per_robot(ax, traces, lambda tr, p=part: tr.errors(p)[idx], f"{kind} error [{unit}]")
        ax.set_title(f"{kind.capitalize()} errors of the {name}")
    axes[0].legend(ncol=6, fontsize=7)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def neighbour_figure(traces, kind: str, path) -> pathlib.Path:
    """Figs. 4-5 / 12-13: per-edge errors of relative positions (velocities) on the graph."""
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.5), sharex=True)
    idx = 0 if kind == "position" else 1
    for row, part in enumerate(("ee", "base")):
        for col, comp in enumerate("xy"):
            ax = axes[row, col]
            for tr in traces:
                err = tr.neighbour_errors(part)[idx][..., col]
                for e, (i, j) in enumerate(tr.edges()):
                    ax.plot(
                        tr.t,
                        err[:, e],
                        STYLE[tr.controller],
                        color=ROBOT_COLORS[e % 8],
                        lw=1.0,
                        label=f"{LABEL[tr.controller]} {i + 1}-{j + 1}",
                    )
            ax.set_title(f"{'EE' if part == 'ee' else 'base'} {kind} error to neighbours, {comp}")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(ncol=3, fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    return _save(fig, path)


def sync_figure(traces, path) -> pathlib.Path:
    """Fig. 11: path-parameter synchronisation errors sigma_i - sigma_j on the graph."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for ax, part in zip(axes, ("ee", "base"), strict=True):
        for tr in traces:
            err = tr.sync_errors(part)
            for e, (i, j) in enumerate(tr.edges()):
                ax.plot(
                    tr.t,
                    err[:, e],
                    STYLE[tr.controller],
                    color=ROBOT_COLORS[e % 8],
                    lw=1.0,
                    label=f"{LABEL[tr.controller]} {i + 1}-{j + 1}",
                )
        ax.set_ylabel("sigma_i - sigma_j")
        ax.set_title(
            f"Path-parameter synchronisation, {'EE' if part == 'ee' else 'base'} structure"
        )
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=6, fontsize=7)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def input_figure(traces, u_max: float, path) -> pathlib.Path:
    """Fig. 6: commanded inputs (before the env's clipping) with the +-u_max bounds."""
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.5), sharex=True)
    names = [("task", 0), ("task", 1), ("null", 2), ("null", 3)]
    for ax, (space, col) in zip(axes.ravel(), names, strict=True):
        for tr in traces:
            for i in range(tr.u_cmd.shape[1]):
                ax.plot(
                    tr.t,
                    tr.u_cmd[:, i, col],
                    STYLE[tr.controller],
                    color=ROBOT_COLORS[i % 8],
                    lw=0.9,
                    label=f"{LABEL[tr.controller]} {i + 1}",
                )
        for bound in (-u_max, u_max):
            ax.axhline(bound, color="c", ls=":", lw=1.2)
        ax.set_title(f"{space}-space input u_{'xy'[col % 2]}")
        ax.set_ylabel("[m/s^2]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(ncol=3, fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    return _save(fig, path)
