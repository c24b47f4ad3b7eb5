"""Source roots are walls: for every registered ingestor kind, a link, a ``..`` or an absolute
path that resolves outside the root is skipped with "leaves the source root", links inside
the root are read, and nothing outside is opened (an inotify watch on the outside folder sees
every open, root's included)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh
from fswatch import OpenWatch

from curate.sources import registry
from curate.sources.roots import REASON, RootEscape, guard

HEX = "0123456789abcdef01234567"


def _mesh(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(path)
    return path


def _link(link: Path, target: Path, relative: bool = True) -> Path:
    link.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(os.path.relpath(target, link.parent) if relative else target, link)
    return link


def _folder(root: Path, out: Path):
    _mesh(root / "good.stl")
    _link(root / "inlink.stl", root / "good.stl")
    esc = [_link(root / "escape.stl", out / "outside.stl"), _link(root / "abs.obj", out / "outside.obj", relative=False)]
    # A `..` and an absolute path inside a file: an OBJ naming an MTL outside the root.
    (root / "dotdot.obj").write_text("mtllib ../outside/outside.mtl\n" + (out / "outside.obj").read_text())
    (root / "absmtl.obj").write_text(f"mtllib {out / 'outside.mtl'}\n" + (out / "outside.obj").read_text())
    _link(root / "subdir", out)  # a folder link: never descended into
    return {}, {"folder/good", "folder/inlink"}, [*esc, root / "dotdot.obj", root / "absmtl.obj"]


def _ycb(root: Path, out: Path):
    _mesh(root / "002_master_chef_can" / "google_16k" / "nontextured.stl")
    _link(root / "003_cracker_box" / "google_16k" / "nontextured.stl",
          root / "002_master_chef_can" / "google_16k" / "nontextured.stl")
    esc = [_link(root / "011_banana" / "google_16k" / "textured.obj", out / "outside.obj")]
    return {"extract_dir": str(root.parent / "cache")}, {"ycb/002_master_chef_can", "ycb/003_cracker_box"}, esc


def _thingi(root: Path, out: Path):
    _mesh(root / "raw_meshes" / "1.stl")
    _link(root / "raw_meshes" / "2.stl", root / "raw_meshes" / "1.stl")
    esc = [_link(root / "raw_meshes" / "3.stl", out / "outside.stl")]
    return {}, {"thingi10k/1", "thingi10k/2"}, esc


def _abc(root: Path, out: Path):
    d = root / "abc_0000_stl2_v00"
    _mesh(d / "00000001" / f"00000001_{HEX}_trimesh_000.stl")
    _link(d / "00000002" / f"00000002_{HEX}_trimesh_000.stl", d / "00000001" / f"00000001_{HEX}_trimesh_000.stl")
    esc = [_link(d / "00000003" / f"00000003_{HEX}_trimesh_000.stl", out / "outside.stl")]
    return {"extract_dir": str(root.parent / "cache")}, {"abc/00000001_000", "abc/00000002_000"}, esc


def _threednet(root: Path, out: Path):
    d = root / "Cat10_ModelDatabase" / "cup"
    _mesh(d / "a.ply")
    _link(d / "b.ply", d / "a.ply")
    esc = [_link(d / "c.stl", out / "outside.stl")]
    return {}, {"3dnet/Cat10/cup/a", "3dnet/Cat10/cup/b"}, esc


def _shapenet(root: Path, out: Path):
    (root / "taxonomy.json").write_text(json.dumps([{"synsetId": "02946921", "name": "can,tin"}]))
    _mesh(root / "02946921" / "m1" / "models" / "model_normalized.obj")
    _link(root / "02946921" / "m2" / "models" / "model_normalized.obj",
          root / "02946921" / "m1" / "models" / "model_normalized.obj")
    esc = [_link(root / "02946921" / "m3" / "models" / "model_normalized.obj", out / "outside.obj")]
    return {}, {"shapenet/02946921/m1", "shapenet/02946921/m2"}, esc


def _bigbird(root: Path, out: Path):
    _mesh(root / "a" / "meshes" / "poisson.ply")
    _link(root / "b" / "meshes" / "poisson.ply", root / "a" / "meshes" / "poisson.ply")
    esc = [_link(root / "c" / "meshes" / "poisson.ply", out / "outside.ply")]
    return {}, {"bigbird/a", "bigbird/b"}, esc


def _kit(root: Path, out: Path):
    _mesh(root / "Good_800.obj")
    _link(root / "Inside_800.obj", root / "Good_800.obj")
    esc = [_link(root / "Escape_800.obj", out / "outside.obj")]
    return {}, {"kit/Good", "kit/Inside"}, esc


def _gd(root: Path, out: Path):
    _mesh(root / "a" / "a.stl")
    _link(root / "b" / "b.stl", root / "a" / "a.stl")
    esc = [_link(root / "c" / "c.stl", out / "outside.stl")]
    return {}, {"gd/a", "gd/b"}, esc


def _pybullet(root: Path, out: Path):
    _mesh(root / "random_urdfs" / "000" / "000.obj")
    _link(root / "random_urdfs" / "001" / "001.obj", root / "random_urdfs" / "000" / "000.obj")
    esc = [_link(root / "random_urdfs" / "002" / "002.obj", out / "outside.obj")]
    return {"named": False}, {"pybullet/random_000", "pybullet/random_001"}, esc


def _procedural(root: Path, out: Path):
    # The generator writes its own files: a planted link is replaced, never followed.
    _link(root / "wedge_000.obj", out / "outside.obj")
    return {"count": 2, "shapes": ["wedge"]}, {"procedural/wedge_000", "procedural/wedge_001"}, []


CASES = {
    "folder": _folder, "ycb": _ycb, "thingi10k": _thingi, "abc": _abc, "3dnet": _threednet,
    "shapenet": _shapenet, "bigbird": _bigbird, "kit": _kit, "gd": _gd, "pybullet": _pybullet,
    "procedural": _procedural,
}


def test_every_registered_kind_has_a_case():
    assert set(CASES) == set(registry.kinds()), "a new ingestor kind needs a roots case here"


def _outside(tmp_path: Path) -> Path:
    out = tmp_path / "outside"
    for name in ("outside.stl", "outside.ply", "outside.obj"):
        _mesh(out / name)
    (out / "outside.mtl").write_text("newmtl m\nKd 1 0 0\n")
    return out


@pytest.mark.parametrize("kind", sorted(CASES))
def test_links_out_of_the_root_are_skipped_and_never_opened(tmp_path, kind):
    out = _outside(tmp_path)
    root = tmp_path / "root"
    root.mkdir()
    options, good, escaping = CASES[kind](root, out)
    outside_before = {p.name: p.read_bytes() for p in out.iterdir()}
    with OpenWatch(out) as watch:
        ing = registry.make(kind, root, options)
        recs = ing.records()
        opened = watch.opened()
    assert opened == [], f"{kind} opened files outside its root: {opened}"
    assert {r.id for r in recs} == good
    for r in recs:
        assert all(str(p).startswith(str(root.resolve())) for p in (r.path, *r.files))
        assert r.roots and r.roots[0] == root.resolve()
    skipped = {Path(s.path).name: s.reason for s in ing.skipped}
    for link in escaping:
        assert REASON in skipped.get(link.name, ""), (link.name, skipped)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == outside_before


def test_guard_refuses_opens_outside_and_allows_inside(tmp_path):
    out = _outside(tmp_path)
    root = tmp_path / "root"
    _mesh(root / "in.stl")
    _link(root / "esc.stl", out / "outside.stl")
    with OpenWatch(out) as watch:
        with guard([root]):
            assert (root / "in.stl").read_bytes()
            with pytest.raises(RootEscape, match=REASON):
                (root / "esc.stl").read_bytes()
            with pytest.raises(RootEscape, match=REASON):
                open(root / ".." / "outside" / "outside.stl", "rb")
            with pytest.raises(RootEscape, match=REASON):
                os.listdir(out)
            import curate.mesh.vrml  # noqa: F401 - code is always importable under a guard
        assert (out / "outside.stl").read_bytes()  # the guard is gone after the block
        seen = watch.opened()
    assert set(seen) == {(out, "outside.stl")}


def test_folder_build_opens_nothing_outside(tmp_path):
    """A real `curate build` over a folder with links, `..` references and a glTF whose buffer
    lies outside: every escape is rejected with the reason, the good mesh is built, and the
    watch on the outside folder sees no open at all."""
    out = _outside(tmp_path)
    root = tmp_path / "root"
    root.mkdir()
    _folder(root, out)
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(trimesh.creation.box(extents=(0.04, 0.03, 0.05))))
    doc = json.loads(files["model.gltf"])
    for i, b in enumerate(doc["buffers"]):
        (out / f"buf{i}.bin").write_bytes(files[b["uri"]])
        b["uri"] = f"../outside/buf{i}.bin"
    (root / "buffer_escape.gltf").write_text(json.dumps(doc))
    # The same buffers reached through links inside the root.
    for i, b in enumerate(doc["buffers"]):
        _link(root / f"buf{i}.bin", out / f"buf{i}.bin")
        b["uri"] = f"buf{i}.bin"
    (root / "buffer_link.gltf").write_text(json.dumps(doc))
    cmd = [sys.executable, "-m", "curate.cli", "build", "--source", f"folder:{root}", "--out",
           str(tmp_path / "m.manifest.json"), "--store", str(tmp_path / "store"), "--workers", "1",
           "--no-progress"]
    with OpenWatch(out) as watch:
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                              timeout=300)
        opened = watch.opened()
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert opened == [], f"the build opened files outside the root: {opened}"
    m = json.loads((tmp_path / "m.manifest.json").read_bytes())
    assert {o["id"] for o in m["objects"]} == {"folder/good"}
    rej = {Path(r["path"]).name: r for r in m["rejected"] if r["id"] != "folder/inlink"}
    # The link inside the root was read and built; only dedup sets it aside, as a copy of good.
    (inlink,) = [r for r in m["rejected"] if r["id"] == "folder/inlink"]
    assert inlink["stage"] == "dedup"
    for name in ("escape.stl", "abs.obj", "dotdot.obj", "absmtl.obj"):
        assert rej[name]["stage"] == "ingest" and REASON in rej[name]["reason"]
    for name in ("buffer_escape.gltf", "buffer_link.gltf"):
        assert rej[name]["stage"] == "load" and REASON in rej[name]["reason"], rej[name]
