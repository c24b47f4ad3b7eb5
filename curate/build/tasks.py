"""The task runner both build backends share: one object through the pipeline in a worker.

The local pool (``curate.build.backends``) and the Ray actors (``curate.build.ray_backend``)
call :func:`run_task`; the worker set-up (dying with the parent, one OpenMP thread, the
progress queue) lives here with it so that neither backend imports the other for it, and so
does :func:`worker_context`, the start method of every local pool (the build's, eval's and the
trainer's rollout workers).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from curate.config import Recipe
from curate.sources.base import SourceRecord


@dataclass(frozen=True)
class Task:
    """One object to process: the record, its store key."""

    record: SourceRecord
    key: str


_status_queue: Any = None

WORKER_PRELOAD = ("curate.build.pipeline", "curate.mesh.decompose.measure", "curate.sim.env",
                  "open3d", "trimesh", "scipy.spatial", "curate.sim.preload")
"""What the fork server imports once, so that each worker starts with it loaded: the build's
stages and the env. torch joins it when the parent has imported torch (a learned policy, the
trainer's rollouts); a build never needs it."""


def worker_context() -> Any:
    """The multiprocessing context of every local pool: ``forkserver``, preloaded.

    A spawned worker imports open3d, trimesh, scipy and pybullet itself, some 3 s of CPU each
    time, and a build or an eval starts a pool per call. The fork server imports them once per
    parent process and forks each worker from that clean, single-threaded state: no PyBullet
    connection or OpenMP pool is inherited, as with ``spawn``. What differs from ``spawn`` is
    the environment, which is the server's, from its start: the server starts here with one
    OpenMP thread (libgomp reads it when a library loads), and each worker takes the parent's
    current ``os.environ`` in :func:`serve` before it does anything else.
    """
    import multiprocessing as mp
    from multiprocessing import forkserver

    ctx = mp.get_context("forkserver")
    # Read by the server when it starts; once it runs, later calls change nothing.
    ctx.set_forkserver_preload([*WORKER_PRELOAD, *(["torch"] if "torch" in sys.modules else [])])
    omp = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = omp or "1"
    try:
        forkserver.ensure_running()
    finally:
        if omp is None:
            del os.environ["OMP_NUM_THREADS"]
    return ctx


class Owner(NamedTuple):
    """The process a pool's workers work for, as the pool starts."""

    pid: int
    """Its process ID: a worker ends when it does."""
    environ: dict[str, str]
    """Its ``os.environ``: a fork-server child starts with the server's instead."""


def owner() -> Owner:
    """This process, as the owner of the pool it is about to start."""
    return Owner(os.getpid(), dict(os.environ))


def serve(owner: Owner) -> None:
    """What a local pool worker does first: end with its owner, and take its environment.

    A build or eval killed with SIGTERM (``pkill -f "curate build"``) runs no cleanup, so
    without this its pool workers would live on as orphans, building and starting CoACD
    children (which already die with their worker, ``_coacd_worker``). A fork-server child's
    parent is the server, which outlives the owner while any of its children holds the
    server's liveness pipe, so the parent-death signal alone is not enough: a thread waits on
    the owner's pidfd.
    """
    die_with_parent()
    _die_with(owner.pid)
    os.environ.clear()
    os.environ.update(owner.environ)


def die_with_parent() -> None:
    """Make this process get SIGKILL when its parent dies (Linux ``PR_SET_PDEATHSIG``); a
    no-op where prctl is missing."""
    import ctypes
    import signal

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


def _die_with(pid: int) -> None:
    """SIGKILL this process as soon as process ``pid`` ends (a daemon thread waits for it)."""
    import select
    import signal
    import threading
    import time

    if pid == os.getppid():
        return  # the parent-death signal covers it
    try:
        fd: int | None = os.pidfd_open(pid)
    except ProcessLookupError:
        os._exit(1)  # the owner is gone already
    except (OSError, AttributeError):  # no pidfd here (not Linux, or a kernel before 5.3)
        fd = None

    def wait() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:
            while True:
                time.sleep(1.0)
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=wait, name="curate-owner-watch", daemon=True).start()


def init_with_parent(owner: Owner, initializer: Callable[..., None] | None, *initargs: Any) -> None:
    """A pool initializer: :func:`serve` the ``owner``, then run ``initializer``."""
    serve(owner)
    if initializer is not None:
        initializer(*initargs)


def init_worker(q: Any, owner: Owner) -> None:
    """The build pool's initializer: :func:`serve` the ``owner``; progress goes to ``q``."""
    global _status_queue
    serve(owner)
    _status_queue = q
    # One OpenMP thread per worker: N workers on N cores, never oversubscribed (CoACD, open3d).
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def run_task(task: Task, recipe: Recipe, store_root: str) -> tuple[str, dict[str, Any], bool]:
    """Run the pipeline for one task in a worker; returns (id, result, cached). The local pool
    and the Ray actors both call this."""
    from curate.build.pipeline import process_record
    from curate.build.store import Store

    def report(stage: str) -> None:
        if _status_queue is not None:
            try:
                _status_queue.put_nowait((os.getpid(), task.record.id, stage))
            except Exception:  # noqa: BLE001 - progress is best-effort, never fatal
                pass

    result, cached = process_record(task.record, recipe, Store(store_root), key=task.key, report=report)
    report("done")
    return task.record.id, result, cached
