"""Property-based tests (hypothesis) of issue 13: every input runs or is refused clearly.

Over constructor keyword arguments, ``reset`` seeds and options, and actions: every example
either runs with finite observations inside the observation space, or raises ``ValueError`` /
``TypeError`` (and a refused action leaves the env as it was). Runs on the ideal backend: the
examples must be cheap. Profiles: ``ci`` (1,000 examples per property, loaded when
``CI=true``; ``.ci/run`` sets it) and ``dev`` (the default, 40 examples).
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.task.procedural import ProceduralConfig
from nmm_envs.task.transport import RewardWeights

settings.register_profile(
    "ci", max_examples=1000, deadline=None, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", max_examples=40, deadline=None)
settings.load_profile("ci" if os.environ.get("CI", "").lower() == "true" else "dev")

pytestmark = pytest.mark.filterwarnings("ignore:initial state adjusted")

REFUSED = (ValueError, TypeError)

# -- strategies ----------------------------------------------------------------------------------
junk = st.one_of(
    st.text(max_size=4), st.binary(max_size=4), st.floats(allow_nan=True), st.booleans(),
    st.complex_numbers(max_magnitude=2), st.just(None), st.just([1, 2]), st.just({"a": 1}),
    st.just(np.zeros(2)), st.just(Decimal("1.5")), st.integers(-(10**30), 10**30),
)


def mostly(valid, invalid=junk, odds: int = 8):
    """``valid`` but once in ``odds`` draws ``invalid`` (most examples get past the checks)."""
    return st.integers(1, odds).flatmap(lambda k: invalid if k == 1 else valid)


def ints(lo: int, hi: int):
    """Python or numpy ints in [lo, hi]."""
    return st.one_of(st.integers(lo, hi), st.integers(lo, hi).map(np.int64))


kwargs_strategy = st.fixed_dictionaries(
    # PyBullet is too slow for the bulk: the backend is "ideal", else refused
    {"backend": mostly(st.just("ideal"), st.one_of(st.text(max_size=3), junk))},
    optional={
        "scenario": mostly(
            st.sampled_from(["example_a", "example_b", "procedural:3"]),
            st.one_of(st.sampled_from(["procedural:x", "c"]), junk),
        ),
        "max_cycles": mostly(st.one_of(st.none(), ints(1, 40)),
                             st.one_of(ints(-2, 0), st.just(math.inf), junk)),
        "preview_horizon": mostly(ints(1, 12), st.one_of(ints(-1, 0), junk)),
        "obstacle_slots": mostly(ints(0, 8), st.one_of(st.just(-1), st.just(math.inf), junk)),
        "neighbour_slots": mostly(st.one_of(st.none(), ints(1, 4)), st.one_of(ints(-1, 0), junk)),
        "init_noise": mostly(st.one_of(st.floats(0, 1), st.sampled_from([0, 1])),
                             st.one_of(st.floats(-1, 2), st.just(1e300), junk)),
        "terminate_on_collision": mostly(st.booleans()),
        "procedural": mostly(st.one_of(st.booleans(), st.booleans().map(np.bool_))),
        "procedural_config": mostly(
            st.one_of(st.just(None), st.just(ProceduralConfig(n_robots=3)))),
        "reward_weights": mostly(st.one_of(st.just(None), st.just(RewardWeights()))),
        "action_format": mostly(st.sampled_from(["dict", "flat"])),
        "render_mode": mostly(st.sampled_from([None, "rgb_array"])),
        "render_size": mostly(st.tuples(ints(32, 128), ints(32, 128)),
                              st.one_of(st.tuples(ints(0, 5000), ints(0, 5000)), junk)),
    },
)


def _check_obs(env, obs) -> None:
    assert set(obs) == set(env.possible_agents)
    for agent, o in obs.items():
        assert np.all(np.isfinite(o)), agent
        assert env.observation_space(agent).contains(o), agent


def _zero_action(env):
    if env.action_format == "flat":
        return np.zeros(4, np.float32)
    return {"task": np.zeros(2, np.float32), "null": np.zeros(2, np.float32)}


@given(kwargs=kwargs_strategy)
def test_constructor_kwargs_run_or_are_refused(kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            env = CoopTransportEnv(**kwargs)
        except REFUSED as err:
            event(f"refused: {type(err).__name__}")
            return
    event("ran")
    try:
        assert env.backend == "ideal"
        obs, infos = env.reset(seed=0)
        _check_obs(env, obs)
        assert infos == {a: {} for a in env.agents}
        obs, rewards, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        _check_obs(env, obs)
        assert all(math.isfinite(r) for r in rewards.values())
        if env.render_mode == "rgb_array" and max(env.render_size) <= 256:
            frame = env.render()
            assert frame.shape == (env.render_size[1], env.render_size[0], 3)
    finally:
        env.close()


# -- reset seeds and options ---------------------------------------------------------------------
@functools.cache
def _noisy_env() -> CoopTransportEnv:
    return CoopTransportEnv(backend="ideal", action_format="flat", init_noise=0.05, max_cycles=3)


seeds = mostly(
    st.one_of(st.none(), st.integers(0, 2**70), st.integers(0, 2**31).map(np.int64),
              st.integers(0, 255).map(np.uint8)),
    st.one_of(st.integers(-5, -1), junk),
)
options = mostly(st.one_of(st.none(), st.dictionaries(st.text(max_size=3), st.integers(),
                                                      max_size=2)))


@given(seed=seeds, opts=options)
def test_reset_seeds_and_options_run_or_are_refused(seed, opts):
    env = _noisy_env()
    try:
        obs, infos = env.reset(seed=seed, options=opts)
    except REFUSED:
        event("refused")
        return
    event("ran")
    _check_obs(env, obs)
    assert infos == {a: {} for a in env.agents}
    if seed is not None:  # seeded: the same start again
        again, _ = env.reset(seed=int(seed))
        for a in obs:
            np.testing.assert_array_equal(obs[a], again[a])


# -- actions -------------------------------------------------------------------------------------
# finite reals (beyond [-1, 1] too: clipped), else NaN/inf, ints beyond float range, junk
entry = mostly(st.one_of(st.floats(-3, 3), st.floats(-1e300, 1e300), st.integers(-3, 3)),
               st.one_of(st.floats(allow_nan=True), st.integers(-(10**400), 10**400), junk),
               odds=32)


def vector(k: int):
    return mostly(
        st.one_of(
            st.lists(entry, min_size=k, max_size=k),
            st.lists(st.floats(-3, 3), min_size=k, max_size=k).map(np.float32),
            st.lists(st.integers(-3, 3), min_size=k, max_size=k).map(np.array),
        ),
        st.one_of(
            st.lists(st.floats(-3, 3), max_size=6),
            st.lists(st.floats(-3, 3), min_size=k, max_size=k).map(
                lambda v: np.array(v, dtype=object)),
            junk,
        ),
        odds=16,
    )


vector4, vector2 = vector(4), vector(2)
dict_action = mostly(st.fixed_dictionaries({"task": vector2, "null": vector2}),
                     st.one_of(st.dictionaries(st.sampled_from(["task", "null", "x"]), vector2),
                               junk), odds=16)


@functools.cache
def _env(action_format: str) -> CoopTransportEnv:
    env = CoopTransportEnv(backend="ideal", action_format=action_format, max_cycles=5)
    env.reset(seed=0)
    return env


def _actions(action_format: str):
    one = vector4 if action_format == "flat" else dict_action
    agents = st.sampled_from(["nmm_0", "nmm_1", "nmm_2", "nmm_7", 0])
    return mostly(
        st.fixed_dictionaries({"nmm_0": one, "nmm_1": one, "nmm_2": one}),
        st.one_of(st.dictionaries(agents, one, max_size=4), junk),
    )


@pytest.mark.parametrize("action_format", ["flat", "dict"])
@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_actions_run_or_are_refused(action_format, data):
    env = _env(action_format)
    if not env.agents:
        env.reset(seed=0)
    actions = data.draw(_actions(action_format))
    before = (env.core.cycles.copy(), env.state().copy())
    try:
        obs, rewards, terms, truncs, infos = env.step(actions)
    except REFUSED:
        event("refused")
        # refused before anything moved: same step count and state, and the env still steps
        assert np.array_equal(env.core.cycles, before[0])
        np.testing.assert_array_equal(env.state(), before[1])
        env.step({a: _zero_action(env) for a in env.agents})
        return
    event("ran")
    _check_obs(env, obs)
    assert all(math.isfinite(r) for r in rewards.values())
    assert all(0 <= info["clipped"] <= 4 for info in infos.values())
