"""Tests of the distributed MPC (policies/dmpc.py, policies/mpc_matrices.py)."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest

from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.task.scenario import PathLawSpec, example_a
from nmm_envs.task.virtual_structure import PathParameterUpdate
from policies.dmpc import DistributedMPC
from policies.gpnn import GPNNSolver, kkt_residual
from policies.mpc_matrices import (
    double_integrator,
    path_parameter_matrix,
    prediction_matrices,
    terminal_weight,
)

daqp = pytest.importorskip("daqp")

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

U_TOL = 1e-6
KKT_TOL = 1e-8
CM = 0.01


def _env(scenario, backend="ideal", **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CoopTransportEnv(scenario, backend=backend, **kw)
        obs, _ = env.reset(seed=0)
    return env, obs


def _ring5():
    """The 5-robot ring variant of Example A from tests/test_env.py."""
    return example_a(
        ee_offsets=[[0.6, 0], [0.2, 0.6], [-0.5, 0.4], [-0.5, -0.4], [0.2, -0.6]],
        base_offsets=[[1.1, 0], [0.45, 1.05], [-0.95, 0.7], [-0.95, -0.7], [0.45, -1.05]],
        ee_init=[[0.8, 0.1], [0.4, 0.7], [-0.3, 0.5], [-0.3, -0.3], [0.4, -0.5]],
        base_init=[[1.3, 0.1], [0.65, 1.15], [-0.75, 0.8], [-0.75, -0.6], [0.65, -0.95]],
        graph="ring",
        # eq. 27 on (Example A runs sigma = t by default): the neighbours' messages then carry
        # sigma predictions that depend on their errors
        path_law=PathLawSpec(),
    )


def run_closed_loop(scenario, backend="ideal", steps=None, **kw):
    """Run DMPC on an env; returns per-step arrays and the final info."""
    env, obs = _env(scenario, backend)
    pol = DistributedMPC.from_env(env, **kw)
    lay = env.observation_layout
    sc = env.scenario
    T = sc.control_period
    rows = []
    info = None
    k = 0
    while env.agents and (steps is None or k < steps):
        act = pol.act(obs)
        u = pol.last_info["u"]
        obs, _, _, _, info = env.step(act)
        k += 1
        o = lay.unpack(np.stack([obs[a] for a in pol.agents]))
        m = [[info[a][f] for f in ("ee_error", "base_error", "ee_velocity_error",
                                   "base_velocity_error", "internal_force")] for a in pol.agents]
        rows.append({
            "t": k * T,
            "err": np.array(m),  # (n, 5)
            "u": u.copy(),
            "clipped": sum(info[a]["clipped"] for a in pol.agents),
            "collision": any(info[a]["collision"] for a in pol.agents),
            "intact": bool(np.all(o["grasp"][:, 3] == 1.0)),
            "grasp_force": float(o["grasp"][:, 2].max()),
            "sigma_max": float(o["sigma"].max()),
            "failure": info[pol.agents[0]]["failure"],
        })
    env.close()
    t = np.array([r["t"] for r in rows])
    err = np.array([r["err"] for r in rows])
    return {"t": t, "err": err, "rows": rows, "info": info, "policy": pol, "sigma_end":
            sc.sigma_end}


def tracking_summary(res, t_from=15.0, skip=(50.0, 65.0)):
    t, err = res["t"], res["err"]
    m = t > t_from
    if skip is not None:
        m &= ~((t >= skip[0]) & (t < skip[1]))
    rms = np.sqrt(np.mean(err[m, :, :4] ** 2, axis=(0, 1)))
    return dict(zip(("ee", "base", "ee_vel", "base_vel"), rms, strict=True))


# --------------------------------------------------------------------------------------------
# algebra: prediction, path parameter, terminal weight (Lemma 1)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("M, N", [(5, 1), (5, 3), (4, 4)])
def test_prediction_matrices_match_a_simulation(M, N):
    rng = np.random.default_rng(M + N)
    h, p = double_integrator(0.1)
    S_x, S_u = prediction_matrices(h, p, M, N)
    x0, u = rng.standard_normal(4), rng.standard_normal(2 * N)
    x, pred = x0.copy(), []
    for j in range(M):
        x = h @ x + p @ u[2 * min(j, N - 1) : 2 * min(j, N - 1) + 2]
        pred.append(x)
    np.testing.assert_allclose(S_x @ x0 + S_u @ u, np.concatenate(pred), atol=1e-13)


def test_path_parameter_prediction_matches_the_env_law():
    """sigma_bar = s_0 + S_l l_bar reproduces the env's eq. 27 (unclipped) on predicted errors."""
    rng = np.random.default_rng(1)
    law = PathParameterUpdate(T=0.1, v_s=1.0, gamma=0.5, w_pos=1.0, w_vel=0.5)
    M, phi = 5, 0.3
    t = np.array([np.cos(phi), np.sin(phi)])
    z = law.gamma * np.concatenate([law.w_pos * t, law.w_vel * t])
    errors = 0.02 * rng.standard_normal((M + 1, 4))  # l(k) .. l(k+M), robot minus node
    sigma, seq = 3.0, []
    for j in range(M + 1):
        sigma = law.step(sigma, -errors[j], phi)  # dl = node - robot = -l
        seq.append(float(sigma))
    S_l = path_parameter_matrix(z, M, M + 1)
    s0 = 3.0 + law.T * law.v_s * np.arange(1, M + 2) + z @ errors[0]
    np.testing.assert_allclose(s0 + S_l @ errors[1:].ravel(), seq, atol=1e-13)


@pytest.mark.parametrize("q, r", [(20.0, 0.1), (25.0, 0.1), (1.0, 3.0)])
def test_terminal_weight_satisfies_lemma_1(q, r):
    h, p = double_integrator(0.1)
    Q, R = q * np.eye(4), r * np.eye(2)
    tw = terminal_weight(h, p, Q, R, margin=0.1)
    assert np.max(np.abs(np.linalg.eigvals(tw.closed_loop))) < 1.0  # kappa stabilises
    assert np.linalg.eigvalsh(tw.Q_M)[0] > 0
    assert tw.lambda_min_F > 0  # F of Theorem 1 positive definite
    np.testing.assert_allclose(tw.Q_M, 1.1 * tw.P, rtol=1e-8)
    rng = np.random.default_rng(0)
    L = rng.standard_normal((1000, 4)) * rng.uniform(1e-3, 10.0, (1000, 1))
    nxt = L @ tw.closed_loop.T
    lhs = np.einsum("ki,ij,kj->k", nxt, tw.Q_M, nxt) - np.einsum("ki,ij,kj->k", L, tw.Q_M, L)
    rhs = -np.einsum("ki,ij,kj->k", L, Q, L) - np.einsum("ki,ij,kj->k", L @ tw.kappa.T, R,
                                                         L @ tw.kappa.T)
    slack = np.einsum("ki,ij,kj->k", L, tw.F, L)
    assert np.all(lhs <= rhs - 0.999 * slack)  # Lemma 1's decrease, strict by |l|^2_F
    bound = tw.sync_bound(3)
    assert bound == pytest.approx(np.sqrt(tw.lambda_min_F / (2 * tw.lambda_max_QM)))
    assert tw.input_admissible_level(1.0) > 0


def test_policy_exposes_terminal_ingredients_and_eq43_bound():
    env, _ = _env("example_a")
    pol = DistributedMPC.from_env(env)
    for space, q in (("task", 20.0), ("null", 25.0)):
        assert np.linalg.eigvalsh(pol.F[space])[0] > 0
        assert pol.kappa[space].shape == (2, 4) and pol.Q_M[space].shape == (4, 4)
        tw = pol.terminal[space]
        F = tw.Q_M - q * np.eye(4) - 0.1 * tw.kappa.T @ tw.kappa - (
            tw.closed_loop.T @ tw.Q_M @ tw.closed_loop)
        np.testing.assert_allclose(F, pol.F[space], atol=1e-9)
        assert 0 < pol.sync_bound[space] < np.inf
    env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [({"M": 6}, "M must"), ({"N": 6}, "N must"), ({"solver": "cvx"}, "unknown solver"),
     ({"W": -1.0}, "W must"), ({"position_error_bound": None}, "both error bounds"),
     ({"Q_task": -np.eye(4)}, "positive definite")],
)
def test_bad_arguments(kwargs, match):
    env, _ = _env("example_a")
    with pytest.raises(ValueError, match=match):
        DistributedMPC.from_env(env, **kwargs)
    env.close()


# --------------------------------------------------------------------------------------------
# GPNN against DAQP on recorded closed-loop QPs
# --------------------------------------------------------------------------------------------


def _record(scenario, steps, **kw):
    env, obs = _env(scenario)
    pol = DistributedMPC.from_env(env, record_qps=True, **kw)
    for _ in range(steps):
        obs, *_ = env.step(pol.act(obs))
    env.close()
    return pol.recorded_qps(), 2 * pol.scenario.n_robots


@pytest.fixture(scope="module")
def recorded():
    return {
        "A": _record("example_a", 150),
        "B": _record("example_b", 150),
        # tight error-state bounds: state rows active
        "A-tight": _record("example_a", 80, position_error_bound=1.4, velocity_error_bound=0.3),
        # bounds the start violates: infeasible QPs (and the fallback) in the set
        "A-infeasible": _record("example_a", 20, position_error_bound=0.3,
                                velocity_error_bound=0.3),
    }


def _daqp_all(q):
    U, flags, active = [], [], []
    for k in range(len(q["c"])):
        x, _, flag, info = daqp.solve(q["B"][k], q["c"][k], q["A"], q["h"][k], q["l"][k],
                                      np.zeros(len(q["A"]), dtype=np.int32), primal_tol=1e-10)
        U.append(np.asarray(x))
        flags.append(flag)
        active.append(np.asarray(info["lam"]) != 0)
    return np.array(U), np.array(flags), np.array(active)


@pytest.mark.parametrize("name", ["A", "B", "A-tight", "A-infeasible"])
def test_gpnn_matches_daqp_on_recorded_qps(recorded, name):
    q, per_step = recorded[name]
    U_ref, flags, active = _daqp_all(q)
    feas = flags >= 1
    nu = q["c"].shape[1]
    if name == "A":  # Example A's start saturates the inputs (Example B's does not)
        assert active[feas][:, :nu].any(), "no active input bound in the recorded set"
    if name == "A-tight":
        assert active[feas][:, nu:].any(), "no active error-state bound in the recorded set"
    if name == "A-infeasible":
        assert (~feas).any() and feas.any()
    prep = GPNNSolver(tol=1e-9).prepare(q["B"], q["A"])
    cold = prep.solve(q["c"], q["l"], q["h"])
    # warm: each QP from the solution of the same agent and space one step earlier
    y0 = np.zeros_like(cold.y)
    y0[per_step:] = cold.y[:-per_step]
    warm = prep.solve(q["c"], q["l"], q["h"], y0)
    for res in (cold, warm):
        np.testing.assert_array_equal(res.status == "infeasible", ~feas)
        assert np.all(res.solved[feas])
        err = np.abs(res.u[feas] - U_ref[feas]).max()
        assert err < U_TOL, err
        kkt = kkt_residual(q["B"][feas], q["c"][feas], q["A"], q["l"][feas], q["h"][feas],
                           res.u[feas], res.y[feas])
        assert kkt.max.max() < KKT_TOL, kkt.max.max()
    assert np.median(warm.iterations[feas]) <= np.median(cold.iterations[feas])


def test_gpnn_and_daqp_closed_loops_agree():
    a = run_closed_loop("example_a", steps=300)
    b = run_closed_loop("example_a", steps=300, solver="daqp")
    ua = np.array([r["u"] for r in a["rows"]])
    ub = np.array([r["u"] for r in b["rows"]])
    assert np.abs(ua - ub).max() < 1e-6


def test_infeasible_error_bounds_fall_back_to_the_input_box():
    for solver in ("gpnn", "daqp"):
        res = run_closed_loop("example_a", steps=30, solver=solver,
                              position_error_bound=0.3, velocity_error_bound=0.3)
        pol = res["policy"]
        assert pol.infeasible_total > 0
        u = np.array([r["u"] for r in res["rows"]])
        assert np.all(np.isfinite(u)) and np.abs(u).max() <= 1.0 + 1e-7


# --------------------------------------------------------------------------------------------
# closed loop
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def example_a_ideal():
    return run_closed_loop("example_a")


def test_example_a_ideal_tracking(example_a_ideal):
    res = example_a_ideal
    pol = res["policy"]
    s = tracking_summary(res)
    print("Example A ideal, RMS after 15 s (excl. 50-65 s):",
          {k: f"{v / CM:.4f} cm" for k, v in s.items()})
    assert res["t"][-1] > 99.0  # the whole episode ran
    assert s["ee"] < CM and s["base"] < CM
    assert s["ee_vel"] < CM and s["base_vel"] < CM
    assert pol.infeasible_total == 0 and pol.unconverged_total == 0
    u = np.array([r["u"] for r in res["rows"]])
    print("peak |u|:", np.abs(u).max())
    assert np.abs(u).max() <= 1.0 + 1e-7  # the QP's own inputs, before any clipping
    assert all(r["clipped"] == 0 for r in res["rows"])


def test_example_a_ideal_recovers_from_the_disturbance(example_a_ideal):
    res = example_a_ideal
    t, err = res["t"], res["err"]
    pos = err[:, :, :2].max(axis=(1, 2))
    during = (t >= 50) & (t < 55)
    assert pos[during].max() > CM  # the disturbance does push the team off
    # from 65 s until the preview sees the path's end (the references stop abruptly there:
    # the first node reaches sigma_end at t_end, the MPC starts braking M T = 0.5 s earlier)
    end = np.array([r["sigma_max"] for r in res["rows"]]) >= res["sigma_end"] - 1e-9
    t_end = (t[np.argmax(end)] if end.any() else np.inf) - 1.0
    window = (t >= 65.0) & (t < t_end)
    assert window.sum() > 300
    assert pos[window].max() < CM, pos[window].max()
    late = t[(t > 55) & (pos >= CM) & (t < t_end)]
    print(f"back below 1 cm {late.max() - 55 if late.size else 0:.1f} s after the disturbance")


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["example_a", "example_b"])
def test_pybullet_delivers_without_collision_or_broken_grasp(scenario):
    res = run_closed_loop(scenario, backend="pybullet")
    pol, rows = res["policy"], res["rows"]
    ep = res["info"][pol.agents[0]]["episode_summary"]
    s = tracking_summary(res, skip=(50.0, 65.0) if scenario == "example_a" else None)
    print(f"\n{scenario} PyBullet: delivered={ep['delivered']} steps={ep['steps']} "
          f"collision_steps={ep['collision_steps']} peak_internal_force="
          f"{ep['peak_internal_force']:.3f} N peak_grasp_force="
          f"{max(r['grasp_force'] for r in rows):.1f} N peak|u|={ep['peak_abs_u']:.3f}")
    print("  episode RMS: ee {rms_ee_err:.4f} m, base {rms_base_err:.4f} m, ee vel "
          "{rms_ee_vel_err:.4f} m/s, base vel {rms_base_vel_err:.4f} m/s, sync "
          "{rms_sync_err:.3f}".format(**ep))
    print("  RMS after 15 s:", {k: f"{v / CM:.3f} cm" for k, v in s.items()})
    assert ep["delivered"] and res["info"][pol.agents[0]]["delivered"]
    assert ep["collision_steps"] == 0 and not any(r["collision"] for r in rows)
    assert all(r["intact"] for r in rows) and ep["failure"] is None
    assert pol.infeasible_total == 0


# --------------------------------------------------------------------------------------------
# distribution
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["gpnn", "daqp"])
def test_non_neighbours_do_not_change_an_agents_action(solver):
    env, obs = _env(_ring5())
    pol = DistributedMPC.from_env(env, solver=solver)
    assert pol.neighbours[0] == (1, 4)
    for _ in range(10):
        obs, *_ = env.step(pol.act(obs))
    O = np.stack([obs[a] for a in pol.agents]).astype(np.float64)
    env.close()
    rng = np.random.default_rng(0)
    noise = np.zeros_like(O)
    noise[[2, 3]] = 0.05 * rng.standard_normal((2, O.shape[1]))  # agent 0's non-neighbours
    tol = 0.0 if solver == "daqp" else 1e-10

    base = copy.deepcopy(pol)
    b1, b2 = base.act_array(O), base.act_array(O)
    # non-neighbours perturbed at two consecutive steps: agent 0's actions are unchanged
    pert = copy.deepcopy(pol)
    p1, p2 = pert.act_array(O + noise), pert.act_array(O + noise)
    np.testing.assert_allclose(p1[0], b1[0], rtol=0, atol=tol)
    np.testing.assert_allclose(p2[0], b2[0], rtol=0, atol=tol)
    assert np.abs(p1[2] - b1[2]).max() > 1e-6  # the perturbed agents themselves did change
    # a neighbour's change reaches agent 0 one step later, through its message
    shake = np.zeros_like(O)
    lay = pol.layout
    shake[1, lay.slices["ee_vel"]] = 0.1  # neighbour 1's EE and base velocities
    shake[1, lay.slices["base_vel"]] = 0.1
    nb = copy.deepcopy(pol)
    n1, n2 = nb.act_array(O + shake), nb.act_array(O)
    np.testing.assert_allclose(n1[0], b1[0], rtol=0, atol=tol)  # same step: no effect
    assert np.abs(n2[0] - b2[0]).max() > 1e-9  # next step: its message changed agent 0's plan


def test_sync_term_speeds_up_path_parameter_synchronisation():
    """Example B starts with EE path parameters 4, 2, 0; the W term pulls them together."""

    def spread(W):
        env, obs = _env("example_b")
        pol = DistributedMPC.from_env(env, W=W)
        for _ in range(200):
            obs, *_ = env.step(pol.act(obs))
        sig = np.stack([env.observation_layout.unpack(obs[a])["sigma"] for a in pol.agents])
        env.close()
        return np.ptp(sig[:, 0])

    s0, s1 = spread(0.0), spread(0.1)
    assert s1 < s0 - 0.3, (s0, s1)


def test_step_diagnostics_and_recording():
    env, obs = _env("example_a")
    pol = DistributedMPC.from_env(env, record_qps=True, kkt_check=True)
    for _ in range(3):
        obs, *_ = env.step(pol.act(obs))
    info = pol.last_info
    assert info["residual"].shape == (6,) and np.all(info["residual"] < 1e-8)
    assert np.all(info["kkt"] < KKT_TOL)
    assert set(info["status"]) == {"solved"}
    assert info["solve_time"] > 0 and info["step_time"] >= info["solve_time"]
    q = pol.recorded_qps()
    assert q["B"].shape == (18, 2, 2) and q["A"].shape == (22, 2) and q["l"].shape == (18, 22)
    np.testing.assert_array_equal(q["agent"][:6], [0, 0, 1, 1, 2, 2])
    with pytest.raises(ValueError, match="one policy per env"):
        pol.predict(np.zeros((6, env.observation_layout.size)))
    out, _ = pol.predict(np.stack([obs[a] for a in pol.agents]))
    assert out.shape == (3, 4) and np.all(np.abs(out) <= 1)
    pol.reset()
    assert pol.last_info == {} and pol.infeasible_total == 0
    env.close()
