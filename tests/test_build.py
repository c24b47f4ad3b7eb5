"""End-to-end builds: manifest contents, caching, rejection, kill-and-resume, verify/info."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli, write_primitives

from curate.build.recipe import build, recipe_for_sources
from curate.build.store import Store, object_key
from curate.cli import main
from curate.config import recipe_from_dict
from curate.manifest import dumps, load_manifest, resolve_path, verify_manifest


def test_object_key_changes_with_inputs():
    base = object_key(["a"], {"x": 1}, 7)
    assert base == object_key(["a"], {"x": 1}, 7)
    assert base != object_key(["b"], {"x": 1}, 7)
    assert base != object_key(["a"], {"x": 2}, 7)
    assert base != object_key(["a"], {"x": 1}, 8)


def test_open3d_version_comes_from_either_distribution(monkeypatch):
    """open3d's CPU-only build (``open3d-cpu``, what setup.sh installs on Linux x86_64) and
    the default wheel give the same ``tool_versions``, so the same store keys."""
    from importlib import metadata

    from curate.build.store import tool_versions

    installed = {"open3d-cpu": "0.20.0", "trimesh": "4.0"}

    def version(dist: str) -> str:
        if dist not in installed:
            raise metadata.PackageNotFoundError(dist)
        return installed[dist]

    monkeypatch.setattr(metadata, "version", version)
    assert tool_versions.__wrapped__()["open3d"] == "0.20.0"
    installed["open3d"] = installed.pop("open3d-cpu")
    v = tool_versions.__wrapped__()
    assert v["open3d"] == "0.20.0" and v["trimesh"] == "4.0" and v["coacd"] == "absent"


def test_store_commit_is_atomic(tmp_path):
    st = Store(tmp_path / "s")
    assert st.get("ab" * 32) is None
    with st.staging("ab" * 32) as d:
        (d / "f.txt").write_text("x")
        st.commit("ab" * 32, d, {"status": "ok"})
    assert st.get("ab" * 32) == {"status": "ok"}
    assert (st.object_dir("ab" * 32) / "f.txt").read_text() == "x"
    assert not any((tmp_path / "s" / "tmp").iterdir())


def test_manifest_bytes_are_canonical():
    m = {"schema_version": 1, "name": "n", "recipe_sha256": "", "seed": 0, "tool_versions": {},
         "objects": [{"id": "b", "v": 0.1 + 0.2}, {"id": "a", "v": np.float64(1 / 3)}], "rejected": []}
    a = dumps(m)
    m["objects"].reverse()
    assert dumps(m) == a
    doc = json.loads(a)
    assert [o["id"] for o in doc["objects"]] == ["a", "b"]
    assert doc["objects"][1]["v"] == 0.3


def test_small_manifest_objects_are_sim_ready(small_manifest: Path):
    import pybullet as pb

    m = load_manifest(small_manifest)
    assert m["schema_version"] == 1 and m["name"] == "small"
    ids = {o["id"] for o in m["objects"]}
    assert {"primitives/box", "primitives/cylinder", "pybullet/cube", "pybullet/random_000"} <= ids
    for o in m["objects"]:
        assert max(o["extents_m"]) == pytest.approx(0.055, rel=0.01)
        assert o["mass_kg"] == pytest.approx(0.05)
        assert o["source"]["sha256"] and o["source"]["license"]
        assert o["collision_stats"]["hull_count"] == len(o["collision"]) >= 1
        assert "seconds" not in json.dumps(o["collision_stats"])
        for k in ("extents_m", "volume_m3", "area_m2", "convexity", "components", "thickness_ratio"):
            assert k in o["descriptors"]
        pts = np.load(resolve_path(small_manifest, o["pointcloud"]))
        assert pts["points"].shape == (1024, 3) and pts["normals"].shape == (1024, 3)
    nonconvex = next(o for o in m["objects"] if o["id"] == "pybullet/random_000")
    assert nonconvex["collision_stats"]["method"] == "coacd"

    # Every object loads at 5.5 cm / 50 g and stays put when dropped from its resting pose.
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        pb.createMultiBody(0, plane, physicsClientId=cid)
        for o in m["objects"]:
            body = pb.loadURDF(str(resolve_path(small_manifest, o["urdf"])),
                               basePosition=o["resting_pose"]["position"],
                               baseOrientation=o["resting_pose"]["quaternion"],
                               flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
            assert pb.getDynamicsInfo(body, -1, physicsClientId=cid)[0] == pytest.approx(0.05)
            p0, q0 = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
            for _ in range(240):
                pb.stepSimulation(physicsClientId=cid)
            p1, q1 = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
            assert np.linalg.norm(np.subtract(p1, p0)[:2]) < 0.005, o["id"]
            dot = abs(float(np.dot(q0, q1)))
            assert np.degrees(2 * np.arccos(min(1.0, dot))) < 10.0, o["id"]
            pb.removeBody(body, physicsClientId=cid)
    finally:
        pb.disconnect(cid)


def test_verify_and_info_commands(small_manifest: Path, tmp_path, capsys):
    assert verify_manifest(small_manifest) == []
    assert main(["verify", str(small_manifest)]) == 0
    assert main(["info", str(small_manifest)]) == 0
    out = capsys.readouterr().out
    assert "by source" in out and "primitives" in out and "descriptors" in out

    # A tampered copy fails verification and names the file.
    copy_dir = tmp_path / "copy"
    shutil.copytree(small_manifest.parent, copy_dir)
    cm = copy_dir / small_manifest.name
    m = load_manifest(cm)
    victim = resolve_path(cm, m["objects"][0]["visual"])
    victim.write_text(victim.read_text() + "\n# edited\n")
    problems = verify_manifest(cm, load_urdfs=False)
    assert any("visual changed" in p for p in problems)
    assert main(["verify", str(cm), "--no-urdf"]) == 1


def test_rebuild_recomputes_nothing(small_manifest: Path):
    m = load_manifest(small_manifest)
    before = small_manifest.read_bytes()
    recipe = recipe_from_dict({
        "name": "small", "seed": 0,
        "sources": [
            {"kind": "folder", "path": m["objects"][0]["source"]["path"].rsplit("/", 1)[0],
             "units": "m", "dataset": "primitives"},
            {"kind": "pybullet", "random": False, "include": ["cube.obj"]},
            {"kind": "pybullet", "named": False, "include": ["random_urdfs/000/*", "random_urdfs/485/*"]},
        ],
        "split": {"train": 4, "test": 3},
    })
    res = build(recipe, out=small_manifest, store=small_manifest.parent / "store", workers=2)
    assert res.summary["built"] == 0
    assert res.summary["cached"] == len(m["objects"])
    assert sum(res.summary["stage_seconds"].values()) == 0
    assert small_manifest.read_bytes() == before


def test_bad_files_are_rejected_and_the_rest_built(tmp_path, pybullet_data_root):
    src = write_primitives(tmp_path / "src")
    for extra in ("coin.stl", "wedge.stl", "cylinder.stl"):
        (src / extra).unlink()
    (src / "empty.stl").write_bytes(b"")
    (src / "truncated.stl").write_bytes((src / "box.stl").read_bytes()[:200])
    shutil.copy(pybullet_data_root / "random_urdfs" / "168" / "168.obj", src / "nan_vertices.obj")
    res = build(recipe_for_sources([f"folder:{src}"]), out=tmp_path / "m.manifest.json",
                store=tmp_path / "store", workers=1)
    m = res.manifest
    assert [o["id"] for o in m["objects"]] == ["folder/box"]
    rej = {r["id"]: r for r in m["rejected"]}
    assert set(rej) == {"folder/empty", "folder/truncated", "folder/nan_vertices"}
    for r in rej.values():
        assert r["stage"] == "load"
        assert Path(r["path"]).name in r["reason"] or r["path"] in r["reason"]
    assert "nan" in rej["folder/nan_vertices"]["reason"].lower() or "finite" in rej["folder/nan_vertices"]["reason"].lower()


def _recipe_file(tmp: Path, src: Path) -> Path:
    p = tmp / "kill.toml"
    p.write_text(
        'name = "kill"\nseed = 3\n'
        f'[[sources]]\nkind = "folder"\npath = "{src}"\nunits = "m"\n'
        '[[sources]]\nkind = "pybullet"\nnamed = false\ninclude = ["random_urdfs/485/*", "random_urdfs/003/*"]\n'
    )
    return p


@pytest.mark.slow
def test_killed_build_resumes_to_identical_bytes(tmp_path):
    """SIGKILL a build mid-way, resume it: same bytes as an uninterrupted build with other workers.

    Slow (21 s): tests/test_crash.py's quick kill-and-resume test covers the same behaviour
    (killed runs on one worker, resumed to the bytes of an uninterrupted two-worker build)."""
    src = write_primitives(tmp_path / "src")
    recipe = _recipe_file(tmp_path, src)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "curate.cli", "build", str(recipe), "--no-progress"]

    ref_dir = tmp_path / "ref"
    # The uninterrupted reference and the resume run in this process (run_cli); only the
    # killed build needs an interpreter of its own.
    ref = run_cli([*cmd[3:], "--out", str(ref_dir / "m.manifest.json"), "--store", str(ref_dir / "store"),
                   "--workers", "2"])
    assert ref.returncode == 0, ref.stderr[-3000:]

    run_dir = tmp_path / "run"
    store = run_dir / "store"
    proc = subprocess.Popen([*cmd, "--out", str(run_dir / "m.manifest.json"), "--store", str(store),
                             "--workers", "1"], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:
        done = list((store / "objects").glob("*/*/result.json")) if (store / "objects").exists() else []
        if len(done) >= 2:
            break
        if proc.poll() is not None:
            pytest.fail("the build finished before it could be killed")
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (run_dir / "m.manifest.json").exists()
    n_done = len(list((store / "objects").glob("*/*/result.json")))
    assert 2 <= n_done < 6

    out = run_cli([*cmd[3:], "--out", str(run_dir / "m.manifest.json"), "--store", str(store), "--workers", "1"])
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"{n_done} cached" in out.stdout
    assert (run_dir / "m.manifest.json").read_bytes() == (ref_dir / "m.manifest.json").read_bytes()


def test_tasks_start_longest_first(tmp_path):
    """The build schedules the largest source files first, ties in record order, so a long
    mesh does not start last and hold the build's tail on one worker (issue #10, point 9)."""
    from curate.build.backends import Task, longest_first
    from curate.sources.base import SourceRecord

    sizes = {"a": 10, "b": 5000, "c": 10, "d": 800}
    tasks = []
    for name, n in sizes.items():
        f = tmp_path / f"{name}.obj"
        f.write_bytes(b"#" * n)
        tasks.append(Task(SourceRecord(id=f"x/{name}", name=name, dataset="x", path=f), key=name))
    tasks.append(Task(SourceRecord(id="x/gone", name="gone", dataset="x", path=tmp_path / "gone.obj"), key="gone"))
    assert [t.key for t in longest_first(tasks)] == ["b", "d", "a", "c", "gone"]
