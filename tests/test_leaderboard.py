"""Leaderboard: suite, registry, evaluation cache/resume, aggregation, outputs, bad input.

Everything runs on the ``mini`` suite (ideal backend, 2 tasks x 2 episodes x 40 steps) with
the zero and consensus policies, so the module takes well under a minute.
"""

from __future__ import annotations

import importlib.util
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.stats import trim_mean

from baselines import evaluate as ev
from baselines import leaderboard, registry
from baselines.batch_eval import run_batch
from baselines.registry import PolicyError, PolicySpec, resolve
from baselines.stats import aggregate, episode_score
from baselines.suite import SUITE_VERSION, Task, TaskError, get_suite

TIMING = set(ev.TIMING_FIELDS)
HAS_RAY = importlib.util.find_spec("ray") is not None


def strip_timing(obj):
    """``obj`` without timing fields (keys of TIMING, and the run's wall time)."""
    if isinstance(obj, dict):
        return {k: strip_timing(v) for k, v in obj.items() if k not in TIMING}
    if isinstance(obj, list):
        return [strip_timing(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def records(mini, specs, tmp_path_factory):
    """Every episode run on its own (the reference the batched path is compared with)."""
    cache = tmp_path_factory.mktemp("cache")
    return ev.evaluate(specs, mini, workers=1, cache_dir=cache, progress=False,
                       batch_runner=None)


NUMERIC = ("rms_ee_err", "rms_base_err", "rms_ee_vel_err", "rms_base_vel_err", "rms_sync_err",
           "rms_formation_err", "saturation_fraction", "peak_abs_u", "peak_internal_force")


def test_batched_episodes_equal_single_episodes_and_resume(mini, specs, records, tmp_path):
    calls = []

    def batch(spec, task, seeds):
        calls.append((spec.name, task.task_id, tuple(seeds)))
        return run_batch(spec, task, seeds)

    cache = tmp_path / "cache"
    out = ev.evaluate(specs, mini, workers=1, cache_dir=cache, progress=False,
                      batch_runner=batch)
    # one batched call per (policy, task), holding all of its episodes
    assert sorted(calls) == sorted((s.name, t.task_id, tuple(t.episode_seeds))
                                   for s in specs for t in mini.tasks)
    for a, b in zip(out, records, strict=True):
        assert (a["policy"], a["task"], a["seed"]) == (b["policy"], b["task"], b["seed"])
        assert a["delivered"] == b["delivered"] and a["steps"] == b["steps"]
        assert a["failure"] == b["failure"]
        for k in NUMERIC:
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12), k
    # a missing episode is recomputed alone, the rest comes from the cache
    victim = sorted(cache.rglob("*.json"))[0]
    victim.unlink()
    calls.clear()
    again = ev.evaluate(specs, mini, workers=1, cache_dir=cache, progress=False,
                        batch_runner=batch)
    assert len(calls) == 1 and len(calls[0][2]) == 1
    assert strip_timing(again) == strip_timing(out)


class Counter:
    """An in-process episode runner that counts calls (and can stop after ``limit``)."""

    def __init__(self, limit=None):
        self.calls, self.limit = [], limit

    def __call__(self, spec, task, seed):
        if self.limit is not None and len(self.calls) >= self.limit:
            raise KeyboardInterrupt
        self.calls.append((spec.name, task.task_id, seed))
        return ev.run_episode(spec, task, seed)


# -- suite and registry ---------------------------------------------------------------------
def test_default_suite_is_fixed_and_valid():
    suite = get_suite("default")
    assert suite.version == SUITE_VERSION and suite.key == "nmm_envs-default-v1"
    assert suite.task_ids[:2] == ["ExampleA-v0", "ExampleB-v0"]
    assert len(set(suite.task_ids)) == len(suite.tasks) == 6
    scenarios = [t.build_scenario() for t in suite.tasks]
    assert {sc.n_robots for sc in scenarios} == {2, 3, 4, 5}
    assert {sc.graph for sc in scenarios} == {"full", "ring", "line"}
    assert {len(sc.obstacles) for sc in scenarios} >= {0, 2, 3, 4}
    assert all(t.backend == "ideal" and t.n_episodes >= 30 for t in suite.tasks)
    pyb = get_suite("pybullet")  # the same tasks on the PyBullet backend (sim-to-sim)
    assert pyb.task_ids == suite.task_ids and pyb.version == suite.version
    assert all(t.backend == "pybullet" and t.n_episodes >= 5 for t in pyb.tasks)
    # same definition, same scenario (the procedural draws are fixed by their seeds)
    again = get_suite("default").tasks[4].build_scenario()
    np.testing.assert_array_equal(again.ee_offsets, scenarios[4].ee_offsets)
    quick = suite.cap(max_cycles=100, n_episodes=1)
    assert all(t.max_cycles == 100 and t.n_episodes == 1 for t in quick.tasks)
    assert quick.tasks[0].fingerprint() != suite.tasks[0].fingerprint()


def test_unknown_names_raise_clear_errors(mini, tmp_path, monkeypatch):
    with pytest.raises(TaskError, match="unknown suite 'nope'"):
        get_suite("nope")
    with pytest.raises(TaskError, match="unknown task 'Nope-v0'.*ExampleA-ideal-v0"):
        mini.select(["Nope-v0"])
    with pytest.raises(TaskError):
        Task("X", "example_c")
    with pytest.raises(PolicyError, match="unknown policy 'nope'.*sb3:PATH"):
        resolve("nope")
    with pytest.raises(PolicyError, match="does not exist"):
        resolve(f"sb3:{tmp_path / 'missing.zip'}")
    # a reference policy whose module is missing fails on use only, with the import error
    monkeypatch.setitem(registry.REFERENCE_POLICIES, "ghost", ("policies.ghost", "Ghost"))
    with pytest.raises(PolicyError, match="'ghost' is not available.*policies.ghost"):
        resolve("ghost")
    assert "ghost" not in registry.available_reference_policies()
    assert {"zero", "random", "consensus"} <= set(registry.default_policies())


def test_cli_bad_input_exits_2(tmp_path, capsys):
    base = ["--suite", "mini", "--out", str(tmp_path), "--no-plots", "--no-progress"]
    bad_model = tmp_path / "garbage.zip"
    bad_model.write_bytes(b"not a model")
    cases = [
        (["--policies", "nope"], "unknown policy 'nope'"),
        (["--policies", "zero", "--tasks", "Nope-v0"], "unknown task 'Nope-v0'"),
        (["--policies", "zero", "--suite", "huge"], "unknown suite 'huge'"),
        (["--policies", f"sb3:{tmp_path / 'missing.zip'}"], "does not exist"),
        (["--policies", f"sb3:{bad_model}"], "garbage.zip"),
    ]
    for argv, message in cases:
        assert leaderboard.main(base + argv) == 2, argv
        err = capsys.readouterr().err
        assert "error:" in err and message in err, (argv, err)
        assert "Traceback" not in err
    assert not (tmp_path / "results.json").exists()


# -- determinism, outputs -----------------------------------------------------------------
def test_cli_outputs_are_deterministic(tmp_path, capsys):
    runs = []
    for i in (1, 2):
        out = tmp_path / f"run{i}"
        argv = [
            "--suite",
            "mini",
            "--policies",
            "zero",
            "consensus",
            "--out",
            str(out),
            "--workers",
            str(i),
            "--no-progress",
            "--bootstrap",
            "500",
        ]
        assert leaderboard.main(argv) == 0
        assert "| rank | policy |" in capsys.readouterr().out
        assert (out / "leaderboard.md").read_text().startswith("## Leaderboard: suite `mini`")
        assert (out / "aggregate.png").stat().st_size > 0 and (out / "per_task.png").exists()
        assert len(list((out / "cache" / SUITE_VERSION).rglob("*.json"))) == 8
        runs.append(json.loads((out / "results.json").read_text()))
    a, b = (strip_timing(r) for r in runs)
    a["meta"].pop("workers"), b["meta"].pop("workers")
    assert a == b  # 1 worker in-process and 2 worker processes, separate caches
    per = a["nmm_envs-mini-v1"]
    assert set(per) == {"ExampleA-ideal-v0", "Procedural-n2-s7-ideal-v0"}
    cons = per["Procedural-n2-s7-ideal-v0"]["consensus"]
    zero = per["Procedural-n2-s7-ideal-v0"]["zero"]
    assert cons["seed"] == [0, 1] and cons["steps"] == [40, 40]
    assert cons["rms_ee_err"][0] != cons["rms_ee_err"][1]  # seeds perturb the start
    assert max(cons["rms_ee_err"]) < min(zero["rms_ee_err"])
    assert zero["peak_abs_u"] == [0.0, 0.0]
    assert [r["policy"] for r in a["aggregate"]["ranking"]] == ["consensus", "zero"]
    t = runs[0]["nmm_envs-mini-v1"]["ExampleA-ideal-v0"]["consensus"]["act_time_mean_s"]
    assert all(0 < x < 1 for x in t)


def test_records_carry_keys_and_metrics(records, mini, specs):
    assert len(records) == len(specs) * sum(t.n_episodes for t in mini.tasks)
    r = records[0]
    assert r["suite_version"] == SUITE_VERSION and r["policy"] == "zero"
    assert r["policy_fingerprint"] == specs[0].fingerprint
    assert {"act_time_mean_s", "act_time_p95_s", "failure", "delivered"} <= set(r)
    assert all(r["act_time_p95_s"] >= 0 and r["compatible"] for r in records)


# -- cache, resume, atomic writes ---------------------------------------------------------
def test_resume_computes_only_missing_episodes(mini, specs, records, tmp_path):
    cache = tmp_path / "cache"
    first = Counter()
    ev.evaluate(
        specs,
        mini.select(["ExampleA-ideal-v0"]),
        workers=1,
        cache_dir=cache,
        runner=first,
        progress=False,
    )
    assert len(first.calls) == 4  # 2 policies x 2 episodes of one task: "part of the cache"
    # an interrupted run: stops after 1 more episode; what finished is kept
    stop = Counter(limit=1)
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(specs, mini, workers=1, cache_dir=cache, runner=stop, progress=False)
    assert len(list(cache.rglob("*.json"))) == 5
    assert not list(cache.rglob("*.tmp"))
    resume = Counter()
    out = ev.evaluate(specs, mini, workers=1, cache_dir=cache, runner=resume, progress=False)
    assert len(resume.calls) == 3
    assert all(task == "Procedural-n2-s7-ideal-v0" for _, task, _ in resume.calls)
    assert set(resume.calls).isdisjoint(stop.calls)
    assert strip_timing(out) == strip_timing(records)
    again = Counter()  # fully cached: no pool is started, nothing runs
    ev.evaluate(specs, mini, workers=2, cache_dir=cache, runner=again, progress=False)
    assert again.calls == []
    # a different fingerprint (edited policy code / another model) is a miss, not a hit
    other = [PolicySpec("zero", "reference", "zero", "0" * 16)]
    changed = Counter()
    ev.evaluate(other, mini, workers=1, cache_dir=cache, runner=changed, progress=False)
    assert len(changed.calls) == 4


def test_cache_writes_are_atomic(mini, specs, tmp_path):
    cache = ev.Cache(tmp_path)
    job = ev.Job(specs[0], mini.tasks[0], 0, 0)
    path = cache.store(job, mini, {"ok": 1})
    for bad in ({"ok": 1, "x": object()}, {"ok": 1, "x": math.nan}):
        with pytest.raises((TypeError, ValueError)):
            cache.store(job, mini, bad)
        assert json.loads(path.read_text()) == {"ok": 1}  # the old entry is intact
        assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left
    path.write_text('{"truncated": ')  # a corrupt file (not written by us) is a miss
    with pytest.warns(UserWarning, match="unreadable cache file"):
        assert cache.load(job, mini, {"seed": 0}) is None


# -- aggregation ----------------------------------------------------------------------------
def test_aggregate_matches_direct_iqm(records, mini):
    agg = aggregate(records, n_resamples=500)
    for name in ("zero", "consensus"):
        mine = [r for r in records if r["policy"] == name]
        overall = agg["policies"][name]["overall"]
        for metric in ("rms_ee_err", "rms_sync_err", "peak_abs_u", "act_time_mean_s"):
            x = np.array([r[metric] for r in mine])
            assert overall[metric]["iqm"] == pytest.approx(trim_mean(x, 0.25), rel=1e-12)
            assert overall[metric]["n"] == len(x) == 4
            lo, hi = overall[metric]["ci"]
            ulp = 1e-12 * np.abs(x).max()  # the bootstrap's own rounding
            assert x.min() - ulp <= lo <= hi <= x.max() + ulp
        score = trim_mean([episode_score(r) for r in mine], 0.25)
        assert overall["score"]["iqm"] == pytest.approx(score)
        assert overall["success_rate"]["value"] == np.mean([r["delivered"] for r in mine])
        lo, hi = overall["success_rate"]["ci"]
        assert 0 <= lo <= overall["success_rate"]["value"] <= hi <= 1 and hi > 0
        for t in mini.task_ids:
            x = [r["rms_ee_err"] for r in mine if r["task"] == t]
            per = agg["policies"][name]["per_task"][t]["rms_ee_err"]["iqm"]
            assert per == pytest.approx(trim_mean(x, 0.25))
    assert aggregate(records, n_resamples=500) == agg  # fixed bootstrap seed


@dataclass(frozen=True)
class ThreeRobotModel(PolicySpec):
    """A stand-in for a learned model trained on 3 robots: fits only 3-robot tasks."""

    def build(self, env):
        from policies.base import ZeroPolicy

        if env.scenario.n_robots != 3:
            raise PolicyError(f"{self.name}: trained for 3 robots, not {env.scenario.n_robots}")
        return ZeroPolicy.from_env(env)


def test_incompatible_tasks_count_as_failures(mini, tmp_path):
    spec = ThreeRobotModel("sb3:fake.zip", "sb3", "fake.zip", "f" * 16)
    recs = ev.evaluate([spec], mini, workers=1, cache_dir=tmp_path, progress=False)
    bad = [r for r in recs if r["task"] == "Procedural-n2-s7-ideal-v0"]
    assert len(bad) == 2 and all(
        not r["compatible"] and r["failure"] == "incompatible" and r["rms_ee_err"] is None
        for r in bad
    )
    agg = aggregate(recs, n_resamples=200)["policies"][spec.name]
    assert agg["tasks_compatible"] == 1 and agg["tasks"] == 2
    assert agg["overall"]["success_rate"]["n"] == 4
    assert agg["overall"]["rms_ee_err"]["n"] == 2
    assert agg["per_task"]["Procedural-n2-s7-ideal-v0"]["score"]["iqm"] == 0.0
    with pytest.raises(PolicyError, match="incompatible with every task"):
        ev.evaluate(
            [spec],
            mini.select(["Procedural-n2-s7-ideal-v0"]),
            workers=1,
            cache_dir=None,
            progress=False,
        )


# -- Ray ------------------------------------------------------------------------------------
@pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install 'ray[default]')")
def test_ray_matches_local(mini, specs, records, tmp_path):
    import ray

    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        out = ev.evaluate(specs, mini, cache_dir=tmp_path, ray_address="local", progress=False)
    finally:
        ray.shutdown()
    assert strip_timing(out) == strip_timing(records)
    assert len(list(tmp_path.rglob("*.json"))) == len(records)
