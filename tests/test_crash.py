"""Crash and concurrency safety of `curate build`, with real processes.

- killed with SIGKILL at seeded random moments, then resumed: the manifest is byte-identical to
  an uninterrupted build's, and the store never holds an entry that fails its hashes;
- a store entry whose hashes fail is rebuilt, never used;
- two builds into one store at the same time: both finish, each object is built once, and
  both manifests equal a build on its own.

The objects are small (primitives and one L-shaped solid that goes through CoACD) so each
build takes seconds.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import run_cli, write_primitives

from curate.build.store import Store

KILL_SEED = 20261215


def _source(tmp: Path) -> Path:
    src = write_primitives(tmp / "src")
    # Non-convex: it goes through a CoACD child, so kills also land while one runs.
    a = trimesh.creation.box(extents=(0.05, 0.015, 0.015))
    b = trimesh.creation.box(extents=(0.015, 0.015, 0.04))
    b.apply_translation((0.0175, 0.0, 0.0125))
    trimesh.boolean.union([a, b], engine="manifold").export(src / "ell.stl")
    return src


def _cmd(src: Path, out: Path, store: Path, workers: int = 1) -> list[str]:
    return [sys.executable, "-m", "curate.cli", "build", "--source", f"folder:{src}", "--out", str(out),
            "--store", str(store), "--workers", str(workers), "--no-progress"]


ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    """A build that is not killed runs in this process (``run_cli``)."""
    assert cmd[:3] == [sys.executable, "-m", "curate.cli"]
    proc = run_cli(cmd[3:])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _counts(stdout: str) -> tuple[int, int, int]:
    m = re.search(r"objects: (\d+) built, (\d+) cached, (\d+) rejected", stdout)
    assert m, stdout
    return int(m.group(1)), int(m.group(2)), int(m.group(3))


def _assert_store_sound(store: Path) -> int:
    """Every completed entry passes its hashes; returns how many there are."""
    st = Store(store)
    n = 0
    for d in sorted((store / "objects").glob("*/*")) if (store / "objects").exists() else []:
        assert (d / "result.json").exists(), f"an object folder without its result: {d}"
        assert st.get(d.name) is not None, f"a stored entry fails its hashes: {d}"
        n += 1
    return n


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, Path, float]:
    """(source folder, folder of an uninterrupted build's manifest and store, its wall time)."""
    tmp = tmp_path_factory.mktemp("crash")
    src = _source(tmp)
    ref = tmp / "ref"
    t0 = time.monotonic()
    _run(_cmd(src, ref / "m.manifest.json", ref / "store", workers=2))
    return src, ref, time.monotonic() - t0


def _kill_and_resume(tmp_path: Path, reference: tuple[Path, Path, float], kills: int) -> None:
    src, ref, wall = reference
    run = tmp_path / "run"
    rng = np.random.default_rng(KILL_SEED)
    killed, upper, runs = 0, 0.9 * wall, 0
    # Kill moments drawn from the seeded generator over the time a run takes. A run that ends
    # before its moment (later runs have less left to do) narrows the range to what is left.
    while killed < kills and runs < 4 * kills:
        runs += 1
        delay = float(rng.uniform(0.3, max(upper, 0.6)))
        t0 = time.monotonic()
        proc = subprocess.Popen(_cmd(src, run / "m.manifest.json", run / "store"), env=ENV,
                                start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            killed += 1
        else:
            assert proc.returncode == 0
            upper = min(upper, 0.9 * (time.monotonic() - t0))
        _assert_store_sound(run / "store")
    assert killed == kills, f"only {killed} of {runs} runs were still going when killed"
    _run(_cmd(src, run / "m.manifest.json", run / "store", workers=2))
    assert (run / "m.manifest.json").read_bytes() == (ref / "m.manifest.json").read_bytes()


def test_killed_at_random_points_resumes_to_identical_bytes_quick(tmp_path, reference):
    _kill_and_resume(tmp_path, reference, kills=3)


@pytest.mark.slow
def test_killed_at_12_random_points_resumes_to_identical_bytes(tmp_path, reference):
    _kill_and_resume(tmp_path, reference, kills=12)


def test_entry_failing_its_hashes_is_rebuilt(tmp_path, reference):
    src, ref, _ = reference
    # A copy of the reference build, manifest and store side by side as they were.
    shutil.copytree(ref, tmp_path / "ref")
    out, store = tmp_path / "ref" / "m.manifest.json", tmp_path / "ref" / "store"
    before = out.read_bytes()
    m = json.loads(before)
    dirs = {o["id"]: Store(store).object_dir(o["key"]) for o in m["objects"]}
    assert len(dirs) >= 3
    a, b, c = sorted(dirs)[:3]
    with open(dirs[a] / "visual.obj", "ab") as f:  # one byte more
        f.write(b"\n")
    res = json.loads((dirs[b] / "result.json").read_bytes())  # a plausible hand edit
    res["entry"]["mass_kg"] = 0.06
    (dirs[b] / "result.json").write_text(json.dumps(res))
    coll = sorted(dirs[c].glob("collision_*.obj"))[0]
    coll.write_bytes(coll.read_bytes()[:50])  # cut short, as by a machine crash
    for oid in (a, b, c):
        assert Store(store).get(dirs[oid].name) is None
    second = _run(_cmd(src, out, store, workers=2))
    assert _counts(second.stdout)[:2] == (3, len(dirs) - 3)
    assert out.read_bytes() == before
    assert _assert_store_sound(store) == len(dirs)


def test_two_concurrent_builds_share_one_store(tmp_path, reference):
    src, ref, _ = reference
    both = tmp_path / "both"
    procs = [subprocess.Popen(_cmd(src, both / f"{n}.manifest.json", both / "store"), env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for n in ("a", "b")]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    counts = [_counts(o) for o, _ in outs]
    # The per-key lock: every object was built by exactly one of the two.
    n_objects = len(json.loads((ref / "m.manifest.json").read_bytes())["objects"])
    assert counts[0][0] + counts[1][0] == n_objects, counts
    ref_bytes = (ref / "m.manifest.json").read_bytes()
    assert (both / "a.manifest.json").read_bytes() == ref_bytes
    assert (both / "b.manifest.json").read_bytes() == ref_bytes
    assert _assert_store_sound(both / "store") == _assert_store_sound(ref / "store")
    assert not any((both / "store" / "tmp").iterdir())
