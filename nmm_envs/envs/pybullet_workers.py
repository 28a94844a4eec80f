"""The PyBullet backend over worker processes: B worlds split across W processes.

PyBullet cannot batch, so a batch of PyBullet envs scales over processes: worker w owns the
envs ``w, w + W, w + 2W, ...`` (one :class:`~nmm_envs.sim.pybullet_world.PyBulletWorld` each)
and steps them when the parent sends the commands; the parent stacks the read-outs into one
:class:`~nmm_envs.sim.batch_state.BatchState` and runs the task layer on it, exactly as for
the ideal backend. Workers are daemonic and leave when the parent's end of their pipe closes
(also when the parent is killed).
"""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from ..sim.batch_state import BatchState

__all__ = ["PyBulletWorkers"]


def _serve(conn, configs, inits) -> None:
    from ..sim.pybullet_world import PyBulletWorld

    worlds = [PyBulletWorld(c, i) for c, i in zip(configs, inits, strict=True)]
    conn.send([w.state() for w in worlds])
    try:
        while True:
            cmd, *args = conn.recv()
            if cmd == "step":
                u_t, u_n = args
                conn.send([w.step(u_t[j], u_n[j]) for j, w in enumerate(worlds)])
            elif cmd == "reset":
                local, cfgs, its = args
                for j, c, i in zip(local, cfgs, its, strict=True):
                    worlds[j].close()
                    worlds[j] = PyBulletWorld(c, i)
                conn.send([worlds[j].state() for j in local])
            elif cmd == "placements":
                conn.send([w.placement for w in worlds])
            else:  # "close"
                break
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        for w in worlds:
            w.close()
        conn.close()


class PyBulletWorkers:
    """A PyBullet world batch spread over ``workers`` processes (see the module docstring)."""

    def __init__(self, configs, inits, workers: int = 2):
        configs, inits = list(configs), list(inits)
        B = self.num_envs = len(configs)
        W = max(1, min(int(workers), B))
        self._owned = [np.arange(w, B, W) for w in range(W)]
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for idx in self._owned:
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child, [configs[b] for b in idx],
                                                 [inits[b] for b in idx]), daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        self._states = [None] * B
        for idx, conn in zip(self._owned, self._conns, strict=True):
            for b, s in zip(idx, conn.recv(), strict=True):
                self._states[b] = s
        self._placements = None

    @property
    def placements(self) -> list:
        if self._placements is None:
            out = [None] * self.num_envs
            for idx, conn in zip(self._owned, self._conns, strict=True):
                conn.send(("placements",))
                for b, p in zip(idx, conn.recv(), strict=True):
                    out[b] = p
            self._placements = out
        return self._placements

    def step(self, u_task, u_null) -> BatchState:
        for idx, conn in zip(self._owned, self._conns, strict=True):
            conn.send(("step", np.asarray(u_task)[idx], np.asarray(u_null)[idx]))
        for idx, conn in zip(self._owned, self._conns, strict=True):
            for b, s in zip(idx, conn.recv(), strict=True):
                self._states[b] = s
        return self.state()

    step_unchecked = step  # (the workers' worlds validate their commands anyway)

    def reset_envs(self, index, configs, inits) -> BatchState:
        index = np.atleast_1d(np.asarray(index, dtype=np.int64))
        W = len(self._owned)
        pending = []
        for w, conn in enumerate(self._conns):
            mine = [k for k, b in enumerate(index) if b % W == w]
            if mine:
                local = [int(index[k]) // W for k in mine]
                conn.send(("reset", local, [configs[k] for k in mine], [inits[k] for k in mine]))
                pending.append((conn, [int(index[k]) for k in mine]))
        for conn, envs in pending:
            for b, s in zip(envs, conn.recv(), strict=True):
                self._states[b] = s
        self._placements = None
        return self.state()

    def state(self) -> BatchState:
        return BatchState.stack(self._states)

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
            conn.close()
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
        self._conns, self._procs = [], []
