"""File helpers every layer uses: a file's sha256, an atomic write, a temporary folder, and
the modes the user's umask gives.

They sit at the bottom of the package (with ``errors``, ``seeding`` and ``config``) because
sources, the manifest, the store, the encoder cache and the trainer's checkpoints all hash
files or replace them in one step; ``curate.build.store`` re-exports the first two.

``tempfile.mkstemp`` and ``mkdtemp`` create 0600 files and 0700 folders whatever the umask,
and a rename keeps that mode: without a ``chmod`` every manifest, store entry and checkpoint
would be private to its owner, unlike what a plain ``open()`` or ``mkdir()`` writes.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import threading
from pathlib import Path

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask, read without leaving it changed.

    Read on each call, not cached: a caller (a test, a wrapper script) may change it. Linux
    reports it in ``/proc/self/status``; elsewhere ``os.umask`` is set and set back under a
    lock, to a restrictive value so that a file another thread creates in between is never
    more open than it should be.
    """
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0o077)
        os.umask(old)
    return old


def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` gives a new file under the current umask."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """The mode a plain ``mkdir()`` gives a new folder under the current umask."""
    return 0o777 & ~current_umask()


def make_temp_dir(parent: Path, prefix: str) -> Path:
    """A new, uniquely named folder in ``parent`` (``tempfile.mkdtemp``) with the mode a plain
    ``mkdir()`` would give it, for a folder that is later renamed into place."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    os.chmod(tmp, dir_mode())
    return tmp


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The file ends with the mode the umask gives (:func:`file_mode`), as ``open()`` would.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), file_mode())
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
