"""Speed of the simulation core: simulated seconds per wall-clock second.

Scene: 3 NMMs carrying the object, 2 box obstacles, default settings (240 Hz physics,
T = 0.1 s, decoupling layer at every physics step), PD commands along a straight line. Runs
each backend ``--runs`` times for ``--seconds`` simulated seconds and reports the median
real-time factor, and the ideal/PyBullet ratio measured in the same run.

    python benchmarks/bench_sim.py [--runs 5] [--seconds 20]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np

from nmm_envs.sim.config import BoxObstacle, ObjectParams, TeamInit, WorldConfig
from nmm_envs.sim.ideal_world import IdealWorld
from nmm_envs.sim.pybullet_world import PyBulletWorld

GRASP = np.array([[0.29, 0.5], [-0.58, 0.0], [0.29, -0.5]])
BASE = GRASP + np.array([[0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])


def scene():
    obstacles = (
        BoxObstacle(center=[4.0, 2.2], half_extents=[0.5, 0.3], height=0.25),
        BoxObstacle(center=[4.0, -2.2], half_extents=[0.5, 0.3], height=0.25),
    )
    cfg = WorldConfig(obj=ObjectParams(GRASP, mass=2.0), obstacles=obstacles)
    return cfg, TeamInit(ee_pos=GRASP, base_pos=BASE, heading=np.zeros(3))


def real_time_factor(world_cls, seconds: float) -> float:
    cfg, init = scene()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        world = world_cls(cfg, init)
    steps = int(round(seconds / cfg.control_period))
    state = world.state()
    v_ref = np.array([0.2, 0.0])
    start = time.perf_counter()
    for k in range(steps):
        ref = np.array([0.2 * k * cfg.control_period, 0.0])
        u_m = 2.0 * (ref + GRASP - state.ee_pos) + 2.5 * (v_ref - state.ee_vel)
        u_b = 2.0 * (ref + BASE - state.base_pos) + 2.5 * (v_ref - state.base_vel)
        state = world.step(u_m, u_b)
    wall = time.perf_counter() - start
    world.close()
    return seconds / wall


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    args = parser.parse_args(argv)
    rates = {"pybullet": [], "ideal": []}
    for _ in range(args.runs):  # interleaved, so both see the same machine load
        rates["pybullet"].append(real_time_factor(PyBulletWorld, args.seconds))
        rates["ideal"].append(real_time_factor(IdealWorld, args.seconds))
    med = {k: statistics.median(v) for k, v in rates.items()}
    print("3 NMMs + object + 2 obstacles, 240 Hz physics, T = 0.1 s, "
          f"{args.runs} runs of {args.seconds} s")
    for k, v in rates.items():
        runs = ", ".join(f"{x:.1f}" for x in v)
        print(f"  {k:9s} real-time factor: median {med[k]:8.1f}x  (runs: {runs})")
    print(f"  ideal / pybullet speed ratio: {med['ideal'] / med['pybullet']:.1f}")


if __name__ == "__main__":
    main()
