"""Leaderboard fault handling: kill -9 and resume, orphans, concurrent runs, bad cache records,
unwritable folders, capped runs. All on the ``mini`` suite (ideal backend)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from baselines import evaluate as ev
from baselines import leaderboard
from baselines.episode_cache import seal
from baselines.registry import resolve

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
TIMING = set(ev.TIMING_FIELDS)


def strip_timing(recs):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in recs]


class Counter:
    def __init__(self):
        self.calls = []

    def __call__(self, spec, task, seed):
        self.calls.append((spec.name, task.task_id, seed))
        return ev.run_episode(spec, task, seed)


@pytest.fixture(scope="module")
def reference(mini, specs, tmp_path_factory):
    """An uninterrupted run."""
    cache = tmp_path_factory.mktemp("ref")
    return ev.evaluate(specs, mini, workers=1, cache_dir=cache, progress=False)


def _script(cache, workers, delay, log):
    return (
        f"import sys; sys.path.insert(0, {str(TESTS)!r})\n"
        "from _slow_runner import SlowRunner\n"
        "from baselines import evaluate as ev\n"
        "from baselines.registry import resolve\n"
        "from baselines.suite import get_suite\n"
        "ev.evaluate([resolve('zero'), resolve('consensus')], get_suite('mini'), "
        f"workers={workers}, cache_dir={str(cache)!r}, runner=SlowRunner({delay}, {log!r}), "
        "progress=False)\n"
        "print('DONE')\n"
    )


def _start(cache, workers, delay, log=None):
    """The run as a subprocess; its output goes to files next to the cache (no pipes, which
    an orphaned worker would hold open)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    Path(cache).parent.mkdir(parents=True, exist_ok=True)
    tag = f"{time.monotonic_ns()}"
    out = open(Path(cache).parent / f"run-{tag}.out", "w")  # noqa: SIM115 - closed by _finish
    err = open(Path(cache).parent / f"run-{tag}.err", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-c", _script(cache, workers, delay, log)],
        cwd=ROOT, env=env, stdout=out, stderr=err,
    )
    proc.files = (out, err)
    return proc


def _finish(proc, timeout=300):
    """Wait for ``proc``; its (stdout, stderr) text."""
    proc.wait(timeout=timeout)
    for f in proc.files:
        f.close()
    return tuple(Path(f.name).read_text() for f in proc.files)


def _proc_state(pid):
    """The /proc state letter of ``pid``, or None if it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0]
    except OSError:
        return None


def _descendants(pid):
    """Pids of all processes below ``pid`` (from /proc)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[-1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def _records(cache):
    return [p for p in Path(cache).rglob("*.json") if p.is_file()]


def test_kill_9_then_resume_matches_and_leaves_no_orphans(mini, specs, reference, tmp_path):
    cache = tmp_path / "cache"
    proc = _start(cache, workers=2, delay=1.0)
    deadline = time.monotonic() + 180
    while len(_records(cache)) < 2:
        assert proc.poll() is None, _finish(proc)
        assert time.monotonic() < deadline, "the run never finished an episode"
        time.sleep(0.05)
    kids = _descendants(proc.pid)
    assert kids, "the run has no worker processes"
    os.kill(proc.pid, signal.SIGKILL)
    _finish(proc, timeout=30)
    deadline = time.monotonic() + 20
    while any(_proc_state(k) not in (None, "Z") for k in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [k for k in kids if _proc_state(k) not in (None, "Z")]
    assert alive == [], f"orphaned processes of the killed run: {alive}"
    kept = len(_records(cache))
    assert 2 <= kept < 8  # finished episodes were written by the workers, not all ran
    resume = Counter()
    out = ev.evaluate(specs, mini, workers=1, cache_dir=cache, runner=resume, progress=False)
    assert len(resume.calls) == 8 - kept
    assert strip_timing(out) == strip_timing(reference)
    assert not list(cache.rglob("*.tmp"))


def test_two_concurrent_runs_compute_each_episode_once(mini, specs, reference, tmp_path):
    cache, log = tmp_path / "cache", tmp_path / "episodes.log"
    runs = [_start(cache, workers=1, delay=0.3, log=str(log)) for _ in range(2)]
    for p in runs:
        out, err = _finish(p)
        assert p.returncode == 0 and "DONE" in out, err
    lines = log.read_text().split()
    started = [tuple(lines[i + 1 : i + 4]) for i in range(0, len(lines), 4)]
    assert len(started) == 8 and len(set(started)) == 8, started
    again = Counter()
    out = ev.evaluate(specs, mini, workers=1, cache_dir=cache, runner=again, progress=False)
    assert again.calls == [] and strip_timing(out) == strip_timing(reference)
    assert not list(cache.rglob("*.claim"))


def _bad_cases(rec, key):
    yield "hand-edited success", {**rec, "delivered": True, "rms_ee_err": 0.0}
    yield "negative rms", {**rec, "rms_ee_err": -5.0}
    yield "negative rms, resealed", seal({**_plain(rec), "rms_ee_err": -5.0}, key)
    yield "steps not an int, resealed", seal({**_plain(rec), "steps": 3.5}, key)
    yield "saturation > 1, resealed", seal({**_plain(rec), "saturation_fraction": 2.0}, key)
    yield "missing field", {k: v for k, v in rec.items() if k != "rms_base_err"}
    yield "string", {**rec, "rms_ee_err": "0.01"}
    yield "NaN", {**rec, "rms_ee_err": float("nan")}
    yield "delivered not a bool", {**rec, "delivered": 1}


def _plain(rec):
    return {k: v for k, v in rec.items() if k != "checksum"}


def test_bad_cache_records_are_recomputed_not_believed(mini, specs, tmp_path):
    suite = mini.select(["ExampleA-ideal-v0"])
    cache = tmp_path / "cache"
    first = ev.evaluate(specs[:1], suite, workers=1, cache_dir=cache, progress=False)
    job = ev.Job(specs[0], suite.tasks[0], 0, suite.tasks[0].episode_seeds[0])
    path = ev.Cache(cache).path(job, suite)
    good = json.loads(path.read_text())
    key = {k: good[k] for k in ev._key(job, suite, ev.env_fingerprint())}
    for name, bad in _bad_cases(good, key):
        path.write_text(json.dumps(bad))  # NaN is written as the JSON literal NaN
        count = Counter()
        with pytest.warns(UserWarning, match="invalid cache record"):
            out = ev.evaluate(specs[:1], suite, workers=1, cache_dir=cache, runner=count,
                              progress=False)
        assert count.calls == [("zero", "ExampleA-ideal-v0", job.seed)], name
        assert strip_timing(out) == strip_timing(first), name
        assert json.loads(path.read_text())["delivered"] is False, name  # rewritten


def test_unwritable_output_or_cache_fails_before_any_episode(mini, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")  # as root chmod does not stop writes; this does
    base = ["--suite", "mini", "--policies", "zero", "--no-plots", "--no-progress"]
    for argv, what in (
        (["--out", str(blocker / "out")], "output folder"),
        (["--out", str(tmp_path / "ok"), "--cache", str(blocker / "c")], "cache folder"),
    ):
        assert leaderboard.main(base + argv) == 2
        err = capsys.readouterr().err.strip()
        assert what in err and "not writable" in err and "Traceback" not in err, err
        assert len(err.splitlines()) == 1
    assert not _records(tmp_path)
    # a directory where a cache file belongs: an error before any episode is computed
    cache = tmp_path / "cache"
    suite = mini.select(["ExampleA-ideal-v0"])
    spec = resolve("zero")
    job = ev.Job(spec, suite.tasks[0], 0, suite.tasks[0].episode_seeds[0])
    ev.Cache(cache).path(job, mini).mkdir(parents=True)
    argv = base + ["--out", str(tmp_path / "ok"), "--cache", str(cache)]
    assert leaderboard.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "is a directory" in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert not _records(cache)


def test_capped_run_says_no_episode_could_deliver(mini, reference, tmp_path, capsys):
    argv = ["--suite", "mini", "--policies", "zero", "consensus", "--max-cycles", "5",
            "--out", str(tmp_path), "--no-plots", "--no-progress", "--bootstrap", "200"]
    assert leaderboard.main(argv) == 0
    out = capsys.readouterr().out
    assert "Capped run" in out and "n/a (capped)" in out
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["meta"]["capped_no_delivery"] is True
    assert leaderboard.capped_no_delivery(mini, reference) is False  # not capped by the CLI
