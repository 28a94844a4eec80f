"""Simulation demo: three NMMs carry the object 5 m along a straight line under a PD law.

Run ``python -m nmm_envs.demo [--backend pybullet|ideal] [--out DIR]``; it prints the tracking
figures and writes ``DIR/demo_paths.png``, a top-down plot of the EE, base and object paths.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
from tqdm import tqdm

from .sim.config import ObjectParams, TeamInit, WorldConfig

EE_OFFSETS = np.array(
    [[1 / (2 * np.sqrt(3)), 0.5], [-1 / np.sqrt(3), 0.0], [1 / (2 * np.sqrt(3)), -0.5]]
)
BASE_OFFSETS = EE_OFFSETS + np.array([[0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])


def reference(t: float, length: float = 5.0, duration: float = 25.0):
    """Object reference on the x axis: quintic smoothstep; position, velocity, acceleration."""
    s = min(max(t / duration, 0.0), 1.0)
    pos = length * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vel = length / duration * (30 * s**2 - 60 * s**3 + 30 * s**4)
    acc = length / duration**2 * (60 * s - 180 * s**2 + 120 * s**3)
    return np.array([pos, 0.0]), np.array([vel, 0.0]), np.array([acc, 0.0])


def make_world(backend: str):
    from .envs.backends import get_backend

    cfg = WorldConfig(obj=ObjectParams(EE_OFFSETS, mass=2.0))
    init = TeamInit(ee_pos=EE_OFFSETS, base_pos=BASE_OFFSETS, heading=np.zeros(3))
    return get_backend(backend).world(cfg, init)


def run(backend: str = "pybullet", duration: float = 27.0, kp: float = 4.0, kd: float = 4.0):
    """Run the demo; returns a dict of (steps, ...) arrays of the recorded paths."""
    log = {"t": [], "ee": [], "base": [], "object": [], "internal": []}
    with make_world(backend) as world:
        state = world.state()
        steps = int(round(duration / world.config.control_period))
        for _ in tqdm(range(steps), desc=f"demo ({backend})", unit="step"):
            pos, vel, acc = reference(world.time)
            u_m = acc + kp * (pos + EE_OFFSETS - state.ee_pos) + kd * (vel - state.ee_vel)
            u_b = acc + kp * (pos + BASE_OFFSETS - state.base_pos) + kd * (vel - state.base_vel)
            state = world.step(u_m, u_b)
            log["t"].append(state.time)
            log["ee"].append(state.ee_pos)
            log["base"].append(state.base_pos)
            log["object"].append(state.object_pose)
            log["internal"].append(state.peak_internal_force)
    return {k: np.asarray(v) for k, v in log.items()}


def plot(log, path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    colors = ["tab:blue", "black", "tab:red"]
    for i in range(log["ee"].shape[1]):
        ax.plot(log["ee"][:, i, 0], log["ee"][:, i, 1], "--", color=colors[i % 3], label=f"EE {i}")
        ax.plot(
            log["base"][:, i, 0], log["base"][:, i, 1], "-", color=colors[i % 3], label=f"base {i}"
        )
    ax.plot(log["object"][:, 0], log["object"][:, 1], "-", color="orange", lw=2, label="object")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(ncol=4, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="pybullet", choices=["pybullet", "ideal"])
    parser.add_argument("--out", default="outputs", help="folder for the plot")
    parser.add_argument("--duration", type=float, default=27.0, help="simulated seconds")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = run(args.backend, args.duration)
    final_ref = reference(log["t"][-1])[0]
    err = np.linalg.norm(log["object"][-1, :2] - final_ref)
    print(
        f"object final position error: {100 * err:.2f} cm; "
        f"peak internal force {log['internal'].max():.2f} N"
    )
    path = out / "demo_paths.png"
    plot(log, path, f"Three NMMs carrying the object ({args.backend} backend)")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
