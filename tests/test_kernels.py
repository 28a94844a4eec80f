"""The compiled loops of the task layer equal the array formulas they replaced.

(The heading propagation, the reach check, the observation assembly and the polyline ramps are
covered through the ideal world's and the baselines' own tests; the node formulas in
tests/test_virtual_structure.py.)
"""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.task.geometry import formation_detections, signed_distance_to_boxes
from nmm_envs.task.score_kernel import ENV_TERMS, step_terms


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
    # the graph terms of the step score: references = the errors, states = 0
    zero, z = np.zeros((B, n, 2)), np.zeros((B, n))
    t = step_terms([zero] * 4, list(diff.transpose(1, 0, 2, 3)), sm, sb, adj, edges,
                   [z.astype(bool)] * 3, zero, np.zeros((B, n, 4)), z, np.ones(8), 400.0,
                   np.zeros((B, 3)), np.ones(B, bool), z, zero, np.zeros((B, 2)), np.ones(B),
                   np.ones(B), False)
    env = dict(zip(ENV_TERMS, t["env"], strict=True))
    sync_i, sync_max, sync_sq = t["sync"], env["sync_max"], env["sync_sq"]
    gap_sum, gap_sq = env["gap_sum"], env["gap_sq"]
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


def test_box_distance_ufunc_signs_and_broadcasting():
    c = np.array([[[0.0, 0.0], [3.0, 0.0]]])  # (1, K=2, 2)
    h = np.array([[[1.0, 0.5], [0.5, 0.5]]])
    yaw = np.array([[0.0, np.pi / 2]])
    pts = np.array([[[0.0, 0.0], [2.0, 0.0], [0.0, 1.5]]])  # (1, 3, 2)
    d = signed_distance_to_boxes(pts, c[:, None], h[:, None], yaw[:, None])
    assert d.shape == (1, 3, 2)
    np.testing.assert_allclose(d[0, :, 0], [-0.5, 1.0, 1.0])  # inside, right of, above box 0
    np.testing.assert_allclose(d[0, 1, 1], 0.5)  # 0.5 m left of box 1


def _function_twin(o, v, A, tau):
    """The same sine baseline written as numpy callables (FunctionBaseline)."""
    from nmm_envs.task.baseline import FunctionBaseline

    o, v, A, tau = (np.asarray(x, float) for x in (o, v, A, tau))
    return FunctionBaseline(lambda s: o + v * s[..., None] + A * np.sin(s[..., None] / tau),
                            lambda s: v + A * np.cos(s[..., None] / tau) / tau,
                            lambda s: -A * np.sin(s[..., None] / tau) / tau**2,
                            lambda s: -A * np.cos(s[..., None] / tau) / tau**3)


def test_sine_baseline_equals_its_formulas_and_example_a():
    from nmm_envs.task.baseline import SineBaseline, example_a_baseline

    s = np.linspace(-3.0, 120.0, 301).reshape(7, 43)
    for args in [((0.2, 0.1), (0.2, 0.0), (0.0, 1.0), (np.inf, 100.0)),
                 ((1.0, -2.0), (0.3, -0.4), (0.5, 0.7), (3.0, 7.0))]:
        fast, ref = SineBaseline(*args).evaluate(s), _function_twin(*args).evaluate(s)
        for f in ("pos", "d1", "d2", "phi", "dphi", "ddphi"):
            np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), rtol=1e-12,
                                       atol=1e-15, err_msg=f)
    # Example A's closed form, as the paper writes it
    st = example_a_baseline().evaluate(s)
    np.testing.assert_allclose(st.pos[..., 1], 0.1 + np.sin(s / 100.0), rtol=1e-15)
    np.testing.assert_allclose(st.phi, np.arctan2(np.cos(s / 100.0) / 100.0, 0.2), rtol=1e-14)
    with pytest.raises(ValueError, match="tau"):
        SineBaseline((0, 0), (1, 0), (1, 1), (0.0, 1.0))
    with pytest.raises(ValueError, match="origin"):
        SineBaseline((0, np.nan), (1, 0))
    with pytest.raises(ValueError, match="vanishes"):
        SineBaseline((0, 0), (0, 0)).evaluate(np.array([1.0]))


def test_stacked_batch_evaluation_equals_each_env_alone():
    from nmm_envs.task.baseline import PolylineBaseline, SineBaseline
    from nmm_envs.task.baseline_batch import BaselineBatch

    rng = np.random.default_rng(3)
    polys = [PolylineBaseline(np.cumsum(rng.uniform(0.5, 2.0, (k, 2)), axis=0), speed=0.3,
                              blend_length=0.4) for k in (2, 3, 5, 4)]
    sines = [SineBaseline(rng.normal(size=2), rng.normal(size=2) + 1.0, rng.normal(size=2),
                          rng.uniform(1, 5, 2)) for _ in range(4)]
    for items in (polys, sines):
        batch = BaselineBatch(items)
        assert batch.mode == "stacked"
        s = rng.uniform(-2.0, 30.0, (4, 3, 5))
        rows = np.array([3, 0, 2])
        got = batch.evaluate(s[rows], rows)
        for r, b in enumerate(rows):
            want = items[b].evaluate(s[b])
            for f in ("pos", "d1", "d2", "phi", "dphi", "ddphi"):
                np.testing.assert_array_equal(getattr(got, f)[r], getattr(want, f), err_msg=f)
        np.testing.assert_array_equal(batch.position(s), np.stack(
            [items[b].position(s[b]) for b in range(4)]))


def test_setting_some_envs_baselines_equals_a_fresh_batch():
    """A procedural auto-reset replaces a few envs' baselines: the stacked parameters are then
    written for those rows only (in copies; a polyline with more corners than the padding
    rebuilds them), evaluating bitwise like a batch built from the new baselines, with the
    parameters handed out before unchanged."""
    from nmm_envs.task.baseline import PolylineBaseline, SineBaseline
    from nmm_envs.task.baseline_batch import BaselineBatch

    rng = np.random.default_rng(8)

    def poly(k):
        return PolylineBaseline(np.cumsum(rng.uniform(0.5, 2.0, (k, 2)), axis=0), speed=0.3,
                                blend_length=0.4)

    def sine():
        return SineBaseline(rng.normal(size=2), rng.normal(size=2) + 1.0, rng.normal(size=2),
                            rng.uniform(1, 5, 2))

    s = rng.uniform(-2.0, 40.0, (5, 3, 4))
    for make, counts in ((poly, ([4, 2], [3], [7, 5], [2, 2, 2])), (sine, ([1, 1], [1]))):
        items = [make(k) for k in (5, 3, 4, 6, 2)] if make is poly else [sine() for _ in range(5)]
        batch = BaselineBatch(items)
        for ks in counts:
            index = rng.choice(5, len(ks), replace=False)
            new = [make(k) for k in ks] if make is poly else [sine() for _ in ks]
            before = batch.compiled()[2]
            kept = {key: v.copy() for key, v in before.items()}
            batch.set(index, new)
            for b, bl in zip(index, new, strict=True):
                items[b] = bl
            fresh = BaselineBatch(items)
            got, want = batch.evaluate(s), fresh.evaluate(s)
            for f in ("pos", "d1", "d2", "phi", "dphi", "ddphi"):
                np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)
            for key, v in kept.items():
                np.testing.assert_array_equal(before[key], v, err_msg=key)
            assert [batch[b] for b in range(5)] == items and batch.mode == "stacked"


def test_preview_nodes_equal_compose_nodes():
    from nmm_envs.task.baseline import example_b_baseline
    from nmm_envs.task.node_kernel import preview_nodes
    from nmm_envs.task.virtual_structure import compose_nodes

    rng = np.random.default_rng(5)
    R, H, n = 3, 4, 5
    sig = np.minimum(rng.uniform(0, 160, (R, 2, H + 1, n)), 150.0)
    b = example_b_baseline().evaluate(sig)
    ee_off, base_off = rng.normal(size=(R, n, 2)), rng.normal(size=(R, n, 2))
    rate, v_s, end = rng.uniform(0, 2, (R, 2, n)), rng.uniform(0.5, 1.5, R), np.full(R, 150.0)
    scales, rates = rng.uniform(0.5, 1, (R, H + 1)), rng.normal(size=(R, H + 1))
    out = preview_nodes(b, ee_off, base_off, rate, v_s, end, scales, rates)
    sd = np.where(sig < end[:, None, None, None], v_s[:, None, None, None], 0.0)
    sd[:, :, 0] = rate
    for k, off, y, yd in ((0, ee_off, 1.0, 0.0), (1, base_off, scales[..., None],
                                                   rates[..., None])):
        part = type(b)(*(getattr(b, f)[:, k] for f in ("sigma", "pos", "d1", "d2", "phi",
                                                        "dphi", "ddphi")))
        ref = compose_nodes(part, off[:, None], sd[:, k, ..., None], 0.0, y, yd, 0.0,
                            uniform=True)
        for q, f in enumerate(("pos", "vel", "acc", "dpos_dsigma")):
            np.testing.assert_allclose(out[q, :, k], getattr(ref, f), rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("terminate", [False, True])
def test_step_terms_equal_the_reward_formulas(terminate):
    rng = np.random.default_rng(7)
    B, n = 6, 4
    own = [rng.normal(size=(B, n, 2)) for _ in range(4)]
    ref = [rng.normal(size=(B, n, 2)) for _ in range(4)]
    sm, sb = rng.uniform(0, 10, (B, n)), rng.uniform(0, 10, (B, n))
    sm[0] = 10.0  # env 0 has reached the end
    adj = rng.uniform(size=(B, n, n)) < 0.5
    adj = adj | adj.transpose(0, 2, 1)
    adj[:, np.arange(n), np.arange(n)] = False
    edges = np.triu(adj, 1)
    collided = rng.uniform(size=(B, n)) < 0.2
    collided[0] = False
    internal, actions = rng.normal(size=(B, n, 2)) * 50, rng.uniform(-1, 1, (B, n, 4))
    clipped = rng.integers(0, 3, (B, n))
    w = rng.uniform(0.1, 2.0, 8)
    pose, ee_off = rng.normal(size=(B, 3)), rng.normal(size=(B, n, 2))
    intact = np.array([True, True, False, True, True, True])
    peak = rng.uniform(0, 100, (B, n))
    held_at = lambda b: (np.stack([np.cos(pose[b, 2]) * ee_off[b, :, 0] - np.sin(pose[b, 2])  # noqa: E731
                                   * ee_off[b, :, 1], np.sin(pose[b, 2]) * ee_off[b, :, 0]
                                   + np.cos(pose[b, 2]) * ee_off[b, :, 1]], -1)
                         + pose[b, :2]).mean(0)
    end = pose[:, :2] + rng.normal(size=(B, 2)) * 0.01
    end[0] = pose[0, :2]
    tol, sigma_end = np.full(B, 0.02), np.full(B, 10.0)
    part = rng.integers(0, 3, (B, n))  # which contact flag marks a colliding robot
    contacts = [collided & (part == k) for k in range(3)]
    contacts[1] = contacts[1] | contacts[0]  # a robot with two flags counts once
    t = step_terms(own, ref, sm, sb, adj, edges, contacts, internal, actions, clipped, w, 400.0,
                   pose, intact, peak, ee_off, end, tol, sigma_end, terminate)
    sq = np.stack([np.sum((r - o) ** 2, -1) for r, o in zip(ref, own, strict=True)])
    np.testing.assert_allclose(t["sq"], sq, rtol=1e-14)
    np.testing.assert_array_equal(t["err"], np.sqrt(t["sq"]))
    np.testing.assert_array_equal(t["saturation"], clipped / 4)
    sync = np.array([[sum(adj[b, i, j] * ((sm[b, i] - sm[b, j]) ** 2 + (sb[b, i] - sb[b, j]) ** 2)
                          for j in range(n)) for i in range(n)] for b in range(B)])
    force = np.linalg.norm(internal, axis=-1)
    to_end = np.linalg.norm(pose[:, :2] - end, axis=-1)
    delivered = intact & (to_end <= 0.02) & np.all(sm >= 10.0, axis=1)
    failure = np.where(~intact, 1, np.where(terminate & collided.any(1), 2, 0))
    rows = np.stack([-w[0] * (sq[0] + sq[1]), -w[1] * (sq[2] + sq[3]), -w[2] * sync,
                     -w[3] * np.sum(actions**2, -1), -w[4] * collided,
                     -w[5] * (force / 400.0) ** 2,
                     np.broadcast_to((w[6] * delivered - w[7] * (failure > 0))[:, None], (B, n))])
    np.testing.assert_allclose(t["rows"], rows, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(t["rewards"], rows.sum(0), rtol=1e-13, atol=1e-15)
    assert delivered[0] and not delivered[2]
    env = dict(zip(ENV_TERMS, t["env"], strict=True))
    np.testing.assert_array_equal(env["delivered"], delivered)
    np.testing.assert_array_equal(t["delivered"], delivered)
    np.testing.assert_array_equal(t["failure"], failure)
    np.testing.assert_array_equal(t["terminated"], delivered | (failure > 0))
    np.testing.assert_array_equal(t["collided"], collided)
    np.testing.assert_array_equal(env["failure"], failure)
    gap = [held_at(b) - own[0][b].mean(0) for b in range(B)]
    np.testing.assert_allclose(env["centroid_gap"], np.linalg.norm(gap, axis=-1),
                               rtol=1e-12)
    np.testing.assert_allclose([env[k] for k in ("peak_force", "peak_grasp", "peak_u")],
                               [force.max(1), peak.max(1), np.abs(actions).max((1, 2))])
    np.testing.assert_array_equal(env["colliding"], collided.sum(1))


def test_advance_sigmas_is_eq27_on_both_structures():
    from nmm_envs.task.path_kernel import advance_sigmas

    rng = np.random.default_rng(11)
    B, n, T = 5, 3, 0.1
    sigma = rng.uniform(0, 10, (B, 2, n))
    end = np.full(B, 9.5)
    nominal, gamma = rng.uniform(0.05, 0.2, B), rng.uniform(0, 2, B)
    w_pos, w_vel = rng.uniform(0, 1, B), rng.uniform(0, 1, B)
    nodes = [rng.normal(size=(B, n, 2)) for _ in range(4)]
    robots = [rng.normal(size=(B, n, 2)) for _ in range(4)]
    phi = [rng.uniform(-3, 3, (B, n)) for _ in range(2)]
    tangent = [np.stack([np.cos(p), np.sin(p)], -1) for p in phi]
    new, rate = advance_sigmas(sigma, end, T, nominal, gamma, w_pos, w_vel, nodes, robots,
                               tangent)
    for k in range(2):  # EE structure, base structure
        dl = np.concatenate([nodes[k] - robots[k], nodes[k + 2] - robots[k + 2]], -1)
        t = np.stack([np.cos(phi[k]), np.sin(phi[k])], -1)
        col = (slice(None), None)
        proj = w_pos[col] * np.sum(t * dl[..., :2], -1) + w_vel[col] * np.sum(t * dl[..., 2:], -1)
        inc = np.clip(nominal[col] - gamma[col] * proj, 0.0, 2.0 * nominal[col])
        want = np.minimum(sigma[:, k] + inc, end[:, None])
        np.testing.assert_allclose(new[:, k], want, rtol=1e-14)
        np.testing.assert_allclose(rate[:, k], (want - sigma[:, k]) / T, rtol=1e-12, atol=1e-14)


def test_formation_detections_equal_predict_detections():
    from nmm_envs.task.baseline import example_b_baseline
    from nmm_envs.task.geometry import Boxes, predict_detections
    from nmm_envs.task.virtual_structure import VirtualStructure

    rng = np.random.default_rng(2)
    base, H, la, T = example_b_baseline(), 4, 3, 0.1
    R, n, K = 6, 3, 3
    off, a = rng.normal(size=(R, n, 2)), rng.uniform(0.6, 1.0, R)
    centre = rng.uniform([0, -1], [30, 2], (R, K, 2))
    half, yaw = rng.uniform(0.1, 1.0, (R, K, 2)), rng.uniform(-1, 1, (R, K))
    valid = rng.uniform(size=(R, K)) < 0.7
    rng_det = rng.uniform(0.2, 1.5, R)
    sigma = rng.uniform(0, 140, (R, n))
    steps = np.arange(H + 1 + la) * T
    st = base.evaluate(sigma[:, None, :] + steps[None, :, None])
    got = formation_detections(st.pos[:, : H + 1], st.phi[:, : H + 1], st.pos[:, H + 1:],
                               st.phi[:, H + 1:], off, a, centre, half, yaw,
                               np.hypot(half[..., 0], half[..., 1]), valid, rng_det, la)
    for r in range(R):
        boxes = Boxes(centre[r][valid[r]], half[r][valid[r]], yaw[r][valid[r]])
        vs = VirtualStructure(base, a[r] * off[r])
        want = predict_detections(vs, sigma[r], boxes, rng_det[r], T, H + 1, la)
        np.testing.assert_array_equal(got[r], want)
    assert got.any() and not got.all()


def _baseline_batch(rng, which_kind: str, R: int):
    """R random sine or polyline baselines (one parameter set each) as a BaselineBatch."""
    from nmm_envs.task.baseline import PolylineBaseline, SineBaseline
    from nmm_envs.task.baseline_batch import BaselineBatch

    if which_kind == "sine":
        items = [SineBaseline(rng.normal(size=2), rng.normal(size=2) + 1.0, rng.normal(size=2),
                              rng.uniform(1, 5, 2), sigma_end=20.0) for _ in range(R)]
    else:
        items = [PolylineBaseline(np.cumsum(rng.uniform(0.5, 2.0, (5, 2)), axis=0), speed=0.3,
                                  blend_length=0.4) for _ in range(R)]
    return BaselineBatch(items)


@pytest.mark.parametrize("which_kind", ["sine", "polyline"])
def test_compiled_detections_equal_the_states_then_formation_detections(which_kind):
    """The task's one-loop detection (baseline point, node and box test, nothing stored) gives
    the flags of evaluating the baseline first and then ``formation_detections``, bitwise, for
    one parameter set per env, sigmas capped at the end and boxes near the paths."""
    from nmm_envs.task.baseline_kernel import kernel_args
    from nmm_envs.task.step_kernel import compiled_detections

    rng = np.random.default_rng(7)
    R, H, la, n, K = 400, 4, 3, 3, 3  # many envs: flags at the edge of the range
    batch = _baseline_batch(rng, which_kind, R)
    kind, which, params = batch.compiled()
    sigma = rng.uniform(0, 15, (R, n))
    step, end = rng.uniform(0.05, 0.4, R), np.full(R, 15.5)
    off, a = rng.normal(size=(R, n, 2)), rng.uniform(0.6, 1.0, R)
    # boxes around points of each env's own path, some of them not valid
    centre = batch.position(rng.uniform(0, 16, (R, K))) + rng.normal(0, 1.0, (R, K, 2))
    half, yaw = rng.uniform(0.1, 0.6, (R, K, 2)), rng.uniform(-1, 1, (R, K))
    radius = np.hypot(half[..., 0], half[..., 1])
    valid = rng.uniform(size=(R, K)) < 0.7
    det = rng.uniform(0.1, 0.8, R)
    got = compiled_detections(kind, kernel_args(kind, params), which, sigma, step, end, off, a,
                              centre, half, yaw, radius, valid, det, la, H + 1)
    sig = np.minimum(sigma[:, None, :] + np.arange(H + 1 + la, dtype=float)[None, :, None]
                     * step[:, None, None], end[:, None, None])
    st = batch.evaluate(sig)
    want = formation_detections(st.pos[:, : H + 1], st.phi[:, : H + 1], st.pos[:, H + 1:],
                                st.phi[:, H + 1:], off, a, centre, half, yaw, radius, valid,
                                det, la)
    np.testing.assert_array_equal(got, want)
    assert got.shape == (R, H + 1) and got.any() and not got.all()
    # the broad phase's speed bound holds along every path (and is not vacuous)
    import numba

    from nmm_envs.task.baseline_kernel import speed_bound

    bound = numba.njit(lambda k, e, p: speed_bound(k, e, p[0], p[3], p[6]))
    args = kernel_args(kind, params)
    fine = batch.evaluate(np.linspace(0.0, 16.0, 4000)[None, :].repeat(R, 0))
    speed = np.hypot(fine.d1[..., 0], fine.d1[..., 1]).max(axis=1)
    S = np.array([bound(kind, e, args) for e in which])
    assert (speed <= S * (1 + 1e-12)).all() and (S < 10 * speed).all()  # tight for sines


@pytest.mark.parametrize("which_kind", ["sine", "polyline"])
def test_served_references_equal_baseline_then_nodes(which_kind):
    from nmm_envs.task.node_kernel import preview_nodes
    from nmm_envs.task.reference_kernel import served_references

    rng = np.random.default_rng(4)
    R, H, n = 4, 3, 3
    batch = _baseline_batch(rng, which_kind, R)
    sigma = rng.uniform(0, 15, (R, 2, n))
    sigma[0] = sigma[0, 0, 0]  # repeated sigmas (the reuse path)
    step, end = rng.uniform(0.05, 0.2, R), np.full(R, 15.5)
    rate, v_s = rng.uniform(0, 2, (R, 2, n)), step / 0.1
    ee_off, base_off = rng.normal(size=(R, n, 2)), rng.normal(size=(R, n, 2))
    scales, rates = rng.uniform(0.5, 1, (R, H + 1)), rng.normal(size=(R, H + 1))
    sig, phi, nodes = served_references(*batch.compiled(), sigma, step, end, rate, v_s, ee_off,
                                        base_off, scales, rates)
    want_sig = np.minimum(sigma[:, :, None, :] + np.arange(H + 1)[None, None, :, None]
                          * step[:, None, None, None], end[:, None, None, None])
    np.testing.assert_array_equal(sig, want_sig)
    b = batch.evaluate(want_sig)
    np.testing.assert_array_equal(phi, b.phi)
    want = preview_nodes(b, ee_off, base_off, rate, v_s, end, scales, rates)
    np.testing.assert_allclose(nodes, want, rtol=1e-14, atol=1e-15)
    # the step's pass (the preview's positions and velocities only) gives the same values, and
    # the current nodes' unit tangents: (cos phi, sin phi) to rounding
    tangent = np.empty((R, 2, n, 2))
    _, _, fast = served_references(*batch.compiled(), sigma, step, end, rate, v_s, ee_off,
                                   base_off, scales, rates, full=False, tangent_out=tangent)
    np.testing.assert_array_equal(fast[:2], nodes[:2])
    np.testing.assert_array_equal(fast[2:, :, :, 0], nodes[2:, :, :, 0])
    np.testing.assert_allclose(tangent, np.stack([np.cos(phi[:, :, 0]), np.sin(phi[:, :, 0])],
                                                 -1), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="tangent_out must be"):
        served_references(*batch.compiled(), sigma, step, end, rate, v_s, ee_off, base_off,
                          scales, rates, tangent_out=np.empty((R, 2, n, 3)))


def test_formation_schedule_counts_up_on_detections_and_down_otherwise():
    from nmm_envs.task.reference_kernel import formation_schedule

    rng = np.random.default_rng(3)
    R, H, T = 40, 6, 0.1
    L = rng.integers(1, 6, R).astype(float)
    count = rng.integers(0, 6, R).clip(0, L.astype(int))
    near = rng.random((R, H + 1)) < 0.5
    near[:5] = False  # envs without detections step down to 0
    a, b = rng.uniform(0.5, 1.5, R), rng.uniform(0.0, 0.6, R)
    scales, rates, following = formation_schedule(count, near, L, a, b, T)
    c = count.copy()
    expect = [a * (1 - b * np.clip(c, 0, L) / L)]
    for j in range(H + 1):
        c = np.where(near[:, j], np.minimum(c + 1, L), np.maximum(c - 1, 0)).astype(int)
        if j == 0:
            np.testing.assert_array_equal(following, c)
        expect.append(a * (1 - b * np.clip(c, 0, L) / L))
    expect = np.stack(expect, axis=1)  # (R, H + 2)
    np.testing.assert_array_equal(scales, expect[:, :-1])
    np.testing.assert_allclose(rates, np.diff(expect, axis=1) / T, rtol=1e-15)
    assert (scales[:5, -1] == a[:5] * (1 - b[:5] * np.clip(count[:5] - H, 0, None) / L[:5])).all()


@pytest.mark.filterwarnings("ignore:initial state adjusted")
def test_deferred_preview_fields_equal_the_eager_references(monkeypatch):
    """The compiled path defers the preview's sigma, acc, dpos_dsigma and phi; read, they equal
    the numpy path's (baseline evaluated, then the node formulas), before and after pickling."""
    import pickle

    import nmm_envs
    from nmm_envs.task.outcome import Deferred

    env = nmm_envs.make_env("example_a", num_envs=4)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(rng.uniform(-1, 1, (4, 3, 4)))
    task = env.core.task
    made, *_ = task._references(slice(None))  # compiled baselines: the unbuilt references
    lazy = made.build()
    clone = pickle.loads(pickle.dumps(lazy))
    monkeypatch.setattr(task.baselines, "compiled", lambda rows=slice(None): None)
    eager, *_ = task._references(slice(None))
    for name in ("ee_preview", "base_preview"):
        a, b, c = getattr(lazy, name), getattr(eager, name), getattr(clone, name)
        assert type(object.__getattribute__(a, "acc")) is Deferred  # nothing computed yet
        for f in ("sigma", "pos", "vel", "acc", "dpos_dsigma", "phi"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=1e-12,
                                       err_msg=f"{name}.{f}")
            np.testing.assert_array_equal(getattr(c, f), getattr(a, f))
        assert type(object.__getattribute__(a, "acc")) is np.ndarray  # kept once computed
    one = lazy.env(2)  # a single env's view reads every field
    np.testing.assert_array_equal(one.ee_preview.acc, lazy.ee_preview.acc[2])
    env.close()


def test_accumulate_adds_a_step_to_the_episode_sums():
    from nmm_envs.task.score_kernel import ACC_COUNTS, ACC_TERMS, accumulate

    rng = np.random.default_rng(8)
    B = 7
    env = rng.uniform(0, 2, (len(ENV_TERMS), B))
    env[ENV_TERMS.index("colliding")] = rng.integers(0, 3, B)
    env[ENV_TERMS.index("peak_force"), 2] = np.nan  # a blown-up step stays visible
    denom, u_max = np.maximum(2.0 * rng.integers(0, 4, B), 1.0), rng.uniform(0.5, 2, B)
    substeps = rng.integers(0, 5, B)
    acc = rng.uniform(0, 1, (len(ACC_TERMS), B))
    counts = rng.integers(0, 9, (len(ACC_COUNTS), B))
    before_acc, before_counts = acc.copy(), counts.copy()
    accumulate(env, denom, u_max, substeps, acc, counts)
    e, a = dict(zip(ENV_TERMS, env, strict=True)), dict(zip(ACC_TERMS, before_acc, strict=True))
    want = {"ee_err": a["ee_err"] + e["mean_sq_ee"], "base_err": a["base_err"] + e["mean_sq_base"],
            "ee_vel_err": a["ee_vel_err"] + e["mean_sq_ee_vel"],
            "base_vel_err": a["base_vel_err"] + e["mean_sq_base_vel"],
            "sync_err": a["sync_err"] + e["sync_sq"] / denom,
            "formation_err": a["formation_err"] + e["gap_sq"] / denom,
            "saturation": a["saturation"] + e["saturation"],
            "peak_force": np.maximum(a["peak_force"], e["peak_force"]),
            "peak_grasp": np.maximum(a["peak_grasp"], e["peak_grasp"]),
            "peak_u": np.maximum(a["peak_u"], e["peak_u"] * u_max)}
    np.testing.assert_array_equal(acc, np.stack([want[k] for k in ACC_TERMS]))
    assert np.isnan(acc[ACC_TERMS.index("peak_force"), 2])
    np.testing.assert_array_equal(counts, before_counts + np.stack(
        [np.ones(B, int), e["colliding"] > 0, substeps]))


def _assert_same(a, b, path="") -> None:
    """Equal nested dicts/tuples of arrays and scalars (bitwise for floats, nan == nan)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{path}[{i}]")
    else:
        np.testing.assert_array_equal(a, b, err_msg=path)


@pytest.mark.filterwarnings("ignore:initial state adjusted")
@pytest.mark.parametrize("family", ["example_a", "example_b", "procedural"])
def test_partial_resets_keep_unbuilt_references_equal_to_built_ones(family):
    """Envs reset while the others go on: references left unbuilt across the reset (their
    arrays spliced, the deferred preview pass's inputs taken from the task after it) equal the
    ones built before the reset and spliced, in every field, and so do the observations."""
    import nmm_envs

    envs = [nmm_envs.make_env(family, num_envs=4, init_noise=0.02) for _ in range(2)]
    for env in envs:
        env.reset(seed=3)
    rng = np.random.default_rng(5)
    for k, rows in enumerate([[1, 3], [0], [2, 3], [1]]):
        for _ in range(110 if k == 0 else 3 + k):  # ExampleB's formation shrinks by 110
            a = rng.uniform(-1, 1, (4, envs[0].core.n, 4)) * (k > 0)
            _assert_same(*(env.step(a) for env in envs))
            assert envs[1].core.task.references is not None  # built at every step
        held = envs[1].core.task.references  # handed out before the reset: never changes
        kept = {(part, f): getattr(getattr(held, part), f).copy()
                for part in ("ee", "base", "ee_preview", "base_preview") for f in ("pos", "vel")}
        for env in envs:
            env.core.reset_envs(rows)
            if k % 2:  # a second reset before the next step: spliced again
                env.core.reset_envs(rows[:1])
        assert envs[0].core.task._refs is None  # unbuilt across the reset
        assert envs[1].core.task._pending is None  # built, then spliced
        _assert_same(*(env.core.observe() for env in envs))
        # what the unbuilt ones become when read (built here as a copy: they stay unbuilt)
        ref0, ref1 = envs[0].core.task._pending.build(), envs[1].core.task.references
        for part in ("ee", "base", "ee_preview", "base_preview"):
            for f in ("sigma", "pos", "vel", "acc", "dpos_dsigma", "phi"):
                np.testing.assert_array_equal(getattr(getattr(ref0, part), f),
                                              getattr(getattr(ref1, part), f),
                                              err_msg=f"{k} {part}.{f}")
        np.testing.assert_array_equal(ref0.scale, ref1.scale)
        np.testing.assert_array_equal(ref0.sigma_ee, ref1.sigma_ee)
        for (part, f), v in kept.items():
            np.testing.assert_array_equal(getattr(getattr(held, part), f), v)
    for env in envs:
        env.close()


@pytest.mark.filterwarnings("ignore:initial state adjusted")
@pytest.mark.parametrize("family", ["example_a", "example_b"])
def test_an_env_restarted_alone_starts_with_a_fresh_batchs_references(family):
    """The start references of one env restarted alone are kept for its scenario and read
    again at its next restarts (and other envs'): every field of the restarted env's
    references and observation equals a fresh batch's at its start, bitwise; the references
    handed out before a restart do not change."""
    import nmm_envs

    env = nmm_envs.make_env(family, num_envs=4)
    fresh = nmm_envs.make_env(family, num_envs=1)
    start_obs = fresh.reset(seed=0)[0][0]
    start = fresh.core.task.references
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    parts, names = ("ee", "base", "ee_preview", "base_preview"), (
        "sigma", "pos", "vel", "acc", "dpos_dsigma", "phi")
    for k, b in enumerate([2, 2, 0, 3]):
        for _ in range(30):
            env.step(rng.uniform(-1, 1, (4, env.n_agents, 4)))
        held = env.core.task.references
        kept = {(p, f): getattr(getattr(held, p), f).copy() for p in parts for f in names}
        obs = env.core.restart([b])
        assert env.core.task._start is not None  # (kept from the first restart on)
        got = env.core.task.references
        for p in parts:
            for f in names:
                np.testing.assert_array_equal(getattr(getattr(got, p), f)[b],
                                              getattr(getattr(start, p), f)[0],
                                              err_msg=f"restart {k}: {p}.{f}")
        np.testing.assert_array_equal(got.scale[b], start.scale[0])
        np.testing.assert_array_equal(obs[b], start_obs)
        for (p, f), v in kept.items():
            np.testing.assert_array_equal(getattr(getattr(held, p), f), v)
    env.close()
    fresh.close()


@pytest.mark.filterwarnings("ignore:initial state adjusted")
@pytest.mark.parametrize("family", ["example_a", "example_b", "procedural"])
def test_one_call_task_step_equals_the_step_kernel_by_kernel(family):
    """The task's step as one compiled call (``step_kernel.compiled_step``, the path of every
    shipped scenario) gives exactly what its kernels give called one by one: observations,
    rewards, episode ends, infos, references and episode sums, across auto-resets (envs
    starting again while the others go on), with and without obstacle detections."""
    import nmm_envs

    envs = [nmm_envs.make_env(family, num_envs=4, max_cycles=40, init_noise=0.02)
            for _ in range(2)]
    task = envs[1].core.task
    used = []
    task._advance_compiled = lambda compiled, *a: used.append(1) or task._advance_by_kernel(*a)
    first = [env.reset(seed=7) for env in envs]
    _assert_same(*first)
    rng = np.random.default_rng(2)
    for _ in range(100):
        a = rng.uniform(-1.3, 1.3, (4, envs[0].core.n, 4))
        _assert_same(*(env.step(a) for env in envs))
    assert len(used) == 100  # the second batch took the kernel-by-kernel path at every step
    if family != "example_a":  # obstacles: the detections ran before the compiled call
        assert envs[0].core.task.obstacles.valid.any()
    ref0, ref1 = (env.core.task.references for env in envs)
    for part in ("ee", "base", "ee_preview", "base_preview"):
        for f in ("sigma", "pos", "vel", "acc", "dpos_dsigma", "phi"):
            np.testing.assert_array_equal(getattr(getattr(ref0, part), f),
                                          getattr(getattr(ref1, part), f), err_msg=part + f)
    t0, t1 = (env.core.task for env in envs)
    np.testing.assert_array_equal(t0._acc_rows, t1._acc_rows)
    np.testing.assert_array_equal(t0._count_rows, t1._count_rows)
    # the observation from the references' arrays equals the one from the references
    core = envs[0].core  # a clock whose time_left is 1, 2/3, 1/3 and 0
    args = (core.task.obstacles, core.task.adjacency,
            (np.arange(4), 0.5, np.full(4, 1.5)))
    built = core.layout.build(core.state, core.task.references, *args)
    np.testing.assert_array_equal(built,
                                  core.layout.build_served(core.state, core.task.served(), *args))
    left = core.layout.unpack(built)["time_left"][..., 0]  # (B, n)
    np.testing.assert_allclose(left, np.repeat([[1.0], [2 / 3], [1 / 3], [0.0]], core.n, 1),
                               atol=1e-7)
    for env in envs:
        env.close()
