"""Tests of the task layer: baselines, virtual structure, formation transform, sigma update."""

from __future__ import annotations

import numpy as np
import pytest

from nmm_envs.task import (
    Boxes,
    FormationTransform,
    FunctionBaseline,
    PathParameterUpdate,
    PiecewiseLinearBaseline,
    PolylineBaseline,
    VirtualStructure,
    as_scale_matrix,
    detect_obstacles,
    example_a_baseline,
    example_b_baseline,
    predict_detections,
    reference_nodes,
    update_path_parameter,
)

S3 = np.sqrt(3.0)
EE_A = np.array([[1 / (2 * S3), 0.5], [-1 / S3, 0.0], [1 / (2 * S3), -0.5]])
BASE_B = np.array([[0.29, 1.2], [0.32, 0.3], [0.29, -0.6]])


def random_polyline(seed: int = 3) -> PolylineBaseline:
    rng = np.random.default_rng(seed)
    steps = rng.uniform(2.0, 5.0, 6)
    turns = rng.uniform(-1.8, 1.8, 6)
    head = np.cumsum(turns)
    verts = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(steps[:, None] * np.c_[np.cos(head), np.sin(head)], axis=0)]
    )
    return PolylineBaseline(verts, speed=0.5, blend_length=1.5)


BASELINES = {
    "A": (example_a_baseline(), np.linspace(0.0, 100.0, 101)),
    "B": (example_b_baseline(), np.concatenate([np.linspace(0, 150, 61), np.linspace(26, 44, 73)])),
    "poly": (random_polyline(), None),
}


def _sigmas(name):
    base, s = BASELINES[name]
    return base, (np.linspace(base.sigma_start - 1, base.sigma_end + 1, 400) if s is None else s)


def _fd(f, s, h):
    return (f(s + h) - f(s - h)) / (2 * h)


@pytest.mark.parametrize("name", list(BASELINES))
def test_baseline_derivatives_match_finite_differences(name):
    base, s = _sigmas(name)
    h = 1e-5
    for f, df in ((base.position, base.d1), (base.d1, base.d2), (base.d2, base.d3)):
        scale = np.max(np.abs(df(s))) + 1e-12
        assert np.max(np.abs(_fd(f, s, h) - df(s))) < 1e-5 * scale + 1e-9
    st = base.evaluate(s)
    assert np.allclose(_fd(lambda x: base.evaluate(x).phi, s, h), st.dphi, atol=1e-6)
    assert np.allclose(_fd(lambda x: base.evaluate(x).dphi, s, h), st.ddphi, atol=1e-6)
    # phi is the direction of the tangent
    assert np.allclose(np.c_[np.cos(st.phi), np.sin(st.phi)] * np.linalg.norm(st.d1, axis=-1,
                       keepdims=True), st.d1, atol=1e-12)


@pytest.mark.parametrize("name", ["B", "poly"])
def test_piecewise_continuity_through_corners(name):
    base, _ = _sigmas(name)
    corners = base.knots[1:-1]
    w = base.blend_widths
    eps = 1e-9
    probe = np.concatenate([corners, corners - w / 2, corners + w / 2])
    vs = VirtualStructure(base, [[0.0, 1.5], [0.0, -1.5], [1.0, 0.0]])
    lo, hi = vs.nodes(probe[:, None] - eps), vs.nodes(probe[:, None] + eps)
    assert np.max(np.abs(lo.pos - hi.pos)) < 1e-7
    assert np.max(np.abs(lo.vel - hi.vel)) < 1e-6
    assert np.max(np.abs(lo.acc - hi.acc)) < 1e-5
    assert np.max(np.abs(lo.phi - hi.phi)) < 1e-7
    # dense sampling: no jumps in the tangent angle or node velocities
    s = np.linspace(base.sigma_start, base.sigma_end, 20001)
    st = vs.nodes(s[:, None])
    ds = s[1] - s[0]
    dphi_max = np.max(np.abs(base.evaluate(s).dphi))
    assert np.max(np.abs(np.diff(st.phi[:, 0]))) <= dphi_max * ds * 1.01 + 1e-12
    acc_max = np.max(np.linalg.norm(st.acc, axis=-1))
    assert np.max(np.linalg.norm(np.diff(st.vel, axis=0), axis=-1)) <= acc_max * ds * 1.01 + 1e-12
    # outside the windows the path is exactly the raw polyline
    verts = base.vertices
    mid = 0.5 * (base.knots[:-1] + base.knots[1:])
    assert np.allclose(base.position(base.knots[[0, -1]]), verts[[0, -1]], atol=1e-12)
    assert np.allclose(base.position(mid), 0.5 * (verts[:-1] + verts[1:]), atol=1e-12)


def test_example_b_is_the_paper_parameterisation():
    base = example_b_baseline()
    s = np.array([0.0, 10.0, 25.0, 35.0, 45.0, 100.0, 150.0])
    expected = np.array([[0.2 * x + 0.2, 0.1 if x < 30 else (0.07 * (x - 30) + 0.1 if x < 40
                                                              else 0.8)] for x in s])
    assert np.allclose(base.position(s), expected, atol=1e-12)
    assert np.allclose(base.d1(np.linspace(0, 150, 301))[:, 0], 0.2)  # x always advances 0.2


def test_polyline_is_arc_length_parameterised():
    base = PolylineBaseline([[0, 0], [4, 0], [4, 3]], speed=0.5, blend_length=1.0)
    assert np.allclose(base.knots, [0.0, 8.0, 14.0])
    st = base.evaluate(np.array([1.0, 5.0, 10.0, 13.0]))
    assert np.allclose(np.linalg.norm(st.d1, axis=-1), 0.5)
    assert base.length == pytest.approx(7.0, abs=0.2) and base.length < 7.0


@pytest.mark.parametrize("base", [example_a_baseline(), example_b_baseline()])
def test_rigid_formation_at_equal_sigmas(base):
    vs = VirtualStructure(base, EE_A)
    s = np.linspace(0.0, 100.0, 500)
    s = np.concatenate([s, np.linspace(25.0, 45.0, 100)])
    p = vs.positions(np.repeat(s[:, None], 3, axis=1))
    d_nodes = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
    d_offs = np.linalg.norm(EE_A[:, None] - EE_A[None, :], axis=-1)
    assert np.max(np.abs(d_nodes - d_offs)) < 1e-9
    # the formation is l_i rotated by phi_r about X_r0
    phi = base.evaluate(s).phi
    rel = p - base.position(s)[:, None, :]
    local = np.einsum("kji,knj->kni", np.stack(
        [np.stack([np.cos(phi), -np.sin(phi)], -1), np.stack([np.sin(phi), np.cos(phi)], -1)],
        -2), rel)
    assert np.max(np.abs(local - EE_A)) < 1e-9


@pytest.mark.parametrize("name", ["A", "B", "poly"])
def test_reference_velocity_and_acceleration_match_finite_differences(name):
    base, _ = _sigmas(name)
    t0 = base.sigma_start + 1.0
    # sigma_i(t) per agent, non-uniform rates; Y(t) smooth, anisotropic
    c = np.array([0.0, 0.3, -0.2])

    def traj(t):
        sig = t0 + c + 0.9 * t + 0.05 * np.sin(t)
        sd = 0.9 + 0.05 * np.cos(t) + 0 * c
        sdd = -0.05 * np.sin(t) + 0 * c
        y = np.diag([1.0 - 0.02 * t + 0.01 * np.sin(t), 0.9 + 0.05 * np.cos(t)])
        yd = np.diag([-0.02 + 0.01 * np.cos(t), -0.05 * np.sin(t)])
        ydd = np.diag([-0.01 * np.sin(t), -0.05 * np.cos(t)])
        return reference_nodes(base, BASE_B, sig, sd, y, yd, ydd, sdd)

    h = 1e-4
    span = min(base.sigma_end - base.sigma_start - 3.0, 60.0)
    for t in np.linspace(0.0, span, 150):
        r, rp, rm = traj(t), traj(t + h), traj(t - h)
        assert np.allclose((rp.pos - rm.pos) / (2 * h), r.vel, atol=2e-7)
        assert np.allclose((rp.vel - rm.vel) / (2 * h), r.acc, atol=2e-6)


def test_preview_matches_nodes_and_schedule():
    vs = VirtualStructure(example_b_baseline(), BASE_B)
    ft = FormationTransform(1.0, 0.1, 10, count=3)
    sigma, T, H = np.array([20.0, 20.5, 19.8]), 0.1, 6
    near = np.array([True, True, False, False, False, True, True])
    counts, scales, rates = ft.schedule(near, T)
    assert list(counts) == [3, 4, 5, 4, 3, 2, 3, 4] and ft.count == 3
    pv = vs.preview(sigma, T, H, scales[1:H + 1], rates[1:H + 1])
    assert pv.pos.shape == (H, 3, 2) and pv.vel.shape == (H, 3, 2)
    for j in range(H):
        ref = vs.nodes(sigma + (j + 1) * T, scale=scales[j + 1], scale_rate=rates[j + 1])
        assert np.allclose(pv.pos[j], ref.pos) and np.allclose(pv.vel[j], ref.vel)
    # stepping the state machine reproduces the schedule
    for j, flag in enumerate(near):
        assert np.allclose(ft.rate(flag, T), rates[j])
        assert ft.step(flag) == counts[j + 1]


def test_formation_transform_example_b():
    ft = FormationTransform(a=1.0, b=0.1, L=10)
    assert np.array_equal(ft.scale, np.eye(2))
    for _ in range(10):
        assert ft.scale[0, 0] > 0.9
        ft.step(True)
    assert ft.scale[0, 0] == 0.9 and ft.scale[1, 1] == 0.9 and ft.scale[0, 1] == 0.0
    for _ in range(25):
        ft.step(True)
        assert ft.scale[0, 0] == 0.9
        assert np.array_equal(ft.rate(True, 0.1), np.zeros((2, 2)))
    assert ft.rate(False, 0.1)[0, 0] == pytest.approx(0.01 / 0.1)
    for _ in range(9):
        ft.step(False)
        assert 0.9 < ft.scale[0, 0] < 1.0
    ft.step(False)
    assert ft.scale[0, 0] == 1.0 and ft.count == 0
    ft.step(False)
    assert ft.count == 0
    ft.reset(5)
    assert ft.scale[0, 0] == pytest.approx(0.95)
    ft.reset()
    assert ft.count == 0
    aniso = FormationTransform(a=(1.0, 0.8), b=0.5, L=4, count=4)
    assert np.allclose(aniso.scale, np.diag([0.5, 0.4])) and np.allclose(aniso.base_scale,
                                                                         np.diag([1.0, 0.8]))


def test_path_parameter_update_signs_and_bounds():
    law = PathParameterUpdate(T=0.1, v_s=1.0, gamma=0.5, w_pos=1.0, w_vel=0.5)
    phi = np.full(4, 0.7)
    t = np.array([np.cos(0.7), np.sin(0.7)])
    node = np.zeros((4, 2))
    robot = np.array([-0.05 * t, 0.05 * t, -5.0 * t, 5.0 * t])  # ahead, behind, far ahead/behind
    dl = law.error(node, np.zeros((4, 2)), robot, np.zeros((4, 2)))
    inc, clipped = law.increment(dl, phi)
    assert inc[0] < 0.1 < inc[1]
    assert inc[0] == pytest.approx(0.1 - 0.5 * 0.05) and inc[1] == pytest.approx(0.1 + 0.025)
    assert inc[2] == 0.0 and inc[3] == pytest.approx(0.2) and list(clipped) == [0, 0, 1, 1]
    nxt = law.step(np.ones(4), dl, phi)
    assert np.all(nxt >= 1.0) and np.allclose(nxt, 1.0 + inc)
    # a lateral error (normal to the tangent) does not change the rate
    lat = law.error(node[:1], np.zeros((1, 2)), [[-t[1], t[0]]], np.zeros((1, 2)))
    assert law.increment(lat, phi[:1])[0][0] == pytest.approx(0.1)
    # velocity error: node faster along the tangent than its robot -> slowed
    dv = law.error(node[:1], [0.1 * t], node[:1], np.zeros((1, 2)))
    assert law.increment(dv, phi[:1])[0][0] == pytest.approx(0.1 - 0.5 * 0.5 * 0.1)
    # the exposed gradient is the linear part
    g = law.gradient(phi[:2])
    assert np.allclose(0.1 + np.sum(g * dl[:2], axis=-1), inc[:2])
    assert np.allclose(update_path_parameter(np.ones(4), dl, phi, law), nxt)
    # per-agent gains
    assert law.increment(dl[:2], phi[:2], gamma=np.array([0.0, 1.0]))[0] == pytest.approx(
        [0.1, 0.15])


def test_boxes_signed_distance_and_overlap():
    boxes = Boxes([[0.0, 0.0], [5.0, 1.0]], [[1.0, 0.5], [0.5, 0.5]], [np.pi / 6, 0.0])
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    ex, ey = np.array([c, s]), np.array([-s, c])
    pts = np.array([ex * 2.0, ey * 0.75, ex * 1.0 + ey * 0.5 + (ex + ey) * 0.3, [0.0, 0.0],
                    ex * 0.9])
    d = boxes.signed_distance(pts)[:, 0]
    assert np.allclose(d, [1.0, 0.25, 0.3 * np.sqrt(2), -0.5, -0.1])
    # brute force against sampled boundary points, outside
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, (200, 2))
    corners = boxes.corners()[0]
    edges = [np.linspace(corners[i], corners[(i + 1) % 4], 4001) for i in range(4)]
    bnd = np.concatenate(edges)
    brute = np.min(np.linalg.norm(q[:, None] - bnd[None], axis=-1), axis=1)
    sd = boxes.signed_distance(q)[:, 0]
    assert np.allclose(np.abs(sd), brute, atol=2e-3)
    assert boxes.signed_distance(np.zeros((2, 3, 2))).shape == (2, 3, 2)
    ov = boxes.disc_overlaps(np.array([[5.0, 2.0], [5.0, 2.0]]), np.array([0.49, 0.51]))
    assert list(ov[:, 1]) == [False, True]
    assert Boxes.empty().signed_distance(np.zeros((4, 2))).shape == (4, 0)


def test_detection_near_and_far():
    vs = VirtualStructure(example_b_baseline(), BASE_B)
    # top base node at sigma 0: about (0.49, 1.3)
    near_box = Boxes([[0.49, 1.9]], [[0.3, 0.2]])
    far_box = Boxes([[20.0, 6.0]], [[0.3, 0.2]])
    sigma = np.zeros(3)
    assert detect_obstacles(vs, sigma, near_box, 0.5)
    assert not detect_obstacles(vs, sigma, near_box, 0.3)
    assert not detect_obstacles(vs, sigma, far_box, 0.5)
    assert not detect_obstacles(vs, sigma, Boxes.empty(), 0.5)
    ahead = Boxes([[0.2 * 12 + 0.2 + 0.29, 1.9]], [[0.3, 0.2]])  # reached at sigma ~ 12
    assert not detect_obstacles(vs, sigma, ahead, 0.5)
    assert detect_obstacles(vs, sigma, ahead, 0.5, T=0.1, lookahead_steps=130)
    # the top node (y = 1.3) is within 0.55 m of the box for x in [2.21, 3.57]: sigma 8.6-15.4
    flags = predict_detections(vs, np.full(3, 5.0), ahead, 0.55, T=1.0, horizon=13)
    assert list(np.flatnonzero(flags)) == [4, 5, 6, 7, 8, 9, 10]
    flags = predict_detections(vs, np.full(3, 5.0), ahead, 0.55, T=1.0, horizon=13,
                               lookahead_steps=2)
    assert list(np.flatnonzero(flags)) == [2, 3, 4, 5, 6, 7, 8, 9, 10]


def test_bad_input_raises():
    base = example_a_baseline()
    with pytest.raises(ValueError, match="finite"):
        base.evaluate(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="finite"):
        reference_nodes(base, EE_A, [0.0, np.inf, 1.0])
    with pytest.raises(ValueError, match="offsets"):
        reference_nodes(base, np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="offsets"):
        VirtualStructure(base, [1.0, 2.0])
    with pytest.raises(ValueError, match="sigma must have shape"):
        reference_nodes(base, EE_A, np.zeros(4))
    with pytest.raises(ValueError, match="count"):
        FormationTransform(1.0, 0.1, 10, count=11)
    with pytest.raises(ValueError, match="L"):
        FormationTransform(1.0, 0.1, 0)
    with pytest.raises(ValueError, match="L"):
        FormationTransform(1.0, 0.1, -3)
    for b in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="b must"):
            FormationTransform(1.0, b, 10)
    with pytest.raises(ValueError, match="K >= 2"):
        PolylineBaseline([[0.0, 0.0]], speed=1.0)
    with pytest.raises(ValueError, match="repeated"):
        PolylineBaseline([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 1.0]], speed=1.0)
    with pytest.raises(ValueError, match="repeated"):
        PiecewiseLinearBaseline([0, 1, 2], [[0, 0], [1, 0], [1, 0]])
    with pytest.raises(ValueError, match="increasing"):
        PiecewiseLinearBaseline([0, 2, 1], [[0, 0], [1, 0], [2, 0]])
    with pytest.raises(ValueError, match="turns"):
        PolylineBaseline([[0, 0], [1, 0], [0, 0.01]], speed=1.0)
    with pytest.raises(ValueError, match="speed"):
        PolylineBaseline([[0, 0], [1, 0]], speed=0.0)
    with pytest.raises(ValueError, match="half extents"):
        Boxes([[0.0, 0.0]], [[0.0, 1.0]])
    with pytest.raises(ValueError, match="dl"):
        PathParameterUpdate().increment(np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="min_rate"):
        PathParameterUpdate(min_rate=-0.1)
    with pytest.raises(ValueError, match="callable"):
        FunctionBaseline(1.0, 2.0, 3.0)


def test_scale_matrix_forms():
    assert np.array_equal(as_scale_matrix(0.5), 0.5 * np.eye(2))
    assert np.array_equal(as_scale_matrix([1.0, 2.0]), np.diag([1.0, 2.0]))
    assert as_scale_matrix(np.ones(5)).shape == (5, 2, 2)
    assert as_scale_matrix(np.ones((5, 2, 2))).shape == (5, 2, 2)


def test_served_reference_velocity_is_the_derivative_of_the_served_position():
    """Eq. 27 active (Example B) and the robots lagging (zero commands): the velocity served
    with each node agrees with the central difference of its served positions to the
    discretisation error (the positions' second difference), while eq. 27 moves sigma well
    away from its nominal rate."""
    import warnings

    from nmm_envs.envs.coop_transport import CoopTransportEnv
    from nmm_envs.task.virtual_structure import VirtualStructure

    env = CoopTransportEnv("example_b", backend="ideal", action_format="flat", max_cycles=300)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=0)
    T, sc = env.scenario.control_period, env.scenario
    pos, vel, sig = [], [], []
    zero = {a: np.zeros(4, np.float32) for a in env.possible_agents}
    for _ in range(120):
        refs = env.task.references
        pos.append(np.stack([refs.ee.pos, refs.base.pos]))
        vel.append(np.stack([refs.ee.vel, refs.base.vel]))
        sig.append(np.stack([refs.sigma_ee, refs.sigma_base]))
        env.step(zero)
    pos, vel, sig = map(np.array, (pos, vel, sig))  # (K, 2, n, 2), ..., (K, 2, n)
    central = (pos[2:] - pos[:-2]) / (2 * T)
    second = np.linalg.norm(pos[2:] - 2 * pos[1:-1] + pos[:-2], axis=-1) / (2 * T)
    err = np.linalg.norm(central - vel[1:-1], axis=-1)
    assert np.all(err <= second + 2e-4), float((err - second).max())
    rate = np.diff(sig, axis=0) / T
    assert np.abs(rate - sc.v_s).max() > 0.5 * sc.v_s  # the correction is active
    # the nominal rate's velocity (what was served before) misses the positions' derivative
    nominal = VirtualStructure(sc.baseline, sc.ee_offsets, sc.v_s).nodes(sig[1:-1, 0]).vel
    miss = np.linalg.norm(central[:, 0] - nominal, axis=-1)
    assert np.median(miss) > 10 * np.median(err[:, 0])
    env.close()


@pytest.mark.parametrize("lead", [(), (1,), (3, 4)])
@pytest.mark.parametrize("zero_rates", [False, True])
def test_node_kernel_equals_the_eq23_formulas(lead, zero_rates):
    from nmm_envs.task.node_kernel import node_formulas

    rng = np.random.default_rng(len(lead) + 7 * zero_rates)
    phi, p1, p2, sd, sdd = (rng.normal(size=lead) for _ in range(5))
    pos, d1, d2, yl, ydl, yddl = (rng.normal(size=lead + (2,)) for _ in range(6))
    if zero_rates:
        ydl, yddl, sdd = 0.0 * ydl, 0.0, 0.0
    R = np.stack([np.stack([np.cos(phi), -np.sin(phi)], -1),
                  np.stack([np.sin(phi), np.cos(phi)], -1)], -2)
    S = np.array([[0.0, -1.0], [1.0, 0.0]])
    q, qd, qdd = (np.einsum("...ij,...j->...i", R, np.broadcast_to(y, lead + (2,)))
                  for y in (yl, ydl, yddl))
    perp = lambda v: v @ S.T  # noqa: E731
    g = d1 + p1[..., None] * perp(q)
    vel = g * sd[..., None] + qd
    acc = ((d2 + p2[..., None] * perp(q) - p1[..., None] ** 2 * q) * sd[..., None] ** 2
           + g * np.asarray(sdd)[..., None] + qdd + 2 * p1[..., None] * sd[..., None] * perp(qd))
    out = node_formulas(phi, p1, p2, pos, d1, d2, yl, ydl, yddl, sd, sdd)
    for got, want in zip(out, (pos + q, vel, acc, g), strict=True):
        assert got.shape == lead + (2,)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
