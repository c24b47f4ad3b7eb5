"""A corpus of bad inputs, made from scratch: one file (or archive) per kind of damage real
dataset dumps hold, plus good objects that must still be built beside them.

``make_corpus(base)`` writes ``base/meshes`` (a ``folder`` source), ``base/ycb`` (a ``ycb``
source of downloaded archives), ``base/outside`` (what the links point at) and returns the
kinds: name -> (record id or file name, what the build must do with it).
"""

from __future__ import annotations

import io
import os
import struct
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import trimesh

MAX_FACES = 5000
"""The corpus recipe's ``[limits] max_faces``."""


def _box(e=(0.04, 0.03, 0.05)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=e)


def _obj(v: np.ndarray, f: np.ndarray, head: str = "") -> str:
    lines = [head] if head else []
    lines += [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in np.asarray(v, float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(f)]
    return "\n".join(lines) + "\n"


def _binary_stl(tri: np.ndarray, declared: int | None = None, dtype: str = "<f4") -> bytes:
    """Binary STL bytes of triangles ``(n, 3, 3)``; ``declared`` overrides the header count."""
    tri = np.asarray(tri, dtype=np.float64)
    n = len(tri) if declared is None else declared
    out = io.BytesIO()
    out.write(b"curate corpus".ljust(80, b" "))
    out.write(struct.pack("<I", n))
    for t in tri:
        out.write(struct.pack("<3f", 0.0, 0.0, 0.0))
        out.write(np.asarray(t, dtype=dtype).tobytes())
        out.write(b"\0\0")
    return out.getvalue()


def _tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes]]) -> None:
    with tarfile.open(path, "w:gz") as tf:
        for ti, data in members:
            tf.addfile(ti, io.BytesIO(data) if data else None)


def _member(name: str, data: bytes = b"", **kw) -> tuple[tarfile.TarInfo, bytes]:
    ti = tarfile.TarInfo(name)
    ti.size = len(data)
    for k, v in kw.items():
        setattr(ti, k, v)
    return ti, data


def make_meshes(d: Path, outside: Path) -> dict[str, str]:
    """The ``folder`` part; returns kind -> file name (relative to ``d``)."""
    d.mkdir(parents=True)
    kinds: dict[str, str] = {}

    def put(kind: str, name: str, data: bytes | str) -> None:
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        kinds[kind] = name

    box = _box()
    put("good_box", "good/box.stl", _binary_stl(box.triangles))
    put("good_cylinder", "good/cylinder.obj", _obj(*(lambda m: (m.vertices, m.faces))(
        trimesh.creation.cylinder(radius=0.02, height=0.05, sections=24))))
    put("empty_file", "empty.stl", b"")
    put("zero_faces", "zero_faces.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    v = box.vertices.copy()
    v[3] = np.nan
    put("nan_vertices", "nan_vertices.obj", _obj(v, box.faces))
    v = box.vertices.copy()
    v[5, 1] = np.inf
    put("inf_vertices", "inf_vertices.obj", _obj(v, box.faces))
    put("float32_limit", "float32_limit.stl", _binary_stl(box.triangles / 0.05 * 3.0e38))
    put("float64_limit", "float64_limit.obj", _obj(box.vertices / 0.05 * 1.5e308, box.faces))
    put("truncated_stl", "truncated.stl", _binary_stl(box.triangles)[:84 + 50 * 5 + 17])
    # Whole triangles, but the header says 6 where the file holds 12.
    put("stl_count_mismatch", "count_mismatch.stl", _binary_stl(box.triangles, declared=6))
    put("ascii_garbage", "garbage.stl", "solid junk\n this is not\n an stl at all }{ \x7f\n")
    put("ascii_garbage_obj", "garbage.obj", "%PDF-1.4 not a mesh\n" * 20)
    ply = (b"ply\nformat ascii 1.0\nelement vertex 100\nproperty float x\nproperty float y\n"
           b"property float z\nelement face 50\nproperty list uchar int vertex_indices\nend_header\n")
    ply += b"".join(b"%f %f %f\n" % tuple(p) for p in box.vertices) + b"3 0 1 2\n"
    put("ply_header_lies", "lying_header.ply", ply)
    f = box.faces.copy()
    f[4] = [0, 1, 99]
    put("obj_missing_vertices", "missing_vertices.obj", _obj(box.vertices, f))
    put("over_face_cap", "over_face_cap.stl",
        _binary_stl(trimesh.creation.icosphere(subdivisions=4, radius=0.02).triangles))
    put("zero_volume_plane", "plane.obj", _obj(np.array([[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0.0]]),
                                               np.array([[0, 1, 2], [0, 2, 3]])))
    line = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.05, 0, 0.0]])
    put("collinear_points", "collinear.obj", _obj(line, np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])))
    # Two boxes sharing one edge only: that edge has four faces.
    a, b = _box((0.02, 0.02, 0.02)), _box((0.02, 0.02, 0.02))
    b.apply_translation((0.02, 0.02, 0.0))
    put("non_manifold_edges", "non_manifold.stl", _binary_stl(np.vstack([a.triangles, b.triangles])))
    a, b = _box((0.05, 0.02, 0.02)), _box((0.02, 0.02, 0.05))
    b.apply_translation((0.015, 0.0, 0.015))
    put("self_intersection", "self_intersecting.stl", _binary_stl(np.vstack([a.triangles, b.triangles])))
    put("inverted_normals", "inverted.obj", _obj(box.vertices, box.faces[:, ::-1]))
    frags = [_box((0.04, 0.04, 0.055))]
    for i, off in enumerate(((0.06, 0.0, 0.0), (-0.05, 0.03, 0.01), (0.0, -0.07, 0.02))):
        t = trimesh.creation.icosphere(subdivisions=0, radius=0.0008 + 0.0002 * i)
        t.apply_translation(off)
        frags.append(t)
    put("tiny_fragments", "tiny_fragments.stl", _binary_stl(np.vstack([m.triangles for m in frags])))
    put("missing_mtl", "missing_mtl.obj", _obj(box.vertices, box.faces, "mtllib nowhere.mtl\nusemtl red"))
    (d / "textured").mkdir()
    (d / "textured" / "tex.mtl").write_text("newmtl red\nKd 1 0 0\nmap_Kd missing_texture.png\n")
    put("missing_texture", "textured/missing_texture.obj",
        _obj(box.vertices, box.faces, "mtllib tex.mtl\nusemtl red"))
    put("unicode_xml_name", "tëst_ünï <&> \"quote\" 'apos' 日本.stl", _binary_stl(_box((0.03, 0.03, 0.04)).triangles))
    (d / "directory.stl").mkdir()
    (d / "directory.stl" / "readme.txt").write_text("a folder, not a mesh\n")
    kinds["directory_named_like_mesh"] = "directory.stl"
    put("unreadable_file", "unreadable.stl", _binary_stl(_box((0.02, 0.05, 0.03)).triangles))
    os.chmod(d / "unreadable.stl", 0)
    outside.mkdir(parents=True, exist_ok=True)
    (outside / "outside.stl").write_bytes(_binary_stl(_box((0.05, 0.05, 0.01)).triangles))
    os.symlink(os.path.relpath(outside / "outside.stl", d), d / "escape.stl")
    kinds["link_out_of_root"] = "escape.stl"
    return kinds


def make_archives(d: Path, outside: Path) -> dict[str, str]:
    """The ``ycb`` part: one good download and four hostile ones; returns kind -> archive name."""
    d.mkdir(parents=True)
    good = _binary_stl(_box((0.03, 0.05, 0.02)).triangles)
    kinds = {}
    _tar(d / "011_banana_google_16k.tgz", [_member("011_banana/google_16k/nontextured.stl", good)])
    kinds["archive_good"] = "011_banana_google_16k.tgz"
    _tar(d / "012_strawberry_google_16k.tgz", [_member("012_strawberry/google_16k/../../../evil.stl", good)])
    kinds["archive_traversal"] = "012_strawberry_google_16k.tgz"
    _tar(d / "013_apple_google_16k.tgz", [_member("/tmp/013_apple/google_16k/nontextured.stl", good)])
    kinds["archive_absolute_path"] = "013_apple_google_16k.tgz"
    _tar(d / "014_lemon_google_16k.tgz", [
        _member("014_lemon/google_16k/", type=tarfile.DIRTYPE),
        _member("014_lemon/google_16k/nontextured.stl", type=tarfile.SYMTYPE,
                linkname=os.path.relpath(outside / "outside.stl", d / "x" / "014_lemon" / "google_16k")),
    ])
    kinds["archive_link_out"] = "014_lemon_google_16k.tgz"
    with zipfile.ZipFile(d / "015_peach_google_16k.zip", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("015_peach/google_16k/nontextured.stl", good + b"\0" * (8 << 20))
    kinds["archive_zip_bomb"] = "015_peach_google_16k.zip"
    return kinds


def make_corpus(base: Path) -> dict[str, str]:
    outside = base / "outside"
    kinds = {k: f"meshes/{v}" for k, v in make_meshes(base / "meshes", outside).items()}
    kinds.update({k: f"ycb/{v}" for k, v in make_archives(base / "ycb", outside).items()})
    return kinds
