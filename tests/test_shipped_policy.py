"""The shipped learned checkpoint solves the suite's tasks (a policy is tested by its task).

``baselines/checkpoints/ppo_shared_mixture`` was trained on the ideal backend only; it must
deliver every task of the default suite there, with centimetre tracking, and deliver on
PyBullet too (sim-to-sim transfer: Example B's start, which breaks the grasp of a policy
trained without actuator randomisation, and a procedural task with obstacles).
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("torch")

from baselines import registry  # noqa: E402
from baselines.batch_eval import run_batch  # noqa: E402
from baselines.evaluate import run_episode  # noqa: E402
from baselines.suite import get_suite  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "baselines" / "checkpoints" / "ppo_shared_mixture"


@pytest.fixture(scope="module")
def spec():
    return registry.resolve(f"sb3:{SHIPPED}")


@pytest.mark.slow
@pytest.mark.parametrize("task_id", get_suite("default").task_ids)
def test_shipped_checkpoint_delivers_on_the_ideal_backend(spec, task_id):
    task = get_suite("default").task(task_id)
    results = run_batch(spec, task, task.episode_seeds[:4])
    for r in results:
        assert r["delivered"] and r["failure"] is None, (task_id, r["seed"], r["failure"])
        assert r["rms_ee_err"] < 0.05, (task_id, r["seed"], r["rms_ee_err"])


@pytest.mark.slow
@pytest.mark.parametrize("task_id", ["ExampleB-v0", "Procedural-n5-s2-v0"])
def test_shipped_checkpoint_delivers_on_pybullet(spec, task_id):
    task = get_suite("pybullet").task(task_id)
    assert task.backend == "pybullet"
    r = run_episode(spec, task, seed=0)
    assert r["delivered"] and r["failure"] is None, r["failure"]
    assert r["rms_ee_err"] < 0.05
