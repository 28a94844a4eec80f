"""PettingZoo -> stable-baselines3 glue: one shared policy for every agent, or the joint view.

Parameter sharing (``mode="shared"``): :class:`SharedAgentVecEnv` is an SB3
:class:`~stable_baselines3.common.vec_env.VecEnv` whose *slots* are the agents of one or more
PettingZoo parallel envs, ordered env by env and, inside an env, by agent index (slot
``e * n + i`` is agent ``nmm_i`` of env ``e``). One SB3 policy then acts for every agent, and a
``(num_envs, obs_size)`` batch is a stack of whole teams, the convention of
:meth:`policies.base.Policy.predict`. SB3 counts one timestep per slot, so in shared mode
``total_timesteps`` counts *agent* transitions (team steps times team size).

Why an adapter of our own rather than SuperSuit's ``pettingzoo_env_to_vec_env_v1`` +
``concat_vec_envs_v1``: it is one short file with no extra dependency; it handles our shared
termination explicitly (every agent ends on the same step; anything else is an error rather
than silently padded); it keeps the terminal observation SB3 needs for bootstrapping truncated
episodes (``info["terminal_observation"]``, ``info["TimeLimit.truncated"]``); and it writes
SB3's Monitor record (``info["episode"] = {"r", "l", "t"}``) per agent beside the env's own
episode summary (``info["episode_summary"]``).

:class:`BatchAgentVecEnv` is the same slot convention over the natively batched env
(:class:`~nmm_envs.envs.vector.BatchTransportEnv`, B envs x n agents in one numpy step): what
``baselines.train`` uses. :class:`SharedAgentVecEnv` (over separate PettingZoo envs) stays for
any PettingZoo env and as the per-env reference of ``benchmarks/bench_train.py``.

The centralised view (``mode="central"``) is the Gymnasium env
:class:`~nmm_envs.envs.central.CentralTransportEnv` (joint observation ``n * size``, joint
action ``4 n``, team-mean reward) in a ``DummyVecEnv`` of ``Monitor``-wrapped copies.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from nmm_envs.envs.central import CentralTransportEnv
from nmm_envs.envs.coop_transport import CoopTransportEnv

__all__ = [
    "BatchAgentVecEnv",
    "SharedAgentVecEnv",
    "VecTransformObservation",
    "env_kwargs",
    "make_central_vec_env",
    "make_pettingzoo_vec_env",
    "make_shared_vec_env",
]


def env_kwargs(
    scenario: str,
    backend: str = "ideal",
    max_cycles: int | None = None,
    init_noise: float = 0.0,
    n_robots: int = 3,
    preview_horizon: int = 5,
    obstacle_slots: int = 4,
) -> dict:
    """Keyword arguments of :class:`CoopTransportEnv` for a scenario name of the CLI.

    Parameters
    ----------
    scenario : str
        ``"example_a"``, ``"example_b"``, ``"procedural:SEED"`` (one fixed procedural scenario)
        or ``"procedural"`` (a new scenario of ``n_robots`` robots at every reset, as
        ``nmm_envs/Procedural-v0``).
    backend, max_cycles, init_noise, preview_horizon, obstacle_slots
        Passed through to the env.
    n_robots : int
        Team size of the ``"procedural"`` family (ignored otherwise).

    Returns
    -------
    dict
        The env's keyword arguments (without ``action_format``).
    """
    kwargs = dict(
        backend=backend,
        max_cycles=max_cycles,
        init_noise=init_noise,
        preview_horizon=preview_horizon,
        obstacle_slots=obstacle_slots,
    )
    if scenario == "procedural":
        from nmm_envs.task.procedural import ProceduralConfig

        kwargs.update(procedural=True, procedural_config=ProceduralConfig(n_robots=n_robots))
    else:
        kwargs["scenario"] = scenario
    return kwargs


class SharedAgentVecEnv(VecEnv):
    """SB3 vector env over the agents of PettingZoo parallel envs (parameter sharing).

    Parameters
    ----------
    envs : sequence of pettingzoo.ParallelEnv
        Envs with the same agents, the same ``Box`` observation space and the same ``Box``
        action space for every agent. All agents of an env must end their episode on the same
        step (true of :class:`CoopTransportEnv`). An env whose ``action_format`` is ``"dict"``
        gets its flat 4-vectors split into ``{"task", "null"}``.

    Notes
    -----
    Finished episodes are reset automatically (SB3's convention): the observation returned on
    the last step is the first of the next episode, the last one is in
    ``info["terminal_observation"]``. Seeds given to :meth:`seed` apply to the next
    :meth:`reset`: env ``e`` is reset with ``seed + e``; later automatic resets are unseeded
    (each env's generator runs on).
    """

    def __init__(self, envs: Sequence):
        envs = list(envs)
        if not envs:
            raise ValueError("SharedAgentVecEnv needs at least one env")
        self.envs = envs
        self.agents = list(envs[0].possible_agents)
        self.n_agents = len(self.agents)
        obs_space = envs[0].observation_space(self.agents[0])
        act_space = self._flat_action_space(envs[0])
        for env in envs:
            if list(env.possible_agents) != self.agents:
                raise ValueError(
                    f"all envs need the same agents; got {env.possible_agents} and {self.agents}"
                )
            for agent in self.agents:
                if env.observation_space(agent) != obs_space:
                    raise ValueError(
                        f"agent {agent} observes {env.observation_space(agent)}, "
                        f"agent {self.agents[0]} {obs_space}: parameter sharing needs one space"
                    )
            if self._flat_action_space(env) != act_space:
                raise ValueError("all envs and agents need the same action space")
        if not isinstance(obs_space, gymnasium.spaces.Box):
            raise ValueError(f"observation spaces must be Box, got {obs_space}")
        self._env_seeds: list[int | None] = [None] * len(envs)
        self._returns = np.zeros(len(envs) * self.n_agents)
        self._lengths = np.zeros(len(envs), dtype=int)
        self._t0 = time.perf_counter()
        self._actions = None
        super().__init__(len(envs) * self.n_agents, obs_space, act_space)

    @staticmethod
    def _flat_action_space(env) -> gymnasium.spaces.Box:
        space = env.action_space(env.possible_agents[0])
        if isinstance(space, gymnasium.spaces.Box):
            return space
        if isinstance(space, gymnasium.spaces.Dict) and set(space.spaces) == {"task", "null"}:
            return gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)
        raise ValueError(
            f"action space {space} is neither a Box nor nmm_envs' task/null Dict; "
            "make the env with action_format='flat'"
        )

    # -- VecEnv API -----------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> list[int | None]:
        if seed is None:
            seed = int(np.random.default_rng().integers(0, 2**31 - 1))
        self._env_seeds = [seed + e for e in range(len(self.envs))]
        return [seed + e for e in range(len(self.envs)) for _ in range(self.n_agents)]

    def reset(self) -> np.ndarray:
        obs = np.zeros((self.num_envs, *self.observation_space.shape), np.float32)
        for e, env in enumerate(self.envs):
            team, _ = env.reset(seed=self._env_seeds[e])
            obs[self._slots(e)] = self._stack(team)
        self._env_seeds = [None] * len(self.envs)
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._t0 = time.perf_counter()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        n = self.n_agents
        obs = np.zeros((self.num_envs, *self.observation_space.shape), np.float32)
        rewards = np.zeros(self.num_envs, np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        for e, env in enumerate(self.envs):
            act = self._actions[self._slots(e)]
            team_obs, rew, terms, truncs, team_infos = env.step(
                {a: self._format(env, act[i]) for i, a in enumerate(self.agents)}
            )
            self._lengths[e] += 1
            ended = [bool(terms.get(a, False) or truncs.get(a, False)) for a in self.agents]
            if any(ended) and not all(ended):
                raise RuntimeError(
                    "SharedAgentVecEnv needs every agent to end its episode on the same step; "
                    f"got ended={dict(zip(self.agents, ended, strict=True))}"
                )
            for i, a in enumerate(self.agents):
                s = e * n + i
                rewards[s] = rew[a]
                self._returns[s] += rew[a]
                info = dict(team_infos.get(a, {}))
                infos[s] = info
            if all(ended):
                elapsed = round(time.perf_counter() - self._t0, 6)
                for i, a in enumerate(self.agents):
                    s = e * n + i
                    infos[s]["terminal_observation"] = np.asarray(team_obs[a], np.float32)
                    infos[s]["TimeLimit.truncated"] = bool(truncs[a] and not terms[a])
                    infos[s]["episode"] = {
                        "r": float(self._returns[s]),
                        "l": int(self._lengths[e]),
                        "t": elapsed,
                    }
                    self._returns[s] = 0.0
                self._lengths[e] = 0
                dones[self._slots(e)] = True
                team_obs, _ = env.reset()
            obs[self._slots(e)] = self._stack(team_obs)
        self._actions = None
        return obs, rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [getattr(self.envs[s // self.n_agents], attr_name) for s in self._idx(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        for e in sorted({s // self.n_agents for s in self._idx(indices)}):
            setattr(self.envs[e], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return [
            getattr(self.envs[s // self.n_agents], method_name)(*method_args, **method_kwargs)
            for s in self._idx(indices)
        ]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._idx(indices)]

    def get_images(self) -> list:
        return [None for _ in range(self.num_envs)]

    # -- helpers --------------------------------------------------------------------------------
    def _idx(self, indices) -> list[int]:
        # VecEnv.__init__ asks for render_mode before num_envs is set
        total = getattr(self, "num_envs", len(self.envs) * self.n_agents)
        if indices is None:
            return list(range(total))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def _slots(self, e: int) -> slice:
        return slice(e * self.n_agents, (e + 1) * self.n_agents)

    def _stack(self, team: dict) -> np.ndarray:
        return np.stack([np.asarray(team[a], np.float32) for a in self.agents])

    @staticmethod
    def _format(env, vec: np.ndarray):
        if getattr(env, "action_format", "flat") == "dict":
            return {"task": vec[:2], "null": vec[2:]}
        return vec


class BatchAgentVecEnv(VecEnv):
    """SB3 vector env whose slots are the B x n agents of one natively batched env.

    Slot ``e * n + i`` is agent ``nmm_i`` of env ``e`` (as :class:`SharedAgentVecEnv`). Finished
    envs are reset in the same step (SB3's convention): ``info["terminal_observation"]``,
    ``info["TimeLimit.truncated"]`` (truncated and not terminated), SB3's Monitor record
    ``info["episode"] = {"r", "l", "t"}`` per agent and the env's own summary under
    ``info["episode_summary"]``. Seeds given to :meth:`seed` apply to the next :meth:`reset`
    (env e gets ``seed + e``).

    Parameters
    ----------
    env : BatchTransportEnv
    reward_fn : callable, optional
        ``(reward (B, n), step infos) -> reward (B, n)``: a training reward in place of the
        env's (see :mod:`baselines.rewards`); None keeps the env's.
    stagger : bool
        Desynchronise the envs: after every :meth:`reset`, env e's first episode is cut
        (reported as a truncation, bootstrapped, ``terminal_observation`` set) after a random
        number of steps, uniform in [1, its max_cycles), and the env restarts; later episodes
        run their full length. Without it every env of the batch starts and ends together, so
        a PPO rollout holds one phase of the episode only (all starts, then all mid-path, ...)
        and training chases the phase. Uses the batch's core (``env.core.reset_envs``), the
        same call the env's own auto-reset makes.
    actuators : ActuatorRandomisation, optional
        Training-time actuator randomisation (:mod:`baselines.actuators`): the commands
        applied are the policy's through a per-episode random gain, team coupling and lag.
    """

    def __init__(self, env, reward_fn=None, stagger: bool = False, actuators=None):
        self.env = env
        self.reward_fn = reward_fn
        self.stagger = bool(stagger)
        self._cut = np.zeros(env.num_envs, dtype=np.int64)  # 0: no cut pending
        self._rng = np.random.default_rng()
        self.n_agents = env.n_agents
        self.observation_layout = env.observation_layout
        self._seed = None
        B = env.num_envs
        self._returns = np.zeros(B * self.n_agents)
        self._lengths = np.zeros(B, dtype=np.int64)
        self._t0 = time.perf_counter()
        self._actions = None
        self.actuators = actuators
        self._actuator_model = None
        super().__init__(B * self.n_agents, env.single_observation_space, env.single_action_space)

    @property
    def scenario(self):
        return self.env.scenario

    def seed(self, seed: int | None = None) -> list[int | None]:
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        return [None if seed is None else seed + e for e in range(self.env.num_envs)]

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self._seed)
        self._seed = None
        if self.stagger:
            cycles = np.asarray(self.env.core.max_cycles, dtype=np.int64)
            self._cut = self._rng.integers(1, np.maximum(cycles, 2))
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._t0 = time.perf_counter()
        if self.actuators is not None:
            from baselines.actuators import ActuatorModel

            self._actuator_model = ActuatorModel(self.actuators, self.env.num_envs,
                                                 self.n_agents, self._rng)
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(
            self.env.num_envs, self.n_agents, 4
        )

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        applied = self._actions
        if self._actuator_model is not None:
            applied = self._actuator_model.apply(applied)
        obs, rew, term, trunc, info = self.env.step(applied)
        if self.reward_fn is not None:
            rew = self.reward_fn(rew, info)
        self._actions = None
        n = self.n_agents
        rewards = rew.reshape(-1).astype(np.float32)
        self._returns += rewards
        self._lengths += 1
        done = term | trunc
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        cut = np.zeros_like(done)
        if self.stagger and self._cut.any():
            obs, cut = self._cut_first_episodes(obs, done, infos)
        dones = np.repeat(done | cut, n)
        if self._actuator_model is not None and (done | cut).any():
            self._actuator_model.redraw(np.nonzero(done | cut)[0])
        if done.any():
            final = info["final_obs"]
            summary = info["episode_summary"]
            elapsed = round(time.perf_counter() - self._t0, 6)
            for e in np.nonzero(done)[0]:
                record = {k: float(v[e]) for k, v in summary.items()}
                for i in range(n):
                    s = e * n + i
                    infos[s] = {
                        "terminal_observation": final[e, i].copy(),
                        "TimeLimit.truncated": bool(trunc[e] and not term[e]),
                        "episode": {"r": float(self._returns[s]), "l": int(self._lengths[e]),
                                    "t": elapsed},
                        "episode_summary": record,
                    }
                self._returns[e * n : (e + 1) * n] = 0.0
                self._lengths[e] = 0
        return obs.reshape(self.num_envs, -1), rewards, dones, infos

    def _cut_first_episodes(self, obs, done, infos) -> np.ndarray:
        """Restart the envs whose staggered first episode ends now (see ``stagger``)."""
        self._cut[done] = 0
        cut = (self._cut > 0) & (self._lengths >= self._cut)
        if not cut.any():
            return obs, cut
        n = self.n_agents
        index = np.nonzero(cut)[0]
        for e in index:
            for i in range(n):
                infos[e * n + i] = {"terminal_observation": obs[e, i].copy(),
                                    "TimeLimit.truncated": True}
            self._returns[e * n : (e + 1) * n] = 0.0
            self._lengths[e] = 0
        self._cut[index] = 0
        return self.env.core.restart(index), cut  # (obs: this step's, copied above)

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [getattr(self.env, attr_name) for _ in self._idx(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return [getattr(self.env, method_name)(*method_args, **method_kwargs)
                for _ in self._idx(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._idx(indices)]

    def get_images(self) -> list:
        return [None for _ in range(self.num_envs)]

    def _idx(self, indices) -> list[int]:
        total = getattr(self, "num_envs", self.env.num_envs * self.n_agents)
        if indices is None:
            return list(range(total))
        return [indices] if isinstance(indices, int) else list(indices)


def make_shared_vec_env(n_envs: int = 1, **kwargs) -> BatchAgentVecEnv:
    """``n_envs`` envs of one batch (kwargs: :func:`env_kwargs`) as ``n_envs * n`` agent slots."""
    from nmm_envs.envs.vector import BatchTransportEnv

    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
    return BatchAgentVecEnv(BatchTransportEnv(num_envs=n_envs, **kwargs))


def make_pettingzoo_vec_env(n_envs: int = 1, **kwargs) -> SharedAgentVecEnv:
    """``n_envs`` flat-action :class:`CoopTransportEnv` as slots (the per-env adapter)."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    return SharedAgentVecEnv(
        [CoopTransportEnv(action_format="flat", **kwargs) for _ in range(n_envs)]
    )


def make_central_vec_env(n_envs: int = 1, **kwargs) -> DummyVecEnv:
    """``n_envs`` Monitor-wrapped :class:`CentralTransportEnv` (kwargs: :func:`env_kwargs`)."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")

    def factory() -> Callable[[], gymnasium.Env]:
        return lambda: Monitor(CentralTransportEnv(**kwargs))

    return DummyVecEnv([factory() for _ in range(n_envs)])


class VecTransformObservation(VecEnvWrapper):
    """Applies :func:`policies.learned.transform_observation` to a vector env's observations.

    Parameters
    ----------
    venv : VecEnv
        A shared-mode (per-agent observations) or central-mode (joint observations) vector env.
    layout : ObservationLayout
        The per-agent observation layout.
    kind : str
        The transform (``"none"`` or ``"relative"``); terminal observations are transformed too.
    """

    def __init__(self, venv: VecEnv, layout, kind: str):
        from policies.learned import OBS_TRANSFORMS

        if kind not in OBS_TRANSFORMS:
            raise ValueError(f"unknown observation transform {kind!r}; choose {OBS_TRANSFORMS}")
        super().__init__(venv)
        self.layout, self.kind = layout, kind

    def _apply(self, obs: np.ndarray) -> np.ndarray:
        from policies.learned import transform_observation

        shape = obs.shape
        per_agent = obs.reshape(*shape[:-1], -1, self.layout.size)
        return transform_observation(per_agent, self.layout, self.kind).reshape(shape)

    def reset(self) -> np.ndarray:
        return self._apply(self.venv.reset())

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = self._apply(info["terminal_observation"])
        return self._apply(obs), rewards, dones, infos
