"""Planar obstacle geometry: oriented boxes, signed distances and disc overlaps.

Obstacles are rectangles in the plane (the paper's Example B uses two), described by a
:class:`Boxes` collection of ``K`` oriented boxes. Everything is vectorised: point arrays of
any leading shape ``(..., 2)`` are tested against all ``K`` boxes at once and give ``(..., K)``
results. An empty collection (``K = 0``) is valid and means "no obstacles".

Conventions
-----------
* Lengths in metres, angles in radians, world frame x/y.
* A box ``k`` has centre ``centres[k]``, half extents ``half_extents[k] = (hx, hy)`` along its
  own axes, and ``yaw[k]``, the angle from the world x axis to the box's x axis
  (counter-clockwise positive).
* Signed distance: positive outside (Euclidean distance to the boundary), negative inside
  (minus the distance to the nearest side), zero on the boundary.
* A disc of radius ``r`` at ``p`` *overlaps* a box when ``signed_distance(p) < r``; touching
  (equality) is not an overlap.

Formation-transform detection (:func:`detect_obstacles`, :func:`predict_detections`) lives here
too: it needs only node positions of a structure, which it gets through :class:`FormationLike`;
the batched form (:func:`formation_detections`) places the nodes itself with eq. 23's compiled
node formula (:mod:`.node_kernel`, the only other module imported); its per-node box test and
look-ahead flags are compiled helpers that the task's compiled detection
(:func:`~.step_kernel.compiled_detections`) shares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np

from .node_kernel import node_point

__all__ = [
    "Boxes",
    "FormationLike",
    "box_signed_distance",
    "detect_obstacles",
    "formation_detections",
    "disc_overlaps_box",
    "points_near_boxes",
    "predict_detections",
    "detections_from_positions",
    "signed_distance_to_boxes",
]


class FormationLike(Protocol):
    """What detection needs of a structure (e.g. :class:`~.virtual_structure.VirtualStructure`):
    ``n`` nodes, nominal rate ``v_s`` (1/s) and ``positions(sigma (..., n), scale) -> (..., n, 2)``.
    """

    n: int
    v_s: float

    def positions(self, sigma, scale=1.0) -> np.ndarray: ...


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points must be finite")
    return p


@dataclass(frozen=True, eq=False)
class Boxes:
    """A collection of K oriented rectangles (read-only arrays).

    Parameters
    ----------
    centres : array_like, shape (K, 2)
        Box centres, m.
    half_extents : array_like, shape (K, 2)
        Half side lengths (hx, hy) along the box's own axes, m; strictly positive.
    yaw : array_like, shape (K,), optional
        Box orientation, rad (default 0: axis-aligned).

    Raises
    ------
    ValueError
        On wrong shapes, non-finite values or non-positive half extents.
    """

    centres: np.ndarray
    half_extents: np.ndarray
    yaw: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.array(self.centres, dtype=float)
        h = np.array(self.half_extents, dtype=float)
        c = np.zeros((0, 2)) if c.size == 0 else c
        h = np.zeros((0, 2)) if h.size == 0 else h
        if c.ndim != 2 or c.shape[1] != 2:
            raise ValueError(f"centres must have shape (K, 2), got {np.shape(self.centres)}")
        if h.shape != c.shape:
            raise ValueError(
                f"half_extents must have the shape of centres {c.shape}, got {h.shape}"
            )
        yaw = np.zeros(len(c)) if self.yaw is None else np.array(self.yaw, dtype=float).ravel()
        if yaw.shape != (len(c),):
            raise ValueError(f"yaw must have shape ({len(c)},), got {np.shape(self.yaw)}")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(h)) and np.all(np.isfinite(yaw))):
            raise ValueError("box centres, half extents and yaw must be finite")
        if np.any(h <= 0.0):
            raise ValueError("box half extents must be strictly positive")
        for name, arr in (("centres", c), ("half_extents", h), ("yaw", yaw)):
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @classmethod
    def empty(cls) -> Boxes:
        """A collection with no boxes."""
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def __len__(self) -> int:
        return len(self.centres)

    def corners(self) -> np.ndarray:
        """Box corners, shape (K, 4, 2), counter-clockwise starting at (+hx, +hy) local."""
        signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
        local = signs[None, :, :] * self.half_extents[:, None, :]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return self.centres[:, None, :] + np.stack([x, y], axis=-1)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from points to every box.

        Parameters
        ----------
        points : array_like, shape (..., 2)
            Query points, m.

        Returns
        -------
        ndarray, shape (..., K)
            Signed distance, m (positive outside, negative inside).
        """
        return signed_distance_to_boxes(_as_points(points), self.centres, self.half_extents,
                                        self.yaw)

    def disc_overlaps(self, centres: np.ndarray, radius: float | np.ndarray) -> np.ndarray:
        """Whether discs overlap each box.

        Parameters
        ----------
        centres : array_like, shape (..., 2)
            Disc centres, m.
        radius : float or array_like broadcastable to (...,)
            Disc radii, m (non-negative).

        Returns
        -------
        ndarray of bool, shape (..., K)
            ``signed_distance < radius``.
        """
        r = np.asarray(radius, dtype=float)
        if not np.all(np.isfinite(r)) or np.any(r < 0.0):
            raise ValueError("disc radius must be finite and non-negative")
        return self.signed_distance(centres) < r[..., None]


def signed_distance_to_boxes(points, centres, half_extents, yaw) -> np.ndarray:
    """Signed distance (m) from points (..., 2) to boxes (..., K, 2), (..., K) (no checks).

    The boxes' leading axes broadcast against the points' (a batch of envs passes its padded
    per-env boxes with singleton axes), so one call serves every env. The one home of the
    signed-distance formula of this module's conventions.
    """
    points = np.asarray(points, dtype=float)
    centres, half_extents = np.asarray(centres, dtype=float), np.asarray(half_extents, dtype=float)
    return _box_distance(points[..., None, 0], points[..., None, 1], centres[..., 0],
                         centres[..., 1], half_extents[..., 0], half_extents[..., 1], yaw)


@numba.njit(nogil=True)
def box_distance(px, py, cx, cy, hx, hy, yaw):  # pragma: no cover - compiled
    """Signed distance (m) of the point (px, py) to the box centred (cx, cy) with half sizes
    (hx, hy), rotated by yaw: the scalar form (compiled) of :func:`signed_distance_to_boxes`,
    for other compiled loops."""
    c, s = math.cos(yaw), math.sin(yaw)
    rx, ry = px - cx, py - cy
    dx = abs(c * rx + s * ry) - hx  # world -> box frame, R(-yaw)
    dy = abs(-s * rx + c * ry) - hy
    return math.hypot(max(dx, 0.0), max(dy, 0.0)) + min(max(dx, dy), 0.0)


@numba.vectorize(nopython=True)
def _box_distance(px, py, cx, cy, hx, hy, yaw):  # pragma: no cover - compiled
    """:func:`box_distance` as a ufunc (compiled on first use, broadcasting like numpy)."""
    return box_distance(px, py, cx, cy, hx, hy, yaw)


def formation_detections(pos, phi, pos_ahead, phi_ahead, offsets, scale, centres, half_extents,
                         yaw, radius, valid, detection_range, lookahead_steps: int) -> np.ndarray:
    """The detection flags of B envs' formations (the batched :func:`predict_detections`).

    Env r's nodes at step t are ``X_r0 + R(phi) (a l_i)`` (eq. 23 at scale ``a``, the
    untransformed formation); ``hit_t`` says whether any valid box comes within the detection
    range of any node (:func:`box_distance`; a bounding circle skips far boxes) and the flag of
    step j is ``any(hit_j .. hit_{j + lookahead_steps})``. One compiled pass.

    Parameters
    ----------
    pos, phi : ndarray (R, M, n, 2), (R, M, n)
        Baseline points and tangent angles at the nodes' sigmas for the M flagged steps.
    pos_ahead, phi_ahead : ndarray (R, lookahead_steps, n, 2), (R, lookahead_steps, n)
        The same for the ``lookahead_steps`` steps after them.
    offsets : ndarray (R, n, 2)
        Node offsets l_i, m; ``scale`` (R,) the untransformed scale a.
    centres, half_extents : ndarray (R, K, 2)
        Each env's padded boxes, m; ``yaw``, ``radius`` (R, K) orientation (rad) and bounding
        radius (m); ``valid`` (R, K) which boxes exist.
    detection_range : ndarray (R,)
        m.

    Returns
    -------
    ndarray (R, M) of bool
    """
    f = np.ascontiguousarray
    R, M = np.shape(phi)[:2]
    near = np.zeros((R, M), dtype=np.bool_)
    _formation_hits(f(pos, np.float64), f(phi, np.float64), f(pos_ahead, np.float64),
                    f(phi_ahead, np.float64), f(offsets, np.float64), f(scale, np.float64),
                    f(centres, np.float64), f(half_extents, np.float64), f(yaw, np.float64),
                    f(radius, np.float64), f(valid, np.bool_), f(detection_range, np.float64),
                    int(lookahead_steps), near)
    return near


@numba.njit(nogil=True, inline="always")
def node_near_box(x, y, r, centre, half, yaw, radius, valid, rng):  # pragma: no cover - compiled
    """Whether a valid box of env r comes within ``rng[r]`` of the point (x, y) (the boxes as
    :func:`formation_detections` takes them; a bounding circle skips far boxes)."""
    for k in range(centre.shape[1]):
        if not valid[r, k]:
            continue
        dx, dy = x - centre[r, k, 0], y - centre[r, k, 1]
        lim = rng[r] + radius[r, k] + 1e-9  # |d| >= |p - c| - radius
        if dx * dx + dy * dy > lim * lim:
            continue
        if box_distance(x, y, centre[r, k, 0], centre[r, k, 1], half[r, k, 0], half[r, k, 1],
                        yaw[r, k]) <= rng[r]:
            return True
    return False


@numba.njit(nogil=True, inline="always")
def formation_node_near(ang, bx, by, ox, oy, r, centre, half, yaw, radius, valid,
                        rng):  # pragma: no cover - compiled
    """Whether the node ``X_r0 + R(phi) (ox, oy)`` (eq. 23 at the baseline point (bx, by) with
    tangent angle ``ang``) comes within range of a valid box of env r (:func:`node_near_box`)."""
    q = node_point(math.cos(ang), math.sin(ang), 0.0, 0.0, 0.0, 0.0, ox, oy, 0.0, 0.0, 0.0, 0.0,
                   bx, by, 0.0, 0.0, 0.0, 0.0)
    return node_near_box(q[0], q[1], r, centre, half, yaw, radius, valid, rng)


@numba.njit(nogil=True, inline="always")
def lookahead_flags(r, hit, la, near):  # pragma: no cover - compiled
    """``near[r, j] = any(hit[j .. j + la])`` for every flagged step j (``near`` (R, M))."""
    for j in range(near.shape[1]):
        for t in range(j, j + la + 1):
            if hit[t]:
                near[r, j] = True
                break


@numba.njit(nogil=True)
def _formation_hits(pos_a, phi_a, pos_b, phi_b, off, scale, centre, half, yaw, radius, valid,
                    rng, la, near):  # pragma: no cover - compiled
    R, Ma, n = phi_a.shape
    Mb = phi_b.shape[1]
    hit = np.zeros(Ma + Mb, dtype=np.bool_)
    for r in range(R):
        a = scale[r]
        for t in range(Ma + Mb):
            hit[t] = False
            for i in range(n):
                if t < Ma:
                    ang, bx, by = phi_a[r, t, i], pos_a[r, t, i, 0], pos_a[r, t, i, 1]
                else:
                    u = t - Ma
                    ang, bx, by = phi_b[r, u, i], pos_b[r, u, i, 0], pos_b[r, u, i, 1]
                if formation_node_near(ang, bx, by, a * off[r, i, 0], a * off[r, i, 1], r,
                                       centre, half, yaw, radius, valid, rng):
                    hit[t] = True
                    break
        lookahead_flags(r, hit, la, near)


def box_signed_distance(
    points: np.ndarray, centres: np.ndarray, half_extents: np.ndarray, yaw: np.ndarray | None = None
) -> np.ndarray:
    """Signed distance from points (..., 2) to K oriented boxes; returns (..., K), m.

    Functional form of :meth:`Boxes.signed_distance`.
    """
    return Boxes(centres, half_extents, yaw).signed_distance(points)


def disc_overlaps_box(
    centre: np.ndarray,
    radius: float | np.ndarray,
    centres: np.ndarray,
    half_extents: np.ndarray,
    yaw: np.ndarray | None = None,
) -> np.ndarray:
    """Whether discs (centre (..., 2), radius, m) overlap K boxes; returns bool (..., K).

    Functional form of :meth:`Boxes.disc_overlaps`.
    """
    return Boxes(centres, half_extents, yaw).disc_overlaps(centre, radius)


def points_near_boxes(points: np.ndarray, boxes: Boxes, distance: float) -> np.ndarray:
    """Whether any box comes within ``distance`` of each point.

    Parameters
    ----------
    points : array_like, shape (..., 2)
        Query points, m.
    boxes : Boxes
        Obstacles (may be empty).
    distance : float
        Range, m (non-negative). A box counts when its signed distance is ``<= distance``.

    Returns
    -------
    ndarray of bool, shape (...,)
    """
    if not np.isfinite(distance) or distance < 0.0:
        raise ValueError(f"distance must be finite and non-negative, got {distance}")
    return np.any(boxes.signed_distance(points) <= distance, axis=-1)


def predict_detections(structure: FormationLike, sigma, boxes: Boxes, detection_range: float,
                       T: float, horizon: int = 1, lookahead_steps: int = 0, scale=None
                       ) -> np.ndarray:
    """Detection flags ``near_{k+j}``, j = 0 .. horizon-1, assuming sigma advances at v_s.

    ``near_j`` is true when any box comes within ``detection_range`` (m) of any node of the
    *untransformed* formation (``scale``, default ``Y = I``; pass ``ft.base_scale`` for a != 1)
    at sigmas ``sigma + (j + m) T v_s`` for m = 0 .. lookahead_steps. Detection uses the nodes,
    not the formation's footprint: the transform exists to pull the bases in past obstacles
    flanking the path, so ``detection_range`` should cover a base's radius plus a margin; an
    obstacle inside the footprint is a planning failure that shrinking cannot fix.

    Returns
    -------
    ndarray of bool, shape (horizon,)
    """
    if int(horizon) != horizon or horizon < 1 or int(lookahead_steps) != lookahead_steps \
            or lookahead_steps < 0:
        raise ValueError("horizon must be >= 1 and lookahead_steps >= 0 (integers)")
    s0 = np.broadcast_to(np.asarray(sigma, dtype=float), (structure.n,))
    if not (np.isfinite(T) and T > 0.0):
        raise ValueError(f"T must be finite and positive, got {T}")
    m = int(horizon) + int(lookahead_steps)
    sig = s0[None, :] + np.arange(m)[:, None] * (T * structure.v_s)
    pts = structure.positions(sig, scale=1.0 if scale is None else scale)  # (m, n, 2)
    return detections_from_positions(pts, boxes, detection_range, int(horizon),
                                     int(lookahead_steps))


def detections_from_positions(pts: np.ndarray, boxes: Boxes, detection_range: float, horizon: int,
                              lookahead_steps: int) -> np.ndarray:
    """The flags of :func:`predict_detections` from the node positions it would compute.

    ``pts`` (horizon + lookahead_steps, n, 2) holds the untransformed formation's nodes at
    steps k .. k + horizon + lookahead_steps - 1; for callers that have evaluated them already.
    """
    hit = np.any(points_near_boxes(pts, boxes, detection_range), axis=-1)  # (m,)
    hits_before = np.concatenate([[0], np.cumsum(hit)])  # hits in steps 0 .. j - 1
    w = lookahead_steps + 1  # flag j: any hit in steps j .. j + lookahead_steps
    return hits_before[w:w + horizon] - hits_before[:horizon] > 0


def detect_obstacles(structure: FormationLike, sigma, boxes: Boxes, detection_range: float,
                     T: float = 0.1, lookahead_steps: int = 0, scale=None) -> bool:
    """This step's flag: :func:`predict_detections` with ``horizon=1``."""
    return bool(predict_detections(structure, sigma, boxes, detection_range, T, 1,
                                   lookahead_steps, scale)[0])
