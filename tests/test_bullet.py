"""curate imports PyBullet without its ``pybullet build time`` banner (curate.bullet)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

SCRIPT = """
import sys
print("before")
print("err-before", file=sys.stderr)
from curate.sim.scene import connect, disconnect
c = connect()
disconnect(c)
print("after", c)
print("err-after", file=sys.stderr)
"""


def child_env() -> dict[str, str]:
    """This environment, the worktree first on the path, and C's stdout buffered as it is
    by default into a pipe (PYTHONUNBUFFERED would make it unbuffered and hide a late flush)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return env


def test_pybullet_banner_is_silenced_and_the_streams_come_back():
    # A fresh interpreter: the banner is printed once, by the first import of pybullet.
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=child_env(), cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "pybullet build time" not in run.stdout + run.stderr
    # What curate prints before and after the import still reaches its streams, in order.
    assert run.stdout.split() == ["before", "after", "0"]
    assert run.stderr.split() == ["err-before", "err-after"]


C_BANNER = """
import ctypes, os
from curate.bullet import _silenced
libc = ctypes.CDLL(None)
print("before", flush=True)
libc.printf(b"c-before %d\\n", 1)  # still in C's buffer when the fd is swapped
with _silenced(1):
    libc.printf(b"c-banner %d\\n", 1)  # buffered by C's stdio, as older builds print
    os.write(1, b"raw-banner\\n")
print("after")
"""


def test_a_banner_on_fd_1_buffered_by_c_stdio_is_dropped_too():
    # Older pybullet builds printf the banner to fd 1; into a pipe, C's stdio buffers it, and
    # it must be flushed to the null device before fd 1 comes back.
    run = subprocess.run([sys.executable, "-c", C_BANNER], env=child_env(), cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["before", "c-before", "1", "after"]


POOL = """
from curate.build.backends import LOCAL, map_unordered
print(sorted(map_unordered(abs, [-1, -2], 1, None, (), LOCAL)))
"""


def test_the_pools_fork_server_loads_pybullet_quietly():
    # The fork server is a fresh interpreter that preloads pybullet for every worker it forks.
    run = subprocess.run([sys.executable, "-c", POOL], env=child_env(), cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["[1,", "2]"]
    assert "pybullet build time" not in run.stdout + run.stderr
