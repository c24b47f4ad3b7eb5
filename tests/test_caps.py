"""Resource caps: per-object wall-time and memory caps in the worker give clear rejections that
are not stored; CoACD runs under a CPU-time limit, so a loaded machine does not change its
result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import run_cli

from curate.build.caps import HARD_EXIT_CODE, ObjectTimeout, memory_cap, time_cap
from curate.build.store import Store
from curate.config import DecomposeConfig
from curate.mesh import decompose as dec
from curate.mesh._coacd_worker import FAULT_ENV


def _l_shape(scale: float = 1.0) -> trimesh.Trimesh:
    a = trimesh.creation.box(bounds=[[0, 0, 0], [2, 1, 1]])
    b = trimesh.creation.box(bounds=[[0, 1, 0], [1, 2, 1]])
    m = trimesh.boolean.union([a, b], engine="manifold")
    m.apply_scale(scale)
    return m


def _folder(tmp: Path) -> Path:
    src = tmp / "src"
    src.mkdir()
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(src / "box.stl")
    _l_shape(0.025).export(src / "ell.stl")
    return src


def _build(tmp: Path, src: Path, extra: str, env: dict | None = None) -> tuple[dict, Path]:
    """``curate build`` in this process (``run_cli``) with one worker; its pool workers take
    this environment, ``env`` included, and pass it to their CoACD children."""
    from unittest import mock

    recipe = tmp / "caps.toml"
    recipe.write_text(f'name = "caps"\n[[sources]]\nkind = "folder"\npath = "{src}"\n{extra}')
    out, store = tmp / "out" / "caps.manifest.json", tmp / "store"
    with mock.patch.dict(os.environ, env or {}):
        proc = run_cli(["build", str(recipe), "--out", str(out), "--store", str(store), "--workers", "1",
                        "--no-progress"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_bytes()), store


def _stored_results(store: Path) -> list[dict]:
    return [Store(store).get(d.name) for d in sorted((store / "objects").glob("*/*"))]


def test_time_cap_rejects_at_the_running_stage_and_is_not_stored(tmp_path):
    src = _folder(tmp_path)
    # The CoACD child of the L-shape sleeps (a deadlock): only the object's wall-time cap ends it.
    m, store = _build(tmp_path, src, "[limits]\nobject_timeout_s = 4\n[decompose]\ntimeout_s = 120\n",
                      env={FAULT_ENV: "sleep@*"})
    assert [o["id"] for o in m["objects"]] == ["folder/box"]
    (rej,) = [r for r in m["rejected"] if r["id"] == "folder/ell"]
    assert rej["stage"] == "collision"
    assert "over the time cap ([limits] object_timeout_s = 4 s)" in rej["reason"] and "ell.stl" in rej["reason"]
    # The box was stored; the timed-out L-shape was not, so the next build tries it again.
    stored = _stored_results(store)
    assert len(stored) == 1 and stored[0]["entry"]["id"] == "folder/box"
    m2, _ = _build(tmp_path, src, "")
    assert sorted(o["id"] for o in m2["objects"]) == ["folder/box", "folder/ell"]


def test_memory_cap_rejects_with_a_clear_reason_and_is_not_stored(tmp_path):
    src = _folder(tmp_path)
    # 2M x 8 oversampled surface points need ~1.5 GB: far over a 300 MiB allowance.
    m, store = _build(tmp_path, src, "[limits]\nmax_memory_mb = 300\n[pointcloud]\nn_points = 2000000\n")
    assert m["objects"] == []
    assert {r["id"] for r in m["rejected"]} == {"folder/box", "folder/ell"}
    for r in m["rejected"]:
        assert r["stage"] == "write", r
        assert "out of memory (the cap is [limits] max_memory_mb = 300 MiB" in r["reason"]
    assert not (store / "objects").exists() or _stored_results(store) == []


def test_memory_cap_is_lifted_after_the_object():
    code = (
        "import numpy as np\n"
        "from curate.build.caps import memory_cap\n"
        "with memory_cap(100) as lim:\n"
        "    assert lim is not None\n"
        "    try:\n"
        "        np.ones(400 << 17)\n"  # 400 MiB of float64
        "        raise SystemExit('allocated past the cap')\n"
        "    except MemoryError:\n"
        "        pass\n"
        "np.ones(400 << 17)\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_memory_cap_off_changes_nothing():
    with memory_cap(0) as lim:
        assert lim is None


def test_time_cap_interrupts_python_code_and_not_after():
    t0 = time.monotonic()
    with pytest.raises(ObjectTimeout):
        with time_cap(0.3):
            while True:
                sum(range(1000))
    assert time.monotonic() - t0 < 5
    with time_cap(5.0):
        pass
    time.sleep(0.2)  # a disarmed cap never fires later


def test_time_cap_ends_a_process_stuck_in_native_code():
    # time.sleep is one C call: the timeout exception cannot be delivered inside it.
    code = "import time\nfrom curate.build.caps import time_cap\nwith time_cap(0.3, grace_s=0.5):\n    time.sleep(60)\n"
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == HARD_EXIT_CODE, out.stderr[-2000:]
    assert time.monotonic() - t0 < 30


def test_coacd_child_memory_cap_is_a_clear_outcome(monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "alloc@off")
    parts, outcome = dec.run_coacd(_l_shape(), dec.ladder(DecomposeConfig(), 0)[0].params, 30.0, "off",
                                   memory_bytes=1200 << 20)
    assert parts is None and outcome.startswith("out of memory (address space capped at 1200 MiB)"), outcome


def _spinners(n: int, cpu: int) -> list[subprocess.Popen]:
    # Each in its own session, like the CoACD child: Linux shares the CPU between sessions
    # (autogroups) first, so spinners in one session would count as one.
    return [subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{cpu}}})\nwhile True: pass"],
                             start_new_session=True) for _ in range(n)]


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity (Linux)")
def test_a_loaded_machine_does_not_change_the_decomposition():
    """One CPU shared with seven busy processes: CoACD's wall-clock time grows several times
    past the limit, its CPU time does not, so the result is that of an idle machine."""
    mesh = _l_shape()
    params = dec.ladder(DecomposeConfig(), 0)[0].params
    idle, outcome, cpu = dec.run_coacd_measured(mesh, params, 60.0, "off")
    assert outcome == "ok"
    limit = max(1.0, 2.0 * cpu)
    cpu0 = sorted(os.sched_getaffinity(0))[0]
    before = os.sched_getaffinity(0)
    spin = _spinners(7, cpu0)
    try:
        os.sched_setaffinity(0, {cpu0})  # the child inherits it
        time.sleep(0.5)  # the spinners are up and pinned
        t0 = time.monotonic()
        loaded, outcome, used = dec.run_coacd_measured(mesh, params, limit, "off")
        wall = time.monotonic() - t0
        # The same run under a wall-clock limit, as before: the load cuts it short.
        _, wall_outcome, _ = dec.run_coacd_measured(mesh, params, 60.0, "off", wall_timeout_s=limit)
    finally:
        os.sched_setaffinity(0, before)
        for p in spin:
            p.kill()
            p.wait()
    assert outcome == "ok", outcome
    assert wall > limit, f"the load did not slow the child enough to matter ({wall:.2f} s wall)"
    assert used < limit
    assert wall_outcome.startswith("timeout after"), wall_outcome
    assert len(loaded) == len(idle)
    for (va, fa), (vb, fb) in zip(idle, loaded):
        assert np.array_equal(va, vb) and np.array_equal(fa, fb)
