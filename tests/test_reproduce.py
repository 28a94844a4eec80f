"""The reproduction command runs end to end on a shortened horizon and writes everything."""

from __future__ import annotations

import json

import numpy as np
import pytest

from baselines import reproduce
from baselines.repro_runs import Trace

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_reproduction_command_writes_every_figure_and_the_table(tmp_path, capsys):
    docs = tmp_path / "docs"
    assert reproduce.main(["--duration", "2", "--out", str(tmp_path), "--docs", str(docs)]) == 0
    assert sorted(p.name for p in docs.iterdir()) == sorted(reproduce.README_FIGURES)
    names = {p.name for p in tmp_path.iterdir()}
    for backend in ("ideal", "pybullet"):
        for scenario in ("example_a", "example_b"):
            for fig in (
                "tracking_errors",
                "velocity_errors",
                "neighbour_position_errors",
                "neighbour_velocity_errors",
                "sync_errors",
                "inputs",
            ):
                assert f"{scenario}_{backend}_{fig}.png" in names
            assert f"{scenario}_{backend}_dmpc_trajectories.png" in names
        assert f"example_a_{backend}_consensus_trajectories.png" in names
        assert f"example_a_{backend}_consensus_ff_trajectories.png" in names
    assert (
        "example_b_pybullet.mp4" in names
        and (tmp_path / "example_b_pybullet.mp4").stat().st_size > 0
    )
    table = (tmp_path / "metrics.md").read_text()
    assert "| pybullet | example_b | dmpc |" in table and "## Claims" in table
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert len(data["runs"]) == 8  # 3 controllers on A, DMPC on B, per backend
    # the B3 sensitivity grid ran on both backends (too short here to give a gap)
    sens = data["b3_sensitivity"]
    assert len(sens) == 18 and {r["backend"] for r in sens} == {"ideal", "pybullet"}
    assert all(np.isnan(r["gap"]) for r in sens) and "B3 sensitivity" in table
    ids = {c["id"] for c in data["claims"]}
    assert {"A1", "A2", "A3", "A4", "B1", "B2", "B3", "B4"} <= ids
    # a 2 s run cannot judge a claim about 15 s: it says so instead of guessing
    a1 = next(c for c in data["claims"] if c["id"] == "A1")
    assert a1["held"] is None and "not evaluated" in a1["measured"]
    assert "| ideal | A4 |" in capsys.readouterr().out


def test_claims_are_judged_on_the_measured_figures():
    good = {
        "settling_time": 3.0,
        "rms_ee_vel_error_after_15s": 0.001,
        "rms_ee_error_after_15s": 0.001,
        "rms_base_error_after_15s": 0.001,
        "recovery_time_after_disturbance": 2.0,
        "peak_abs_u": 1.0,
        "rms_u": 0.1,
        "duration": 110.0,
    }
    cons = {
        **good,
        "settling_time": 4.0,
        "rms_ee_error_after_15s": 0.0005,
        "recovery_time_after_disturbance": 3.0,
        "peak_abs_u": 3.0,
        "rms_u": 0.2,
    }
    claims = {
        c["id"]: c
        for c in reproduce.check_claims(
            {("ideal", "example_a", "dmpc"): good, ("ideal", "example_a", "consensus"): cons},
            "ideal",
        )
    }
    assert claims["A1"]["held"] and claims["A3"]["held"] and claims["A4"]["held"]
    assert claims["A2"]["held"] is False  # consensus converged: the paper's claim does not hold

    def a2(**cons_metrics):
        runs = {
            ("ideal", "example_a", "dmpc"): good,
            ("ideal", "example_a", "consensus"): {**cons, **cons_metrics},
        }
        return next(c for c in reproduce.check_claims(runs, "ideal") if c["id"] == "A2")["held"]

    assert a2(rms_ee_error_after_15s=0.4, settled_error_spread=0.001) is True  # a steady lag
    assert a2(rms_ee_error_after_15s=0.4, settled_error_spread=0.05) is False  # not settled
    assert a2(settled_error_spread=0.001) is False  # settled, but at (almost) zero


def _trace(sigma, err, t):
    """A minimal Example B trace: EE sigma (T, n) and EE errors along x (T, n)."""
    T, n = sigma.shape
    tr = Trace("dmpc", "example_b", "ideal", ~np.eye(n, dtype=bool))
    zeros = np.zeros((T, n, 2))
    tr.t, tr.sigma_ee, tr.sigma_base = t, sigma, sigma
    tr.ee_pos = np.stack([err, np.zeros((T, n))], axis=-1)
    for name in (
        "ee_vel",
        "base_pos",
        "base_vel",
        "ee_ref",
        "ee_ref_vel",
        "base_ref",
        "base_ref_vel",
    ):
        setattr(tr, name, zeros)
    tr.u_cmd = tr.u_applied = zeros.repeat(2, axis=-1)
    tr.internal_force, tr.base_contact = np.zeros((T, n)), np.zeros((T, n), bool)
    tr.compute_time, tr.summary = np.zeros(T), {"delivered": True}
    return tr


def test_b4_is_judged_in_each_robots_own_sigma_window_with_a_margin():
    t = np.arange(0.0, 150.0, 0.1)
    sigma = np.stack([t / 3 + 2, t / 3 + 0.5, t / 3], axis=1)  # robot 0 runs 1.5 - 2 ahead
    base = np.full_like(sigma, 0.002)
    bump = base + 0.004 * ((sigma[:, :1] >= 30) & (sigma[:, :1] < 40))  # robot 0's switch
    results = {}
    for name, err in (("bump", bump), ("flat", base)):
        m = reproduce.metrics(_trace(sigma, err, t), 1.0)
        results[name] = m
        assert m["max_ee_error_before_switch"] == pytest.approx(0.002)
    assert results["bump"]["max_ee_error_during_switch"] == pytest.approx(0.006)
    # the switch window in time is where the robots' own sigmas are in it
    lo, hi = results["bump"]["time_during_switch"]
    assert lo == pytest.approx(75.0, abs=0.2) and hi == pytest.approx(129.0, abs=0.2)

    def verdict(m):
        claims = reproduce.check_claims({("ideal", "example_b", "dmpc"): m}, "ideal")
        return next(c for c in claims if c["id"] == "B4")["held"]

    assert verdict(results["bump"]) is True
    assert verdict(results["flat"]) is False  # no growth
    small = dict(results["flat"], max_ee_error_during_switch=0.0022)  # +10% < the margin
    assert verdict(small) is False
