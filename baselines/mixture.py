"""A training mixture: several batched envs of different team sizes as one SB3 vector env.

A :class:`~nmm_envs.envs.vector.BatchTransportEnv` holds one team size, so a mixture over
ExampleA, ExampleB and the procedural family of 2..8 robots is several batched envs side by
side. With ``neighbour_slots=K`` every one of them has the same per-agent observation size, and
:class:`MixtureVecEnv` concatenates their agent slots: component c's slots follow those of
components 0..c-1, each in :class:`~baselines.sb3_env.BatchAgentVecEnv`'s order (slot
``e * n + i`` of the component is agent ``nmm_i`` of its env ``e``). One shared policy then
learns on every team size in the same rollout.

The mixture spec of the CLI is a comma-separated list of ``NAME:B`` items, ``B`` envs of
component ``NAME``, where ``NAME`` is ``example_a``, ``example_b`` or ``procN`` (the procedural
family with ``N`` robots, 2..8, obstacles and every graph kind), e.g.
``example_a:64,example_b:64,proc2:32,proc5:16``. :data:`DEFAULT_MIXTURE` is the one the shipped
checkpoint was trained on.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["DEFAULT_MIXTURE", "MixtureVecEnv", "make_mixture_vec_env", "parse_mixture"]

DEFAULT_MIXTURE = "example_a:48,example_b:48,proc2:48,proc3:32,proc4:24,proc5:20,proc6:16,proc8:12"
"""ExampleA, ExampleB and procedural teams of 2..8 robots; each item ``NAME:envs``. Roughly
equal agent slots per team size (envs x robots between 96 and 144)."""


def parse_mixture(spec: str) -> list[tuple[str, int]]:
    """``"example_a:64,proc3:32"`` -> ``[("example_a", 64), ("proc3", 32)]``.

    Raises ``ValueError`` naming the bad item (unknown name, team size outside 2..8, a count
    that is not a positive int, a name given twice).
    """
    out: list[tuple[str, int]] = []
    for item in (s.strip() for s in str(spec).split(",")):
        if not item:
            continue
        name, _, count = item.partition(":")
        try:
            b = int(count)
        except ValueError:
            raise ValueError(f"mixture item {item!r}: use NAME:ENVS with an integer ENVS") from None
        if b < 1:
            raise ValueError(f"mixture item {item!r}: ENVS must be >= 1")
        if name not in ("example_a", "example_b"):
            n = name[4:] if name.startswith("proc") else ""
            if not n.isdigit() or not 2 <= int(n) <= 8:
                raise ValueError(
                    f"mixture item {item!r}: NAME is example_a, example_b or procN (N = 2..8)"
                )
        if name in [m for m, _ in out]:
            raise ValueError(f"mixture item {item!r}: {name} given twice")
        out.append((name, b))
    if not out:
        raise ValueError(f"empty mixture spec {spec!r}")
    return out


def component_kwargs(name: str) -> dict:
    """Env keyword arguments of one mixture component (scenario part only)."""
    if name in ("example_a", "example_b"):
        return {"scenario": name}
    from nmm_envs.task.procedural import ProceduralConfig

    return {"procedural": True, "procedural_config": ProceduralConfig(n_robots=int(name[4:]))}


class MixtureVecEnv(VecEnv):
    """The agent slots of several SB3 vector envs with one observation space, concatenated.

    Parameters
    ----------
    parts : sequence of VecEnv
        Typically :class:`~baselines.sb3_env.BatchAgentVecEnv` of different team sizes made
        with the same ``neighbour_slots``. Every part needs the same observation and action
        space.
    names : sequence of str, optional
        A label per part (for :attr:`slot_names`).

    Notes
    -----
    :meth:`seed` gives part ``c`` the seed ``seed + 100_003 * c`` (its envs then ``+ e``), so
    parts never share an env seed. Infos, terminal observations and dones pass through per
    slot.
    """

    def __init__(self, parts: Sequence[VecEnv], names: Sequence[str] | None = None):
        parts = list(parts)
        if not parts:
            raise ValueError("MixtureVecEnv needs at least one part")
        obs_space, act_space = parts[0].observation_space, parts[0].action_space
        for p in parts[1:]:
            if p.observation_space.shape != obs_space.shape:
                raise ValueError(
                    f"parts observe {p.observation_space.shape} and {obs_space.shape}: build "
                    "every part with the same neighbour_slots"
                )
            if p.action_space.shape != act_space.shape:
                raise ValueError("every part needs the same action space")
        self.parts = parts
        self.names = list(names) if names is not None else [f"part{c}" for c in range(len(parts))]
        sizes = [p.num_envs for p in parts]
        self._bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.slot_names = [nm for nm, k in zip(self.names, sizes, strict=True) for _ in range(k)]
        super().__init__(int(self._bounds[-1]), obs_space, act_space)

    def _part_slice(self, c: int) -> slice:
        return slice(int(self._bounds[c]), int(self._bounds[c + 1]))

    def seed(self, seed: int | None = None) -> list:
        out: list = []
        for c, p in enumerate(self.parts):
            out += p.seed(None if seed is None else int(seed) + 100_003 * c)
        return out

    def reset(self) -> np.ndarray:
        return np.concatenate([p.reset() for p in self.parts], axis=0)

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        for c, p in enumerate(self.parts):
            p.step_async(actions[self._part_slice(c)])

    def step_wait(self):
        obs, rew, done, infos = [], [], [], []
        for p in self.parts:
            o, r, d, i = p.step_wait()
            obs.append(o)
            rew.append(r)
            done.append(d)
            infos += list(i)
        return np.concatenate(obs), np.concatenate(rew), np.concatenate(done), infos

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def _locate(self, indices) -> list[tuple[int, int]]:
        total = getattr(self, "num_envs", int(self._bounds[-1]))
        if indices is None:
            idx = range(total)
        elif isinstance(indices, int):
            idx = [indices]
        else:
            idx = list(indices)
        out = []
        for s in idx:
            c = int(np.searchsorted(self._bounds, s, side="right") - 1)
            out.append((c, int(s - self._bounds[c])))
        return out

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [self.parts[c].get_attr(attr_name, [s])[0] for c, s in self._locate(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        for c, s in self._locate(indices):
            self.parts[c].set_attr(attr_name, value, [s])

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return [
            self.parts[c].env_method(method_name, *method_args, indices=[s], **method_kwargs)[0]
            for c, s in self._locate(indices)
        ]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._locate(indices)]

    def get_images(self) -> list:
        return [None for _ in range(self.num_envs)]


def make_mixture_vec_env(spec, neighbour_slots: int = 4, reward_fn=None, stagger: bool = False,
                         actuators=None, **env_kwargs) -> MixtureVecEnv:
    """A :class:`MixtureVecEnv` of batched envs from a mixture spec (see :func:`parse_mixture`).

    Parameters
    ----------
    spec : str or list of (str, int)
        The components and their env counts.
    neighbour_slots : int
        K of every component's observation (the same for all, so the sizes agree).
    reward_fn : callable, optional
        Training reward (see :class:`~baselines.sb3_env.BatchAgentVecEnv`).
    stagger : bool
        Desynchronise the envs' episodes (see :class:`~baselines.sb3_env.BatchAgentVecEnv`).
    actuators : ActuatorRandomisation, optional
        Training-time actuator randomisation (:mod:`baselines.actuators`).
    **env_kwargs
        Passed to every :class:`~nmm_envs.envs.vector.BatchTransportEnv` (``backend``,
        ``max_cycles``, ``init_noise``, ``preview_horizon``, ``obstacle_slots``, ...).
    """
    from baselines.sb3_env import BatchAgentVecEnv
    from nmm_envs.envs.vector import BatchTransportEnv

    items = parse_mixture(spec) if isinstance(spec, str) else list(spec)
    parts = [
        BatchAgentVecEnv(
            BatchTransportEnv(num_envs=b, neighbour_slots=neighbour_slots,
                              **component_kwargs(name), **env_kwargs),
            reward_fn=reward_fn, stagger=stagger, actuators=actuators,
        )
        for name, b in items
    ]
    return MixtureVecEnv(parts, [name for name, _ in items])
