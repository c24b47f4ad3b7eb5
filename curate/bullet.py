"""PyBullet, imported without its banner.

``import pybullet`` prints ``pybullet build time: ...`` from C straight to a file descriptor,
past ``sys.stdout`` and ``sys.stderr``: fd 2 in pybullet 3.2.7, fd 1 in older builds. It lands
in the middle of progress bars (on stderr) or in front of output meant for a pipe (``curate
logs info ... | jq``). Every module of curate gets pybullet through :func:`import_pybullet`,
which points fds 1 and 2 at the null device for the first import only.

It sits at the bottom of the package (with ``fileio``) because the mesh stages, the manifest
check, the gallery, the bench and the renderer all load pybullet.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from collections.abc import Iterator
from types import ModuleType

_LOCK = threading.Lock()


def import_pybullet() -> ModuleType:
    """The ``pybullet`` module, imported on the first call with fds 1 and 2 silenced.

    Later calls return the loaded module at the cost of a dict look-up, so callers may call it
    where they would write a function-level ``import pybullet as p``. While the first import
    runs (some milliseconds), whatever another thread writes to fd 1 or 2 is lost too; an
    import error is raised as usual, after both are back.
    """
    mod = sys.modules.get("pybullet")
    if mod is not None:
        return mod
    with _LOCK, _silenced(1), _silenced(2):
        import pybullet

    return pybullet


@contextlib.contextmanager
def _silenced(fd: int) -> Iterator[None]:
    """``fd`` on the null device for the body; left alone where it is not open."""
    # Text Python or C has buffered belongs to the real stream: out it goes before the swap.
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):
            stream.flush()
    _flush_c_stdio()
    try:
        saved = os.dup(fd)
    except OSError:
        yield
        return
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, fd)
        finally:
            os.close(null)
        yield
    finally:
        # C's stdio buffers the banner when fd 1 is a pipe or a file; flushed after the swap
        # back, it would reach the real stream at exit after all.
        _flush_c_stdio()
        os.dup2(saved, fd)
        os.close(saved)


def _flush_c_stdio() -> None:
    """``fflush(NULL)``: every C stdio stream's buffer out to its descriptor."""
    with contextlib.suppress(OSError, AttributeError, TypeError):
        ctypes.CDLL(None).fflush(None)
