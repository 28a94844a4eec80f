"""The physics backends: an explicit, closed list, each one registered type.

A backend makes the *world batch* of B envs that the env core steps, and knows how it renders.
A world batch has ``num_envs``, ``placements`` (one :class:`~nmm_envs.sim.world.InitialPlacement`
per env), ``reset_envs(index, configs, inits) -> BatchState``,
``step(u_task (B, n, 2), u_null (B, n, 2)) -> BatchState``, ``step_unchecked`` (the same for
commands the caller has validated: float64, finite), ``state()`` and ``close()``.

* ``"ideal"``: :class:`~nmm_envs.sim.ideal_world.BatchIdealWorld`, all envs in one numpy pass;
  renders top-down (:class:`~nmm_envs.render.topdown.TopDownRenderer`).
* ``"pybullet"``: one :class:`~nmm_envs.sim.pybullet_world.PyBulletWorld` per env (PyBullet
  cannot batch), in this process (:class:`PyBulletBatch`) or spread over worker processes
  (``workers > 0``, :class:`~nmm_envs.envs.pybullet_workers.PyBulletWorkers`); renders with
  the TinyRenderer follow camera, or live in PyBullet's GUI (``render_mode="human"``, one env).
"""

from __future__ import annotations

import numpy as np

from ..sim.batch_state import BatchState

__all__ = ["BACKENDS", "Backend", "IdealBackend", "PyBulletBackend", "PyBulletBatch", "get_backend"]


class PyBulletBatch:
    """B PyBullet worlds in this process, stepped one after the other."""

    def __init__(self, configs, inits, gui: bool = False):
        from ..sim.pybullet_world import PyBulletWorld

        self._make = lambda cfg, init: PyBulletWorld(cfg, init, gui=gui)
        self.worlds = [self._make(c, i) for c, i in zip(configs, inits, strict=True)]
        self.num_envs = len(self.worlds)
        self._states = [w.state() for w in self.worlds]

    @property
    def placements(self) -> list:
        return [w.placement for w in self.worlds]

    def reset_envs(self, index, configs, inits) -> BatchState:
        for b, cfg, init in zip(np.atleast_1d(index), configs, inits, strict=True):
            self.worlds[b].close()
            self.worlds[b] = self._make(cfg, init)
            self._states[b] = self.worlds[b].state()
        return self.state()

    def step(self, u_task, u_null) -> BatchState:
        self._states = [w.step(u_task[b], u_null[b]) for b, w in enumerate(self.worlds)]
        return self.state()

    step_unchecked = step  # (each world's step validates its commands anyway)

    def state(self) -> BatchState:
        return BatchState.stack(self._states)

    def close(self) -> None:
        for w in self.worlds:
            w.close()


class Backend:
    """A physics backend: how to make a world batch (or one world) and how to render one of
    its envs."""

    name = ""
    render_modes = ("rgb_array", "human")
    live_gui = False
    """Whether ``render_mode="human"`` shows the world live in the engine's own window."""

    @staticmethod
    def world(config, init):
        """One :class:`~nmm_envs.sim.world.World` (the single-world interface)."""
        raise NotImplementedError

    @staticmethod
    def make(configs, inits, *, gui: bool = False, workers: int = 0):
        raise NotImplementedError

    @staticmethod
    def make_renderer(core, b: int, width: int, height: int):
        raise NotImplementedError


class IdealBackend(Backend):
    """The paper's closed-loop model, batched."""

    name = "ideal"

    @staticmethod
    def world(config, init):
        from ..sim.ideal_world import IdealWorld

        return IdealWorld(config, init)

    @staticmethod
    def make(configs, inits, *, gui: bool = False, workers: int = 0):
        from ..sim.ideal_world import BatchIdealWorld

        return BatchIdealWorld(configs, inits)

    @staticmethod
    def render(core, b: int, renderer, width: int, height: int):
        """A top-down frame of env ``b`` (reuses ``renderer`` when it fits); (frame, renderer)."""
        from ..render.topdown import TopDownRenderer

        scenario = core.scenarios[b]
        if renderer is None or renderer.scenario is not scenario:
            renderer = TopDownRenderer(scenario, width=width, height=height)
        refs = core.task.references
        frame = renderer.render(core.state.env(b), ee_ref=refs.ee.pos[b],
                                base_ref=refs.base.pos[b])
        return frame, renderer


class PyBulletBackend(Backend):
    """The multibody plant, one world per env."""

    name = "pybullet"
    live_gui = True

    @staticmethod
    def world(config, init):
        from ..sim.pybullet_world import PyBulletWorld

        return PyBulletWorld(config, init)

    @staticmethod
    def make(configs, inits, *, gui: bool = False, workers: int = 0):
        if workers:
            from .pybullet_workers import PyBulletWorkers

            return PyBulletWorkers(configs, inits, workers=workers)
        return PyBulletBatch(configs, inits, gui=gui)

    @staticmethod
    def render(core, b: int, renderer, width: int, height: int):
        from ..render.camera import FollowCamera

        world = getattr(core.world, "worlds", None)
        if world is None:
            raise RuntimeError("rendering a PyBullet batch needs workers=0 (worlds in process)")
        if renderer is None:
            renderer = FollowCamera(width=width, height=height)
        return renderer.render(world[b].client, core.state.env(b)), renderer


BACKENDS = {cls.name: cls for cls in (PyBulletBackend, IdealBackend)}
"""Every backend by name; the first is the default."""


def get_backend(name) -> type[Backend]:
    """The backend called ``name`` (ValueError naming the choices otherwise)."""
    if not isinstance(name, str) or name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {tuple(BACKENDS)}")
    return BACKENDS[name]
