"""The compiled loops of the task layer equal the array formulas they replaced.

(The heading propagation, the reach check, the observation assembly and the polyline ramps are
covered through the ideal world's and the baselines' own tests; the node formulas in
tests/test_virtual_structure.py.)
"""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.task.geometry import any_point_near, signed_distance_to_boxes
from nmm_envs.task.score_kernel import graph_terms


@pytest.mark.parametrize("n", [1, 2, 5])
def test_graph_terms_equal_the_pairwise_formulas(n):
    rng = np.random.default_rng(n)
    B = 6
    diff = rng.normal(size=(B, 4, n, 2))
    sm, sb = rng.normal(size=(B, n)), rng.normal(size=(B, n))
    adj = rng.random((B, n, n)) < 0.5
    adj = (adj | adj.transpose(0, 2, 1)) & ~np.eye(n, dtype=bool)
    adj[0] = False  # an env without edges
    edges = np.triu(adj, 1)
    sync_i, sync_max, sync_sq, gap_sum, gap_sq = graph_terms(diff, sm, sb, adj, edges)
    dsm, dsb = sm[:, :, None] - sm[:, None, :], sb[:, :, None] - sb[:, None, :]
    np.testing.assert_allclose(sync_i, np.sum(adj * (dsm**2 + dsb**2), axis=2), atol=1e-12)
    np.testing.assert_allclose(
        sync_max, np.where(edges, np.maximum(abs(dsm), abs(dsb)), 0.0).max(axis=(1, 2)))
    np.testing.assert_allclose(sync_sq, np.sum(edges * (dsm**2 + dsb**2), axis=(1, 2)),
                               atol=1e-12)
    gap = diff[:, :2, None, :, :] - diff[:, :2, :, None, :]
    g2 = np.where(edges[:, None], np.sum(gap * gap, axis=-1), 0.0)
    np.testing.assert_allclose(gap_sq, g2.sum(axis=(1, 2, 3)), atol=1e-12)
    np.testing.assert_allclose(gap_sum, np.sqrt(g2).sum(axis=(1, 2, 3)), atol=1e-12)
    assert sync_max[0] == sync_sq[0] == gap_sum[0] == 0.0


def test_any_point_near_is_the_bounding_circle_test():
    rng = np.random.default_rng(0)
    R, K = 40, 3
    pts = rng.uniform(-5, 5, (R, 4, 3, 2))
    centres = rng.uniform(-5, 5, (R, K, 2))
    limit = rng.uniform(0, 2, (R, K)) ** 2
    valid = rng.random((R, K)) < 0.7
    gap = pts[:, :, :, None, :] - centres[:, None, None]
    want = ((np.sum(gap * gap, -1) <= limit[:, None, None]) & valid[:, None, None]).any((1, 2, 3))
    assert want.any() and not want.all()
    np.testing.assert_array_equal(any_point_near(pts, centres, limit, valid), want)


def test_box_distance_ufunc_signs_and_broadcasting():
    c = np.array([[[0.0, 0.0], [3.0, 0.0]]])  # (1, K=2, 2)
    h = np.array([[[1.0, 0.5], [0.5, 0.5]]])
    yaw = np.array([[0.0, np.pi / 2]])
    pts = np.array([[[0.0, 0.0], [2.0, 0.0], [0.0, 1.5]]])  # (1, 3, 2)
    d = signed_distance_to_boxes(pts, c[:, None], h[:, None], yaw[:, None])
    assert d.shape == (1, 3, 2)
    np.testing.assert_allclose(d[0, :, 0], [-0.5, 1.0, 1.0])  # inside, right of, above box 0
    np.testing.assert_allclose(d[0, 1, 1], 0.5)  # 0.5 m left of box 1
