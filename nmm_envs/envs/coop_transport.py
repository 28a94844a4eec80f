"""The PettingZoo parallel environment (the real implementation; the AEC env derives from it)."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle, seeding
from pettingzoo import ParallelEnv

from ..sim.config import TeamInit
from ..task.scenario import Scenario, example_a, example_b
from ..task.transport import REWARD_TERMS, RewardWeights, TransportTask
from .observation import ObservationLayout

__all__ = ["CoopTransportEnv", "SCENARIOS", "resolve_scenario"]

SCENARIOS = {"example_a": example_a, "example_b": example_b}
_PER_AGENT_METRICS = (
    "ee_error",
    "base_error",
    "ee_velocity_error",
    "base_velocity_error",
    "internal_force",
    "collision",
)
BACKENDS = ("pybullet", "ideal")
ACTION_FORMATS = ("dict", "flat")


def resolve_scenario(scenario) -> Scenario:
    """A Scenario from a name (``"example_a"``, ``"example_b"``, ``"procedural:SEED"``)."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str):
        if scenario in SCENARIOS:
            return SCENARIOS[scenario]()
        if scenario.startswith("procedural:"):
            try:
                seed = int(scenario.split(":", 1)[1])
            except ValueError:
                raise ValueError(
                    f"bad procedural scenario name {scenario!r}; use 'procedural:SEED'"
                ) from None
            from ..task.procedural import procedural

            return procedural(seed)
        raise ValueError(
            f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}, 'procedural:SEED' "
            "or pass a Scenario"
        )
    raise TypeError(f"scenario must be a name or a Scenario, got {type(scenario).__name__}")


class CoopTransportEnv(ParallelEnv, EzPickle):
    """Cooperative transport by nonholonomic mobile manipulators (PettingZoo parallel API).

    ## Description
    A team of n NMMs (differential-drive base + planar arm, agents ``nmm_0 .. nmm_{n-1}``)
    carries one object along the scenario's baseline. Every EE tracks its node of a rigid
    virtual structure, every base its node of a dynamic structure that shrinks near obstacles
    (eqs. 23, 26); the env owns the path parameters (eq. 27). Physics: ``backend="pybullet"``
    (default: the multibody plant with contacts and the grasped object) or ``"ideal"`` (the
    paper's double integrators, thousands of times faster, same spaces and metrics).

    ## Action Space
    Per agent, accelerations normalised by ``u_max`` (default 1 m/s^2, the paper's bound):
    ``Dict({"task": Box(-1, 1, (2,)), "null": Box(-1, 1, (2,))})`` — the EE's (task space)
    and the base look-ahead point's (null space) commanded accelerations in the world frame.
    With ``action_format="flat"``: ``Box(-1, 1, (4,))`` = [task x, task y, null x, null y].
    Out-of-bound actions are clipped and counted (``info["clipped"]``); NaN/inf, wrong
    shapes, missing or unknown agent ids raise ``ValueError``.

    ## Observation Space
    Per agent a float32 ``Box`` of size ``observation_layout.size``; the layout (named,
    shaped slices: ``env.observation_layout.unpack(obs)``) is documented in
    :mod:`nmm_envs.envs.observation`: own EE and base state, heading and arm angles, the
    references now and ``preview_horizon`` steps ahead, path parameters, neighbours over the
    communication graph (masked slots), nearest obstacles, the object, grasp forces.
    ``state()`` concatenates all agents' observations (for centralised critics).

    ## Rewards
    Per agent, the sum of the terms of :mod:`nmm_envs.task.transport` (tracking, velocity,
    synchronisation, effort, collision, internal force, terminal bonus/penalty); each term is
    returned in ``info["reward_terms"]``.

    ## Episode End
    Terminated (all agents together) when the object is delivered (object frame within
    ``delivery_tolerance`` of the baseline's end, with every EE path parameter at the end) or on
    failure (a grasp broke; a collision if ``terminate_on_collision``). Truncated after
    ``max_cycles`` steps (default 10% beyond the scenario's duration). The last step's info
    holds the episode summary under ``"episode"``. Stepping a finished episode raises
    ``RuntimeError``.

    ## Arguments
    ``scenario`` (name or :class:`~nmm_envs.task.scenario.Scenario`), ``backend``,
    ``render_mode`` (``"rgb_array"`` or ``"human"``), ``max_cycles``, ``preview_horizon`` (5),
    ``obstacle_slots`` (4), ``action_format``, ``reward_weights``, ``terminate_on_collision``,
    ``procedural`` (draw a new scenario of ``procedural_config`` from the env's generator at
    every reset), ``procedural_config`` (a :class:`~nmm_envs.task.procedural.ProceduralConfig`
    with one team size; default 3 robots), ``init_noise`` (std of a Gaussian perturbation of the
    initial EE and base positions, m; default 0), ``render_size`` ((width, height) of frames).
    """

    metadata = {
        "name": "nmm_coop_transport_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario="example_a",
        backend: str = "pybullet",
        render_mode: str | None = None,
        max_cycles: int | None = None,
        preview_horizon: int = 5,
        obstacle_slots: int = 4,
        action_format: str = "dict",
        reward_weights: RewardWeights | None = None,
        terminate_on_collision: bool = False,
        procedural: bool = False,
        procedural_config=None,
        init_noise: float = 0.0,
        render_size: tuple[int, int] = (480, 360),
    ):
        EzPickle.__init__(
            self,
            scenario,
            backend,
            render_mode,
            max_cycles,
            preview_horizon,
            obstacle_slots,
            action_format,
            reward_weights,
            terminate_on_collision,
            procedural,
            procedural_config,
            init_noise,
            render_size,
        )
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; "
                f"choose one of {self.metadata['render_modes']}"
            )
        if action_format not in ACTION_FORMATS:
            raise ValueError(
                f"unknown action_format {action_format!r}; choose one of {ACTION_FORMATS}"
            )
        if max_cycles is not None and (int(max_cycles) != max_cycles or max_cycles < 1):
            raise ValueError(f"max_cycles must be a positive int, got {max_cycles!r}")
        if int(obstacle_slots) != obstacle_slots or obstacle_slots < 0:
            raise ValueError(f"obstacle_slots must be a non-negative int, got {obstacle_slots!r}")
        if not (np.isfinite(init_noise) and init_noise >= 0):
            raise ValueError(f"init_noise must be >= 0, got {init_noise!r}")
        self.backend = backend
        self.render_mode = render_mode
        self.action_format = action_format
        self.procedural = bool(procedural)
        if self.procedural:
            from ..task.procedural import ProceduralConfig

            if procedural_config is None:
                procedural_config = ProceduralConfig(n_robots=3)
            elif not isinstance(procedural_config, ProceduralConfig):
                raise TypeError("procedural_config must be a ProceduralConfig")
            lo, hi = procedural_config.n_robots
            if lo != hi:
                raise ValueError(
                    "procedural_config.n_robots must be one team size for fixed spaces, "
                    f"got {lo}..{hi}; make one env per team size"
                )
        self.procedural_config = procedural_config
        self.init_noise = float(init_noise)
        self.render_size = tuple(render_size)
        self._task_kwargs = dict(
            preview_horizon=preview_horizon,
            reward_weights=reward_weights,
            terminate_on_collision=terminate_on_collision,
        )
        self._max_cycles_arg = max_cycles
        self._np_random, self._np_random_seed = seeding.np_random(None)
        if self.procedural:
            from ..task.procedural import sample_scenario

            first = sample_scenario(np.random.default_rng(0), self.procedural_config)
        else:
            first = resolve_scenario(scenario)
        self._set_scenario(first)
        n, k = first.n_robots, first.robot.n_arm_joints
        self.possible_agents = [f"nmm_{i}" for i in range(n)]
        self.agents = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.observation_layout = ObservationLayout(n, k, int(preview_horizon), int(obstacle_slots))
        size = self.observation_layout.size
        self.observation_spaces = {
            a: gymnasium.spaces.Box(-np.inf, np.inf, (size,), dtype=np.float32)
            for a in self.possible_agents
        }
        if action_format == "dict":
            make = lambda: gymnasium.spaces.Dict(  # noqa: E731
                {
                    "task": gymnasium.spaces.Box(-1, 1, (2,), np.float32),
                    "null": gymnasium.spaces.Box(-1, 1, (2,), np.float32),
                }
            )
        else:
            make = lambda: gymnasium.spaces.Box(-1, 1, (4,), np.float32)  # noqa: E731
        self.action_spaces = {a: make() for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (n * size,), dtype=np.float32)
        self.world = None
        self._renderer = None
        self._finished = True
        self._obs = None

    # -- PettingZoo API ------------------------------------------------------------------
    def observation_space(self, agent):
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent):
        return self.action_spaces[self._check_agent(agent)]

    def _check_agent(self, agent):
        if agent not in self._index:
            raise ValueError(f"unknown agent id {agent!r}; agents are {self.possible_agents}")
        return agent

    @property
    def max_cycles(self) -> int:
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._max_cycles_arg = self._max_cycles = int(value)

    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.task = TransportTask(scenario, **self._task_kwargs)
        self._max_cycles = int(self._max_cycles_arg or scenario.max_cycles)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        if self.procedural:
            from ..task.procedural import sample_scenario

            self._set_scenario(sample_scenario(self._np_random, self.procedural_config))
        self.task.reset()
        if self.world is not None:
            self.world.close()
        self.world = self._make_world()
        self.agents = list(self.possible_agents)
        self._cycles = 0
        self._finished = False
        self._state = self.world.state()
        self._obs = self._observe()
        infos = {a: {"placement": self.world.placement.adjustments} for a in self.agents}
        return self._obs_dict(), infos

    def _make_world(self):
        sc = self.scenario
        init = sc.team_init()
        if self.init_noise > 0:
            n = sc.n_robots
            init = TeamInit(
                ee_pos=init.ee_pos + self._np_random.normal(0, self.init_noise, (n, 2)),
                base_pos=init.base_pos + self._np_random.normal(0, self.init_noise, (n, 2)),
                heading=init.heading,
                ee_vel=init.ee_vel,
                base_vel=init.base_vel,
            )
        cfg = sc.world_config()
        if self.backend == "pybullet":
            from ..sim.pybullet_world import PyBulletWorld

            return PyBulletWorld(cfg, init, gui=self.render_mode == "human")
        from ..sim.ideal_world import IdealWorld

        return IdealWorld(cfg, init)

    def _observe(self) -> np.ndarray:
        sc = self.scenario
        time_left = max(0.0, 1.0 - self._cycles * sc.control_period / sc.duration)
        return self.observation_layout.build(
            self._state, self.task.references, self.task._boxes, self.task.adjacency, time_left
        )

    def _obs_dict(self) -> dict:
        return {a: self._obs[i] for i, a in enumerate(self.agents)}

    def _parse_actions(self, actions) -> np.ndarray:
        if not isinstance(actions, Mapping):
            raise ValueError(
                f"actions must be a dict keyed by agent id, got {type(actions).__name__}"
            )
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(f"unknown agent id(s) {unknown}; agents are {self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent(s) {missing}")
        out = np.zeros((len(self.possible_agents), 4))
        for agent in self.agents:
            act = actions[agent]
            if self.action_format == "dict":
                if not isinstance(act, Mapping) or set(act) != {"task", "null"}:
                    raise ValueError(
                        f"action of {agent} must be a dict with keys 'task' and 'null', got {act!r}"
                    )
                parts = [np.asarray(act["task"], dtype=float), np.asarray(act["null"], dtype=float)]
                for key, part in zip(("task", "null"), parts, strict=True):
                    if part.shape != (2,):
                        raise ValueError(
                            f"action[{agent!r}][{key!r}] must have shape (2,), got {part.shape}"
                        )
                vec = np.concatenate(parts)
            else:
                vec = np.asarray(act, dtype=float)
                if vec.shape != (4,):
                    raise ValueError(f"action of {agent} must have shape (4,), got {vec.shape}")
            if not np.all(np.isfinite(vec)):
                raise ValueError(f"action of {agent} contains NaN or inf: {vec.tolist()}")
            out[self._index[agent]] = vec
        return out

    def step(self, actions):
        if self._finished:
            raise RuntimeError(
                "the episode has ended (or reset() was never called); call reset() first"
            )
        raw = self._parse_actions(actions)
        applied = np.clip(raw, -1.0, 1.0)
        clipped = np.sum(applied != raw, axis=1)
        u = applied * self.scenario.u_max
        prev = self._state
        self._state = self.world.step(u[:, :2], u[:, 2:])
        self._cycles += 1
        outcome = self.task.advance(prev, self._state, applied, clipped)
        self._obs = self._observe()
        truncated = self._cycles >= self._max_cycles and not outcome.terminated
        obs = self._obs_dict()
        rewards = {a: float(outcome.rewards[i]) for i, a in enumerate(self.agents)}
        terms = {a: outcome.terminated for a in self.agents}
        truncs = {a: truncated for a in self.agents}
        m = outcome.metrics
        shared = {
            "sync_error": m["sync_error"],
            "formation_error": m["formation_error"],
            "formation_scale": m["formation_scale"],
            "object_to_end": m["object_to_end"],
            "delivered": outcome.delivered,
            "failure": outcome.failure,
        }
        per_agent = {key: m[key].tolist() for key in _PER_AGENT_METRICS}
        term_rows = {t: outcome.reward_terms[t].tolist() for t in REWARD_TERMS}
        clipped_list = clipped.tolist()
        infos = {}
        for i, a in enumerate(self.agents):
            info = {
                "reward_terms": {t: term_rows[t][i] for t in REWARD_TERMS},
                "clipped": int(clipped_list[i]),
            }
            for key in _PER_AGENT_METRICS:
                info[key] = per_agent[key][i]
            info.update(shared)
            infos[a] = info
        if outcome.terminated or truncated:
            summary = self.task.episode_summary(outcome.delivered, outcome.failure)
            for a in self.agents:
                infos[a]["episode"] = summary
            self._finished = True
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        if self._obs is None:
            raise RuntimeError("call reset() before state()")
        return self._obs.reshape(-1).copy()

    # -- rendering / lifecycle ---------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode= to the constructor"
            )
            return None
        if self.world is None:
            raise RuntimeError("call reset() before render()")
        if self.backend == "pybullet":
            if self.render_mode == "human":
                return None  # the PyBullet GUI shows the world live
            from ..render.camera import FollowCamera

            if self._renderer is None:
                self._renderer = FollowCamera(width=self.render_size[0], height=self.render_size[1])
            return self._renderer.render(self.world.client, self._state)
        from ..render.topdown import TopDownRenderer

        if self._renderer is None or self._renderer.scenario is not self.scenario:
            self._renderer = TopDownRenderer(
                self.scenario, width=self.render_size[0], height=self.render_size[1]
            )
        refs = self.task.references
        frame = self._renderer.render(self._state, ee_ref=refs.ee.pos, base_ref=refs.base.pos)
        if self.render_mode == "human":
            self._show(frame)
            return None
        return frame

    def _show(self, frame: np.ndarray) -> None:
        """Human mode of the ideal backend: the top-down frame in a matplotlib window."""
        import matplotlib.pyplot as plt

        if getattr(self, "_window", None) is None:
            fig, ax = plt.subplots()
            ax.set_axis_off()
            self._window = (fig, ax.imshow(frame))
        else:
            self._window[1].set_data(frame)
        plt.pause(1.0 / self.metadata["render_fps"])

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None
        if self._renderer is not None and hasattr(self._renderer, "close"):
            self._renderer.close()
        self._renderer = None
        if getattr(self, "_window", None) is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None
