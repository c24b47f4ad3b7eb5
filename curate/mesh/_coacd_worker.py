"""Child process that runs one CoACD decomposition (used by :mod:`curate.mesh.decompose`).

CoACD can ``abort()`` or segfault on some inputs (CoACD issues #23 #63 #71), which would take
the whole build down if it ran in the parent. The parent writes the mesh and the CoACD settings
to an ``.npz`` file, runs ``python -m curate.mesh._coacd_worker IN OUT``, and reads the hulls
back from ``OUT``; a crash or a hang costs that one attempt.

Input ``.npz``: ``vertices (n, 3) float64``, ``faces (m, 3) int64``, ``params`` (a JSON string
of keyword arguments for ``coacd.run_coacd``) and ``label`` (the ladder rung's name).
Output ``.npz``: ``count`` and, per hull ``i``, ``v{i} (k, 3) float64`` and ``f{i} (j, 3) int64``.
The output is written to a temporary name and renamed, so a half-written file never looks done.

The environment variable ``CURATE_TEST_COACD_FAULT`` injects failures for tests:
``abort@LABEL`` calls ``os.abort()``, ``hang@LABEL`` spins on the CPU forever, ``sleep@LABEL``
sleeps forever and ``alloc@LABEL`` allocates memory until it fails, when the rung's label is
``LABEL`` (``*`` matches every rung). It is read only here, so it cannot change a real build
unless someone sets it.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

FAULT_ENV = "CURATE_TEST_COACD_FAULT"
PARENT_ENV = "CURATE_COACD_PARENT_PID"
LIMITS_ENV = "CURATE_COACD_RLIMITS"
"""``"CPU_SECONDS,AS_BYTES"``: resource limits the child sets on itself first (0 = none)."""

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies.

    The parent runs the child in its own session (so a timeout can kill the whole group), which
    also means a build killed with SIGKILL would leave CoACD running as an orphan for minutes.
    """
    parent = os.environ.get(PARENT_ENV)
    if not sys.platform.startswith("linux") or not parent:
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    # The parent may already have died before prctl took effect.
    if os.getppid() != int(parent):
        os._exit(1)


def _apply_limits() -> None:
    """Set ``RLIMIT_CPU`` and ``RLIMIT_AS`` from ``LIMITS_ENV`` (set by the parent)."""
    spec = os.environ.get(LIMITS_ENV)
    if not spec:
        return
    import resource

    cpu, _, mem = spec.partition(",")
    if int(cpu or 0) > 0:
        resource.setrlimit(resource.RLIMIT_CPU, (int(cpu), int(cpu) + 1))
    if int(mem or 0) > 0:
        resource.setrlimit(resource.RLIMIT_AS, (int(mem), int(mem)))


def _inject_fault(label: str) -> None:
    spec = os.environ.get(FAULT_ENV, "")
    for item in filter(None, (s.strip() for s in spec.split(","))):
        kind, _, target = item.partition("@")
        if target not in ("*", label):
            continue
        if kind == "abort":
            os.abort()
        if kind == "hang":
            # Busy, like CoACD lost in its tree search: it is the CPU limit that stops it.
            while True:
                pass
        if kind == "sleep":
            # Idle, like a deadlock: only the parent's wall-clock backstop stops it.
            while True:
                time.sleep(3600)
        if kind == "alloc":
            _hog = [bytearray(64 << 20) for _ in range(1 << 16)]  # noqa: F841 - until the cap
        if kind == "exit":
            os._exit(3)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m curate.mesh._coacd_worker IN.npz OUT.npz", file=sys.stderr)
        return 2
    _die_with_parent()
    _apply_limits()
    src, dst = Path(argv[0]), Path(argv[1])
    with np.load(src, allow_pickle=False) as data:
        vertices = np.asarray(data["vertices"], dtype=np.float64)
        faces = np.asarray(data["faces"], dtype=np.int64)
        params = json.loads(str(data["params"]))
        label = str(data["label"])
    _inject_fault(label)

    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), **params)

    arrays: dict[str, np.ndarray] = {"count": np.array(len(parts), dtype=np.int64)}
    for i, (v, f) in enumerate(parts):
        arrays[f"v{i}"] = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        arrays[f"f{i}"] = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    tmp = dst.with_name(dst.name + ".part")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, dst)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
