"""Closed-loop runs for the paper reproduction, recorded step by step.

A :class:`Trace` holds everything the figures and the metrics need, from the env's own
read-out (world state and the task's references): it is an analysis of a run, so it may look
at the simulator; the policies that produce the run see observations only.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from nmm_envs.envs.coop_transport import CoopTransportEnv

__all__ = ["Trace", "make_policy", "run_episode", "CONTROLLERS"]

CONTROLLERS = ("dmpc", "consensus", "consensus_ff")


def make_policy(name: str, env, **kwargs):
    """A reference policy for ``env`` by name (one of :data:`CONTROLLERS`).

    ``kwargs`` go to the policy's constructor (default: the documented default gains).
    """
    if name == "consensus":
        from policies.consensus import ConsensusPolicy

        return ConsensusPolicy.from_env(env, **kwargs)
    if name == "consensus_ff":
        from policies.consensus import FeedforwardConsensusPolicy

        return FeedforwardConsensusPolicy.from_env(env, **kwargs)
    if name == "dmpc":
        from policies.dmpc import DistributedMPC

        return DistributedMPC.from_env(env, **kwargs)
    raise ValueError(f"unknown controller {name!r}; choose one of {CONTROLLERS}")


@dataclass
class Trace:
    """One recorded episode (T steps, n robots). Arrays are stacked by :meth:`finish`."""

    controller: str
    scenario: str
    backend: str
    adjacency: np.ndarray
    t: list = field(default_factory=list)
    ee_pos: list = field(default_factory=list)
    ee_vel: list = field(default_factory=list)
    base_pos: list = field(default_factory=list)
    base_vel: list = field(default_factory=list)
    ee_ref: list = field(default_factory=list)
    ee_ref_vel: list = field(default_factory=list)
    base_ref: list = field(default_factory=list)
    base_ref_vel: list = field(default_factory=list)
    sigma_ee: list = field(default_factory=list)
    sigma_base: list = field(default_factory=list)
    u_cmd: list = field(default_factory=list)  # what the policy asked for, m/s^2
    u_applied: list = field(default_factory=list)  # after the env's clipping, m/s^2
    internal_force: list = field(default_factory=list)
    base_contact: list = field(default_factory=list)
    object_pose: list = field(default_factory=list)
    heading: list = field(default_factory=list)
    arm_angles: list = field(default_factory=list)
    compute_time: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    def record(self, env, u_cmd: np.ndarray, u_max: float) -> None:
        s, r = env.world.state(), env.task.references
        self.t.append(s.time)
        for name, value in (
            ("ee_pos", s.ee_pos),
            ("ee_vel", s.ee_vel),
            ("base_pos", s.base_pos),
            ("base_vel", s.base_vel),
            ("ee_ref", r.ee.pos),
            ("ee_ref_vel", r.ee.vel),
            ("base_ref", r.base.pos),
            ("base_ref_vel", r.base.vel),
            ("sigma_ee", r.sigma_ee),
            ("sigma_base", r.sigma_base),
            ("object_pose", s.object_pose),
            ("heading", s.heading),
            ("arm_angles", s.arm_angles),
        ):
            getattr(self, name).append(np.array(value))
        self.u_cmd.append(u_cmd * u_max)
        self.u_applied.append(np.clip(u_cmd, -1, 1) * u_max)
        self.internal_force.append(np.linalg.norm(s.internal_force, axis=1))
        c = s.contacts
        self.base_contact.append(c.base_obstacle | c.base_base)

    def finish(self) -> Trace:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if isinstance(value, list):
                setattr(self, name, np.asarray(value))
        return self

    # -- derived series -------------------------------------------------------------------
    def errors(self, part: str) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity error norms (T, n) of ``"ee"`` or ``"base"``."""
        pos, vel = getattr(self, f"{part}_pos"), getattr(self, f"{part}_vel")
        ref, ref_vel = getattr(self, f"{part}_ref"), getattr(self, f"{part}_ref_vel")
        return np.linalg.norm(pos - ref, axis=-1), np.linalg.norm(vel - ref_vel, axis=-1)

    def edges(self) -> list[tuple[int, int]]:
        n = self.adjacency.shape[0]
        return [(i, j) for i in range(n) for j in range(i + 1, n) if self.adjacency[i, j]]

    def neighbour_errors(self, part: str) -> tuple[np.ndarray, np.ndarray]:
        """Per graph edge (T, E, 2): relative position and velocity minus their references."""
        pos, vel = getattr(self, f"{part}_pos"), getattr(self, f"{part}_vel")
        ref, ref_vel = getattr(self, f"{part}_ref"), getattr(self, f"{part}_ref_vel")
        i, j = (np.array(x) for x in zip(*self.edges(), strict=True))
        dp = (pos[:, i] - pos[:, j]) - (ref[:, i] - ref[:, j])
        dv = (vel[:, i] - vel[:, j]) - (ref_vel[:, i] - ref_vel[:, j])
        return dp, dv

    def sync_errors(self, part: str) -> np.ndarray:
        """Per graph edge (T, E): sigma_i - sigma_j of the EE or base structure."""
        sig = self.sigma_ee if part == "ee" else self.sigma_base
        i, j = (np.array(x) for x in zip(*self.edges(), strict=True))
        return sig[:, i] - sig[:, j]


def run_episode(
    scenario: str,
    controller: str,
    backend: str,
    duration: float | None = None,
    video=None,
    video_every: int = 5,
    progress: bool = True,
    overrides: dict | None = None,
    policy_kwargs: dict | None = None,
) -> Trace:
    """Run one closed-loop episode and record it.

    Parameters
    ----------
    scenario : str
        ``"example_a"`` or ``"example_b"``.
    controller : str
        One of :data:`CONTROLLERS`.
    backend : str
        ``"ideal"`` or ``"pybullet"``.
    duration : float, optional
        Simulated seconds (default: the scenario's, plus the env's 10% margin).
    video : VideoRecorder, optional
        Receives a PyBullet camera frame every ``video_every`` steps.
    progress : bool
        Show a tqdm bar of the episode's steps.
    overrides : dict, optional
        Scenario fields replacing the defaults (``example_b(**overrides)``, e.g. ``path_law``).
    policy_kwargs : dict, optional
        Controller constructor arguments (e.g. ``{"W": 1.0}`` for DMPC).
    """
    from nmm_envs.task.library import SCENARIOS

    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}")
    max_cycles = None if duration is None else max(1, int(round(duration / 0.1)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # start-pose adjustments are reported in the trace
        env = CoopTransportEnv(
            SCENARIOS[scenario](**(overrides or {})),
            backend=backend,
            action_format="flat",
            max_cycles=max_cycles,
            render_mode="rgb_array" if video is not None else None,
        )
        obs, _ = env.reset(seed=0)
    policy = make_policy(controller, env, **(policy_kwargs or {}))
    policy.reset(seed=0)
    trace = Trace(controller, scenario, backend, env.scenario.adjacency)
    trace.summary["placement"] = env.placement_adjustments
    u_max = env.scenario.u_max
    bar = tqdm(
        total=env.max_cycles,
        desc=f"{controller:9s} {scenario} {backend}",
        unit="step",
        disable=not progress,
        leave=False,
    )
    k = 0
    while env.agents:
        start = time.perf_counter()
        actions = policy.act(obs)
        trace.compute_time.append(time.perf_counter() - start)
        u = np.stack([actions[a] for a in env.possible_agents]).astype(float)
        obs, _, _, _, info = env.step(actions)
        trace.record(env, u, u_max)
        if video is not None and k % video_every == 0:
            video.add_frame(env.render())
        k += 1
        bar.update()
    bar.close()
    trace.summary.update(info["nmm_0"]["episode_summary"])
    env.close()
    return trace.finish()
