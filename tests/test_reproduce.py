"""The reproduction command runs end to end on a shortened horizon and writes everything."""

from __future__ import annotations

import json

import pytest

from baselines import reproduce

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_reproduction_command_writes_every_figure_and_the_table(tmp_path, capsys):
    assert reproduce.main(["--duration", "2", "--out", str(tmp_path)]) == 0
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
    assert (
        "example_b_pybullet.mp4" in names
        and (tmp_path / "example_b_pybullet.mp4").stat().st_size > 0
    )
    table = (tmp_path / "metrics.md").read_text()
    assert "| pybullet | example_b | dmpc |" in table and "## Claims" in table
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert len(data["runs"]) == 6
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
