"""Fragments and separate parts (issue #10 point 2), normals_fixed, and workers that die with
their parent."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from curate.config import Recipe, RepairConfig, stage_params
from curate.errors import StageError
from curate.mesh.repair import PartsFound, find_parts, repair_mesh

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _body_with_fragments() -> trimesh.Trimesh:
    """A 30 x 20 x 10 mm box with three 1 mm cubes up to 150 mm away (0.03% of the volume)."""
    body = trimesh.creation.box(extents=(0.03, 0.02, 0.01))
    frags = [trimesh.creation.box(extents=(0.001,) * 3).apply_translation(t)
             for t in ((0.15, 0.0, 0.0), (-0.1, 0.08, 0.0), (0.0, 0.0, 0.12))]
    return trimesh.util.concatenate([body, *frags])


def _plate(n: int = 3) -> trimesh.Trimesh:
    """A print plate: ``n`` boxes of decreasing size side by side, 20 mm apart."""
    boxes = [trimesh.creation.box(extents=(0.02 - 0.002 * i, 0.02, 0.01)).apply_translation((0.04 * i, 0, 0))
             for i in range(n)]
    return trimesh.util.concatenate(boxes)


def _build(src: Path, tmp: Path, **repair) -> dict:
    from curate.build.recipe import build, recipe_for_sources

    recipe = recipe_for_sources([f"folder:{src}"])
    recipe = dataclasses.replace(recipe, repair=dataclasses.replace(recipe.repair, **repair))
    res = build(recipe, out=tmp / "m.manifest.json", store=tmp / "store", workers=1)
    return json.loads(Path(res.manifest_path).read_text())


def test_fragments_dropped_before_scaling_in_a_real_build(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    _body_with_fragments().export(src / "body.stl")
    m = _build(src, tmp_path)
    assert not m["rejected"], m["rejected"]
    (obj,) = m["objects"]
    assert "fragments_dropped" in obj["flags"]
    assert obj["repair"]["fragments_dropped"] == 3
    assert obj["repair"]["fragments_measure"] == "volume"
    assert max(obj["extents_m"]) == pytest.approx(0.055, rel=1e-3)
    # What is left is the body alone (30 x 20 x 10 mm before scaling).
    assert obj["repair"]["volume_m3"] == pytest.approx(0.03 * 0.02 * 0.01, rel=1e-9)


def test_split_plate_gives_one_object_per_part_in_one_group(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    _plate(3).export(src / "plate.stl")
    _body_with_fragments().export(src / "single.stl")
    m = _build(src, tmp_path)
    ids = sorted(o["id"] for o in m["objects"])
    assert ids == ["folder/plate#1", "folder/plate#2", "folder/plate#3", "folder/single"], ids
    parts = [o for o in m["objects"] if "#" in o["id"]]
    assert {o["duplicate_group"] for o in parts} == {"folder/plate#1"}
    assert len({o["split"] for o in parts}) == 1
    assert [o["part"]["index"] for o in sorted(parts, key=lambda o: o["id"])] == [1, 2, 3]
    assert all(o["part"] == {"of": "folder/plate", "index": o["part"]["index"], "count": 3} for o in parts)
    single = next(o for o in m["objects"] if o["id"] == "folder/single")
    assert "part" not in single and single["duplicate_group"] is None
    # Every part is scaled on its own: the 20 x 20 x 10 mm part #1 to 55 mm.
    p1 = next(o for o in parts if o["part"]["index"] == 1)
    assert max(p1["extents_m"]) == pytest.approx(0.055, rel=1e-3)
    assert "multi_body" not in p1["flags"]


def test_parts_settings_on_the_repair_stage():
    plate = _plate(3)
    with pytest.raises(PartsFound) as e:
        repair_mesh(plate, RepairConfig())
    assert e.value.count == 3
    _, flags, info = repair_mesh(plate, RepairConfig(parts="largest"))
    assert "parts_dropped" in flags and info["components"] == 1
    _, flags, info = repair_mesh(plate, RepairConfig(parts="keep"))
    assert "multi_body" in flags and info["components"] == 3 and info["parts"] == 3
    with pytest.raises(StageError, match="3 separate parts"):
        repair_mesh(plate, RepairConfig(parts="reject"))
    with pytest.raises(StageError, match="unknown parts setting"):
        repair_mesh(plate, RepairConfig(parts="explode"))
    out, _, info = repair_mesh(plate, RepairConfig(), part=2)
    assert info["part"] == 2
    assert out.bounds[0][0] == pytest.approx(0.04 - 0.009)


def test_touching_and_interlocking_pieces_are_one_part():
    a = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    b = trimesh.creation.box(extents=(0.01, 0.01, 0.01)).apply_translation((0.015, 0, 0))  # face contact
    # A bar through a ring: no contact at all, but the hulls overlap (interlocked).
    ring = trimesh.creation.annulus(r_min=0.006, r_max=0.01, height=0.004).apply_translation((0, 0, 0.03))
    bar = trimesh.creation.box(extents=(0.002, 0.002, 0.03)).apply_translation((0, 0, 0.03))
    m = trimesh.util.concatenate([a, b, ring, bar])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    from curate.mesh.repair import _clean

    v, f, _, _ = _clean(v, f)
    rank, size, _ = find_parts(v, f, 0.02)
    assert len(size) == 2  # the box pair, and the ring with its bar
    rank, size, _ = find_parts(v, f, 0.0)
    assert len(size) == 2


@pytest.mark.parametrize("n", ["000", "001", "100"])
def test_random_urdfs_stay_single_objects(pybullet_data_root, n):
    from curate.mesh.load import load_mesh

    obj = next((pybullet_data_root / "random_urdfs" / n).glob("*.obj"))
    mesh, _ = load_mesh(obj, unit_scale=0.015)
    out, flags, info = repair_mesh(mesh, RepairConfig())
    assert "fragments_dropped" not in flags and "part" not in info and "parts" not in info


def test_normals_fixed_only_where_winding_turned():
    box = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    out, flags, _ = repair_mesh(box, RepairConfig())
    assert "normals_fixed" not in flags
    assert np.array_equal(out.faces, box.faces)
    inv = box.copy()
    inv.invert()
    out, flags, _ = repair_mesh(inv, RepairConfig())
    assert "normals_fixed" in flags and out.volume > 0
    some = box.copy()
    f = np.asarray(some.faces).copy()
    f[:3] = f[:3, ::-1]
    some = trimesh.Trimesh(some.vertices, f, process=False)
    _, flags, _ = repair_mesh(some, RepairConfig())
    assert "normals_fixed" in flags


def test_new_repair_settings_enter_the_key_only_off_their_defaults():
    base = stage_params(Recipe())["repair"]
    for name in ("fragment_share", "touch_tolerance", "parts"):
        assert name not in base
    changed = stage_params(Recipe(repair=RepairConfig(parts="keep", fragment_share=0.0)))["repair"]
    assert changed["parts"] == "keep" and changed["fragment_share"] == 0.0
    assert {k: v for k, v in changed.items() if k not in ("parts", "fragment_share")} == base


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True).stdout
    pairs = [tuple(int(x) for x in line.split()) for line in out.splitlines() if line.strip()]
    kids, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        for c, pp in pairs:
            if pp == p:
                kids.append(c)
                frontier.append(c)
    return kids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(") ")[-1].startswith("Z"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
def test_sigterm_on_build_leaves_no_worker(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    # Non-convex meshes, so the workers sit in CoACD children when the parent is killed.
    for i in range(4):
        a = trimesh.creation.box(extents=(0.05, 0.015, 0.015))
        b = trimesh.creation.box(extents=(0.015, 0.015, 0.04)).apply_translation((0.0175 - 0.002 * i, 0, 0.0125))
        trimesh.boolean.union([a, b], engine="manifold").export(src / f"ell{i}.stl")
    cmd = [sys.executable, "-m", "curate.cli", "build", "--source", f"folder:{src}", "--out",
           str(tmp_path / "m.manifest.json"), "--store", str(tmp_path / "store"), "--workers", "2",
           "--no-progress"]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kids: list[int] = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if len(kids) >= 3:  # the resource tracker and two workers at least
            break
        time.sleep(0.2)
    assert proc.poll() is None and len(kids) >= 3, "the build ended before its workers were seen"
    time.sleep(1.0)
    kids = _children(proc.pid)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:  # never leave them running whatever the outcome
        os.kill(k, signal.SIGKILL)
    assert not left, f"{len(left)} of {len(kids)} child processes outlived the SIGTERM'd build"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
def test_sigterm_on_map_unordered_leaves_no_worker():
    # The pool that curate eval runs its episodes on.
    code = ("import time\nfrom curate.build.backends import map_unordered\n"
            "for _ in map_unordered(time.sleep, [60, 60], 2):\n    pass\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env=ENV)
    kids: list[int] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(kids) < 3:
        time.sleep(0.2)
        kids = _children(proc.pid)
    time.sleep(1.0)  # past the workers' initializer
    kids = _children(proc.pid)
    assert proc.poll() is None and len(kids) >= 3, kids
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:
        os.kill(k, signal.SIGKILL)
    assert not left, f"{len(left)} of {len(kids)} pool processes outlived the SIGTERM'd parent"


def test_pool_workers_take_the_owners_environment_of_now(monkeypatch):
    """Workers fork from a server that keeps the environment of its own start; each must
    still see what the owner's ``os.environ`` holds when the pool starts, as a spawned one did."""
    from curate.build.backends import map_unordered

    monkeypatch.setenv("CURATE_POOL_PROBE", "before")
    assert list(map_unordered(os.getenv, ["CURATE_POOL_PROBE"], 1)) == ["before"]   # the server runs now
    monkeypatch.setenv("CURATE_POOL_PROBE", "after")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    # The owner's variables as they are now, its removals included.
    got = list(map_unordered(os.getenv, ["CURATE_POOL_PROBE", "OMP_NUM_THREADS"], 2))
    assert sorted(got, key=str) == sorted(["after", None], key=str)


def test_fragments_of_an_open_mesh_are_measured_by_area():
    box = trimesh.creation.box(extents=(0.03, 0.02, 0.01))
    body = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)  # one triangle missing
    specks = [trimesh.Trimesh([[x, 0.1, 0], [x + 0.001, 0.1, 0], [x, 0.101, 0]], [[0, 1, 2]], process=False)
              for x in (0.0, 0.05)]
    out, flags, info = repair_mesh(trimesh.util.concatenate([body, *specks]), RepairConfig())
    assert info["fragments_measure"] == "area" and info["fragments_dropped"] == 2
    assert {"fragments_dropped", "holes_filled"} <= set(flags)
    assert out.is_watertight and out.volume == pytest.approx(6e-6, rel=1e-9)
    # fragment_share = 0 keeps them; a flat speck then is a part of its own and no solid.
    with pytest.raises((PartsFound, StageError)):
        repair_mesh(trimesh.util.concatenate([body, *specks]), RepairConfig(fragment_share=0.0))
