"""An episode runner for the leaderboard fault tests: logs each episode it starts, then sleeps
before running it (so a test can kill the run while episodes are in flight)."""

from __future__ import annotations

import os
import time

from baselines import evaluate as ev


class SlowRunner:
    """``runner(spec, task, seed)`` for :func:`baselines.evaluate.evaluate` (picklable)."""

    def __init__(self, delay: float, log: str | None = None):
        self.delay, self.log = float(delay), log

    def __call__(self, spec, task, seed):
        if self.log:
            fd = os.open(self.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            os.write(fd, f"{os.getpid()} {spec.name} {task.task_id} {seed}\n".encode())
            os.close(fd)
        time.sleep(self.delay)
        return ev.run_episode(spec, task, seed)
