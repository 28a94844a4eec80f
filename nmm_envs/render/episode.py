"""Recording an episode (:class:`EpisodeLog`) and drawing it as a PNG (:func:`plot_episode`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from .shapes import (
    OBJECT_COLOR,
    OBSTACLE_COLOR,
    WHEEL_COLOR,
    _baseline_points,
    _color,
    _obstacle_outlines,
    arm_chain,
    object_outline,
    robot_outlines,
)

__all__ = ["EpisodeLog", "plot_episode"]


# -- episode log -------------------------------------------------------------------------------
@dataclass
class EpisodeLog:
    """A recorded episode, T steps of n robots with k arm joints.

    Record with :meth:`append` (fields are lists while recording) and call :meth:`as_arrays`
    for the stacked arrays; or build one directly from arrays.

    Attributes
    ----------
    t : (T,)
        Time, s.
    ee_pos, base_pos : (T, n, 2)
        EE positions X_m and base look-ahead points X_b, m.
    object_pose : (T, 3)
        Object frame (x, y in m, yaw in rad).
    heading : (T, n)
        Base headings, rad.
    arm_angles : (T, n, k)
        Arm joint angles, rad.
    ee_ref, base_ref : (T, n, 2) or None
        Reference nodes, m; NaN rows where a step was appended without them; None if none was
        ever given.
    """

    t: list | np.ndarray = field(default_factory=list)
    ee_pos: list | np.ndarray = field(default_factory=list)
    base_pos: list | np.ndarray = field(default_factory=list)
    object_pose: list | np.ndarray = field(default_factory=list)
    heading: list | np.ndarray = field(default_factory=list)
    arm_angles: list | np.ndarray = field(default_factory=list)
    ee_ref: list | np.ndarray | None = None
    base_ref: list | np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    def append(self, state, ee_ref=None, base_ref=None) -> None:
        """Record one TeamState, optionally with the reference nodes (n, 2) each (m)."""
        n = state.ee_pos.shape[0]
        refs = {}
        for name, ref in (("ee_ref", ee_ref), ("base_ref", base_ref)):
            if ref is not None:
                ref = np.array(ref, dtype=float)
                if ref.shape != (n, 2):
                    raise ValueError(f"{name} must have shape ({n}, 2), got {ref.shape}")
            refs[name] = ref
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                setattr(self, f.name, list(v))
        self.t.append(float(state.time))
        for name in ("ee_pos", "base_pos", "object_pose", "heading", "arm_angles"):
            getattr(self, name).append(np.array(getattr(state, name), dtype=float))
        for name, ref in refs.items():
            rows = getattr(self, name)
            if ref is None and rows is None:
                continue
            if rows is None:
                rows = [np.full((n, 2), np.nan)] * (len(self.t) - 1)
                setattr(self, name, rows)
            rows.append(np.full((n, 2), np.nan) if ref is None else ref)

    def as_arrays(self) -> EpisodeLog:
        """A new log with stacked float arrays (shapes in the class docstring), validated."""
        if len(self) == 0:
            raise ValueError("EpisodeLog is empty")
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out = {k: None if v is None else np.asarray(v, dtype=float) for k, v in out.items()}
        T, n = len(out["t"]), out["ee_pos"].shape[1]
        shapes = {"t": (T,), "ee_pos": (T, n, 2), "base_pos": (T, n, 2),
                  "object_pose": (T, 3), "heading": (T, n), "ee_ref": (T, n, 2),
                  "base_ref": (T, n, 2)}
        for k, shape in shapes.items():
            if out[k] is not None and out[k].shape != shape:
                raise ValueError(f"EpisodeLog.{k} must have shape {shape}, got {out[k].shape}")
        if out["arm_angles"].ndim != 3 or out["arm_angles"].shape[:2] != (T, n):
            raise ValueError(f"EpisodeLog.arm_angles must have shape ({T}, {n}, k)")
        return EpisodeLog(**out)

    def save(self, path) -> None:
        """Write the arrays to a compressed ``.npz`` file."""
        a = self.as_arrays()
        arrays = {f.name: getattr(a, f.name) for f in fields(a)}
        np.savez_compressed(path, **{k: v for k, v in arrays.items() if v is not None})

    @classmethod
    def load(cls, path) -> EpisodeLog:
        """Read a log written by :meth:`save`."""
        with np.load(path) as data:
            return cls(**{k: data[k] for k in data.files}).as_arrays()


# -- static episode plot -----------------------------------------------------------------------
def _draw_team(ax, scenario, obj, base_pos, heading, arm_angles, ee_pos, pose, alpha, z):
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Polygon

    rp, n = scenario.robot, scenario.n_robots
    colors = [_color(i) for i in range(n)]
    outl = robot_outlines(rp, base_pos, heading)
    ax.add_collection(PolyCollection(
        list(outl[:, 0]), facecolors=[(*c, 0.3 * alpha) for c in colors],
        edgecolors=[(*c, alpha) for c in colors], lw=1.0, zorder=z))
    wheels = np.concatenate([outl[:, 1], outl[:, 2], outl[:, 3]])
    ax.add_collection(PolyCollection(list(wheels), facecolors=(*WHEEL_COLOR, alpha), lw=0,
                                     zorder=z))
    ax.add_collection(LineCollection(list(arm_chain(rp, base_pos, heading, arm_angles)),
                                     colors=[(*c, alpha) for c in colors], lw=1.8, zorder=z + 1))
    ax.add_patch(Polygon(object_outline(obj, pose), closed=True, fc=(*OBJECT_COLOR, 0.5 * alpha),
                         ec=(0.7, 0.55, 0.0, alpha), lw=1.0, zorder=z + 2))
    ax.scatter(ee_pos[:, 0], ee_pos[:, 1], s=12, c=colors, alpha=alpha, zorder=z + 3,
               edgecolors="white", linewidths=0.4)


def plot_episode(log: EpisodeLog, scenario, path, title: str | None = None,
                 snapshots: int = 3, dpi: int = 150):
    """Save a static top-down figure of a whole episode as PNG.

    Draws the obstacles, the baseline (dotted), each robot's EE path (dashed) and base path
    (solid) in its colour, the object's path (thick orange), and the team (footprints, arms,
    object, EEs) at ``snapshots`` times spread evenly from the first to the last step (the
    first and last drawn solid, those between lighter, each labelled with its time).

    Parameters
    ----------
    log : EpisodeLog
        The episode (lists or arrays).
    scenario : Scenario
        Its scenario.
    path : str or path-like
        Output file (PNG).
    title : str, optional
        Figure title (default: the scenario's name).
    snapshots : int
        Number of team snapshots, >= 1.
    dpi : int
        Resolution of the PNG.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    import pathlib

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    lg = log.as_arrays()
    T, n = lg.ee_pos.shape[:2]
    if n != scenario.n_robots:
        raise ValueError(f"log has {n} robots, scenario {scenario.name!r} {scenario.n_robots}")
    if snapshots < 1:
        raise ValueError(f"snapshots must be >= 1, got {snapshots!r}")
    obj = scenario.world_config().obj
    base = _baseline_points(scenario)
    obstacles = _obstacle_outlines(scenario.obstacles)
    pts = np.concatenate([lg.ee_pos.reshape(-1, 2), lg.base_pos.reshape(-1, 2), *obstacles]
                         + ([] if T < 1 else [lg.object_pose[:, :2]]))
    idx = np.unique(np.round(np.linspace(0, T - 1, snapshots)).astype(int))
    tops = np.maximum(lg.ee_pos[idx, :, 1].max(axis=1), lg.base_pos[idx, :, 1].max(axis=1)) + 0.4
    lo, hi = pts.min(axis=0) - 0.6, pts.max(axis=0) + 0.6
    hi[1] = max(hi[1], tops.max() + 0.5)  # room for the time labels
    span = hi - lo
    width_in = 10.0
    height_in = float(np.clip(width_in * span[1] / span[0] + 1.6, 3.0, 9.0))
    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for outline in obstacles:
        ax.add_patch(Polygon(outline, closed=True, fc=OBSTACLE_COLOR, ec=OBSTACLE_COLOR,
                             zorder=1))
    ax.plot(base[:, 0], base[:, 1], ":", color="0.45", lw=1.0, zorder=1.5)
    for i in range(n):
        c = _color(i)
        ax.plot(lg.base_pos[:, i, 0], lg.base_pos[:, i, 1], "-", color=c, lw=1.1, alpha=0.8,
                zorder=2)
        ax.plot(lg.ee_pos[:, i, 0], lg.ee_pos[:, i, 1], "--", color=c, lw=1.1, zorder=2)
    ax.plot(lg.object_pose[:, 0], lg.object_pose[:, 1], "-", color="tab:orange", lw=3.0,
            alpha=0.75, zorder=2.2)
    for j, top in zip(idx, tops, strict=True):
        solid = j in (idx[0], idx[-1])
        _draw_team(ax, scenario, obj, lg.base_pos[j], lg.heading[j], lg.arm_angles[j],
                   lg.ee_pos[j], lg.object_pose[j], 1.0 if solid else 0.45, 3 if solid else 2.5)
        ax.text(lg.object_pose[j, 0], top, f"t = {lg.t[j]:.1f} s", ha="center", va="bottom",
                fontsize=8, color="0.25", zorder=9,
                bbox=dict(fc="white", ec="none", alpha=0.7, pad=1.0))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, color="0.9", lw=0.6, zorder=0)
    ax.set_axisbelow(True)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title if title is not None else scenario.name)
    handles = [Line2D([], [], color=_color(i), lw=2, label=f"robot {i}") for i in range(n)]
    handles += [
        Line2D([], [], color="0.3", ls="--", label="EE paths"),
        Line2D([], [], color="0.3", ls="-", label="base paths"),
        Line2D([], [], color="tab:orange", lw=3, alpha=0.75, label="object path"),
        Line2D([], [], color="0.45", ls=":", label="baseline"),
    ]
    if obstacles:
        handles.append(Patch(fc=OBSTACLE_COLOR, label="obstacle"))
    fig.legend(handles=handles, ncol=min(len(handles), 5), fontsize=8,
               loc="outside lower center", frameon=False)
    path = pathlib.Path(path)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    fig.clear()
    return path
