"""Batched DMPC (``DistributedMPC.act_batch``): equal to B single-env policies, per-env state.

Also the gathered GPNN preparation it relies on (``PreparedQP.take``) and the cache
fingerprint of the policy covering every module of the GPNN package and its compiled kernels.
"""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import pytest

from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.task.procedural import procedural
from policies.dmpc import DistributedMPC
from policies.gpnn import GPNNSolver

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

B_ENVS = 4
STEPS = 60


def _envs(scenario, n_envs):
    envs, obs = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for b in range(n_envs):
            env = CoopTransportEnv(scenario, backend="ideal", init_noise=0.03 * (b + 1))
            o, _ = env.reset(seed=100 + b)
            envs.append(env)
            obs.append(o)
    return envs, obs


def _stack(env, o):
    return np.stack([o[a] for a in env.possible_agents]).astype(np.float64)


def _fmt(env, a):
    return {
        ag: {"task": a[i, :2].astype(np.float32), "null": a[i, 2:].astype(np.float32)}
        for i, ag in enumerate(env.possible_agents)
    }


@pytest.mark.parametrize(
    "scenario", ["example_a", "example_b", procedural(1, n_robots=4)], ids=["A", "B", "proc4"]
)
def test_batched_actions_equal_single_env_actions(scenario):
    envs, obs = _envs(scenario, B_ENVS)
    batched = DistributedMPC.from_env(envs[0], kkt_check=True)
    singles = [DistributedMPC.from_env(e) for e in envs]
    worst = 0.0
    seen_diff = 0.0
    for _ in range(STEPS):
        O = np.stack([_stack(e, o) for e, o in zip(envs, obs, strict=True)])
        act = batched.act_batch(O)
        ref = np.stack([p.act_array(O[b]) for b, p in enumerate(singles)])
        assert act.shape == (B_ENVS, envs[0].scenario.n_robots, 4)
        worst = max(worst, float(np.abs(act - ref).max()))
        seen_diff = max(seen_diff, float(np.abs(act[0] - act[-1]).max()))
        assert np.all(batched.last_info["kkt"] < 1e-8)
        obs = [e.step(_fmt(e, ref[b]))[0] for b, e in enumerate(envs)]
    for e in envs:
        e.close()
    assert worst <= 1e-9, worst
    assert seen_diff > 1e-4  # the envs really differ (seeds, init noise)
    assert batched.last_info["u"].shape == (B_ENVS, envs[0].scenario.n_robots, 4)
    assert batched.infeasible_total == sum(p.infeasible_total for p in singles)


def test_reset_envs_clears_only_the_chosen_envs():
    envs, obs = _envs("example_b", 3)
    pol = DistributedMPC.from_env(envs[0])
    O = np.stack([_stack(e, o) for e, o in zip(envs, obs, strict=True)])
    first = pol.act_batch(O)
    second = pol.act_batch(O)  # messages and warm starts now exist
    untouched = copy.deepcopy(pol)
    pol.reset_envs(np.array([False, True, False]))
    third = pol.act_batch(O)
    fresh = DistributedMPC.from_env(envs[0])
    np.testing.assert_allclose(third[1], fresh.act_array(O[1]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(third[1], first[1], rtol=0, atol=1e-12)  # as on its first step
    np.testing.assert_allclose(third[[0, 2]], untouched.act_batch(O)[[0, 2]], rtol=0, atol=1e-9)
    assert np.abs(second[0] - first[0]).max() > 1e-9  # the messages do change the plans
    with pytest.raises(ValueError, match="shape"):
        pol.reset_envs(np.zeros(2, dtype=bool))
    with pytest.raises(TypeError, match="done"):
        pol.reset_envs(np.zeros(3))
    with pytest.raises(ValueError, match="reset"):
        pol.act_batch(O[:2])  # another batch size without reset()
    with pytest.raises(ValueError, match="NaN"):
        pol.act_batch(np.where(np.arange(O.shape[-1]) == 0, np.nan, O))
    with pytest.raises(ValueError, match="shape"):
        pol.act_batch(O[0])
    pol.reset()
    assert pol.act_batch(O[:2]).shape == (2, 3, 4)
    for e in envs:
        e.close()


def test_prepared_take_equals_preparing_the_gathered_problems():
    rng = np.random.default_rng(3)
    nu, mc = 3, 7
    X = rng.normal(size=(4, nu, nu))
    B = X @ np.swapaxes(X, 1, 2) + 0.5 * np.eye(nu)
    A = rng.normal(size=(mc, nu))
    idx = np.array([2, 0, 0, 3, 2, 1, 3])
    c = rng.normal(size=(idx.size, nu))
    lo, hi = -rng.random((idx.size, mc)), rng.random((idx.size, mc))
    solver = GPNNSolver()
    a = solver.prepare(B, A).take(idx).solve(c, lo, hi)
    b = solver.prepare(B[idx], A).solve(c, lo, hi)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    with pytest.raises(ValueError, match="stacked"):
        solver.prepare(B[0], A).take(idx)
    with pytest.raises(ValueError, match="index"):
        solver.prepare(B, A).take(np.array([4]))
    with pytest.raises(TypeError, match="index"):
        solver.prepare(B, A).take(np.array([0.5]))


def test_dmpc_fingerprint_covers_the_gpnn_package():
    import policies.dmpc as dmpc
    from baselines import registry

    deps = registry._local_deps(Path(dmpc.__file__).resolve())
    gpnn = Path(dmpc.__file__).resolve().parent / "gpnn"
    modules = {p for p in gpnn.glob("*.py") if p.name != "__init__.py"}
    modules.add(gpnn.parent / "dmpc_kernels.py")  # imported on the first step
    assert modules <= deps, sorted(p.name for p in modules - deps)
