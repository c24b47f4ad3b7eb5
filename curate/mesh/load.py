"""Load stage: read one mesh file into a single triangle mesh in metres, z up.

Every format trimesh reads (OBJ+MTL, STL, PLY, OFF, GLB/glTF, DAE) goes through one path:
the file becomes a scene or a mesh, every triangle geometry of the scene is placed by its node
transform, and the pieces are concatenated into one mesh without visuals. Visuals are dropped
on purpose: the repair stage merges vertices across UV seams, which UVs cannot survive.
Thingi10K ``.npz`` arrays and KIT ``.wrl`` files have their own small readers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from curate.errors import StageError

# File suffix -> trimesh file_type. Listed explicitly so a misnamed file fails with the
# format we expected rather than trimesh guessing.
_TRIMESH_TYPES = {
    ".obj": "obj",
    ".stl": "stl",
    ".ply": "ply",
    ".off": "off",
    ".glb": "glb",
    ".gltf": "gltf",
    ".dae": "dae",
}

# +90 degrees about X: y-up (glTF, many DCC tools) becomes z-up.
_Y_UP_TO_Z_UP = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


# Largest coordinate (m) a mesh may have. trimesh merges vertices by rounding them to 1e-8 in
# int64, which overflows past ~9e10 and merges everything into one point; no real object comes
# near this, a corrupt file's coordinates (float32's 3.4e38) can.
_MAX_COORD_M = 1e9


def _fail(path: Path, reason: str) -> StageError:
    return StageError("load", f"{path}: {reason}")


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """Thingi10K-style arrays: ``vertices`` (n, 3) and ``facets`` or ``faces`` (m, 3)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            names = set(data.files)
            if "vertices" not in names:
                raise _fail(
                    path,
                    f"npz has no 'vertices' array (arrays: {', '.join(sorted(names)) or 'none'})",
                )
            face_key = "facets" if "facets" in names else "faces" if "faces" in names else None
            if face_key is None:
                raise _fail(path, "npz has no 'facets' or 'faces' array: no faces")
            vertices = np.asarray(data["vertices"], dtype=np.float64)
            faces = np.asarray(data[face_key])
    except StageError:
        raise
    except Exception as e:  # zipfile, pickle and value errors all mean "not a readable npz"
        raise _fail(path, f"cannot read npz ({type(e).__name__}: {e})") from e
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise _fail(path, f"vertices must be (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise _fail(path, f"faces must be (m, 3) integers, got {faces.shape} {faces.dtype}")
    return vertices, faces.astype(np.int64), 1


def _check_binary_stl(path: Path) -> None:
    """Catch a cut-off binary STL, which trimesh would otherwise retry as ASCII and read as
    an empty scene: the header's triangle count fixes the file size exactly."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
        rest = fh.read(512)
    if len(head) < 84:
        if not head.lstrip().lower().startswith(b"solid"):
            raise _fail(path, f"truncated STL ({size} bytes, shorter than a binary header)")
        return
    count = int(np.frombuffer(head[80:84], dtype="<u4")[0])
    expected = 84 + 50 * count
    ascii_like = head.lstrip().lower().startswith(b"solid") and b"facet" in (head + rest).lower()
    if size < expected and not ascii_like:
        raise _fail(
            path,
            f"truncated binary STL: header says {count} triangles ({expected} bytes), file has {size}",
        )
    if size > expected and (size - 84) % 50 == 0 and not ascii_like:
        # trimesh reads such a file as an empty ASCII one; say what is wrong instead.
        raise _fail(
            path,
            f"binary STL triangle count disagrees with its size: header says {count}, "
            f"the file holds {(size - 84) // 50}",
        )


def _collada_declared(path: Path) -> dict:
    """The unit and up axis a Collada file declares in its <asset>. trimesh ignores both, so
    they are reported (not applied): the source's stated units stay the one authority."""
    import re

    with open(path, "rb") as fh:
        head = fh.read(8192).decode("utf-8", "replace")
    out: dict = {}
    unit = re.search(r"<unit[^>]*\bmeter\s*=\s*[\"']([0-9.eE+-]+)[\"']", head)
    if unit:
        out["declared_unit_m"] = float(unit.group(1))
    up = re.search(r"<up_axis>\s*([XYZ])_UP\s*</up_axis>", head)
    if up:
        out["declared_up_axis"] = up.group(1).lower()
    return out


def _read_trimesh(path: Path, file_type: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Any trimesh-readable file, scenes flattened with their node transforms applied."""
    if file_type == "stl":
        _check_binary_stl(path)
    kwargs = {}
    if file_type == "obj":
        # Textures are not needed for geometry and decoding a 2k PNG costs more than the mesh.
        kwargs["skip_materials"] = True
    try:
        loaded = trimesh.load(str(path), file_type=file_type, process=False, **kwargs)
    except Exception as e:  # trimesh raises many types for bad files; all mean unreadable
        from curate.sources.roots import REASON, RootEscape

        # A referenced file (glTF buffer, texture) outside the roots: refused by the pipeline's
        # guard, or by trimesh's own resolver for a `..` name.
        if isinstance(e, RootEscape) or "escapes resolver root" in str(e):
            raise _fail(path, f"a file it references {REASON} ({type(e).__name__}: {e})") from e
        raise _fail(path, f"cannot read {file_type} ({type(e).__name__}: {e})") from e

    if isinstance(loaded, trimesh.Trimesh):
        parts = [(np.eye(4), loaded)]
    elif isinstance(loaded, trimesh.Scene):
        parts = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            geom = loaded.geometry.get(name)
            if isinstance(geom, trimesh.Trimesh):
                parts.append((np.asarray(transform, dtype=np.float64), geom))
    else:
        parts = []

    vertices, faces = [], []
    offset = 0
    for transform, geom in parts:
        if len(geom.faces) == 0:
            continue
        v = np.asarray(geom.vertices, dtype=np.float64)
        f = np.asarray(geom.faces, dtype=np.int64)
        if not np.allclose(transform, np.eye(4)):
            v = v @ transform[:3, :3].T + transform[:3, 3]
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not faces:
        what = type(loaded).__name__
        declared = declared_faces(path)
        lie = f"; the header declares {declared} faces: truncated, or the header lies" if declared else ""
        raise _fail(
            path, f"no triangle faces ({what} with no mesh geometry: curves, points or empty{lie})"
        )
    return np.concatenate(vertices), np.concatenate(faces), len(faces)


def declared_faces(path: Path) -> int | None:
    """The face count a binary STL or a PLY header declares, read before any parsing (None for
    other formats or when the header does not say)."""
    suffix = path.suffix.lower()
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    if suffix == ".stl" and len(head) >= 84 and not head.lstrip().lower().startswith(b"solid"):
        return int(np.frombuffer(head[80:84], dtype="<u4")[0])
    if suffix == ".ply" and head.startswith(b"ply"):
        import re

        m = re.search(rb"^element\s+face\s+(\d+)", head, re.M)
        return int(m.group(1)) if m else None
    return None


def _face_cap(path: Path, n: int, max_faces: int) -> None:
    if max_faces > 0 and n > max_faces:
        raise _fail(path, f"{n} faces is over the face cap ([limits] max_faces = {max_faces})")


def load_mesh(
    path: Path, unit_scale: float = 1.0, up_axis: str = "z", max_faces: int = 0
) -> tuple[trimesh.Trimesh, dict]:
    """Read a mesh file into one triangle mesh in metres with z up.

    Args:
        path: OBJ(+MTL), STL (ASCII/binary), PLY, OFF, GLB/glTF, DAE, Thingi10K ``.npz``
            (``vertices`` and ``facets`` or ``faces``) or VRML ``.wrl``.
        unit_scale: metres per file unit (0.001 for a millimetre file).
        up_axis: ``"z"``, or ``"y"`` to turn a y-up file to z-up (+90 degrees about X).
        max_faces: reject a mesh with more faces than this (0 = no cap); a binary STL or PLY
            header that declares more is rejected before the file is parsed.

    Returns:
        (mesh, info): the mesh with ``vertices (n, 3) float64`` in metres and no visuals, not
        processed (no merging; that is the repair stage); info has ``format``, ``n_vertices``,
        ``n_faces``, ``n_geometries``, ``unit_scale``, ``up_axis`` and ``original_extents_m``
        (axis-aligned extents in metres, before any normalisation); a Collada file adds the
        ``declared_unit_m`` and ``declared_up_axis`` of its header, which are not applied.

    Raises:
        StageError: ("load", reason naming the file) for a missing, empty, truncated or
            unreadable file, no faces, non-finite vertices, face indices out of range, or a
            mesh with no extent.
    """
    path = Path(path)
    if up_axis not in ("y", "z"):
        raise _fail(path, f"up_axis must be 'y' or 'z', got {up_axis!r}")
    if not (np.isfinite(unit_scale) and unit_scale > 0):
        raise _fail(path, f"unit_scale must be a positive number, got {unit_scale!r}")
    if not path.is_file():
        raise _fail(path, "file not found")
    if path.stat().st_size == 0:
        raise _fail(path, "file is empty (0 bytes)")

    suffix = path.suffix.lower()
    declared = declared_faces(path) if max_faces > 0 else None
    if declared is not None:
        _face_cap(path, declared, max_faces)
    if suffix == ".npz":
        fmt = "npz"
        vertices, faces, n_geom = _read_npz(path)
    elif suffix == ".wrl":
        fmt = "wrl"
        from curate.mesh.vrml import load_vrml

        try:
            vrml = load_vrml(path)
        except StageError:
            raise
        except Exception as e:
            raise _fail(path, f"cannot read wrl ({type(e).__name__}: {e})") from e
        vertices = np.asarray(vrml.vertices, dtype=np.float64)
        faces = np.asarray(vrml.faces, dtype=np.int64)
        n_geom = 1
    elif suffix in _TRIMESH_TYPES:
        fmt = _TRIMESH_TYPES[suffix]
        vertices, faces, n_geom = _read_trimesh(path, fmt)
    else:
        known = ", ".join(sorted([*_TRIMESH_TYPES, ".npz", ".wrl"]))
        raise _fail(path, f"unsupported file type {suffix or '(none)'!r}; known: {known}")

    if len(faces) == 0 or len(vertices) == 0:
        raise _fail(path, "no faces")
    _face_cap(path, len(faces), max_faces)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise _fail(
            path, f"face index out of range (0..{len(vertices) - 1}): file truncated or corrupt"
        )

    # Vertices no face uses may be junk (NaN placeholders); only the used ones must be finite.
    used = np.unique(faces)
    finite = np.isfinite(vertices[used]).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        raise _fail(path, f"{bad} of {len(used)} used vertices are not finite (NaN or inf)")
    if len(used) < len(vertices):
        remap = np.full(len(vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        vertices = vertices[used]
        faces = remap[faces]

    vertices = vertices * float(unit_scale)
    if up_axis == "y":
        vertices = vertices @ _Y_UP_TO_Z_UP[:3, :3].T

    extents = vertices.max(axis=0) - vertices.min(axis=0)
    if not extents.max() > 0:
        raise _fail(path, "zero extent (all vertices coincide)")
    biggest = float(np.abs(vertices).max())
    if not (np.isfinite(extents).all() and biggest < _MAX_COORD_M):
        raise _fail(path, f"coordinates near the float limit (largest {biggest:.3g} m, over "
                          f"{_MAX_COORD_M:.0e} m): cannot be merged or scaled safely")

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
    info = {
        "format": fmt,
        "n_vertices": int(len(vertices)),
        "n_faces": int(len(faces)),
        "n_geometries": int(n_geom),
        "unit_scale": float(unit_scale),
        "up_axis": up_axis,
        "original_extents_m": [float(x) for x in extents],
    }
    if fmt == "dae":
        info.update(_collada_declared(path))
    return mesh, info
