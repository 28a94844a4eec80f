"""The batch-native core: a batch equals its singles, determinism, bad input, vector APIs."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest

import nmm_envs
from nmm_envs.envs.coop_transport import CoopTransportEnv
from nmm_envs.envs.vector import BatchTransportEnv
from nmm_envs.task.procedural import ProceduralConfig, procedural
from nmm_envs.task.transport import FAILURES, PER_AGENT_METRICS, SHARED_METRICS, TransportTask

pytestmark = pytest.mark.filterwarnings("ignore:initial state adjusted")

CASES = {
    "example_a": dict(scenario="example_a"),
    "example_b": dict(scenario="example_b"),
    "procedural": dict(procedural=True, procedural_config=ProceduralConfig(n_robots=3)),
}


def _run_singles(kwargs, seeds, actions, backend="ideal"):
    """Single envs stepped with the batch's actions, reset (unseeded) when they finish."""
    out = []
    for b, seed in enumerate(seeds):
        env = CoopTransportEnv(backend=backend, action_format="flat", **kwargs)
        obs, _ = env.reset(seed=seed)
        rows = [np.stack([obs[a] for a in env.possible_agents])]
        steps = []
        for act in actions[:, b]:
            o, r, te, tr, info = env.step({a: act[i] for i, a in enumerate(env.possible_agents)})
            a0 = env.possible_agents[0]
            final = np.stack([o[a] for a in env.possible_agents])
            rec = dict(final=final, reward=np.array([r[a] for a in env.possible_agents]),
                       term=te[a0], trunc=tr[a0], info=info)
            if te[a0] or tr[a0]:
                o, _ = env.reset()
                rec["summary"] = info[a0]["episode_summary"]
            rec["obs"] = np.stack([o[a] for a in env.possible_agents])
            steps.append(rec)
        out.append((rows[0], steps))
        env.close()
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_batch_equals_singles_across_auto_resets(case):
    kwargs = dict(CASES[case], init_noise=0.02, max_cycles=70)
    B, seed, T = 8, 11, 300
    batch = BatchTransportEnv(num_envs=B, backend="ideal", **kwargs)
    obs0, _ = batch.reset(seed=seed)
    n = batch.n_agents
    actions = np.random.default_rng(5).uniform(-1.3, 1.3, (T, B, n, 4))
    singles = _run_singles(kwargs, [seed + b for b in range(B)], actions)
    tol = dict(rtol=0, atol=1e-12)
    for b, (first, _) in enumerate(singles):
        np.testing.assert_allclose(obs0[b], first, **tol)
    resets = 0
    for k in range(T):
        obs, rew, term, trunc, info = batch.step(actions[k])
        for b, (_, steps) in enumerate(singles):
            rec = steps[k]
            assert term[b] == rec["term"] and trunc[b] == rec["trunc"], (k, b)
            np.testing.assert_allclose(rew[b], rec["reward"], **tol)
            np.testing.assert_allclose(obs[b], rec["obs"], **tol)
            a0 = batch.agents[0]
            for key in PER_AGENT_METRICS:
                if key == "saturation":
                    continue
                want = [rec["info"][a][key] for a in batch.agents]
                np.testing.assert_allclose(info[key][b], want, **tol, err_msg=key)
            for key in SHARED_METRICS:
                if key in rec["info"][a0]:
                    np.testing.assert_allclose(info[key][b], rec["info"][a0][key], **tol)
            assert info["failure"][b] == rec["info"][a0]["failure"]  # both codes
            if "summary" in rec:
                resets += 1
                assert info["_final_obs"][b] and info["_episode_summary"][b]
                np.testing.assert_allclose(info["final_obs"][b], rec["final"], **tol)
                for key, value in rec["summary"].items():
                    got = info["episode_summary"][key][b]
                    if key == "failure":
                        assert FAILURES[int(got)] == value
                    else:
                        np.testing.assert_allclose(got, float(value), **tol, err_msg=key)
    assert resets >= B * 4  # every env crossed several auto-reset boundaries
    batch.close()


def _snapshot(value):
    """A deep copy of a step's return (arrays, dicts of them, bools)."""
    if isinstance(value, dict):
        return {k: _snapshot(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return type(value)(_snapshot(v) for v in value)
    return value.copy() if isinstance(value, np.ndarray) else value


def _assert_unchanged(kept, copy, where):
    if isinstance(kept, dict):
        for k in kept:
            _assert_unchanged(kept[k], copy[k], f"{where}[{k!r}]")
    elif isinstance(kept, (tuple, list)):
        for i, (x, y) in enumerate(zip(kept, copy, strict=True)):
            _assert_unchanged(x, y, f"{where}[{i}]")
    elif isinstance(kept, np.ndarray):
        np.testing.assert_array_equal(kept, copy, err_msg=where)


def test_staggered_auto_resets_equal_singles_and_change_nothing_handed_out():
    """Envs that end at different steps (procedural paths of different lengths) are reset one
    or two at a time inside the step that ends them, rebuilding their rows of that step's
    observation in place: each env still equals its single env, the final observation's done
    rows hold the last one (the others are zeros), and no array a step returned earlier --
    observations, rewards, flags, infos -- changes afterwards."""
    cfg = ProceduralConfig(n_robots=3, n_obstacles=(0, 0), path_length=(4.0, 6.0),
                           n_segments=(1, 1), speed=(0.25, 0.25))
    kwargs = dict(procedural=True, procedural_config=cfg, init_noise=0.02)
    B, seed, T = 5, 2, 300
    batch = BatchTransportEnv(num_envs=B, backend="ideal", **kwargs)
    batch.reset(seed=seed)
    lengths = batch.core.max_cycles.copy()
    assert len(set(lengths.tolist())) == B and lengths.max() < T  # every env ends once, apart
    actions = np.random.default_rng(3).uniform(-1.2, 1.2, (T, B, 3, 4))
    singles = _run_singles(kwargs, [seed + b for b in range(B)], actions)
    kept, copies, ended_at = [], [], []
    for k in range(T):
        out = batch.step(actions[k])
        kept.append(out)
        copies.append(_snapshot(out))
        obs, _, term, trunc, info = out
        done = term | trunc
        if done.any():
            ended_at.append(k)
            np.testing.assert_array_equal(info["final_obs"][~done], 0.0)
        for b, (_, steps) in enumerate(singles):
            rec = steps[k]
            assert term[b] == rec["term"] and trunc[b] == rec["trunc"], (k, b)
            np.testing.assert_allclose(obs[b], rec["obs"], rtol=0, atol=1e-12)
            if done[b]:
                np.testing.assert_allclose(info["final_obs"][b], rec["final"], rtol=0,
                                           atol=1e-12)
    assert len(ended_at) >= B  # the envs' episodes ended at different steps
    for k, (x, y) in enumerate(zip(kept, copies, strict=True)):
        _assert_unchanged(x, y, f"step {k}")
    batch.close()


def test_bitwise_determinism_and_seed_sensitivity():
    def roll(seed):
        env = nmm_envs.make_env("procedural", num_envs=6, init_noise=0.02, max_cycles=30)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        traj = [obs]
        for _ in range(60):
            obs, rew, *_ = env.step(rng.uniform(-1, 1, (6, env.n_agents, 4)))
            traj += [obs, rew]
        return traj

    a, b, c = roll(3), roll(3), roll(4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_pickling_keeps_the_batch_and_central_vector_env_arguments():
    """A pickled batch (or its Gymnasium vector view, from make_vec) is a new batch of the same
    envs (EzPickle, as the PettingZoo env), picklable also after steps: seeded alike, it
    repeats the original's episode."""
    import pickle

    batch = nmm_envs.make_env("example_b", num_envs=2, max_cycles=6, init_noise=0.01)
    central = gymnasium.make_vec("nmm_envs/CentralExampleA-v0", num_envs=3, max_cycles=6,
                                 vectorization_mode="vector_entry_point", backend="ideal")
    for env, shape in ((batch, (2, 3, 4)), (central, (3, 12))):
        rng = np.random.default_rng(4)
        actions = rng.uniform(-1, 1, (4,) + shape)
        first, _ = env.reset(seed=7)
        runs = [[env.step(a)[:2] for a in actions]]
        clone = pickle.loads(pickle.dumps(env))  # after steps
        assert clone.num_envs == env.num_envs and type(clone) is type(env)
        again, _ = clone.reset(seed=7)
        np.testing.assert_array_equal(again, first)
        runs.append([clone.step(a)[:2] for a in actions])
        for (o1, r1), (o2, r2) in zip(*runs, strict=True):
            np.testing.assert_array_equal(o1, o2)
            np.testing.assert_array_equal(r1, r2)
        env.close()
        clone.close()


def test_step_returns_new_arrays_that_later_steps_leave_alone():
    """What a step hands out (observations, rewards, episode ends, infos) is never written by
    a later step or auto-reset, and the rewards hold their own memory (a rollout kept as a
    list of reward arrays keeps nothing else alive)."""
    env = nmm_envs.make_env("example_a", num_envs=3, max_cycles=4)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    kept = []
    for _ in range(9):  # two auto-resets
        obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, (3, env.n_agents, 4)))
        assert rew.base is None and rew.shape == (3, env.n_agents)
        items = [obs, rew, term, trunc, info["clipped"], info["failure"], info["delivered"],
                 *(info[k] for k in PER_AGENT_METRICS + SHARED_METRICS),
                 *info["reward_terms"].values()]
        kept.append((items, [x.copy() for x in items]))
    assert kept[3][0][3].all()  # truncated at max_cycles
    for items, copies in kept:
        for x, y in zip(items, copies, strict=True):
            np.testing.assert_array_equal(x, y)
    env.close()


def test_procedural_batch_holds_a_different_instance_per_env():
    env = nmm_envs.make_env("procedural", num_envs=4)
    env.reset(seed=0)
    names = {sc.baseline.vertices.tobytes() for sc in env.scenarios}
    assert len(names) == 4
    assert env.core.task.baselines.mode == "stacked"


def test_a_bad_env_index_to_restart_is_refused_before_any_env_changes():
    """``restart`` / ``reset_envs`` take env indices in 0..B-1: an index out of range (negative
    ones included) or not an int raises ValueError naming it, before any env's generator or
    state is touched (the batch then runs on exactly as an untouched one)."""
    envs = [nmm_envs.make_env("example_a", num_envs=4, init_noise=0.02) for _ in range(2)]
    for env in envs:
        env.reset(seed=9)
    core = envs[0].core
    for bad, match in (([7], "env index 7 out of range 0..3"),
                       ([1, -1], "env index -1 out of range 0..3"),
                       ([1.5], "index must hold env indices")):
        for call in (core.restart, core.reset_envs):
            with pytest.raises(ValueError, match=match):
                call(bad)
    rng = np.random.default_rng(0)
    for k in range(5):
        a = rng.uniform(-1, 1, (4, 3, 4))
        outs = [env.step(a)[0] for env in envs]
        if k == 2:
            outs = [env.core.restart([3]) for env in envs]
        np.testing.assert_array_equal(outs[0], outs[1])
    for env in envs:
        env.close()


def test_bad_input_names_the_env_index_and_agent():
    env = BatchTransportEnv(num_envs=4)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((4, 3, 4)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4, 3, 4\)"):
        env.step(np.zeros((4, 4)))
    bad = np.zeros((4, 3, 4))
    bad[2, 1, 3] = np.nan
    with pytest.raises(ValueError, match="env 2, agent 'nmm_1'"):
        env.step(bad)
    bad[2, 1, 3] = np.inf
    with pytest.raises(ValueError, match="env 2, agent 'nmm_1'"):
        env.step(bad)
    huge = np.full((4, 3, 4), 1.5e308)  # finite, though their sum overflows: clipped, not refused
    huge[0, 2, 1] = -1.5e308
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # and no overflow warning on the way
        *_, infos = env.step(huge)
    assert (infos["clipped"] == 4).all()
    huge[3, 0, 0] = -np.inf  # an inf among huge entries is still named
    with pytest.raises(ValueError, match="env 3, agent 'nmm_0'"):
        env.step(huge)
    for junk in (np.full((4, 3, 4), "a"), np.zeros((4, 3, 4), dtype=bool),
                 np.zeros((4, 3, 4), dtype=complex), np.zeros((4, 3, 4), dtype=object)):
        with pytest.raises(TypeError, match="actions"):
            env.step(junk)
    with pytest.raises(ValueError, match="nmm_2"):
        env.step({"nmm_0": np.zeros((4, 4)), "nmm_1": np.zeros((4, 4))})
    with pytest.raises(ValueError, match=r"actions\['nmm_0'\] must have shape \(4, 4\)"):
        env.step({a: np.zeros((3, 4)) for a in env.agents})
    obs, *_ = env.step({a: np.zeros((4, 4)) for a in env.agents})  # the dict form works
    assert obs.shape == (4, 3, env.observation_layout.size)
    with pytest.raises(ValueError, match="num_envs"):
        BatchTransportEnv(num_envs=0)
    with pytest.raises(TypeError, match="num_envs"):
        BatchTransportEnv(num_envs=2.5)
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros((4, 3, 4)))


def test_the_core_refuses_non_finite_actions_before_the_world_moves():
    """The world steps the core's commands unchecked: the core itself refuses a NaN / inf
    action (env and agent index) and leaves every env where it was."""
    env = nmm_envs.make_env("example_a", num_envs=2)
    env.reset(seed=0)
    env.step(np.zeros((2, 3, 4)))
    core = env.core
    state, steps = core.state, core.cycles.copy()
    for value in (np.nan, np.inf):
        bad = np.zeros((2, 3, 4))
        bad[1, 2, 3] = value
        with pytest.raises(ValueError, match="NaN or inf in env 1, agent 2"):
            core.step(bad)
        assert core.state is state and np.array_equal(core.cycles, steps)
    obs, *_ = env.step(np.zeros((2, 3, 4)))
    assert np.isfinite(obs).all() and np.array_equal(core.cycles, steps + 1)


def test_mixed_team_sizes_in_one_batch_are_refused():
    with pytest.raises(ValueError, match="env 1.*3 robots, the batch has 2"):
        TransportTask([procedural(7, n_robots=2), procedural(0, n_robots=3)])


@pytest.mark.parametrize("env_id", [i for i in gymnasium.registry if i.startswith("nmm_envs/C")])
def test_make_vec_vector_entry_point_for_every_central_id(env_id):
    env = gymnasium.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point",
                             backend="ideal", max_cycles=5)
    assert isinstance(env, gymnasium.vector.VectorEnv)
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    obs, _ = env.reset(seed=1)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
    for _ in range(5):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert rew.shape == (3,) and np.isfinite(obs).all()
    assert trunc.all() and info["_final_obs"].all()
    assert info["final_obs"].shape == obs.shape
    env.close()


@pytest.mark.parametrize("kwargs", [
    dict(scenario="example_b"),
    dict(scenario="procedural", neighbour_slots=3,
         procedural_config=ProceduralConfig(n_robots=4, n_obstacles=(2, 4))),
], ids=["example_b", "procedural_slots"])
def test_observation_of_reset_rows_equals_a_full_rebuild(kwargs):
    """After a partial reset the observation rebuilds only the reset envs' rows (in a copy):
    equal to building every row, and the observation handed out before is left as it was."""
    env = nmm_envs.make_env(num_envs=6, **kwargs)
    env.reset(seed=4)
    rng = np.random.default_rng(0)
    core = env.core
    for index in ([2], [0, 5], [1, 3, 4], [2]):
        for _ in range(3):
            env.step(rng.uniform(-1.2, 1.2, (6, env.n_agents, 4)))
        before = core.obs
        kept = before.copy()
        core.reset_envs(index)
        rebuilt = core.observe(index)
        full = core.observe()
        assert rebuilt is not before and rebuilt.dtype == np.float32
        np.testing.assert_array_equal(rebuilt, full)
        np.testing.assert_array_equal(before, kept)
        changed = np.any(rebuilt != kept, axis=(1, 2))
        assert set(np.nonzero(changed)[0]) == set(index)  # only the reset envs' rows differ
    assert core.task.obstacles.valid.any() or kwargs["scenario"] == "example_b"
    with pytest.raises(ValueError, match="out must be a float32 array"):
        core.layout.build_served(core.state, core.task.served(), core.task.obstacles,
                                 core.task.adjacency, (core.cycles, 0.1, np.ones(6)), rows=[0],
                                 out=None)
    env.close()


def test_neighbour_slots_make_the_observation_team_size_agnostic():
    sizes = set()
    for n in (2, 3, 5):
        env = nmm_envs.make_env("procedural", num_envs=2, neighbour_slots=4,
                                procedural_config=ProceduralConfig(n_robots=n, graphs="ring"))
        obs, _ = env.reset(seed=n)
        sizes.add(obs.shape[-1])
        nb = env.observation_layout.unpack(obs)["neighbours"]  # (B, n, 4, 11)
        adj = env.core.task.adjacency
        np.testing.assert_array_equal(nb[..., 0].sum(axis=-1), adj.sum(axis=-1))
        live = nb[..., 0] > 0
        dist = np.where(live, np.hypot(nb[..., 1], nb[..., 2]), 1e9)
        assert np.all(np.diff(dist, axis=-1)[live[..., 1:]] >= 0)  # nearest first
    assert len(sizes) == 1


def test_sb3_ppo_trains_through_the_agent_slot_vec_env():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from baselines.sb3_env import make_shared_vec_env

    venv = make_shared_vec_env(16, scenario="example_a", backend="ideal", max_cycles=40)
    assert venv.num_envs == 48
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=256, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=3 * 48 * 32)
    assert model.num_timesteps >= 3 * 48 * 32
    ep = model.ep_info_buffer
    assert len(ep) >= 48 and all(np.isfinite(e["r"]) for e in ep)
    venv.close()


@pytest.mark.parametrize("workers", [0, 2])
def test_pybullet_batch_equals_singles(workers):
    B, T = 3, 15
    batch = BatchTransportEnv(num_envs=B, scenario="example_a", backend="pybullet",
                              workers=workers, init_noise=0.02, max_cycles=10)
    obs, _ = batch.reset(seed=2)
    actions = np.random.default_rng(1).uniform(-1, 1, (T, B, 3, 4))
    singles = _run_singles(dict(scenario="example_a", init_noise=0.02, max_cycles=10),
                           [2 + b for b in range(B)], actions, backend="pybullet")
    for k in range(T):
        obs, rew, term, trunc, info = batch.step(actions[k])
        for b, (_, steps) in enumerate(singles):
            np.testing.assert_allclose(obs[b], steps[k]["obs"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(rew[b], steps[k]["reward"], rtol=0, atol=1e-12)
            assert trunc[b] == steps[k]["trunc"]
    batch.close()


def test_batched_detection_equals_the_single_structure_prediction():
    """The task's detection (one compiled pass with bounding circles) against
    ``geometry.predict_detections`` on every env of a procedural batch and Example B."""
    from nmm_envs.task.geometry import predict_detections
    from nmm_envs.task.virtual_structure import VirtualStructure

    rng = np.random.default_rng(0)
    for maker in (lambda: nmm_envs.make_env("example_b", num_envs=6),
                  lambda: nmm_envs.make_env("procedural", num_envs=6,
                                            procedural_config=ProceduralConfig(
                                                n_robots=4, n_obstacles=(3, 4)))):
        env = maker()
        env.reset(seed=1)
        task = env.core.task
        checked = hits = 0
        for _ in range(40):
            ends = np.array([sc.sigma_end for sc in env.scenarios])
            # away from the end, where the task caps sigma and predict_detections does not
            task._sigma = rng.uniform(0, 0.8, (6, 2, env.n_agents)) * ends[:, None, None]
            near = task._detect(slice(None), task._sigma, task.T * task._v_s, task._sigma_end,
                                task.obstacles.valid)
            for b, sc in enumerate(env.scenarios):
                vs = VirtualStructure(sc.baseline, sc.base_offsets, sc.v_s)
                tr = sc.transform
                want = predict_detections(vs, task._sigma[b, 1], sc.boxes, tr.detection_range,
                                          sc.control_period, task.horizon + 1,
                                          tr.lookahead_steps, scale=tr.a)
                np.testing.assert_array_equal(near[b], want)
                checked += 1
                hits += int(want.any())
        assert checked == 240 and 0 < hits < checked  # both outcomes occurred
        env.close()
