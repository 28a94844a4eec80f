"""Tests of the batched GPNN QP solver (policies/gpnn.py) against DAQP and quadprog."""

from __future__ import annotations

import numpy as np
import pytest

from policies.gpnn import GPNNConfig, GPNNResult, GPNNSolver, kkt_residual
from policies.qp_samples import mpc_data, mpc_structure

daqp = pytest.importorskip("daqp")
quadprog = pytest.importorskip("quadprog")

U_TOL = 1e-6  # agreement with the reference solvers
KKT_TOL = 1e-8


# --------------------------------------------------------------------------------------------
# problem generators and reference solutions
# --------------------------------------------------------------------------------------------


def random_qp(rng, nu, mc, active_bias=1.0):
    """Strictly convex QP with a mix of active and inactive rows (box + general rows)."""
    M = rng.standard_normal((nu, nu))
    B = M @ M.T + 0.1 * np.eye(nu)
    c = active_bias * rng.standard_normal(nu) * 3.0
    A = np.vstack([np.eye(nu), rng.standard_normal((mc - nu, nu))])
    mid = rng.standard_normal(mc) * 0.2
    half = rng.uniform(0.3, 2.0, mc)
    return B, c, A, mid - half, mid + half


def daqp_ref(B, c, A, l, h):
    """DAQP solution ``(u, y, exitflag)``; DAQP's multipliers are ``-y`` in our convention."""
    sense = np.zeros(A.shape[0], dtype=np.int32)
    x, _, flag, info = daqp.solve(B, c, A, h, l, sense)
    return np.asarray(x), -np.asarray(info["lam"]), flag


def quadprog_ref(B, c, A, l, h):
    """quadprog solution; rows with ``l == h`` are passed as equalities."""
    eq = l == h
    fl, fh = np.isfinite(l) & ~eq, np.isfinite(h) & ~eq
    C = np.vstack([A[eq], A[fl], -A[fh]]).T
    b = np.concatenate([l[eq], l[fl], -h[fh]])
    return quadprog.solve_qp(B, -c, C, b, int(eq.sum()))[0]


def feasible_mpc_problems(rng, N, M, count, x_scale=None):
    """``count`` feasible QPs of one MPC structure; by default the initial error scale varies
    so that some QPs have active input or state bounds and some have none."""
    s = mpc_structure(rng, N, M)
    out = []
    while len(out) < count:
        scale = rng.choice([0.2, 1.0, 2.0]) if x_scale is None else x_scale
        c, l, h = mpc_data(s, rng.standard_normal(4) * scale)
        u, y, flag = daqp_ref(s["B"], c, s["A"], l, h)
        if flag == 1:
            out.append((c, l, h, u, y))
    return s, out


def assert_solution(B, c, A, l, h, res, u_ref):
    assert res.status == "solved", res.status
    assert np.abs(res.u - u_ref).max() < U_TOL
    assert kkt_residual(B, c, A, l, h, res.u, res.y).max < KKT_TOL
    assert res.residual <= 1e-9


# --------------------------------------------------------------------------------------------
# accuracy
# --------------------------------------------------------------------------------------------


def test_random_qps_match_daqp_with_active_and_inactive_rows():
    rng = np.random.default_rng(0)
    solver = GPNNSolver()
    n_active = n_inactive = 0
    for _ in range(60):
        nu = int(rng.integers(2, 8))
        mc = nu + int(rng.integers(1, 12))
        B, c, A, l, h = random_qp(rng, nu, mc)
        u_ref, y_ref, flag = daqp_ref(B, c, A, l, h)
        assert flag == 1
        res = solver.solve(B, c, A, l, h)
        assert_solution(B, c, A, l, h, res, u_ref)
        active = np.abs(y_ref) > 1e-9
        n_active += int(active.sum())
        n_inactive += int((~active).sum())
        # the multipliers agree where the active set is unique (DAQP: lam = -y)
        assert np.sign(res.y[active]).tolist() == np.sign(y_ref[active]).tolist()
    assert n_active > 50 and n_inactive > 200


@pytest.mark.parametrize("N", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("M", [3, 6, 10])
def test_mpc_shaped_qps_match_daqp(N, M):
    rng = np.random.default_rng(100 * N + M)
    s, probs = feasible_mpc_problems(rng, N, M, 8)
    prepared = GPNNSolver().prepare(s["B"], s["A"])
    assert (prepared.nu, prepared.mc) == (2 * N, 2 * N + 4 * M)
    n_active = 0
    for c, l, h, u_ref, y_ref in probs:
        res = prepared.solve(c, l, h)
        assert_solution(s["B"], c, s["A"], l, h, res, u_ref)
        n_active += int((np.abs(y_ref) > 1e-9).sum())
    assert n_active > 0  # the set exercises active constraints


def test_one_sided_and_equality_rows_match_quadprog():
    rng = np.random.default_rng(1)
    solver = GPNNSolver()
    n_solved = 0
    while n_solved < 20:
        nu, mc = 4, 9
        B, c, A, l, h = random_qp(rng, nu, mc)
        l[[5, 6]] = -np.inf
        h[[7]] = np.inf
        l[8] = h[8] = 0.3 * rng.standard_normal()  # an equality row
        res = solver.solve(B, c, A, l, h)
        try:
            u_ref = quadprog_ref(B, c, A, l, h)
        except ValueError:  # "constraints are inconsistent"
            assert res.status in ("infeasible", "max_iter")
            continue
        n_solved += 1
        assert res.status == "solved"
        assert np.abs(res.u - u_ref).max() < U_TOL
        assert kkt_residual(B, c, A, l, h, res.u, res.y).max < KKT_TOL
        assert abs(A[8] @ res.u - l[8]) < 1e-8


@pytest.mark.parametrize(
    "kwargs", [dict(implicit=False), dict(implicit=False, direction="gpnn"), dict(relaxation=1.0)]
)
def test_pure_projection_contraction_integration_converges(kwargs):
    rng = np.random.default_rng(2)
    solver = GPNNSolver(tol=1e-10, max_iter=50_000, **kwargs)
    s, probs = feasible_mpc_problems(rng, 2, 5, 5)
    for c, l, h, u_ref, _ in probs:
        res = solver.solve(s["B"], c, s["A"], l, h)
        assert res.status == "solved"
        assert np.abs(res.u - u_ref).max() < U_TOL
        assert kkt_residual(s["B"], c, s["A"], l, h, res.u, res.y).max < 1e-6


def test_unconstrained_optimum_needs_no_iteration():
    B = np.diag([2.0, 4.0])
    c = np.array([-2.0, 4.0])  # optimum (1, -1), inside the box
    res = GPNNSolver().solve(B, c, np.eye(2), -5 * np.ones(2), 5 * np.ones(2))
    assert res.status == "solved" and res.iterations == 0
    np.testing.assert_allclose(res.u, [1.0, -1.0], atol=1e-12)
    np.testing.assert_array_equal(res.y, 0.0)


def test_zero_rows_of_A():
    B, c = np.eye(2), np.array([1.0, -1.0])
    A = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    l, h = np.array([-0.5, -1.0, -0.5]), np.array([0.5, 1.0, 0.5])
    res = GPNNSolver().solve(B, c, A, l, h)
    assert res.status == "solved"
    np.testing.assert_allclose(res.u, [-0.5, 0.5], atol=1e-9)
    l[1] = 0.5  # now 0 is outside [l_1, h_1]: trivially infeasible
    assert GPNNSolver().solve(B, c, A, l, h).status == "infeasible"


# --------------------------------------------------------------------------------------------
# warm start
# --------------------------------------------------------------------------------------------


def test_warm_start_from_solution_converges_immediately():
    rng = np.random.default_rng(3)
    s, probs = feasible_mpc_problems(rng, 3, 8, 10)
    prepared = GPNNSolver().prepare(s["B"], s["A"])
    for c, l, h, u_ref, _ in probs:
        cold = prepared.solve(c, l, h)
        warm = prepared.solve(c, l, h, y0=cold.y)
        assert warm.status == "solved" and warm.iterations == 0
        np.testing.assert_allclose(warm.u, cold.u, atol=1e-12)
        assert np.abs(warm.u - u_ref).max() < U_TOL


def test_warm_start_on_consecutive_mpc_steps():
    rng = np.random.default_rng(4)
    s = mpc_structure(rng, 3, 8)
    prepared = GPNNSolver().prepare(s["B"], s["A"])
    warm_its = []
    for _ in range(40):
        x0 = rng.standard_normal(4) * 0.5
        c0, l0, h0 = mpc_data(s, x0)
        if daqp_ref(s["B"], c0, s["A"], l0, h0)[2] != 1:
            continue
        prev = prepared.solve(c0, l0, h0)
        # next step: propagate with the applied input, plus a small disturbance
        x1 = x0 @ s["hd"].T + prev.u[:2] @ s["pd"].T + 0.005 * rng.standard_normal(4)
        c1, l1, h1 = mpc_data(s, x1)
        u_ref, _, flag = daqp_ref(s["B"], c1, s["A"], l1, h1)
        if flag != 1:
            continue
        warm = prepared.solve(c1, l1, h1, y0=prev.y)
        assert_solution(s["B"], c1, s["A"], l1, h1, warm, u_ref)
        warm_its.append(warm.iterations)
    assert len(warm_its) >= 20
    assert np.median(warm_its) <= 1 and max(warm_its) <= 20


# --------------------------------------------------------------------------------------------
# batching
# --------------------------------------------------------------------------------------------


def _assert_same(batch: GPNNResult, singles: list[GPNNResult]):
    for k, r in enumerate(singles):
        assert batch.status[k] == r.status
        if r.status == "solved":  # (a diverging dual of an infeasible QP is not compared)
            np.testing.assert_allclose(batch.u[k], r.u, rtol=0, atol=1e-10)
            np.testing.assert_allclose(batch.y[k], r.y, rtol=0, atol=1e-9)
            assert batch.iterations[k] == r.iterations


def test_batched_equals_unbatched_shared_structure():
    rng = np.random.default_rng(5)
    s = mpc_structure(rng, 4, 7)
    X = rng.standard_normal((40, 4)) * 0.6
    X[:3] *= 10  # a few infeasible ones in the batch
    C, L, H = mpc_data(s, X)
    prepared = GPNNSolver().prepare(s["B"], s["A"])
    batch = prepared.solve(C, L, H)
    singles = [prepared.solve(C[k], L[k], H[k]) for k in range(len(X))]
    _assert_same(batch, singles)
    assert batch.u.shape == (40, 8) and batch.y.shape == (40, 36)
    assert batch.residual.shape == batch.iterations.shape == batch.status.shape == (40,)
    assert {"solved", "infeasible"} <= set(batch.status.tolist())
    # warm started batch
    Y0 = batch.y + 0.05 * rng.standard_normal(batch.y.shape)
    warm = prepared.solve(C, L, H, y0=Y0)
    _assert_same(warm, [prepared.solve(C[k], L[k], H[k], y0=Y0[k]) for k in range(len(X))])


def test_batched_equals_unbatched_stacked_structure():
    rng = np.random.default_rng(6)
    probs = [random_qp(rng, 5, 12) for _ in range(12)]
    B, c, A, l, h = (np.stack(x) for x in zip(*probs, strict=True))
    solver = GPNNSolver()
    batch = solver.solve(B, c, A, l, h)
    singles = [solver.solve(*p) for p in probs]
    _assert_same(batch, singles)
    for k, p in enumerate(probs):
        u_ref = daqp_ref(*p)[0]
        assert np.abs(batch.u[k] - u_ref).max() < U_TOL
    assert np.all(kkt_residual(B, c, A, l, h, batch.u, batch.y).max < KKT_TOL)


def test_unbatched_arguments_broadcast_against_batched_ones():
    rng = np.random.default_rng(7)
    B, c, A, l, h = random_qp(rng, 3, 7)
    C = c + rng.standard_normal((5, 3))
    res = GPNNSolver().solve(B, C, A, l, h)  # c batched, l and h shared
    assert res.u.shape == (5, 3)
    for k in range(5):
        assert np.abs(res.u[k] - daqp_ref(B, C[k], A, l, h)[0]).max() < U_TOL
    single = GPNNSolver().solve(B, c, A, l, h)
    assert isinstance(single.status, str) and isinstance(single.iterations, int)
    assert isinstance(single.residual, float) and single.u.shape == (3,)


# --------------------------------------------------------------------------------------------
# infeasibility and iteration limits
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs", [dict(), dict(implicit=False), dict(direction="gpnn")])
def test_contradictory_rows_are_infeasible(kwargs):
    rng = np.random.default_rng(8)
    B, c, A, l, h = random_qp(rng, 3, 6)
    a = rng.standard_normal(3)
    A = np.vstack([A, a, a])
    l = np.concatenate([l, [1.0, -np.inf]])
    h = np.concatenate([h, [np.inf, -1.0]])  # a'u >= 1 and a'u <= -1
    res = GPNNSolver(**kwargs).solve(B, c, A, l, h)
    assert res.status == "infeasible"
    assert res.iterations < 1000


def test_box_and_sum_constraint_infeasible():
    A = np.vstack([np.eye(2), [1.0, 1.0]])
    res = GPNNSolver().solve(np.eye(2), np.zeros(2), A, [-1, -1, 3.0], [1, 1, np.inf])
    assert res.status == "infeasible" and not res.solved


def test_infeasible_mpc_problems_are_detected():
    rng = np.random.default_rng(9)
    s = mpc_structure(rng, 3, 8)
    prepared = GPNNSolver().prepare(s["B"], s["A"])
    X = rng.standard_normal((60, 4)) * rng.choice([0.3, 3.0], size=(60, 1))
    C, L, H = mpc_data(s, X)
    res = prepared.solve(C, L, H)
    flags = np.array([daqp_ref(s["B"], C[k], s["A"], L[k], H[k])[2] for k in range(60)])
    assert (flags != 1).sum() >= 10 and (flags == 1).sum() >= 5
    np.testing.assert_array_equal(res.status == "infeasible", flags != 1)
    for k in np.flatnonzero(flags == 1):
        assert res.status[k] == "solved"
        assert np.abs(res.u[k] - daqp_ref(s["B"], C[k], s["A"], L[k], H[k])[0]).max() < U_TOL


def test_iteration_limit_is_reported():
    rng = np.random.default_rng(10)
    s, probs = feasible_mpc_problems(rng, 5, 10, 30, x_scale=1.0)
    solver = GPNNSolver(max_iter=1, implicit=False)
    statuses = [solver.solve(s["B"], c, s["A"], l, h) for c, l, h, _, _ in probs]
    limited = [r for r in statuses if r.status == "max_iter"]
    assert limited, "expected some QPs to need more than one step"
    for r in limited:
        assert r.iterations == 1 and r.residual > 1e-9 and not r.solved


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------


def _good():
    return np.eye(2) * 2.0, np.array([1.0, -1.0]), np.eye(2), -np.ones(2), np.ones(2)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda p: p.__setitem__(0, np.array([[2.0, 1.0], [0.0, 2.0]])), "not symmetric"),
        (lambda p: p.__setitem__(0, np.array([[1.0, 2.0], [2.0, 1.0]])), "not positive definite"),
        (lambda p: p.__setitem__(0, np.zeros((2, 2))), "not positive definite"),
        (lambda p: p.__setitem__(0, np.eye(3)), "nu = 3 columns"),
        (lambda p: p.__setitem__(0, np.ones((2, 3))), "square"),
        (lambda p: p.__setitem__(1, np.array([np.nan, 0.0])), "c contains NaN or inf"),
        (lambda p: p.__setitem__(1, np.ones(3)), "c must have length nu = 2"),
        (lambda p: p.__setitem__(2, np.array([[1.0, np.inf], [0.0, 1.0]])), "A contains"),
        (lambda p: p.__setitem__(3, np.array([0.5, 2.0])), r"l > h at index \(1,\)"),
        (lambda p: p.__setitem__(3, np.array([np.nan, 0.0])), "l contains NaN"),
        (lambda p: p.__setitem__(4, np.array([np.nan, 0.0])), "h contains NaN"),
        (lambda p: p.__setitem__(3, np.array([np.inf, 0.0])), r"l contains \+inf"),
        (lambda p: p.__setitem__(4, np.array([-np.inf, 0.0])), "h contains -inf"),
        (lambda p: p.__setitem__(3, -np.ones(3)), "l must have length mc = 2"),
        (lambda p: p.__setitem__(1, np.ones((3, 2))) or p.__setitem__(4, np.ones((4, 2))),
         "batch size mismatch"),
        (lambda p: p.__setitem__(1, np.ones((1, 1, 2))), "c must have 1 or 2 dimensions"),
    ],
)
def test_invalid_inputs_raise_value_error(change, message):
    p = list(_good())
    change(p)
    with pytest.raises(ValueError, match=message):
        GPNNSolver().solve(*p)


def test_invalid_warm_start_raises():
    B, c, A, l, h = _good()
    with pytest.raises(ValueError, match="y0 must have length mc = 2"):
        GPNNSolver().solve(B, c, A, l, h, y0=np.zeros(3))
    with pytest.raises(ValueError, match="y0 contains NaN or inf"):
        GPNNSolver().solve(B, c, A, l, h, y0=np.array([np.nan, 0.0]))


def test_batched_non_pd_item_is_named():
    B = np.stack([np.eye(2), -np.eye(2)])
    with pytest.raises(ValueError, match="batch item 1"):
        GPNNSolver().prepare(B, np.eye(2))


def test_configuration_is_validated():
    with pytest.raises(TypeError):
        GPNNSolver(tolerance=1e-9)  # unknown keyword
    for kwargs in (dict(tol=0.0), dict(relaxation=2.0), dict(max_iter=0),
                   dict(direction="euler"), dict(implicit_rcond=1.0)):
        with pytest.raises(ValueError):
            GPNNSolver(**kwargs)
    cfg = GPNNSolver(tol=1e-7).config
    assert isinstance(cfg, GPNNConfig) and cfg.tol == 1e-7
    with pytest.raises(AttributeError):
        cfg.tol = 1.0  # frozen


def test_kkt_residual_flags_wrong_points():
    B, c, A, l, h = _good()
    res = GPNNSolver().solve(B, c, A, l, h)
    assert kkt_residual(B, c, A, l, h, res.u, res.y).max < 1e-12
    bad = kkt_residual(B, c, A, l, h, res.u + 0.1, res.y)
    assert bad.stationarity > 0.1
    assert kkt_residual(B, c, A, l, h, np.array([2.0, 0.0]), res.y).primal == pytest.approx(1.0)
    # a multiplier with the wrong sign on an inactive bound breaks complementarity
    assert kkt_residual(B, c, A, l, h, np.zeros(2), np.array([1.0, 0.0])).complementarity > 0.5


# --------------------------------------------------------------------------------------------
# trusted (unchecked) path and the fast exit
# --------------------------------------------------------------------------------------------


def _assert_identical(a: GPNNResult, b: GPNNResult):
    for name in ("u", "y", "residual", "iterations", "status"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and x.dtype == y.dtype, name
        assert np.array_equal(x, y), name  # bitwise (no NaN in solved results)


@pytest.mark.parametrize("stacked", [False, True])
def test_unchecked_path_equals_checked_path_bitwise(stacked):
    rng = np.random.default_rng(11)
    s = mpc_structure(rng, 3, 8)
    X = rng.standard_normal((300, 4)) * 0.15  # > 256 rows: the many-row code paths too
    X[:4] *= 10  # a few infeasible ones
    C, L, H = mpc_data(s, X)
    B = np.broadcast_to(s["B"], (len(X),) + s["B"].shape).copy() if stacked else s["B"]
    prepared = GPNNSolver().prepare(B, s["A"])
    cold = prepared.solve(C, L, H)
    _assert_identical(cold, prepared.solve(C, L, H, check=False))
    # warm start: most problems converge at once (fast exit), a perturbed few are integrated
    Y0 = cold.y.copy()
    Y0[::7] += 0.05 * rng.standard_normal(Y0[::7].shape)
    warm = prepared.solve(C, L, H, y0=Y0)
    _assert_identical(warm, prepared.solve(C, L, H, y0=Y0, check=False))
    kept = cold.solved.copy()
    kept[::7] = False
    assert kept.sum() >= 100 and (warm.iterations[kept] == 0).all()
    assert (warm.iterations[::7] > 0).any()
    # unbatched
    one = prepared if not stacked else GPNNSolver().prepare(s["B"], s["A"])
    _assert_identical(one.solve(C[5], L[5], H[5]), one.solve(C[5], L[5], H[5], check=False))


def test_fast_exit_rows_match_single_solves():
    """Problems that converge at the warm start and the integrated rest, in one batch, give
    the answers of one-at-a-time solves."""
    rng = np.random.default_rng(12)
    probs = [random_qp(rng, 4, 10) for _ in range(30)]
    B, c, A, l, h = (np.stack(x) for x in zip(*probs, strict=True))
    prepared = GPNNSolver().prepare(B, A)
    ref = prepared.solve(c, l, h)
    Y0 = ref.y.copy()
    Y0[::3] = 0.0  # these need iterations again
    batch = prepared.solve(c, l, h, y0=Y0)
    singles = [GPNNSolver().prepare(B[k], A[k]).solve(c[k], l[k], h[k], y0=Y0[k])
               for k in range(len(probs))]
    _assert_same(batch, singles)
    assert (batch.iterations[1::3] == 0).all()
    assert np.all(kkt_residual(B, c, A, l, h, batch.u, batch.y).max < KKT_TOL)
