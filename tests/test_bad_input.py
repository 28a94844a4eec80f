"""Issue 13: every bad input either works or raises ValueError/TypeError naming what is wrong.

One test per case of the issue (env constructor, reset, step, registered ids, policies).
"""

from __future__ import annotations

import math
import warnings
from decimal import Decimal

import gymnasium
import numpy as np
import pytest

import nmm_envs  # noqa: F401  (registers the ids)
from nmm_envs.envs.central import CentralTransportEnv
from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.task.transport import RewardWeights
from policies.base import ZeroPolicy
from policies.consensus import ConsensusPolicy

pytestmark = pytest.mark.filterwarnings("ignore:initial state adjusted")


def make(**kwargs) -> CoopTransportEnv:
    return CoopTransportEnv(**{"backend": "ideal", "action_format": "flat", **kwargs})


@pytest.fixture
def env():
    e = make()
    e.reset(seed=0)
    yield e
    e.close()


# -- constructor arguments accepted that should not be ------------------------------------------
@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"reward_weights": 5}, TypeError, "reward_weights must be a RewardWeights"),
        ({"procedural": 1}, TypeError, "procedural must be a bool"),
        ({"procedural": "yes"}, TypeError, "procedural must be a bool"),
        ({"terminate_on_collision": 1.0}, TypeError, "terminate_on_collision must be a bool"),
        ({"init_noise": 1e300}, ValueError, r"init_noise must be in \[0, 1\]"),
        ({"init_noise": 10**400}, ValueError, r"init_noise must be in \[0, 1\]"),
        ({"init_noise": np.zeros(2)}, TypeError, "init_noise must be a real number"),
        ({"render_mode": np.array(["human"])}, TypeError, "render_mode must be one of"),
        ({"render_mode": 5}, TypeError, "render_mode must be one of"),
        ({"action_format": np.array(["flat"])}, TypeError, "action_format must be one of"),
        ({"max_cycles": math.inf}, TypeError, "max_cycles must be an int"),
        ({"obstacle_slots": math.inf}, TypeError, "obstacle_slots must be an int"),
        ({"obstacle_slots": None}, TypeError, "obstacle_slots must be an int"),
        ({"preview_horizon": math.inf}, TypeError, "preview_horizon must be an int"),
        ({"preview_horizon": 10**6}, ValueError, r"preview_horizon must be in \[1, 1000\]"),
        ({"max_cycles": True}, TypeError, "max_cycles must be an int"),
        ({"render_size": (100000, 100000)}, ValueError, "render_size width must be <= 4096"),
        ({"render_size": (640, 0)}, ValueError, "render_size height must be >= 32"),
        ({"render_size": "640x480"}, TypeError, "render_size must be a"),
        ({"backend": np.array(["ideal"])}, ValueError, "unknown backend"),
        ({"backend": np.array(["pybullet"]), "render_mode": "human"}, ValueError,
         "unknown backend"),
        ({"scenario": "example_b", "procedural": True}, ValueError, "not used with procedural"),
    ],
)
def test_constructor_rejects(kwargs, error, match):
    with pytest.raises(error, match=match):
        make(**kwargs)


def test_constructor_accepts_numpy_ints_and_bools():
    e = make(max_cycles=np.int64(7), preview_horizon=np.int32(3), procedural=np.bool_(False),
             reward_weights=RewardWeights(), init_noise=np.float32(0.01))
    assert e.max_cycles == 7 and e.observation_layout.size > 0
    e.close()


def test_render_size_on_pybullet_is_refused_before_any_world():
    with pytest.raises(ValueError, match="render_size width"):
        CoopTransportEnv(render_mode="rgb_array", render_size=(100000, 100000))


# -- reset ---------------------------------------------------------------------------------------
def test_seed_true_is_rejected(env):
    with pytest.raises(TypeError, match="seed must be a non-negative int"):
        env.reset(seed=True)


def test_negative_and_float_seeds_are_rejected(env):
    with pytest.raises(ValueError, match="seed must be a non-negative int"):
        env.reset(seed=-1)
    with pytest.raises(TypeError, match="seed must be"):
        env.reset(seed=1.5)


def test_numpy_int_seed_is_the_int_seed(env):
    a, _ = env.reset(seed=np.int64(11))
    b, _ = env.reset(seed=11)
    for agent in a:
        np.testing.assert_array_equal(a[agent], b[agent])


def test_reset_options(env):
    a, _ = env.reset(seed=0, options={})
    b, _ = env.reset(seed=0, options={"difficulty": 3})  # no options: keys are ignored
    np.testing.assert_array_equal(a["nmm_0"], b["nmm_0"])
    with pytest.raises(TypeError, match="options must be a dict"):
        env.reset(options=[1])


def test_central_seed_checks():
    c = CentralTransportEnv(backend="ideal")
    with pytest.raises(TypeError, match="seed"):
        c.reset(seed=True)
    obs, _ = c.reset(seed=np.uint8(3))
    assert obs.shape == c.observation_space.shape
    c.close()


# -- actions -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "action, error, match",
    [
        ("abcd", TypeError, "must be an array of real numbers, got str"),
        ("1.0", TypeError, "got str"),
        (b"abcd", TypeError, "got bytes"),
        ([True, False, True, False], TypeError, "dtype bool"),
        (np.array([0.1, 0, 0, 0], dtype=object), TypeError, "dtype object"),
        ([Decimal("0.1")] * 4, TypeError, "dtype object"),
        ([1j, 0, 0, 0], TypeError, "dtype complex"),
        ([10**400, 0, 0, 0], ValueError, "too large for a float"),
        ([math.nan, 0, 0, 0], ValueError, "NaN or inf"),
        ([0.0, 0.0, 0.0], ValueError, r"shape \(4,\)"),
        ([[0, 0], [0, 0]], ValueError, r"shape \(4,\)"),
    ],
)
def test_flat_action_rejects(env, action, error, match):
    with pytest.raises(error, match=f"action of nmm_0 {match}|{match}") as err:
        env.step({a: action for a in env.agents})
    assert "nmm_0" in str(err.value)


def test_dict_action_names_agent_and_part():
    e = make(action_format="dict")
    e.reset(seed=0)
    acts = {a: {"task": np.zeros(2), "null": np.zeros(2)} for a in e.agents}
    acts["nmm_2"] = {"task": np.zeros(2), "null": ["x", "y"]}
    with pytest.raises(TypeError, match=r"action\['nmm_2'\]\['null'\]"):
        e.step(acts)
    e.close()


@pytest.mark.parametrize("fmt", ["flat", "dict"])
@pytest.mark.parametrize("value", [math.nan, -math.inf])
def test_a_nonfinite_float_array_action_names_the_agent_and_moves_nothing(fmt, value):
    """NaN / inf in float ndarrays (the parse's common case, checked in the core's clipping
    pass): the error names the agent (and the part) as the entry-by-entry check does, and the
    env is where it was: same state, same step count, and the next valid step runs."""
    e = make(action_format=fmt)
    e.reset(seed=0)
    e.step(_zeros(e, fmt, np.float32))
    state, steps = e.core.state, e.core.cycles.copy()
    acts = _zeros(e, fmt, np.float32)
    if fmt == "flat":
        acts["nmm_1"][2] = value
        match = r"action of nmm_1 contains NaN or inf"
    else:
        acts["nmm_1"]["null"][0] = value
        match = r"action\['nmm_1'\]\['null'\] contains NaN or inf"
    with pytest.raises(ValueError, match=match):
        e.step(acts)
    assert e.core.state is state and np.array_equal(e.core.cycles, steps)
    obs, *_ = e.step(_zeros(e, fmt, np.float64))
    assert np.array_equal(e.core.cycles, steps + 1)
    assert all(np.isfinite(o).all() for o in obs.values())
    e.close()


def _zeros(e, fmt, dtype):
    if fmt == "flat":
        return {a: np.zeros(4, dtype) for a in e.agents}
    return {a: {"task": np.zeros(2, dtype), "null": np.zeros(2, dtype)} for a in e.agents}


def test_integer_and_float32_actions_work(env):
    acts = {a: np.array([1, 0, -1, 0]) for a in env.agents}
    acts["nmm_1"] = np.float32([0.5, 0.5, 0.5, 0.5])
    acts["nmm_2"] = [2, 0.0, np.int8(0), np.float64(0)]  # 2 is clipped and counted
    _, _, _, _, infos = env.step(acts)
    assert infos["nmm_2"]["clipped"] == 1 and infos["nmm_0"]["clipped"] == 0


@pytest.mark.parametrize("fmt", ["flat", "dict"])
@pytest.mark.parametrize("bad, match", [
    (np.array([0.0, math.inf]), "NaN or inf"), (np.array([0.0, math.nan]), "NaN or inf"),
    (np.zeros(3), "shape"), (np.zeros((2, 1)), "shape"),
])
def test_float_array_actions_are_checked_like_any_other(fmt, bad, match):
    """Float ndarrays take the common case's quick path; a bad one still gets the named error."""
    e = make(action_format=fmt)
    e.reset(seed=0)
    if fmt == "flat":
        acts = {a: np.zeros(4) for a in e.agents}
        acts["nmm_1"] = np.concatenate([bad, bad]) if bad.ndim == 1 and len(bad) == 2 else bad
    else:
        acts = {a: {"task": np.zeros(2), "null": np.zeros(2)} for a in e.agents}
        acts["nmm_1"] = {"task": np.zeros(2), "null": bad}
    with pytest.raises(ValueError, match=match) as err:
        e.step(acts)
    assert "nmm_1" in str(err.value)
    e.close()


@pytest.mark.parametrize("fmt", ["flat", "dict"])
def test_float_arrays_and_lists_step_alike(fmt):
    """The quick path for float ndarrays gives exactly what the checked path gives for lists."""
    envs = [make(action_format=fmt) for _ in range(2)]
    for e in envs:
        e.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        raw = {a: rng.uniform(-1.5, 1.5, 4).astype(np.float32) for a in envs[0].agents}
        if fmt == "flat":
            fast, slow = raw, {a: v.tolist() for a, v in raw.items()}
        else:
            fast = {a: {"task": v[:2], "null": v[2:]} for a, v in raw.items()}
            slow = {a: {"task": v[:2].tolist(), "null": v[2:].tolist()} for a, v in raw.items()}
        out_fast, out_slow = envs[0].step(fast), envs[1].step(slow)
        for a in raw:
            np.testing.assert_array_equal(out_fast[0][a], out_slow[0][a])
            assert out_fast[1][a] == out_slow[1][a]
            assert out_fast[4][a] == out_slow[4][a]
    for e in envs:
        e.close()


def test_central_action_rejects_strings():
    c = CentralTransportEnv(backend="ideal")
    c.reset(seed=0)
    with pytest.raises(TypeError, match="action must be an array of real numbers"):
        c.step("0" * 12)
    with pytest.raises(TypeError, match="dtype bool"):
        c.step(np.ones(12, dtype=bool))
    c.close()


# -- lifecycle -----------------------------------------------------------------------------------
def test_step_after_close_raises_and_reset_reopens(env):
    env.close()
    with pytest.raises(RuntimeError, match="the env was closed"):
        env.step({a: np.zeros(4) for a in env.possible_agents})
    obs, _ = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents)
    env.step({a: np.zeros(4) for a in env.agents})


# -- registered ids ------------------------------------------------------------------------------
def test_example_a_id_refuses_another_scenario():
    from nmm_envs.envs import example_a_v0

    with pytest.raises(ValueError, match="ExampleA-v0 fixes scenario='example_a'"):
        example_a_v0.parallel_env(scenario="example_b", backend="ideal")
    ok = example_a_v0.parallel_env(scenario="example_a", backend="ideal")
    assert ok.scenario.name == "example_a"


def test_gymnasium_ids_refuse_contradicting_kwargs():
    with pytest.raises(ValueError, match="CentralExampleA-v0 fixes scenario"):
        gymnasium.make("nmm_envs/CentralExampleA-v0", scenario="example_b", backend="ideal")
    with pytest.raises(ValueError, match="CentralProcedural-v0 fixes procedural=True"):
        gymnasium.make("nmm_envs/CentralProcedural-v0", procedural=False, backend="ideal")
    with pytest.raises(ValueError, match="CentralExampleB-v0 fixes scenario"):
        gymnasium.make_vec("nmm_envs/CentralExampleB-v0", num_envs=2,
                           vectorization_mode="vector_entry_point", scenario="example_a")
    env = gymnasium.make("nmm_envs/CentralExampleB-v0", backend="ideal")
    assert env.unwrapped.par_env.scenario.name == "example_b"
    env.close()
    any_id = gymnasium.make("nmm_envs/CentralCoopTransport-v0", scenario="example_b",
                            backend="ideal")
    assert any_id.unwrapped.par_env.scenario.name == "example_b"
    any_id.close()


# -- infos and the placement warning ---------------------------------------------------------
def test_reset_infos_are_empty_and_adjustments_an_attribute():
    e = make()
    assert e.placement_adjustments == []
    _, infos = e.reset(seed=0)
    assert infos == {a: {} for a in e.possible_agents}
    assert any("outside the arm's reach" in line for line in e.placement_adjustments)
    e.close()


def test_step_infos_are_numbers_and_booleans(env):
    _, _, _, _, infos = env.step({a: np.zeros(4) for a in env.agents})
    for info in infos.values():
        for key, value in info.items():
            values = value.values() if key == "reward_terms" else [value]
            for v in values:
                assert isinstance(v, (bool, int, float)) and not isinstance(v, str), key
        assert info["failure"] == 0


@pytest.mark.filterwarnings("default")
def test_placement_warning_once_per_scenario():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        e = make(init_noise=0.01)
        for seed in range(4):
            e.reset(seed=seed)
        e2 = make(init_noise=0.01)
        e2.reset(seed=9)
    placed = [w for w in caught if "initial state adjusted" in str(w.message)]
    assert len(placed) == 1 and "shown once per scenario" in str(placed[0].message)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make(scenario="example_b").reset(seed=0)
    assert sum("initial state adjusted" in str(w.message) for w in caught) == 1
    e.close()
    e2.close()


# -- headless human mode ---------------------------------------------------------------------
def test_pybullet_gui_refuses_without_display(monkeypatch):
    from nmm_envs.sim.display import gui_unavailable
    from nmm_envs.sim.pybullet_world import PyBulletWorld
    from nmm_envs.task.library import resolve_scenario

    monkeypatch.delenv("DISPLAY", raising=False)
    assert gui_unavailable() == "no display: DISPLAY is not set"
    sc = resolve_scenario("example_a")
    with pytest.raises(RuntimeError, match="GUI cannot open: no display"):
        PyBulletWorld(sc.world_config(), sc.team_init(), gui=True)
    monkeypatch.setenv("DISPLAY", ":987")
    assert "X987" in gui_unavailable()


def test_human_mode_without_display_warns_and_runs(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.warns(UserWarning, match="GUI is not opened"):
        e = CoopTransportEnv(render_mode="human", action_format="flat", max_cycles=3)
    e.reset(seed=0)
    assert not e.core.config.gui
    _, _, _, _, infos = e.step({a: np.zeros(4) for a in e.agents})
    assert e.render() is None and infos["nmm_0"]["failure"] == 0
    e.close()


# -- policies ------------------------------------------------------------------------------------
@pytest.fixture
def team(env):
    obs = env.reset(seed=0)[0]
    return ZeroPolicy.from_env(env), np.stack([obs[a] for a in env.possible_agents])


def test_predict_on_a_flat_team_vector_gives_the_joint_action(team):
    pol, obs = team
    out, _ = pol.predict(obs.reshape(-1))
    assert out.shape == (12,)
    batch, _ = pol.predict(np.stack([obs.reshape(-1)] * 2))
    assert batch.shape == (2, 12)
    teams, _ = pol.predict(np.stack([obs] * 2))
    assert teams.shape == (2, 3, 4)


def test_predict_rejects_transposed_batches_and_single_agents(team):
    pol, obs = team
    with pytest.raises(ValueError, match="not a whole number of 3-robot teams"):
        pol.predict(obs.T)
    with pytest.raises(ValueError, match="not a whole number of 3-robot teams"):
        pol.predict(obs[0])
    with pytest.raises(TypeError, match="observation must be an array of real numbers"):
        pol.predict("obs")


def test_act_none_and_non_numeric_observations(team, env):
    pol, obs = team
    with pytest.raises(TypeError, match="observations must be a dict"):
        pol.act(None)
    bad = {a: obs[i] for i, a in enumerate(env.possible_agents)}
    bad["nmm_1"] = obs[1].astype(complex)
    with pytest.raises(TypeError, match="observation of nmm_1 must hold real numbers"):
        pol.act(bad)


def test_consensus_with_huge_observations_raises(env):
    obs = env.reset(seed=0)[0]
    pol = ConsensusPolicy.from_env(env)
    with pytest.raises(ValueError, match="beyond the float32 range"):
        pol.act({a: np.full_like(o, 1e20) for a, o in obs.items()})
    acts = pol.act(obs)
    assert all(np.all(np.isfinite(a)) for a in acts.values())


def test_act_batch_takes_real_numbers_only(team, env):
    pol, obs = team
    cons = ConsensusPolicy.from_env(env)
    for policy in (pol, cons):
        assert policy.act_batch(obs[None]).shape == (1, 3, 4)
        with pytest.raises(TypeError, match="obs must hold real numbers"):
            policy.act_batch(obs[None].astype(str))
        with pytest.raises(ValueError, match=r"\(B, 3, 117\)"):
            policy.act_batch(obs)
