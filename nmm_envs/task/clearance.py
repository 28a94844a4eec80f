"""Clearance measures of a scenario's obstacles along its path (the procedural guarantees).

:func:`clearances` measures, on a 5 cm grid along the whole path, how every obstacle stands
to the baseline, the EE nodes, the object box and the base footprints (:data:`FOOTPRINT`) of
both formation scales, and to the footprints of the nominal run; the procedural sampler
(:mod:`.procedural`) accepts an obstacle or a scenario by the same measures, decided by the
compiled tests of :mod:`.procedural_kernel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..sim.config import ObjectParams
from ..sim.geometry2d import rect_gaps
from .baseline import Baseline
from .geometry import Boxes, predict_detections
from .procedural_kernel import rects_clear
from .scenario import Scenario
from .virtual_structure import FormationTransform, VirtualStructure, reference_nodes

__all__ = ["BASE_RADIUS", "FOOTPRINT", "FOOTPRINT_HALF", "Clearances", "clearances", "fit_arrays",
           "nominal_run_clear", "path_sweep"]

FOOTPRINT = (-0.41, 0.15, -0.30, 0.30)
"""Base footprint around the look-ahead point, heading frame: x_min, x_max, y_min, y_max (m)."""
BASE_RADIUS = 0.32
"""Radius (m) of the disc around a base node that must also clear every obstacle when shrunk."""
_FC = (FOOTPRINT[0] + FOOTPRINT[1]) / 2  # footprint centre ahead of the node
FOOTPRINT_HALF = np.array([(FOOTPRINT[1] - FOOTPRINT[0]) / 2,
                           (FOOTPRINT[3] - FOOTPRINT[2]) / 2])
"""Half sizes (m) of :data:`FOOTPRINT`, whose centre is ``_FC`` ahead of the node."""


# -- measures -------------------------------------------------------------------------------
def _footprints(baseline: Baseline, offsets, sigma, scale=1.0):
    """Base nodes (G, n, 2), footprint centres (G, n, 2) and headings (G, n) at sigma (G,)."""
    ref = reference_nodes(baseline, offsets, np.asarray(sigma)[:, None], scale=scale)
    yaw = np.arctan2(ref.dpos_dsigma[..., 1], ref.dpos_dsigma[..., 0])
    centre = ref.pos + _FC * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    return ref.pos, centre, yaw


def path_sweep(baseline, ee_offsets, base_offsets, shrink, step=0.05):
    """What an obstacle is checked against, on a sigma grid with ``step`` m spacing (G points).

    Returns the baseline points (G, 2), the EE nodes (G, n, 2), the object box (centres (G, 2),
    yaws (G,), half sizes (2,)) and the base nodes, footprint centres and headings ((G, n, 2),
    (G, n, 2), (G, n)) of the unshrunk formation and of the one shrunk by ``shrink``.
    """
    lo, hi = baseline.sigma_start, baseline.sigma_end
    v = np.linalg.norm(baseline.d1(np.linspace(lo, hi, 64)), axis=-1).max()
    sig = np.linspace(lo, hi, int(math.ceil((hi - lo) * v / step)) + 1)
    st, ob = baseline.evaluate(sig), ObjectParams(ee_offsets)
    obj = reference_nodes(baseline, ob.box_center[None], sig[:, None]).pos[:, 0]
    ee = reference_nodes(baseline, ee_offsets, sig[:, None]).pos
    bases = [_footprints(baseline, base_offsets, sig, k) for k in (1.0, shrink)]
    return st.pos, ee, (obj, st.phi, ob.box_half_extents), bases


def fit_arrays(sweep) -> tuple:
    """The arrays of a :func:`path_sweep` as :func:`~.procedural_kernel.obstacle_fits` takes
    them after the box (points flattened to (P, 2), yaws to (P,))."""
    path, ee, (obj, phi, obj_h), ((_, c0, y0), (n1, c1, y1)) = sweep
    return (_flat(path, 2), _flat(ee, 2), _flat(obj, 2), _flat(phi), _flat(obj_h), _flat(n1, 2),
            _flat(c1, 2), _flat(y1), _flat(c0, 2), _flat(y0), FOOTPRINT_HALF)


def _flat(a, d: int | None = None) -> np.ndarray:
    """``a`` as a C-contiguous float array (N, d), or (N,) without ``d``."""
    return np.ascontiguousarray(a, dtype=float).reshape(-1 if d is None else (-1, d))


def _measure(sweep, obstacles) -> dict:
    """Per-obstacle extremes (arrays (K,)) over the sweep, see :class:`Clearances`."""
    path, ee, obj, ((_, c0, y0), (n1, c1, y1)) = sweep
    bx = Boxes(np.array([o.center for o in obstacles]), np.array([o.half_extents
               for o in obstacles]), np.array([o.yaw for o in obstacles]))

    def gap(c, y, h, axes):
        return rect_gaps(c, y, h, bx.centres, bx.yaw, bx.half_extents).min(axis=axes)

    return dict(path=bx.signed_distance(path).min(axis=0),
                ee=bx.signed_distance(ee).min(axis=(0, 1)), object=gap(*obj, 0),
                shrunk=gap(c1, y1, FOOTPRINT_HALF, (0, 1)),
                shrunk_node=bx.signed_distance(n1).min(axis=(0, 1)),
                unshrunk_depth=-gap(c0, y0, FOOTPRINT_HALF, (0, 1)))


@dataclass(frozen=True)
class Clearances:
    """Per-obstacle extremes (m, arrays (K,)) over the whole path (see :func:`clearances`).

    ``path``, ``ee``, ``shrunk_node``: least signed distance of the baseline, the EE nodes and
    the shrunk base nodes; ``object``, ``shrunk``: least gap of the object box and of the
    shrunk base footprints; ``unshrunk_depth``: greatest penetration of an unshrunk footprint;
    ``nominal``: least footprint gap when following the nominal references with the env's
    detection rule and transform schedule (sigma advancing ``T v_s`` per step).
    """

    path: np.ndarray
    ee: np.ndarray
    object: np.ndarray
    shrunk: np.ndarray
    shrunk_node: np.ndarray
    unshrunk_depth: np.ndarray
    nominal: np.ndarray


def _nominal_footprints(sc: Scenario):
    """Footprint centres (S, n, 2) and headings (S, n) along the nominal run (sigma advancing
    ``T v_s`` per step, the env's detections and transform schedule)."""
    tr, T = sc.transform, sc.control_period
    steps = int(math.ceil((sc.sigma_end - sc.baseline.sigma_start) / (T * sc.v_s))) + 1
    vs = VirtualStructure(sc.baseline, sc.base_offsets, sc.v_s)
    near = predict_detections(vs, sc.baseline.sigma_start, sc.boxes, tr.detection_range, T,
                              steps, tr.lookahead_steps, scale=tr.a)
    scales = FormationTransform(tr.a, tr.b, tr.L).schedule(near, T)[1][:steps]
    sig = sc.baseline.sigma_start + np.arange(steps) * T * sc.v_s
    return _footprints(sc.baseline, sc.base_offsets, sig, scales)[1:]


def _nominal_gap(sc: Scenario) -> np.ndarray:
    """Least gap (K,) of the nominal run's footprints to every obstacle, m."""
    bx = sc.boxes
    c, y = _nominal_footprints(sc)
    return rect_gaps(c, y, FOOTPRINT_HALF, bx.centres, bx.yaw, bx.half_extents).min(axis=(0, 1))


def nominal_run_clear(sc: Scenario) -> bool:
    """Whether no footprint of the nominal run touches an obstacle (every gap > 0; the
    ``nominal`` clearance of :func:`clearances` > 0, decided early)."""
    bx = sc.boxes
    c, y = _nominal_footprints(sc)
    return rects_clear(c.reshape(-1, 2), y.reshape(-1), FOOTPRINT_HALF, bx.centres, bx.yaw,
                       bx.half_extents)


def clearances(scenario: Scenario, step: float = 0.05) -> Clearances:
    """Measure a scenario's obstacles against its structures along the whole path.

    Parameters
    ----------
    scenario : Scenario
        Any scenario with a finite ``sigma_end`` and at least one obstacle.
    step : float
        Grid spacing along the path, m.
    """
    if not scenario.obstacles:
        raise ValueError("clearances needs a scenario with obstacles")
    tr = scenario.transform
    sw = path_sweep(scenario.baseline, scenario.ee_offsets, scenario.base_offsets,
                    tr.a * (1 - tr.b), step)
    return Clearances(**_measure(sw, scenario.obstacles), nominal=_nominal_gap(scenario))


