"""The compiled row loops against the straightforward formulas they implement.

``policies/dmpc_kernels.py`` (the DMPC's QP build and sent predictions), ``policies/gpnn/
_kernels.py`` (the GPNN's residual at the start point and primal) and the lookup tables of
``TangentTerms`` (policies/mpc_matrices.py).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.envs.observation import NEIGHBOUR_FIELDS
from nmm_envs.task.procedural import procedural
from policies.dmpc import DistributedMPC
from policies.dmpc_kernels import messages
from policies.gpnn import GPNNSolver, _kernels
from policies.mpc_matrices import path_parameter_matrix

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _env(scenario, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CoopTransportEnv(scenario, backend="ideal", **kw)
        obs, _ = env.reset(seed=0)
    return env, np.stack([obs[a] for a in env.possible_agents]).astype(np.float64)


def _reference_qp(pol, O, msg, has_msg, e, i, s):
    """The QP of (env e, agent i, space s) from the module docstring of policies/dmpc.py."""
    d, sc, lay = pol.design, pol.scenario, pol.layout
    M, T, law = d.M, sc.control_period, sc.path_law
    o = lay.unpack(O[e, i])
    part = ("ee", "base")[s]
    v, rp, rv = o[f"{part}_vel"], o[f"{part}_ref_pos"], o[f"{part}_ref_vel"]
    l_free = d.S_x @ np.r_[0.0, 0.0, v] - np.concatenate(
        [np.r_[rp[m], rv[m]] for m in range(1, M + 1)])
    l0 = np.r_[-rp[0], v - rv[0]]
    sigma = o["sigma"][s]
    key = np.rint(np.interp(sigma, pol._tab_s, pol._tab_phi) / pol.tangent_tol)
    t = np.array([np.cos(key * pol.tangent_tol), np.sin(key * pol.tangent_tol)])
    z = law.gamma * np.r_[law.w_pos * t, law.w_vel * t]
    S_l = path_parameter_matrix(z, M, M + 1)
    Pi = S_l @ d.S_u
    s0 = sigma + z @ l0 + pol.v_s * T * np.arange(1, M + 2) + S_l @ l_free
    others = [j for j in range(sc.n_robots) if j != i]
    col = NEIGHBOUR_FIELDS.index(("sigma_ee", "sigma_base")[s])
    gap = np.zeros(M)
    for j in pol.neighbours[i]:
        now = o["neighbours"][others.index(j), col]
        if has_msg[e]:
            pred = now + msg[e, j, s, 1:] - msg[e, j, s, 0]
        else:
            pred = now + pol.v_s * T * np.arange(1, M + 1)
        gap += s0[:M] - pred
    SuQ = d.S_u.T @ d.Qbar[s]
    c = 2.0 * (SuQ @ l_free + pol.W * Pi[:M].T @ gap)
    deg = len(pol.neighbours[i])
    B = 2.0 * (SuQ @ d.S_u + d.Rbar[s] + pol.W * deg * Pi[:M].T @ Pi[:M])
    bound = d.upper[d.nu :]
    lo = np.r_[d.lower[: d.nu], -bound - l_free]
    hi = np.r_[d.upper[: d.nu], bound - l_free]
    return {"l_free": l_free, "s0": s0, "c": c, "lo": lo, "hi": hi, "B": B, "Pi": Pi}


@pytest.mark.parametrize("scenario", [procedural(2, n_robots=5), "example_b"], ids=["path5", "B"])
def test_build_equals_the_formulas_with_and_without_messages(scenario):
    env, obs = _env(scenario)
    pol = DistributedMPC.from_env(env)
    n, E, M = pol.scenario.n_robots, 3, pol.design.M
    rng = np.random.default_rng(7)
    O = obs[None] + 0.05 * rng.standard_normal((E,) + obs.shape)
    O[..., pol._f_sigma] = obs[None, :, pol._f_sigma] + rng.uniform(0, 2.0, (E, n, 2))
    pol._state(E)
    msg = O[..., pol._f_sigma][..., None] + 0.1 * np.cumsum(rng.random((E, n, 2, M + 1)), -1)
    has_msg = np.array([True, False, True])
    pol._sigma_msg, pol._has_msg = msg, has_msg.copy()
    c, lo, hi, brows = pol._build(O)
    U = rng.standard_normal((E, n, 2, pol.design.nu))
    sent = messages(pol._s0, pol._trows, pol._terms.pi, U)
    for e in range(E):
        for i in range(n):
            for s in range(2):
                k = (e * n + i) * 2 + s
                ref = _reference_qp(pol, O, msg, has_msg, e, i, s)
                np.testing.assert_allclose(pol._l_free[e, i, s], ref["l_free"], atol=1e-12)
                np.testing.assert_allclose(pol._s0[e, i, s], ref["s0"], rtol=1e-13, atol=1e-12)
                np.testing.assert_allclose(c[k], ref["c"], rtol=1e-11, atol=1e-11)
                np.testing.assert_allclose(lo[k], ref["lo"], atol=1e-12)
                np.testing.assert_allclose(hi[k], ref["hi"], atol=1e-12)
                np.testing.assert_allclose(pol._terms.B[brows[k]], ref["B"], rtol=1e-12)
                np.testing.assert_allclose(sent[e, i, s], ref["s0"] + ref["Pi"] @ U[e, i, s],
                                           rtol=1e-13, atol=1e-12)


def test_tangent_rows_grow_with_the_keys_and_keep_their_rows():
    env, _ = _env("example_b")
    pol = DistributedMPC.from_env(env)
    terms, tol, law = pol._terms, pol.tangent_tol, pol.scenario.path_law
    seen = {}
    for keys in ([[3, 5]], [[-40, 5], [3, 2]], [[700, -700]], [[3, 5], [-41, 699]]):
        keys = np.array(keys, dtype=np.int64)
        rows = terms.tangent_rows(keys)
        for (s, k), r in zip(np.ndindex(*keys.shape), rows.ravel(), strict=True):
            key = (k, int(keys[s, k]))
            assert seen.setdefault(key, int(r)) == r  # a (space, key) keeps its row
            assert terms.space[r] == k
            phi = keys[s, k] * tol
            t = np.array([np.cos(phi), np.sin(phi)])
            np.testing.assert_allclose(terms.z[r], law.gamma * np.r_[law.w_pos * t, law.w_vel * t])
    assert len(set(seen.values())) == len(seen) == len(terms.z)
    trows = terms.tangent_rows(np.array([[[3, 5], [-40, 699]]]))  # (E=1, n=2, 2)
    deg = np.array([1, 2])
    brows = terms.hessian_rows(trows, deg)
    assert (terms.hessian_rows(trows, deg) == brows).all()
    for i, s in np.ndindex(2, 2):
        pi = terms.pi[trows[0, i, s], : pol.design.M]
        B = pol.design.H0[s] + 2.0 * pol.W * deg[i] * pi.T @ pi
        np.testing.assert_allclose(terms.B[brows[0, i, s]], B, rtol=1e-14)


def test_dmpc_rejects_nearest_neighbour_slots():
    env, _ = _env("example_b", neighbour_slots=2)
    with pytest.raises(ValueError, match="neighbour_slots"):
        DistributedMPC.from_env(env)


def _random_prepared(rng, stacked, nu=3, mc=8, b=4):
    X = rng.normal(size=(b, nu, nu))
    B = X @ np.swapaxes(X, 1, 2) + 0.5 * np.eye(nu)
    A = rng.normal(size=(b, mc, nu)) if stacked else rng.normal(size=(mc, nu))
    return B if stacked else B[0], A


@pytest.mark.parametrize("case", ["shared", "stacked", "taken", "shared_B"])
def test_start_and_primal_equal_the_formulas(case):
    rng = np.random.default_rng(11)
    nu, mc, n = 3, 8, 6
    B, A = _random_prepared(rng, case != "shared", nu, mc)
    if case == "shared_B":
        B = B[0]  # shared B, stacked A: L^-1 shared, Ws stacked
    prep = GPNNSolver().prepare(B, A)
    rows = np.arange(n) % 4
    if case == "taken":
        rows = np.array([3, 0, 0, 2, 1, 3])
        prep = prep.take(rows)
    elif case in ("stacked", "shared_B"):
        n = 4
        rows = np.arange(n)
    Bk = np.broadcast_to(B, (4, nu, nu))[rows] if B.ndim == 3 else np.broadcast_to(B, (n, nu, nu))
    Ak = A[rows] if A.ndim == 3 else np.broadcast_to(A, (n, mc, nu))
    c = rng.normal(size=(n, nu))
    lo = -rng.random((1, mc))  # one row: shared by all problems
    lo[0, 0] = -np.inf
    hi = rng.random((n, mc))
    y0 = rng.normal(size=(n, mc))
    tol2 = 0.5
    Y, u, y, res, todo = _kernels.start(
        np.arange(n) if prep._rows is None else prep._rows, c, lo, hi, y0, *prep._factors, tol2)
    for k in range(n):
        Binv = np.linalg.inv(Bk[k])
        dk = 1.0 / np.sqrt(np.einsum("ij,jk,ik->i", Ak[k], Binv, Ak[k]))  # diag(Q) = 1
        As = dk[:, None] * Ak[k]
        Yk = y0[k] / dk
        F = As @ Binv @ As.T @ Yk - As @ Binv @ c[k]  # Q y + q
        e = F - np.clip(F - Yk, lo[0] * dk, hi[k] * dk)
        np.testing.assert_allclose(u[k], Binv @ (Ak[k].T @ y0[k] - c[k]), rtol=1e-10,
                                   atol=1e-12)
        np.testing.assert_allclose(y[k], y0[k], rtol=1e-13)
        np.testing.assert_allclose(res[k], np.abs(e).max(), rtol=1e-10)
        assert todo[k] == (e @ e > tol2)
        if todo[k]:
            np.testing.assert_allclose(Y[k], Yk, rtol=1e-14)
    sub = np.flatnonzero(todo)
    fac = prep._factors
    r = (np.arange(n) if prep._rows is None else prep._rows)[sub]
    u2, y2 = _kernels.primal(r, c[sub], np.ascontiguousarray(Y[sub]), fac[0], fac[2], fac[3])
    np.testing.assert_array_equal(u2, u[sub])
    np.testing.assert_array_equal(y2, y[sub])
