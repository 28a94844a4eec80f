"""Top-down (bird's-eye) pictures of a team: live frames, and a static plot of an episode.

:class:`TopDownRenderer` draws RGB frames from a :class:`~nmm_envs.sim.state.TeamState` (either
backend: it needs no PyBullet client); :mod:`.episode` records and plots whole episodes.
Matplotlib is imported inside the classes and functions (Agg canvas, no pyplot), so
importing this module stays light.

What is drawn (world frame, m; x right, y up, equal scale):

* the baseline X_r0 (thin dotted grey) and the obstacles (dark grey rectangles);
* each base: the chassis (oriented rectangle ``chassis_com_x +- hx`` by ``+- hy`` around the
  axle), the two wheels (``+- wheel_radius`` by ``wheel_width`` at ``y = +- half_track``) and
  the caster, in the robot's colour; the look-ahead point X_b (the null-space output, where the
  shoulder sits) as a small dot; the edge turns red while the base touches an obstacle or
  another base;
* each arm: line segments shoulder -> elbow -> ... -> tip by forward kinematics of
  ``arm_angles`` (absolute link angle = heading + cumulative joint angles) and the link
  lengths; the EE X_m as a filled disc at the reported EE position (where the ideal backend's
  arm cannot reach its EE the gap is visible);
* the object's box (``ObjectParams.box_center`` / ``box_half_extents``) at its pose;
* reference nodes, when given: EE references as hollow circles, base references as hollow
  squares, in the robots' colours;
* the communication graph as faint lines between the EEs of neighbours;
* trails: EE paths dashed, base paths solid, object path thick orange.

Robot colours follow the PyBullet backend's (robot 0 blue, 1 near-black, 2 red, ...).
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from .camera import FollowCamera
from .shapes import (
    BACKGROUND,
    OBJECT_COLOR,
    OBSTACLE_COLOR,
    WHEEL_COLOR,
    _baseline_points,
    _color,
    _edges,
    _obstacle_outlines,
    arm_chain,
    object_outline,
    robot_outlines,
)

if TYPE_CHECKING:
    from .episode import EpisodeLog

__all__ = ["TopDownRenderer"]


# -- live frames -------------------------------------------------------------------------------
class TopDownRenderer:
    """Draws top-down RGB frames of a team; one Agg canvas reused across frames.

    Parameters
    ----------
    scenario : Scenario
        Supplies the baseline, obstacles, robot geometry, object and communication graph.
    width, height : int
        Frame size, px.
    window : float, tuple of 4 floats, or None
        ``float``: the view is that many metres wide and follows the team's centroid (mean of
        the EE and base points, exponentially smoothed by ``smoothing`` per frame); a light 1 m
        grid replaces the axes. ``(xmin, xmax, ymin, ymax)``: a fixed view (widened to equal
        scale). ``None``: a fixed view of the whole scene (baseline, obstacles, start). Fixed
        views draw axes in metres and blit the static layer, so they are the cheapest.
    trail : int or None
        How many past frames of EE/base/object trails to keep (None: all, 0: none).
    smoothing : float
        Following views only: fraction of the way to the centroid moved per frame, (0, 1].
    show_graph : bool
        Draw the communication graph between the EEs.
    dpi : int
        Resolution of the canvas (sets the size of text and lines).
    """

    def __init__(self, scenario, width: int = 640, height: int = 480, window=6.0,
                 trail: int | None = 300, smoothing: float = 0.25, show_graph: bool = True,
                 dpi: int = 100):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.figure import Figure
        from matplotlib.patches import Polygon

        for name, v in (("width", width), ("height", height)):
            if not (isinstance(v, (int, np.integer)) and v >= 32):
                raise ValueError(f"{name} must be an int >= 32, got {v!r}")
        self.width, self.height = int(width), int(height)
        self.scenario = scenario
        self.robot = scenario.robot
        self.obj = scenario.world_config().obj
        self.n = scenario.n_robots
        self._follow = window is not None and np.ndim(window) == 0
        if self._follow and not (np.isfinite(window) and window > 0):
            raise ValueError(f"window must be a positive width in m, got {window!r}")
        self.window = window
        self._cam = FollowCamera(smoothing=smoothing) if self._follow else None
        if not (trail is None or (isinstance(trail, (int, np.integer)) and trail >= 0)):
            raise ValueError(f"trail must be None or an int >= 0, got {trail!r}")
        self.trail = trail
        self._trails: deque = deque(maxlen=trail)

        self.fig = Figure(figsize=((width + 0.01) / dpi, (height + 0.01) / dpi), dpi=dpi,
                          facecolor=BACKGROUND)
        self.canvas = FigureCanvasAgg(self.fig)
        rect = [0.0, 0.0, 1.0, 1.0] if self._follow else [0.085, 0.075, 0.9, 0.91]
        ax = self.ax = self.fig.add_axes(rect)
        ax.set_facecolor(BACKGROUND)
        if self._follow:
            ax.set_axis_off()
        else:
            ax.tick_params(labelsize=7, length=3)
            ax.set_xlabel("x [m]", fontsize=8, labelpad=1)
            ax.set_ylabel("y [m]", fontsize=8, labelpad=1)
            ax.grid(True, color="0.9", lw=0.6, zorder=0)
        anim = not self._follow
        colors = [_color(i) for i in range(self.n)]

        self._grid = ax.add_collection(LineCollection([], colors="0.88", lw=0.6, zorder=0))
        for outline in _obstacle_outlines(scenario.obstacles):
            ax.add_patch(Polygon(outline, closed=True, fc=OBSTACLE_COLOR, ec=OBSTACLE_COLOR,
                                 lw=1.0, zorder=1))
        base = _baseline_points(scenario)
        ax.plot(base[:, 0], base[:, 1], ":", color="0.45", lw=1.0, zorder=1.5)

        def add(artist):
            artist.set_animated(anim)
            return artist

        self._ee_trail = add(ax.add_collection(LineCollection(
            [], colors=colors, lw=1.0, linestyles=(0, (3, 2)), alpha=0.8, zorder=2)))
        self._base_trail = add(ax.add_collection(LineCollection(
            [], colors=colors, lw=1.0, alpha=0.55, zorder=2)))
        (self._obj_trail,) = ax.plot([], [], "-", color="tab:orange", lw=2.5, alpha=0.6,
                                     zorder=2.1)
        add(self._obj_trail)
        self._graph = add(ax.add_collection(LineCollection(
            [], colors="0.5", lw=0.8, alpha=0.35, zorder=2.5)))
        self._graph.set_visible(bool(show_graph))
        face = [(*c, 0.3) for c in colors] + [WHEEL_COLOR] * (3 * self.n)
        edge = list(colors) + [WHEEL_COLOR] * (3 * self.n)
        self._body_edge = np.array([(*c, 1.0) for c in edge])
        self._bodies = add(ax.add_collection(PolyCollection(
            [], facecolors=face, edgecolors=self._body_edge, lw=1.2, zorder=3)))
        (self._shoulders,) = ax.plot([], [], "o", color="0.15", ms=3.0, zorder=3.5)
        add(self._shoulders)
        self._arms = add(ax.add_collection(LineCollection(
            [], colors=colors, lw=2.2, capstyle="round", zorder=4)))
        self._object = add(ax.add_patch(Polygon(np.zeros((4, 2)), closed=True, fc=OBJECT_COLOR,
                                                ec=(0.7, 0.55, 0.0), alpha=0.55, lw=1.2,
                                                zorder=5)))
        self._ees = add(ax.scatter(np.zeros(self.n), np.zeros(self.n), s=22, c=colors,
                                   edgecolors="white", linewidths=0.6, zorder=6))
        self._ee_ref = add(ax.scatter(np.zeros(self.n), np.zeros(self.n), s=46, marker="o",
                                      facecolors="none", edgecolors=colors, linewidths=1.1,
                                      zorder=7))
        self._base_ref = add(ax.scatter(np.zeros(self.n), np.zeros(self.n), s=40, marker="s",
                                        facecolors="none", edgecolors=colors, linewidths=1.1,
                                        zorder=7))
        self._text = add(ax.text(0.012, 0.985, "", transform=ax.transAxes, fontsize=8,
                                 va="top", ha="left", family="monospace", zorder=8,
                                 bbox=dict(fc="white", ec="0.7", alpha=0.85, pad=2.5)))
        self._dynamic = [self._ee_trail, self._base_trail, self._obj_trail, self._graph,
                         self._bodies, self._shoulders, self._arms, self._object, self._ees,
                         self._ee_ref, self._base_ref, self._text]
        self._edge_idx = _edges(scenario)
        self._background = None
        if not self._follow:
            self._set_view(*self._fixed_limits(base))

    # -- view -------------------------------------------------------------------------------
    def _axes_aspect(self) -> float:
        """Height / width of the axes in pixels."""
        pos = self.ax.get_position()
        return (pos.height * self.height) / (pos.width * self.width)

    def _fixed_limits(self, base: np.ndarray):
        if self.window is not None:
            x0, x1, y0, y1 = (float(v) for v in self.window)
        else:
            pts = [base, self.scenario.ee_init, self.scenario.base_init]
            pts += _obstacle_outlines(self.scenario.obstacles)
            pts = np.concatenate(pts)
            m = 0.8
            x0, y0 = pts.min(axis=0) - m
            x1, y1 = pts.max(axis=0) + m
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"window must be (xmin, xmax, ymin, ymax), got {self.window!r}")
        cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
        aspect = self._axes_aspect()
        w, h = max(w, h / aspect), max(h, w * aspect)
        return cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2

    def _set_view(self, x0, x1, y0, y1) -> None:
        self.ax.set_xlim(x0, x1)
        self.ax.set_ylim(y0, y1)
        if self._follow:
            xs = np.arange(math.floor(x0), math.ceil(x1) + 1)
            ys = np.arange(math.floor(y0), math.ceil(y1) + 1)
            segs = [((x, y0), (x, y1)) for x in xs] + [((x0, y), (x1, y)) for y in ys]
            self._grid.set_segments(segs)

    def world_to_pixel(self, xy) -> np.ndarray:
        """Pixel (row, column) of world points (..., 2) in the last frame's view (floats)."""
        xy = np.asarray(xy, dtype=float)
        disp = self.ax.transData.transform(xy.reshape(-1, 2))
        rc = np.stack([self.height - disp[:, 1], disp[:, 0]], axis=-1)
        return rc.reshape(xy.shape)

    def reset(self) -> None:
        """Clear the trails and re-centre a following view on the next frame."""
        self._trails.clear()
        if self._cam is not None:
            self._cam.reset()

    # -- frames -----------------------------------------------------------------------------
    def render(self, state, ee_ref=None, base_ref=None, history: EpisodeLog | None = None
               ) -> np.ndarray:
        """Draw one frame.

        Parameters
        ----------
        state : TeamState
            The team to draw (it is also appended to the renderer's own trail).
        ee_ref, base_ref : array (n, 2), optional
            Reference nodes of the EEs and the bases, m.
        history : EpisodeLog, optional
            Draw this log's paths as the trails instead of the renderer's own.

        Returns
        -------
        ndarray (height, width, 3) of uint8
        """
        n, rp = self.n, self.robot
        if state.ee_pos.shape != (n, 2):
            raise ValueError(f"state has {state.ee_pos.shape[0]} robots, scenario {n}")
        if self.trail != 0:
            self._trails.append((state.ee_pos, state.base_pos, state.object_pose[:2]))
        if history is not None and len(history):
            h = history.as_arrays()
            ee_tr, base_tr, obj_tr = h.ee_pos, h.base_pos, h.object_pose[:, :2]
        elif len(self._trails) > 1:
            ee_tr, base_tr, obj_tr = (np.array(a) for a in zip(*self._trails, strict=True))
        else:
            ee_tr = base_tr = np.zeros((0, n, 2))
            obj_tr = np.zeros((0, 2))
        self._ee_trail.set_segments(list(ee_tr.transpose(1, 0, 2)))
        self._base_trail.set_segments(list(base_tr.transpose(1, 0, 2)))
        self._obj_trail.set_data(obj_tr[:, 0], obj_tr[:, 1])

        outlines = robot_outlines(rp, state.base_pos, state.heading)  # (n, 4, 8, 2)
        order = [outlines[:, 0]] + [outlines[:, j] for j in (1, 2, 3)]
        self._bodies.set_verts(list(np.concatenate(order)))
        c = state.contacts
        hit = np.asarray(c.base_obstacle) | np.asarray(c.base_base)
        edge = self._body_edge.copy()
        edge[:n][hit] = (0.9, 0.0, 0.0, 1.0)
        self._bodies.set_edgecolors(edge)
        self._bodies.set_linewidths([2.5 if h_ else 1.2 for h_ in hit] + [0.8] * (3 * n))
        self._shoulders.set_data(state.base_pos[:, 0], state.base_pos[:, 1])
        self._arms.set_segments(list(arm_chain(rp, state.base_pos, state.heading,
                                               state.arm_angles)))
        self._object.set_xy(object_outline(self.obj, state.object_pose))
        self._ees.set_offsets(state.ee_pos)
        self._graph.set_segments(list(state.ee_pos[self._edge_idx]))
        for art, ref in ((self._ee_ref, ee_ref), (self._base_ref, base_ref)):
            art.set_visible(ref is not None)
            if ref is not None:
                art.set_offsets(np.asarray(ref, dtype=float).reshape(n, 2))
        text = f"t = {state.time:.1f} s   f_int = {state.peak_internal_force:.1f} N"
        if self._follow:
            text += "  grid 1 m"
        if not state.grasp_intact:
            text += "\nGRASP BROKEN"
        self._text.set_text(text)
        self._text.get_bbox_patch().set_edgecolor("red" if not state.grasp_intact else "0.7")

        if self._follow:
            cx, cy = self._cam.update(state)
            w = float(self.window)
            h = w * self._axes_aspect()
            self._set_view(cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2)
            self.canvas.draw()
        else:
            if self._background is None:
                self.canvas.draw()
                self._background = self.canvas.copy_from_bbox(self.fig.bbox)
            self.canvas.restore_region(self._background)
            for art in self._dynamic:
                self.ax.draw_artist(art)
        frame = np.asarray(self.canvas.buffer_rgba())[:, :, :3]
        if frame.shape[:2] != (self.height, self.width):  # pragma: no cover - dpi rounding
            raise RuntimeError(f"canvas is {frame.shape[:2]}, expected {self.height, self.width}")
        return frame.copy()

    def close(self) -> None:
        """Release the figure."""
        self.fig.clear()
        self._background = None
