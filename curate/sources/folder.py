"""``folder``: any folder of mesh files, with the units given in the recipe."""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from curate.errors import LayoutError
from curate.sources.base import MESH_EXTENSIONS, UNIT_SCALE, Ingestor, SourceRecord
from curate.sources.registry import register

_MTLLIB = re.compile(rb"^\s*mtllib\s+(.+?)\s*$", re.M)
_MAP = re.compile(rb"^\s*(?:map_\w+|bump|disp|decal|norm)\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", re.M)


def obj_missing_references(path: Path) -> list[str]:
    """The MTL libraries and texture maps an OBJ names that do not exist, as written in it.

    The mesh still loads (geometry needs neither); the names are recorded so a user can see
    what the download lacks.
    """
    out: list[str] = []
    try:
        data = path.read_bytes()
    except OSError:
        return out
    for m in _MTLLIB.findall(data):
        name = m.decode("utf-8", "replace")
        mtl = path.parent / name
        if not mtl.is_file():
            out.append(name)
            continue
        try:
            mdata = mtl.read_bytes()
        except OSError:
            continue
        out += [t.decode("utf-8", "replace") for t in _MAP.findall(mdata)
                if not (mtl.parent / t.decode("utf-8", "replace")).is_file()]
    return out


def obj_references(path: Path) -> list[Path]:
    """Files an OBJ references: its MTL libraries and the texture maps those name.

    Only files that exist are returned; a missing texture is not an error (the mesh loads
    without it), but a present one must be hashed.
    """
    out: list[Path] = []
    try:
        data = path.read_bytes()
    except OSError:
        return out
    for m in _MTLLIB.findall(data):
        mtl = (path.parent / m.decode("utf-8", "replace")).resolve()
        if mtl.is_file():
            out.append(mtl)
            try:
                mdata = mtl.read_bytes()
            except OSError:
                continue
            for t in _MAP.findall(mdata):
                tex = (mtl.parent / t.decode("utf-8", "replace")).resolve()
                if tex.is_file() and tex not in out:
                    out.append(tex)
    return out


@register
class FolderIngestor(Ingestor):
    """Every mesh file under a folder (recursively), one object per file."""

    NAME = "folder"
    VERSION = "1"
    LICENSE = "as given in the recipe (option 'license')"
    UNITS = "recipe option 'units' (default m)"
    LAYOUT = "<root>/**/<name>.{obj,stl,ply,off,glb,gltf,dae}"
    OPTIONS = {
        "units": "unit of the mesh coordinates: m, cm, mm, in, ft or unknown (default m)",
        "up_axis": "z (default) or y",
        "license": "licence recorded for every object (default unknown)",
        "dataset": "dataset name recorded in the manifest (default folder)",
        "category": "category recorded for every object",
    }

    def scan(self) -> Iterator[SourceRecord]:
        root = self.root
        if root is None:
            raise LayoutError("folder: a 'path' is required")
        if not root.is_dir():
            raise LayoutError(f"folder: {root} is not a directory (expected {self.LAYOUT})")
        units = str(self.options.get("units", "m"))
        if units not in UNIT_SCALE:
            raise LayoutError(f"folder: unknown units {units!r}; known: {', '.join(UNIT_SCALE)}")
        up = str(self.options.get("up_axis", "z"))
        dataset = str(self.options.get("dataset", "folder"))
        found = 0
        paths = sorted(root.rglob("*"))
        # x.stl beside x.obj: both are kept, their ids then carry the extension.
        stems = Counter(q.with_suffix("").as_posix() for q in paths if q.suffix.lower() in MESH_EXTENSIONS)
        for p in paths:
            if p.suffix.lower() not in MESH_EXTENSIONS or p.suffix.lower() == ".npz":
                continue
            if not p.is_file():
                if p.is_dir() and not p.is_symlink():
                    self.skip(p, "a directory named like a mesh file, not a mesh")
                elif p.is_symlink() and not p.exists():
                    self.skip(p, "a broken link")
                continue
            found += 1
            rel = p.relative_to(root).as_posix()
            is_obj = p.suffix.lower() == ".obj"
            files = tuple(obj_references(p)) if is_obj else ()
            missing = obj_missing_references(p) if is_obj else []
            local = rel if stems[p.with_suffix("").as_posix()] > 1 else rel.rsplit(".", 1)[0]
            yield SourceRecord(
                id=f"{dataset}/{local}",
                name=p.stem,
                dataset=dataset,
                path=p.resolve(),
                files=files,
                units=units,
                up_axis=up,
                license=str(self.options.get("license", "unknown")),
                category=self.options.get("category"),
                metadata={"missing_files": missing} if missing else {},
                rel_path=rel,
            )
        if not found:
            raise LayoutError(f"folder: no mesh files under {root} (expected {self.LAYOUT})")
