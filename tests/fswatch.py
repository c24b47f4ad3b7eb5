"""A small inotify watch (Linux): proves that a folder's files were never opened.

``IN_OPEN`` is reported for every ``open(2)`` of a file in a watched folder, by any process,
root included, which makes it a sentinel that chmod cannot be (root reads mode-000 files).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct
import sys
from pathlib import Path

import pytest

IN_ACCESS = 0x001
IN_OPEN = 0x020
IN_NONBLOCK = 0o4000
_EVENT = struct.Struct("iIII")


class OpenWatch:
    """Watch folders for opens; ``opened()`` lists ``(folder, name)`` seen so far."""

    def __init__(self, *folders: Path):
        if not sys.platform.startswith("linux"):
            pytest.skip("inotify is Linux only")
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        self.fd = libc.inotify_init1(IN_NONBLOCK)
        if self.fd < 0:
            pytest.skip(f"inotify unavailable (errno {ctypes.get_errno()})")
        self.wd: dict[int, Path] = {}
        for f in folders:
            wd = libc.inotify_add_watch(self.fd, os.fsencode(f), IN_OPEN | IN_ACCESS)
            if wd < 0:
                raise OSError(ctypes.get_errno(), f"inotify_add_watch {f}")
            self.wd[wd] = Path(f)
        self.events: list[tuple[Path, str]] = []

    def opened(self) -> list[tuple[Path, str]]:
        while True:
            try:
                buf = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            i = 0
            while i < len(buf):
                wd, _mask, _cookie, n = _EVENT.unpack_from(buf, i)
                name = buf[i + _EVENT.size : i + _EVENT.size + n].rstrip(b"\0").decode()
                self.events.append((self.wd.get(wd, Path("?")), name))
                i += _EVENT.size + n
        return list(self.events)

    def close(self) -> None:
        os.close(self.fd)

    def __enter__(self) -> OpenWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
