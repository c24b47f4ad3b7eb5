"""Repair stage: real broken meshes become valid solids or are rejected with a reason."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from curate.config import RepairConfig
from curate.errors import StageError
from curate.mesh.inertia import mass_properties
from curate.mesh.load import load_mesh
from curate.mesh.repair import repair_mesh

THINGI = "thingi10k/Thingi10K/raw_meshes"
# MeshPrep's defect categories (see shared/datasets/SOURCES.md).
HOLES = ["567029", "63506", "73335", "73336"]
NON_MANIFOLD = ["40922", "93074", "49883"]
SELF_INTERSECTING = ["37621", "100827", "54137"]
MANY_SMALL_HOLES = ["59849", "70375", "741527"]


def assert_valid_solid(mesh: trimesh.Trimesh) -> None:
    """Closed, consistently wound, positive volume, and mass properties accept it."""
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert m.is_watertight, "not watertight"
    assert m.is_winding_consistent, "winding inconsistent"
    assert m.volume > 0
    assert np.isfinite(m.vertices).all()
    mass_properties(m, 0.05)  # raises on an open or inverted mesh


def _repair(mesh: trimesh.Trimesh, **cfg) -> tuple[trimesh.Trimesh, list[str], dict]:
    return repair_mesh(mesh, RepairConfig(**cfg))


# --- real data -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", HOLES + NON_MANIFOLD + SELF_INTERSECTING + MANY_SMALL_HOLES)
def test_thingi10k_defect_samples(datasets_root: Path, name: str):
    mesh, _ = load_mesh(datasets_root / THINGI / f"{name}.stl", unit_scale=0.001)
    try:
        # "keep": this checks the solid; splitting plates is tests/test_parts.py's.
        out, flags, info = _repair(mesh, parts="keep")
    except StageError as e:
        assert e.stage == "repair" and e.reason
        return
    assert_valid_solid(out)
    assert info["faces_in"] == len(mesh.faces) and info["faces_out"] == len(out.faces)
    assert set(flags) <= {"decimated", "holes_filled", "remeshed", "multi_body", "normals_fixed",
                          "fragments_dropped"}
    assert ("multi_body" in flags) == (info["components"] > 1)


def test_thingi10k_holes_are_filled_without_remeshing(datasets_root: Path):
    """A solid with small open loops is closed directly, keeping its triangles."""
    mesh, _ = load_mesh(datasets_root / THINGI / "37621.stl", unit_scale=0.001)
    out, flags, info = _repair(mesh)
    assert_valid_solid(out)
    assert "holes_filled" in flags and "remeshed" not in flags
    assert info["holes_filled"] >= 1 and info["method"] == "clean"


def test_non_manifold_goes_through_fallback(datasets_root: Path):
    mesh, _ = load_mesh(datasets_root / THINGI / "49886.stl", unit_scale=0.001)
    out, flags, info = _repair(mesh)
    assert_valid_solid(out)
    assert "remeshed" in flags and info["method"] in ("manifold", "voxel")
    assert info["watertight_in"] is False


def test_random_urdfs_come_out_watertight(pybullet_data_root: Path):
    for i in list(range(0, 1000, 50)) + [485]:
        path = pybullet_data_root / f"random_urdfs/{i:03d}/{i:03d}.obj"
        mesh, _ = load_mesh(path)
        out, flags, info = _repair(mesh)
        assert_valid_solid(out)
        assert "remeshed" not in flags, path


def test_uv_seams_merge(datasets_root: Path):
    """YCB's textured OBJ is split at UV seams as loaded; merging makes it the closed scan."""
    mesh, _ = load_mesh(datasets_root / "ycb/061_foam_brick/google_16k/textured.obj")
    assert not trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight
    out, flags, info = _repair(mesh)
    assert_valid_solid(out)
    assert info["watertight_in"] is True and info["method"] == "clean"
    assert flags == [] and len(out.faces) == 16384
    assert len(out.vertices) < len(mesh.vertices)


def test_ycb_soup_can_needs_welding(datasets_root: Path):
    """The soup can has cracks (two degenerate faces, see SOURCES.md) that need the fallback."""
    mesh, _ = load_mesh(datasets_root / "ycb/005_tomato_soup_can/google_16k/textured.obj")
    out, flags, info = _repair(mesh)
    assert_valid_solid(out)
    assert "remeshed" in flags
    # Welding kept the shape: the can is nearly convex (recessed rims only), and the weld
    # moved no vertex further than 0.1% of its size.
    assert 0.8 < out.volume / out.convex_hull.volume < 1.0
    np.testing.assert_allclose(out.extents, mesh.extents, rtol=2e-3)


def test_kit_open_scan_is_made_solid(datasets_root: Path):
    mesh, _ = load_mesh(datasets_root / "kit/Glassbowl_800_tex.obj")
    out, flags, _ = _repair(mesh)
    assert_valid_solid(out)
    assert "remeshed" in flags


# --- synthetic cases -------------------------------------------------------------------------


def test_duplicate_and_degenerate_faces_dropped():
    box = trimesh.creation.box(extents=(1, 2, 3))
    faces = np.vstack([box.faces, box.faces[:2], box.faces[3:4, ::-1], [[0, 0, 1]], [[0, 1, 1]]])
    out, flags, info = _repair(trimesh.Trimesh(box.vertices, faces, process=False))
    assert_valid_solid(out)
    assert len(out.faces) == 12 and info["duplicate_faces"] == 3 and info["degenerate_faces"] == 2
    assert abs(out.volume - 6.0) < 1e-9


def test_split_vertices_are_merged():
    """Triangle soup (every face with its own vertices, like STL) is welded into a solid."""
    box = trimesh.creation.box(extents=(1, 1, 1))
    soup = trimesh.Trimesh(
        box.triangles.reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False
    )
    out, flags, info = _repair(soup)
    assert_valid_solid(out)
    assert len(out.vertices) == 8 and info["watertight_in"] is True


def test_winding_and_inversion_fixed():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    faces = sphere.faces.copy()
    faces[::3] = faces[::3, ::-1]  # a third of the faces wound the wrong way
    out, _, _ = _repair(trimesh.Trimesh(sphere.vertices, faces, process=False))
    assert_valid_solid(out)
    inverted = trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False)
    out2, _, _ = _repair(inverted)
    assert_valid_solid(out2)
    assert abs(out2.volume - sphere.volume) < 1e-12


def test_small_hole_filled():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    # Remove the fan of faces around one vertex: a hexagonal or pentagonal hole.
    around = np.any(sphere.faces == 0, axis=1)
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[~around], process=False)
    out, flags, info = _repair(holed)
    assert_valid_solid(out)
    assert "holes_filled" in flags and info["holes_filled"] == 1
    assert abs(out.volume / sphere.volume - 1) < 1e-3


def test_large_hole_goes_to_fallback_or_is_rejected():
    tube = trimesh.creation.cylinder(radius=1.0, height=2.0, sections=32)
    # Drop the cap faces: two 32-edge holes.
    caps = np.abs(tube.face_normals[:, 2]) > 0.5
    open_tube = trimesh.Trimesh(tube.vertices, tube.faces[~caps], process=False)
    out, flags, _ = _repair(open_tube, max_hole_edges=64)
    assert_valid_solid(out)
    assert "holes_filled" in flags and abs(out.volume / tube.volume - 1) < 1e-6

    out, flags, info = _repair(open_tube, max_hole_edges=8, fallback="voxel")
    assert_valid_solid(out)
    assert "remeshed" in flags and info["method"] == "voxel"

    with pytest.raises(StageError) as e:
        _repair(open_tube, max_hole_edges=8, fallback="none")
    assert e.value.stage == "repair" and "open edges" in e.value.reason


def test_separate_bodies_kept():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(
        extents=(1, 1, 1), transform=trimesh.transformations.translation_matrix([3, 0, 0])
    )
    out, flags, info = _repair(trimesh.util.concatenate([a, b]), parts="keep")
    assert_valid_solid(out)
    assert "multi_body" in flags and info["components"] == 2 and info["unioned"] is False
    assert abs(out.volume - 2.0) < 1e-9


def test_overlapping_bodies_unioned():
    a = trimesh.creation.box(extents=(2, 2, 2))
    b = trimesh.creation.box(
        extents=(2, 2, 2), transform=trimesh.transformations.translation_matrix([1, 0, 0])
    )
    out, flags, info = _repair(trimesh.util.concatenate([a, b]))
    assert_valid_solid(out)
    # Overlap counted once: 3 x 2 x 2, not 16.
    assert info["unioned"] is True and abs(out.volume - 12.0) < 1e-6
    assert info["components"] == 1 and "multi_body" not in flags


def test_cavity_turned_inward():
    outer = trimesh.creation.box(extents=(4, 4, 4))
    inner = trimesh.creation.box(extents=(2, 2, 2))  # also wound outward, as files often are
    out, flags, info = _repair(trimesh.util.concatenate([outer, inner]))
    assert_valid_solid(out)
    assert abs(out.volume - (64 - 8)) < 1e-9
    assert info["components"] == 2


def test_non_manifold_edge_remeshed():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(
        extents=(1, 1, 1), transform=trimesh.transformations.translation_matrix([1, 1, 0])
    )
    out, flags, info = _repair(trimesh.util.concatenate([a, b]))  # the two cubes share one edge
    assert_valid_solid(out)
    assert "remeshed" in flags


def test_decimation_above_max_faces():
    sphere = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    out, flags, info = _repair(sphere, max_faces=2000)
    assert_valid_solid(out)
    assert "decimated" in flags and len(out.faces) <= 2000
    assert abs(out.volume / sphere.volume - 1) < 0.02


def test_flat_sheet_rejected():
    sheet = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False
    )
    with pytest.raises(StageError) as e:
        _repair(sheet)
    assert e.value.stage == "repair" and "flat" in e.value.reason


def test_unknown_fallback_rejected():
    with pytest.raises(StageError, match="unknown fallback"):
        _repair(trimesh.creation.box(), fallback="magic")


def test_deterministic(datasets_root: Path):
    mesh, _ = load_mesh(datasets_root / "kit/LetterP_800_tex.obj")
    a, fa, ia = _repair(mesh)
    b, fb, ib = _repair(mesh)
    assert fa == fb and ia == ib
    assert a.vertices.tobytes() == b.vertices.tobytes() and a.faces.tobytes() == b.faces.tobytes()


def test_manifold3d_refusal_is_a_fallback_not_a_crash():
    """A mesh manifold3d refuses gives None (try the next fallback), whether the installed
    manifold3d reports it through ``status()`` (3.x) or raises ``ManifoldError`` (4.x)."""
    from curate.mesh.repair import _to_manifold

    box = trimesh.creation.box()
    open_box = np.asarray(box.faces[:-1])  # one triangle missing: not a 2-manifold
    assert _to_manifold(np.asarray(box.vertices), open_box) is None
    solid = _to_manifold(np.asarray(box.vertices), np.asarray(box.faces))
    assert solid is not None and abs(solid.volume() - 1.0) < 1e-9


def test_real_meshes_needing_the_fallback_are_repaired(datasets_root: Path):
    """The YCB drill and the KIT glass bowl go through the fallbacks (with manifold3d 4.0 they
    were rejected by an uncaught ManifoldError); they must come out as solids."""
    for rel in ("ycb/035_power_drill/google_16k/textured.obj", "kit/Glassbowl_800_tex.obj"):
        mesh, _ = load_mesh(datasets_root / rel, unit_scale=1.0)
        out, flags, _ = repair_mesh(mesh, RepairConfig())
        assert out.is_watertight and out.volume > 0, (rel, flags)


def test_inside_test_is_deterministic_and_matches_geometry():
    """Nested bodies are found by a parity test with fixed ray directions (trimesh's retry
    draws an unseeded direction): points inside and outside a box and a torus, and a point on
    a box edge's plane, where the first direction's two rays can disagree."""
    from curate.mesh.repair import _contains

    box = trimesh.creation.box([2.0, 2.0, 2.0])
    pts = np.array([[0, 0, 0], [0.9, 0.9, 0.9], [1.5, 0, 0], [0, 0, 3.0], [0.999, 0.0, 0.0]])
    assert _contains(box, pts).tolist() == [True, True, False, False, True]
    torus = trimesh.creation.torus(1.0, 0.3)
    tpts = np.array([[1.0, 0, 0], [0, 0, 0], [0, 1.2, 0.1], [0, 2.0, 0]])
    assert _contains(torus, tpts).tolist() == [True, False, True, False]
    runs = {tuple(_contains(torus, tpts)) for _ in range(3)}
    assert len(runs) == 1
