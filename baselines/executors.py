"""Where leaderboard episodes run: this process, local worker processes, or Ray tasks.

:func:`execute` takes work items ``(jobs, args of evaluate._run_and_store)`` and calls
``done(job, record)`` for every finished episode. Worker processes end when their parent dies
(``PR_SET_PDEATHSIG`` on Linux, plus a thread watching the parent pid). Errors are re-raised
as :class:`EpisodeError` naming the episodes.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

__all__ = ["EpisodeError", "RayUnavailable", "execute"]


class RayUnavailable(ImportError):
    """Ray is not installed, or its cluster cannot be reached."""


class EpisodeError(RuntimeError):
    """An episode raised; names the (policy, task, seed) it came from."""


def _worker_init(parent: int) -> None:
    """Worker processes end when the parent dies: ``PR_SET_PDEATHSIG`` (Linux) and, as a
    fallback, a thread that exits the process when its parent pid changes."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _check_reachable(address, timeout: float = 5.0) -> None:
    """Fail fast on an explicit ``host:port`` / ``ray://host:port`` that does not answer (Ray
    itself retries for minutes)."""
    if address in (None, "local", "auto"):
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return  # let Ray interpret it
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise RayUnavailable(f"cannot reach Ray at {address!r}: {exc}") from None


def _ray_run(items, address, on_done) -> None:
    from .evaluate import _run_and_store as run_and_store

    try:
        import ray
    except ImportError:
        raise RayUnavailable(
            "--ray needs Ray: pip install 'ray[default]' (or the project's 'ray' extra)"
        ) from None
    if not ray.is_initialized():
        _check_reachable(address)
        try:
            ray.init(
                address=None if address in (None, "local") else address,
                log_to_driver=False,
                include_dashboard=False,
            )
        except Exception as exc:  # noqa: BLE001 - Ray raises ConnectionError, ValueError, ...
            raise RayUnavailable(f"cannot connect to Ray at {address!r}: {exc}") from exc
    remote = ray.remote(num_cpus=1)(run_and_store)
    refs = {remote.remote(*args): group for group, args in items}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for r in done:
            group = refs[r]
            try:
                result = ray.get(r)
            except Exception as exc:  # noqa: BLE001 - re-raised with the episode's identity
                for p in pending:
                    ray.cancel(p)
                raise EpisodeError(_where(group, exc)) from exc
            for job, rec in zip(group, result, strict=True):
                on_done(job, rec)


def _where(group, exc: BaseException) -> str:
    job = group[0]
    seeds = ", ".join(str(j.seed) for j in group)
    what = "episode" if len(group) == 1 else "batched episodes"
    return (
        f"{what} (policy {job.policy.name!r}, task {job.task.task_id!r}, seed {seeds}) "
        f"failed: {type(exc).__name__}: {exc}"
    )


def execute(items, workers: int, ray_address, done) -> None:
    """Run ``items`` (job, args of :func:`_run_and_store`) in this process, local worker
    processes or Ray; ``done(job, record)`` for each finished one."""
    from .evaluate import _run_and_store as run_and_store

    if not items:
        return
    if ray_address is not None:
        _ray_run(items, ray_address, done)
    elif workers == 1 or len(items) <= 1:
        for group, args in items:
            try:
                recs = run_and_store(*args)
            except Exception as exc:
                raise EpisodeError(_where(group, exc)) from exc
            for job, rec in zip(group, recs, strict=True):
                done(job, rec)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            min(workers, len(items)),
            mp_context=ctx,
            initializer=_worker_init,
            initargs=(os.getpid(),),
        ) as pool:
            futures = {pool.submit(run_and_store, *args): group for group, args in items}
            try:
                for fut in as_completed(futures):
                    group = futures[fut]
                    try:
                        recs = fut.result()
                    except Exception as exc:
                        raise EpisodeError(_where(group, exc)) from exc
                    for job, rec in zip(group, recs, strict=True):
                        done(job, rec)
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
