"""Where the work runs: a local process pool (the default) or Ray (``--backend ray``).

This module is the one place that picks the backend. :func:`run_tasks` runs the build's
per-object pipeline, :func:`map_unordered` eval's episodes, and ``curate.rl.rollout``'s pool
asks :func:`ray_actors` for the trainer's rollout workers; the Ray side lives in
:mod:`curate.build.ray_backend`, behind the ``curate[ray]`` extra.

The local pool:

Workers are forked from a preloaded fork server (``tasks.worker_context``: no inherited
PyBullet/OpenMP state, as with ``spawn``, without each worker importing the libraries again)
and run one object at a time. CoACD runs in its own child process below that, so it cannot take a worker down; if a
worker still dies (a segfault in a native library), the pool is rebuilt, the objects that were in
flight are retried once each on their own, and an object that kills its worker twice is rejected.
Each worker sends ``(object id, stage)`` on a queue so the progress bar can show what runs.
"""

from __future__ import annotations

import argparse
import os
import queue
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from curate.build.tasks import Task, init_with_parent, init_worker, owner, run_task, worker_context
from curate.config import Recipe
from curate.errors import CurateError


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def run_local(
    tasks: Iterable[Task],
    recipe: Recipe,
    store_root: Path,
    workers: int,
    on_status: Callable[[int, str, str], None] | None = None,
) -> Iterator[tuple[str, dict[str, Any], bool]]:
    """Process ``tasks`` on ``workers`` processes; yields (id, result, cached) as they finish."""
    ctx = worker_context()
    pending = list(tasks)
    retry_alone: list[Task] = []
    crashed_once: set[str] = set()
    while pending or retry_alone:
        solo = bool(retry_alone) and not pending
        batch = [retry_alone.pop(0)] if solo else pending
        if not solo:
            pending = []
        q = ctx.Queue()
        n = 1 if solo else max(1, min(workers, len(batch)))
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=init_worker,
                                 initargs=(q, owner())) as ex:
            futs: dict[Future, Task] = {ex.submit(run_task, t, recipe, str(store_root)): t for t in batch}
            live = set(futs)
            broken = False
            while live:
                done, live = wait(live, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(q, on_status)
                for f in done:
                    t = futs[f]
                    try:
                        yield f.result()
                    except BrokenProcessPool:
                        broken = True
                        if t.record.id in crashed_once:
                            yield t.record.id, _crash_result(t), False
                        else:
                            crashed_once.add(t.record.id)
                            retry_alone.append(t)
                if broken:
                    # Every unfinished future of a broken pool fails too; retry each alone.
                    for f in live:
                        t = futs[f]
                        if t.record.id not in crashed_once:
                            crashed_once.add(t.record.id)
                            retry_alone.append(t)
                        else:
                            yield t.record.id, _crash_result(t), False
                    live = set()
            _drain(q, on_status)


def _crash_result(t: Task) -> dict[str, Any]:
    return {
        "status": "rejected",
        "stage": "worker",
        "reason": f"{t.record.path}: the worker process died twice processing this object",
        "times": {},
    }


def _drain(q: Any, on_status: Callable[[int, str, str], None] | None) -> None:
    while True:
        try:
            pid, oid, stage = q.get_nowait()
        except (queue.Empty, OSError, ValueError):
            return
        if on_status:
            on_status(pid, oid, stage)


# -- picking the backend --------------------------------------------------------------------
BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Backend:
    """Where work runs."""

    name: str = "local"
    """``local``: processes on this machine; ``ray``: tasks and actors on a Ray cluster."""
    address: str | None = None
    """Ray address (``auto``, ``ray://HOST:10001``, ``HOST:6379``); None joins the instance
    this process already started, else starts a local one (``ray`` only)."""

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise CurateError(f"unknown backend {self.name!r}; choose from {', '.join(BACKENDS)}")
        if self.address and self.name != "ray":
            raise CurateError("--address is a Ray cluster address: give it with --backend ray")

    @property
    def is_ray(self) -> bool:
        return self.name == "ray"

    def workers(self, asked: int | None) -> int:
        """``asked``, or all the backend's CPUs when None or 0 (connects to Ray first)."""
        if not self.is_ray:
            return asked or default_workers()
        from curate.build import ray_backend

        cpus = ray_backend.connect(self.address, asked or None)
        return asked or cpus


LOCAL = Backend()


def add_backend_args(p: argparse.ArgumentParser) -> None:
    """``--backend local|ray`` and ``--address ADDR``."""
    p.add_argument("--backend", choices=BACKENDS, default="local",
                   help="where the work runs: local processes (default) or a Ray cluster (curate[ray])")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster address (auto, ray://HOST:10001); default: start a local Ray "
                   "instance with --workers CPUs (see docs/cluster.md)")


def backend_from_args(args: argparse.Namespace) -> Backend:
    return Backend(getattr(args, "backend", "local") or "local", getattr(args, "address", None) or None)


def expected_cost(task: Task) -> int:
    """A cheap stand-in for a task's build time: its source file's size in bytes (CoACD's time
    grows with the mesh), 0 when the file cannot be read."""
    try:
        return os.path.getsize(task.record.path)
    except OSError:
        return 0


def longest_first(tasks: Iterable[Task]) -> list[Task]:
    """``tasks`` by decreasing :func:`expected_cost`, ties in their given order (a stable sort,
    so the schedule is deterministic)."""
    return sorted(tasks, key=expected_cost, reverse=True)


def run_tasks(
    tasks: Iterable[Task],
    recipe: Recipe,
    store_root: Path,
    workers: int,
    on_status: Callable[[int, str, str], None] | None = None,
    backend: Backend = LOCAL,
) -> Iterator[tuple[str, dict[str, Any], bool]]:
    """The build's per-object pipeline on ``backend``; yields (id, result, cached) as they end.

    Tasks start longest first (:func:`longest_first`), so that one long mesh started last does
    not leave the other workers idle at the end; the manifest does not depend on the order."""
    tasks = longest_first(tasks)
    if backend.is_ray:
        from curate.build import ray_backend

        ray_backend.connect(backend.address, workers)
        return ray_backend.run_pipeline(tasks, recipe, str(store_root), workers, on_status, _crash_result)
    return run_local(tasks, recipe, store_root, workers, on_status=on_status)


def map_unordered(
    fn: Callable[[Any], Any],
    items: list[Any],
    workers: int,
    initializer: Callable[..., None] | None = None,
    initargs: tuple = (),
    backend: Backend = LOCAL,
) -> Iterator[Any]:
    """``fn(item)`` for each item on ``workers`` processes (each set up once by
    ``initializer(*initargs)``), yielded as they finish; ``fn`` and ``initializer`` must be
    module-level functions."""
    if backend.is_ray:
        from curate.build import ray_backend

        ray_backend.connect(backend.address, workers)
        yield from ray_backend.map_unordered(fn, items, workers, initializer, initargs)
        return
    # From the fork server: a child forked from this process would share its PyBullet and
    # OpenMP state.
    ctx = worker_context()
    with ctx.Pool(max(1, min(workers, len(items))), initializer=init_with_parent,
                  initargs=(owner(), initializer, *initargs)) as pool:
        yield from pool.imap_unordered(fn, items)


def ray_actors(cls: type, args: list[tuple], backend: Backend) -> Any:
    """``len(args)`` Ray actors of ``cls`` behind a submit/get queue (``ray_backend.ActorQueue``)."""
    from curate.build import ray_backend

    ray_backend.connect(backend.address, len(args))
    return ray_backend.ActorQueue(cls, args)
