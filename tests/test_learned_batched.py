"""Training on the batched core, the data-only checkpoint, and checkpoints that cannot run code.

A tiny PPO run on a mixture of batched ideal envs (teams of 2 and 5, ``neighbour_slots=4``)
is saved, reloaded through the data-only path and acted through the policy interface on teams
of 2, 3, 5 and 8; crafted pickle payloads (a ``policy.pt`` and an SB3 ``.zip``) must not run.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import warnings
import zipfile

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch  # noqa: E402

from baselines import registry  # noqa: E402
from baselines.mixture import MixtureVecEnv, make_mixture_vec_env, parse_mixture  # noqa: E402
from baselines.train import train  # noqa: E402
from nmm_envs.envs.coop_transport import CoopTransportEnv  # noqa: E402
from nmm_envs.envs.vector import BatchTransportEnv  # noqa: E402
from nmm_envs.task.procedural import ProceduralConfig  # noqa: E402
from policies.learned import LearnedPolicy, to_neighbour_slots  # noqa: E402
from policies.learned_format import load_data_policy  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="initial state adjusted")
        warnings.filterwarnings("ignore", message=".*mini-batch size.*")
        yield


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mix") / "run"
    train([
        "--mixture", "example_a:2,proc2:2,proc5:1", "--max-cycles", "15", "--n-steps", "16",
        "--batch-size", "64", "--n-epochs", "2", "--total-steps", "600", "--normalize",
        "--obs-transform", "relative", "--log-std-init", "-1", "--net-arch", "16,16",
        "--actuators", "robust",
        "--eval-every", "300", "--eval-episodes", "1", "--eval-max-cycles", "12",
        "--no-progress", "--seed", "3", "--out", str(out),
    ])
    return out


def _procedural_env(n: int, **kw) -> CoopTransportEnv:
    return CoopTransportEnv(procedural=True, procedural_config=ProceduralConfig(n_robots=n),
                            backend="ideal", max_cycles=10, **kw)


def test_mixture_run_writes_data_checkpoint_and_eval(run):
    meta = json.loads((run / "policy.json").read_text())
    assert meta["format"] == "nmm_envs-policy" and meta["layout"]["neighbour_slots"] == 4
    assert meta["hidden"] == [16, 16] and meta["obs_norm"] is not None
    assert meta["training"]["agent_steps"] >= 600
    config = json.loads((run / "config.json").read_text())
    assert config["scenario_name"].startswith("mixture(")
    rows = (run / "eval.csv").read_text().splitlines()
    assert rows[0].startswith("agent_steps,wall_s,success,rms_ee,ExampleA-v0_success")
    assert len(rows) >= 3  # two periodic evaluations and the final one
    assert (run / "best" / "policy.pt").is_file()


def test_data_policy_matches_the_sb3_actor(run):
    """The numpy actor of policy.pt reproduces SB3's deterministic predict exactly."""
    from stable_baselines3 import PPO

    model = PPO.load(run / "model.zip", device="cpu")  # our own file, to compare against
    net = load_data_policy(run)
    x = np.random.default_rng(0).normal(size=(7, net.obs_size)).astype(np.float32) * 3
    mean, _ = model.predict(net.normalise(x), deterministic=True)
    np.testing.assert_allclose(net(x), mean, atol=1e-5)


@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_one_checkpoint_acts_for_every_team_size(run, n):
    env = _procedural_env(n)  # the env's own full layout: n - 1 neighbour rows
    policy = LearnedPolicy.from_env(env, path=run)
    assert policy.kind == "data" and policy.slots == 4
    obs, _ = env.reset(seed=n)
    steps = 0
    while env.agents:
        actions = policy.act(obs)
        assert set(actions) == set(env.agents)
        assert all(np.all(np.abs(a["task"]) <= 1) for a in actions.values())
        obs, _, _, _, _ = env.step(actions)
        steps += 1
    assert steps == 10
    # act_batch on a batch of teams agrees with act on each team
    batch = BatchTransportEnv(num_envs=3, procedural=True,
                              procedural_config=ProceduralConfig(n_robots=n), backend="ideal")
    bobs, _ = batch.reset(seed=1)
    pol_b = LearnedPolicy(batch.scenario, batch.observation_layout, "flat", path=run)
    acts = pol_b.act_batch(bobs)
    assert acts.shape == (3, n, 4)
    # float32 network: the BLAS kernels depend on the batch's row count, so the two forward
    # passes agree to rounding only (1e-5 relative seen on an AMD EPYC machine); a wrong row
    # or agent order would differ by the actions themselves (~1e-3 and more here)
    np.testing.assert_allclose(acts[1], pol_b.act_array(bobs[1]), rtol=1e-4, atol=1e-7)
    assert not np.allclose(acts[1], acts[1][::-1], rtol=1e-4, atol=1e-7)  # rows distinguishable


def test_slotted_env_and_remapped_full_layout_act_the_same(run):
    kw = dict(procedural=True, procedural_config=ProceduralConfig(n_robots=5), backend="ideal")
    full, slotted = BatchTransportEnv(2, **kw), BatchTransportEnv(2, neighbour_slots=4, **kw)
    o_full, _ = full.reset(seed=4)
    o_slot, _ = slotted.reset(seed=4)
    np.testing.assert_array_equal(to_neighbour_slots(o_full, full.observation_layout, 4), o_slot)
    a = LearnedPolicy(full.scenario, full.observation_layout, path=run).act_batch(o_full)
    b = LearnedPolicy(slotted.scenario, slotted.observation_layout, path=run).act_batch(o_slot)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_neighbour_slots_remap_matches_the_env_for_every_size():
    rng = np.random.default_rng(0)
    for n in (2, 3, 6, 8):
        kw = dict(procedural=True, procedural_config=ProceduralConfig(n_robots=n),
                  backend="ideal")
        e1, e2 = BatchTransportEnv(3, **kw), BatchTransportEnv(3, neighbour_slots=3, **kw)
        o1, _ = e1.reset(seed=n)
        o2, _ = e2.reset(seed=n)
        for _ in range(4):
            a = rng.uniform(-1, 1, (3, n, 4))
            o1, *_ = e1.step(a)
            o2, *_ = e2.step(a)
        np.testing.assert_array_equal(to_neighbour_slots(o1, e1.observation_layout, 3), o2)


def test_mixture_vec_env_concatenates_slots_and_bootstraps_truncation():
    venv = make_mixture_vec_env("proc2:2,proc3:1", neighbour_slots=2, max_cycles=3)
    assert isinstance(venv, MixtureVecEnv) and venv.num_envs == 2 * 2 + 3
    assert venv.slot_names == ["proc2"] * 4 + ["proc3"] * 3
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (7, venv.observation_space.shape[0])
    for _ in range(3):
        obs, rew, done, infos = venv.step(np.zeros((7, 4), np.float32))
    assert done.all() and rew.shape == (7,)
    assert all(i["TimeLimit.truncated"] and i["terminal_observation"].shape == obs.shape[1:]
               for i in infos)
    venv.close()
    with pytest.raises(ValueError, match="procN"):
        parse_mixture("proc9:4")
    with pytest.raises(ValueError, match="twice"):
        parse_mixture("proc2:1,proc2:3")


def _payload(marker) -> bytes:
    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    return pickle.dumps({"head.weight": Payload()})


def test_payload_is_live(tmp_path):
    """The payload of the tests below does run when unpickled (so their checks can fail)."""
    marker = tmp_path / "RAN"
    pickle.loads(_payload(marker))
    assert marker.exists()


def test_crafted_policy_pt_is_refused_without_running(run, tmp_path):
    marker = tmp_path / "PWNED"
    bad = tmp_path / "ckpt"
    bad.mkdir()
    (bad / "policy.json").write_text((run / "policy.json").read_text())
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:  # torch's zip layout, with a malicious data.pkl
        z.writestr("archive/data.pkl", _payload(marker))
        z.writestr("archive/version", "3\n")
    (bad / "policy.pt").write_bytes(buf.getvalue())
    env = _procedural_env(3)
    with pytest.raises(ValueError, match="not a weights-only tensor file"):
        LearnedPolicy.from_env(env, path=bad)
    (bad / "policy.pt").write_bytes(_payload(marker))  # a bare pickle
    with pytest.raises(ValueError, match="refusing"):
        LearnedPolicy.from_env(env, path=bad)
    spec = registry.resolve(f"sb3:{bad}")
    with pytest.raises(registry.PolicyError, match="refusing"):
        spec.build(env)
    assert not marker.exists()


def test_crafted_sb3_zip_is_refused_by_default(tmp_path):
    marker = tmp_path / "PWNED"
    bad = tmp_path / "model.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("data", json.dumps(
            {"policy_class": {":serialized:": base64.b64encode(_payload(marker)).decode()}}))
        z.writestr("pytorch_variables.pth", b"")
    env = _procedural_env(2)
    with pytest.raises(ValueError, match="allow_pickle=True"):
        LearnedPolicy.from_env(env, path=bad)
    with pytest.raises(ValueError, match="allow_pickle=True"):
        LearnedPolicy.from_env(env, path=tmp_path)  # a folder holding model.zip
    with pytest.raises(registry.PolicyError, match="sb3-unsafe:"):
        registry.resolve(f"sb3:{bad}")
    assert not marker.exists()
    spec = registry.resolve(f"sb3-unsafe:{bad}")  # the opt-in resolves; loading would unpickle
    assert spec.kwargs == {"allow_pickle": True}


def test_registry_lists_data_checkpoints_only(run, tmp_path, monkeypatch):
    ck = tmp_path / "checkpoints"
    (ck / "good").mkdir(parents=True)
    for f in ("policy.pt", "policy.json"):
        (ck / "good" / f).write_bytes((run / f).read_bytes())
    (ck / "legacy").mkdir()
    (ck / "legacy" / "model.zip").write_bytes((run / "model.zip").read_bytes())
    monkeypatch.setattr(registry, "CHECKPOINT_DIR", ck)
    names = [p for p in registry.default_policies() if p.startswith("sb3")]
    assert len(names) == 1 and names[0].endswith("good")
    spec = registry.resolve(names[0])
    policy = spec.build(_procedural_env(8))
    assert policy.kind == "data"


def test_stagger_desynchronises_first_episodes():
    venv = make_mixture_vec_env("proc2:3,example_a:2", neighbour_slots=4, max_cycles=10,
                                stagger=True)
    venv.seed(0)
    venv.reset()
    ends = []
    for _ in range(25):
        _, _, done, infos = venv.step(np.zeros((venv.num_envs, 4), np.float32))
        ends.append(done.copy())
        for s in np.nonzero(done)[0]:
            assert infos[s]["TimeLimit.truncated"] and "terminal_observation" in infos[s]
    ends = np.array(ends)  # (steps, slots)
    first = ends.argmax(axis=0)
    assert len(set(first.tolist())) > 1  # envs end their first episode at different steps
    assert (first < 9).all()
    for s in range(venv.num_envs):  # after the cut, full 10-step episodes
        later = np.nonzero(ends[:, s])[0]
        assert np.all(np.diff(later) == 10)
    venv.close()


def test_bounded_reward_ranks_tracking_above_standing_still():
    from baselines.rewards import bounded_tracking_reward

    venv = make_mixture_vec_env("example_a:2,proc3:2", neighbour_slots=4, max_cycles=200,
                                reward_fn=bounded_tracking_reward)
    sl = venv.parts[0].observation_layout.slices

    def pd(o):  # a plain PD law with reference feedforward on the observation
        a = np.zeros((len(o), 4))
        for j, p in enumerate(("ee", "base")):
            err = o[:, sl[f"{p}_ref_pos"]][:, :2]
            dv = o[:, sl[f"{p}_ref_vel"]][:, :2] - o[:, sl[f"{p}_vel"]]
            a[:, 2 * j : 2 * j + 2] = err + 2 * dv + o[:, sl[f"{p}_ref_acc"]]
        return np.clip(a, -1, 1)

    totals = {}
    for name, act in (("zero", lambda o: np.zeros((len(o), 4))), ("pd", pd)):
        venv.seed(0)
        obs, total = venv.reset(), 0.0
        for _ in range(150):
            obs, rew, _, _ = venv.step(act(obs))
            assert np.all(np.isfinite(rew)) and rew.max() <= 2.6 + 1e-9
            total += rew.mean()
        totals[name] = total
    assert totals["pd"] > 2 * totals["zero"]


@pytest.mark.parametrize("kind", ["tracking", "tracking_scaled"])
def test_tracking_transform_keeps_only_tracking_fields(kind):
    from policies.learned import TRACKING_FIELDS, TRACKING_SCALES, transform_observation

    env = BatchTransportEnv(2, procedural=True, procedural_config=ProceduralConfig(n_robots=3),
                            backend="ideal", neighbour_slots=4)
    obs, _ = env.reset(seed=0)
    layout = env.observation_layout
    out = layout.unpack(transform_observation(obs, layout, kind))
    raw = layout.unpack(obs)
    for name, value in out.items():
        if name in TRACKING_FIELDS:
            scale = TRACKING_SCALES[name] if kind == "tracking_scaled" else 1.0
            np.testing.assert_allclose(value, raw[name] / scale, rtol=1e-6)
        else:
            assert not value.any(), name


def test_actuator_randomisation_rejects_bad_ranges():
    from baselines.actuators import ActuatorRandomisation

    for kw, word in ((dict(gain=(0.0, 1.0)), "gain"), (dict(gain=(1.2, 1.0)), "gain"),
                     (dict(coupling=(-0.1, 0.5)), "coupling"), (dict(lag=(0.0, 1.0)), "lag"),
                     (dict(lag=(0.5, 1.5)), "lag"), (dict(gain=(1.0, np.nan)), "gain")):
        with pytest.raises(ValueError, match=word):
            ActuatorRandomisation(**kw)


def test_actuator_model_applies_gain_coupling_and_lag():
    from baselines.actuators import ActuatorModel, ActuatorRandomisation

    spec = ActuatorRandomisation(gain=(0.8, 0.8), coupling=(0.25, 0.25), lag=(0.5, 0.5))
    model = ActuatorModel(spec, 2, 3, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    prev = np.zeros((2, 3, 4))
    for _ in range(3):
        a = rng.uniform(-1, 1, (2, 3, 4))
        target = a.copy()
        target[..., :2] = 0.75 * a[..., :2] + 0.25 * a[..., :2].mean(axis=1, keepdims=True)
        prev = prev + 0.5 * (0.8 * target - prev)
        np.testing.assert_allclose(model.apply(a), prev, rtol=0, atol=1e-15)
    model.redraw([1])  # a new episode of env 1: its memory restarts, env 0 keeps its own
    assert not model.prev[1].any() and np.array_equal(model.prev[0], prev[0])


def test_actuator_randomisation_drives_the_env_with_the_applied_commands():
    from baselines.actuators import ActuatorModel, ActuatorRandomisation
    from baselines.sb3_env import BatchAgentVecEnv

    spec = ActuatorRandomisation(gain=(0.6, 1.2), coupling=(0.0, 0.5), lag=(0.4, 1.0))
    env_kw = dict(num_envs=3, scenario="example_a", backend="ideal", max_cycles=50)
    venv = BatchAgentVecEnv(BatchTransportEnv(**env_kw), actuators=spec)
    plain = BatchTransportEnv(**env_kw)
    venv.seed(5)
    obs = venv.reset()
    ref, _ = plain.reset(seed=5)
    np.testing.assert_array_equal(obs, ref.reshape(9, -1))
    twin = ActuatorModel(spec, 3, 3, np.random.default_rng(5))  # the same draws
    np.testing.assert_array_equal(twin.gain, venv._actuator_model.gain)
    assert len(set(twin.gain.round(6))) == 3  # per-env parameters
    rng = np.random.default_rng(2)
    for _ in range(10):
        a = rng.uniform(-1, 1, (9, 4)).astype(np.float32)
        obs, *_ = venv.step(a)
        ref, *_ = plain.step(twin.apply(a.reshape(3, 3, 4)))
        np.testing.assert_array_equal(obs, ref.reshape(9, -1))
    venv.close()
    plain.close()


def test_tracking_scaled_run_without_observation_statistics_reloads(tmp_path):
    out = tmp_path / "scaled"
    train([
        "--mixture", "proc2:2,proc3:1", "--max-cycles", "15", "--n-steps", "16",
        "--batch-size", "64", "--n-epochs", "1", "--total-steps", "200", "--normalize",
        "--no-norm-obs", "--obs-transform", "tracking_scaled", "--net-arch", "16,16",
        "--no-progress", "--seed", "1", "--out", str(out),
    ])
    meta = json.loads((out / "policy.json").read_text())
    assert meta["obs_norm"] is None and meta["obs_transform"] == "tracking_scaled"
    assert not list(out.glob("*.obs_norm.npz"))  # no statistics saved beside the SB3 zip
    env = _procedural_env(4)
    policy = LearnedPolicy.from_env(env, path=out)
    obs, _ = env.reset(seed=0)
    act = policy.act(obs)
    assert set(act) == set(env.agents)
    env.close()
