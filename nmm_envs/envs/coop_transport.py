"""The PettingZoo parallel env: the batch-of-1 view of the env core (AEC derives from it)."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from ..task.library import SCENARIOS, resolve_scenario
from ..task.transport import PER_AGENT_METRICS, REWARD_TERMS, SHARED_METRICS, with_scale_matrix
from .backends import BACKENDS
from .core import NonFiniteActions, TransportCore
from .options import (
    ACTION_FORMATS,
    check_choice,
    check_render_size,
    check_seed,
    core_config,
    real_vector,
)

__all__ = ["CoopTransportEnv", "SCENARIOS", "resolve_scenario"]

_INFO_PER_AGENT = tuple(k for k in PER_AGENT_METRICS if k != "saturation")
_INFO_SHARED = tuple(k for k in SHARED_METRICS if k != "object_centroid_gap")
_INFO_KEYS = ("reward_terms", "clipped", *_INFO_PER_AGENT, *_INFO_SHARED, "delivered", "failure")
"""An agent's step info, in order (``episode_summary`` added at the episode's end)."""
_OWN_KEYS = _INFO_KEYS[: 2 + len(_INFO_PER_AGENT)]  # (the agent's own values, then the shared)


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
    shapes, missing or unknown agent ids raise ``ValueError``; entries that are not real
    numbers (strings, bytes, bools, complex, ``Decimal``, objects) raise ``TypeError``.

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
    holds the episode summary under ``"episode_summary"`` (``"episode"`` is SB3's Monitor
    key). Stepping a finished episode, or a closed env, raises ``RuntimeError``.

    ## Infos
    ``reset`` returns an empty info dict per agent (TorchRL builds its info spec from the
    reset infos and then expects every step info key there, nested dicts excluded). The start
    state's adjustments (bases moved into reach, EEs onto their grasp points) are in
    :attr:`placement_adjustments`, with a warning once per scenario. Step infos hold numbers
    and booleans (``failure`` is the code of :data:`~nmm_envs.task.transport.FAILURES`, 0 for
    none) and the nested ``reward_terms`` dict; the episode summary's ``failure`` is the name.

    ## Arguments
    ``scenario`` (name or :class:`~nmm_envs.task.scenario.Scenario`; default Example A; with
    ``procedural`` only None or the default, unused), ``backend``,
    ``render_mode`` (``"rgb_array"`` or ``"human"``; without a display, PyBullet's ``"human"``
    warns and shows nothing instead of opening its GUI), ``max_cycles``, ``preview_horizon`` (5),
    ``obstacle_slots`` (4), ``action_format``, ``reward_weights``, ``terminate_on_collision``,
    ``procedural`` (draw a new scenario of ``procedural_config`` from the env's generator at
    every reset), ``procedural_config`` (a :class:`~nmm_envs.task.procedural.ProceduralConfig`
    with one team size; default 3 robots), ``init_noise`` (std of a Gaussian perturbation of the
    initial EE and base positions, m; default 0), ``render_size`` ((width, height) of frames,
    32..4096 pixels each),
    ``neighbour_slots`` (None: one slot per other robot in index order; an int M: the M nearest
    graph neighbours, so the observation does not depend on the team size).

    ## Implementation
    The batch-of-1 view of :class:`~nmm_envs.envs.core.TransportCore`, the same code that
    steps thousands of envs at once in :class:`~nmm_envs.envs.vector.BatchTransportEnv`.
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
        reward_weights=None,
        terminate_on_collision: bool = False,
        procedural: bool = False,
        procedural_config=None,
        init_noise: float = 0.0,
        render_size: tuple[int, int] = (480, 360),
        neighbour_slots: int | None = None,
    ):
        EzPickle.__init__(
            self, scenario, backend, render_mode, max_cycles, preview_horizon, obstacle_slots,
            action_format, reward_weights, terminate_on_collision, procedural, procedural_config,
            init_noise, render_size, neighbour_slots,
        )
        check_choice("render_mode", render_mode, self.metadata["render_modes"], allow_none=True)
        check_choice("action_format", action_format, ACTION_FORMATS)
        render_size = check_render_size(render_size)
        self._headless = None
        if render_mode == "human" and isinstance(backend, str) and backend in BACKENDS and (
            BACKENDS[backend].live_gui
        ):
            from ..sim.display import gui_unavailable

            self._headless = gui_unavailable()
            if self._headless is not None:
                gymnasium.logger.warn(
                    f"render_mode='human': {self._headless}, so PyBullet's GUI is not opened and "
                    "render() shows nothing; use render_mode='rgb_array' for frames"
                )
        cfg = core_config(
            scenario=scenario, backend=backend, max_cycles=max_cycles,
            preview_horizon=preview_horizon, obstacle_slots=obstacle_slots,
            reward_weights=reward_weights, terminate_on_collision=terminate_on_collision,
            procedural=procedural, procedural_config=procedural_config, init_noise=init_noise,
            neighbour_slots=neighbour_slots,
            gui=render_mode == "human" and self._headless is None,
        )
        self.core = TransportCore(cfg, 1)
        self.backend = backend
        self.render_mode = render_mode
        self.action_format = action_format
        self.procedural = cfg.procedural_config is not None
        self.procedural_config = cfg.procedural_config
        self.init_noise = cfg.init_noise
        self.render_size = render_size
        n = self.core.n
        self.possible_agents = [f"nmm_{i}" for i in range(n)]
        self.agents = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.observation_layout = self.core.layout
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
        self._renderer = None
        self._finished = True
        self._closed = False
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
    def scenario(self):
        """The scenario of the current (or, before the first reset, the first) episode."""
        return self.core.scenarios[0]

    @property
    def max_cycles(self) -> int:
        return int(self.core.max_cycles[0])

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.core.set_max_cycles(value)

    @property
    def world(self):
        """The simulated world of the episode (PyBullet: the world itself; ideal: a view)."""
        w = self.core.world
        if w is None:
            return None
        return w.worlds[0] if hasattr(w, "worlds") else _EnvView(self.core)

    @property
    def task(self):
        """The task of the episode as a single env sees it (references without the env axis)."""
        return _EnvView(self.core)

    @property
    def placement_adjustments(self) -> list[str]:
        """How the current episode's start state differs from the requested one (one line per
        change; empty before the first reset)."""
        w = self.core.world
        return [] if w is None else list(w.placements[0].adjustments)

    def reset(self, seed=None, options=None):
        """Start an episode; ``seed`` a non-negative int (numpy ints too) or None.

        ``options`` must be None or a dict; the env takes no reset options and ignores its keys
        (PettingZoo's API test passes arbitrary ones). Returns the observations and an empty
        info dict per agent.
        """
        seed = check_seed(seed)
        if options is not None and not isinstance(options, Mapping):
            raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
        if seed is not None:
            self.core.seed(seed)
        elif getattr(self, "_seeded", False) is False:
            self.core.seed(None)
        self._seeded = True
        self.core.reset_envs([0])
        self.agents = list(self.possible_agents)
        self._finished = False
        self._closed = False
        self._obs = self.core.observe()[0]
        return self._obs_dict(), {a: {} for a in self.agents}

    def _obs_dict(self) -> dict:
        return {a: self._obs[i] for i, a in enumerate(self.agents)}

    def _parse_actions(self, actions) -> np.ndarray:
        """The actions (n, 4) of a real float dtype, checked (NaN and inf: see ``step``)."""
        fast = self._plain_actions(actions)
        return self._checked_actions(actions) if fast is None else fast

    def _checked_actions(self, actions) -> np.ndarray:
        """The actions (n, 4), float64, checked entry by entry (an error names the agent)."""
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
                vec = np.concatenate([
                    real_vector(act[key], f"action[{agent!r}][{key!r}]", (2,))
                    for key in ("task", "null")
                ])
            else:
                vec = real_vector(act, f"action of {agent}", (4,))
            out[self._index[agent]] = vec
        return out

    def _plain_actions(self, actions) -> np.ndarray | None:
        """The common case without per-entry checks: a dict naming every live agent once, each
        action a float ndarray of the action format's shape(s); None otherwise
        (:meth:`_checked_actions` then checks entry by entry and names what is wrong). NaN and
        inf pass here: the core's step refuses them before the world moves, and ``step`` then
        names the agent as the entry-by-entry check does."""
        agents = self.agents
        if type(actions) is not dict or len(actions) != len(agents) or len(agents) != len(
            self.possible_agents
        ):
            return None
        try:
            acts = [actions[a] for a in agents]
        except KeyError:
            return None
        if self.action_format == "dict":
            parts = []
            for act in acts:
                if type(act) is not dict or len(act) != 2 or "task" not in act or (
                    "null" not in act
                ):
                    return None
                parts += (act["task"], act["null"])
            acts, shape = parts, (2,)
        else:
            shape = (4,)
        for x in acts:
            if type(x) is not np.ndarray or x.shape != shape or x.dtype.kind != "f":
                return None
        return np.array(acts).reshape(len(agents), 4)  # (n, 4) or (2 n, 2); float64 in the core

    def step(self, actions):
        if self._finished:
            raise RuntimeError(
                "the env was closed; call reset() to start a new episode" if self._closed
                else "the episode has ended (or reset() was never called); call reset() first"
            )
        raw = self._parse_actions(actions)
        try:
            outcome, truncated, clipped = self.core.step(raw[None])
        except NonFiniteActions:  # (the common case's parse leaves NaN and inf to the core)
            self._checked_actions(actions)  # raises, naming the agent entry by entry
            raise
        self._obs = self.core.observe()[0]
        terminated, truncated = bool(outcome.terminated[0]), bool(truncated[0])
        agents = self.agents
        obs = self._obs_dict()
        rewards = dict(zip(agents, outcome.rewards[0].tolist(), strict=True))
        terms, truncs = dict.fromkeys(agents, terminated), dict.fromkeys(agents, truncated)
        failure = int(outcome.failure[0])
        delivered = bool(outcome.delivered[0])
        sh = outcome.shared
        shared = {k: float(sh[k][0]) for k in _INFO_SHARED}
        shared["delivered"], shared["failure"] = delivered, failure
        pa = outcome.per_agent
        rows = [pa[key][0].tolist() for key in _INFO_PER_AGENT]  # n values each
        term_rows = outcome.reward_terms[:, 0].T.tolist()  # (n, terms)
        terms_of = [dict(zip(REWARD_TERMS, r, strict=True)) for r in term_rows]
        infos = {}  # each agent's keys in _INFO_KEYS order (its own, then the shared)
        for a, own in zip(agents, zip(terms_of, clipped[0].tolist(), *rows, strict=True),
                          strict=True):
            info = dict(zip(_OWN_KEYS, own, strict=True))
            info.update(shared)
            infos[a] = info
        if terminated or truncated:
            summary = self.core.task.episode_summary(0, delivered, failure)
            for a in self.agents:
                infos[a]["episode_summary"] = summary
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
        if self.core.world is None:
            raise RuntimeError("call reset() before render()")
        if self.core.backend.live_gui and self.render_mode == "human":
            return None  # the PyBullet GUI shows the world live (or, headless, nothing)
        frame, self._renderer = self.core.backend.render(
            self.core, 0, self._renderer, self.render_size[0], self.render_size[1]
        )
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
        """Free the world and the windows; a later :meth:`reset` builds a new world."""
        self._closed = self._finished = True
        self.agents = []
        self.core.close()
        if self._renderer is not None and hasattr(self._renderer, "close"):
            self._renderer.close()
        self._renderer = None
        if getattr(self, "_window", None) is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None


class _EnvView:
    """Env 0 of a core as the single-env code reads it (world ``state()``, task references)."""

    def __init__(self, core: TransportCore):
        self._core = core

    def state(self):
        return self._core.state.env(0)

    @property
    def placement(self):
        return self._core.world.placements[0]

    @property
    def references(self):
        return with_scale_matrix(self._core.task.references.env(0))

    @property
    def scenario(self):
        return self._core.scenarios[0]

    @property
    def adjacency(self):
        return self._core.task.adjacency[0]
