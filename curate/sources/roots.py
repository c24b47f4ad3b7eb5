"""Source roots are walls: no path a dataset names may lead outside the folders the user gave.

Two layers, both used for every ingestor without the ingestor doing anything:

- :func:`escape_reason` checks a record's files after a scan (:meth:`Ingestor.records`): the
  main mesh and every referenced file must resolve (links followed, ``..`` collapsed) inside
  one of the ingestor's roots; a record that does not becomes a skipped file with the reason
  ``"leaves the source root"``.
- :func:`guard` refuses, while it is active, every ``open``, ``os.listdir`` and ``os.scandir``
  of a path that resolves outside the roots, before the operating system is asked. It is a
  Python audit hook (:func:`sys.addaudithook`), so it covers every Python-level read: an
  ingestor's scan (MTL and texture lookups, metadata files), the hashing of the sources and
  the load stage (trimesh's glTF buffer and OBJ MTL resolvers). A refused open raises
  :class:`RootEscape`, a :class:`PermissionError`, so code that treats unreadable files as
  missing still does.

Paths inside the Python installation (``sys.prefix``, ``sys.base_prefix``, the ``sys.path``
folders, where the code itself lives and is imported from while a guard is active), the
process's own files under ``/proc`` and the few machine facts libraries read (``/proc/meminfo``,
CPU counts under ``/sys``) are always allowed: the guard is about data, not code.
So a dataset link that points into the Python installation is not refused by the guard during
a scan; the record check still rejects the record.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

REASON = "leaves the source root"
"""The words every refusal contains, for users and tests to match on."""

_roots: contextvars.ContextVar[tuple[str, ...] | None] = contextvars.ContextVar("curate_roots", default=None)
_installed = False
_code_dirs: tuple[str, ...] = ()
_EVENTS = {"open", "os.listdir", "os.scandir"}
# Files libraries read about the machine (py7zr sizes its buffers from /proc/meminfo).
_ALWAYS = ("/dev/null", "/dev/urandom", "/dev/random", "/proc/meminfo", "/proc/cpuinfo", "/proc/stat")
_ALWAYS_UNDER = ("/sys/devices/system/cpu/", "/sys/fs/cgroup/")


class RootEscape(PermissionError):
    """An open of a path outside every source root was refused."""


def real(p: str | os.PathLike[str]) -> str:
    """``p`` with links followed and ``..`` collapsed (no file is opened to find it)."""
    return os.path.realpath(os.fspath(p))


def inside(path: str, roots: Iterable[str]) -> bool:
    """Whether the resolved ``path`` is one of ``roots`` (resolved) or below one."""
    return any(path == r or path.startswith(r.rstrip(os.sep) + os.sep) for r in roots)


def escape_reason(path: Path | str, roots: Iterable[Path | str]) -> str | None:
    """None when ``path`` resolves inside one of ``roots``, else the reason to skip it."""
    rr = [real(r) for r in roots]
    p = real(path)
    if inside(p, rr):
        return None
    where = rr[0] if len(rr) == 1 else ", ".join(rr)
    return f"{REASON} {where}: {path} resolves to {p}"


def _code() -> tuple[str, ...]:
    global _code_dirs
    if not _code_dirs:
        dirs = {sys.prefix, sys.base_prefix, sys.exec_prefix, str(Path(__file__).resolve().parents[2])}
        dirs.update(p for p in sys.path if p and os.path.isdir(p))
        _code_dirs = tuple(sorted({real(d) for d in dirs if d}))
    return _code_dirs


def _hook(event: str, args: tuple) -> None:
    if event not in _EVENTS:
        return
    roots = _roots.get()
    if roots is None or not args:
        return
    target = args[0]
    if target is None or isinstance(target, int):
        return  # an already open descriptor (or the current folder for listdir())
    try:
        p = real(os.fsdecode(target))
    except (TypeError, ValueError):
        return
    if inside(p, roots) or inside(p, _code()) or p in _ALWAYS or p.startswith(_ALWAYS_UNDER):
        return
    if p.startswith((f"/proc/{os.getpid()}/", "/proc/self/", "/proc/thread-self/")):
        return
    raise RootEscape(f"{os.fsdecode(target)}: {REASON} (resolves to {p}; roots: {', '.join(roots)})")


@contextlib.contextmanager
def guard(roots: Iterable[Path | str]) -> Iterator[None]:
    """Refuse every open outside ``roots`` in this thread until the block ends.

    Nesting replaces the roots for the inner block. An empty ``roots`` turns the guard off
    (a record built by hand, not by an ingestor, has no roots).
    """
    global _installed
    rr = tuple(real(r) for r in roots)
    if not rr:
        yield
        return
    if not _installed:
        _code()  # computed before the hook can see its own isdir calls
        sys.addaudithook(_hook)
        _installed = True
    token = _roots.set(rr)
    try:
        yield
    finally:
        _roots.reset(token)
