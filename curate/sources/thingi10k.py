"""``thingi10k``: Thingi10K (Zhou & Jacobson 2016), 10,000 3D-printing models from Thingiverse.

Layouts::

    <root>/raw_meshes/<file_id>.<ext>    (mostly .stl; as released on Zenodo / Hugging Face)
    <root>/npz/<file_id>.npz             (arrays ``vertices`` (n, 3) and ``facets`` (m, 3))
    <root>/metadata/{input_summary,geometry_data,contextual_data,tag_data}.csv
                                         (or beside the meshes, or in the root)

``<root>`` may also be the folder that holds ``Thingi10K/``. Each file has its own licence,
read from the metadata; the recipe can filter on the metadata (closed, edge manifold, single
component, face count, licence). Units are not declared by the dataset (most models look like
millimetres); they are recorded as ``unknown`` and the pipeline rescales every object anyway.
"""

from __future__ import annotations

import csv
import fnmatch
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from curate.errors import LayoutError, RecipeError
from curate.sources.base import MESH_EXTENSIONS, Ingestor, SourceRecord
from curate.sources.registry import register

METADATA_FILES = ("input_summary.csv", "geometry_data.csv", "contextual_data.csv", "tag_data.csv")

KNOWN_CORRUPT = frozenset({"49911", "74463", "286163", "77942"})
"""File ids the Thingi10K maintainers list as corrupt (``_corrupt_file_ids`` of the thingi10k
package's Hugging Face loader, which publishes no npz for them)."""


def check_mesh_file(path: Path) -> str | None:
    """A reason the file cannot be a mesh, from cheap checks of its bytes, or None.

    Catches what the Thingi10K release is known to contain: empty and truncated files, binary
    STLs whose triangle count disagrees with their size, OBJs that hold only free-form (NURBS)
    geometry, and ``.npz`` files without ``vertices``/``facets``. The load stage does the full
    parse; this only keeps obviously broken files out of a scan.
    """
    try:
        size = path.stat().st_size
    except OSError as e:
        return f"cannot read ({e.strerror})"
    if size == 0:
        return "empty file"
    ext = path.suffix.lower()
    try:
        if ext == ".stl":
            with open(path, "rb") as f:
                head = f.read(84)
            if len(head) >= 84:
                n = int.from_bytes(head[80:84], "little")
                if size == 84 + 50 * n:
                    return None if n > 0 else "binary STL with 0 triangles"
            if head[:5].lower() == b"solid":
                with open(path, "rb") as f:
                    text = f.read(4096).lower()
                return None if b"facet" in text else "ASCII STL without facets"
            if len(head) >= 84:
                n = int.from_bytes(head[80:84], "little")
                return f"truncated or malformed binary STL: header says {n} triangles ({84 + 50 * n} bytes), file has {size}"
            return f"truncated STL ({size} bytes)"
        if ext == ".obj":
            # Blocks searched at C speed: OBJs list every vertex before the first face, so a
            # line-by-line read of a large file would cost seconds per scan.
            faces = free_form = False
            tail = b"\n"
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    buf = tail + block.replace(b"\r", b"\n").replace(b"\t", b" ")
                    if re.search(rb"\n[ ]*f ", buf):
                        faces = True
                        break
                    if re.search(rb"\n[ ]*(?:cstype|surf |curv |curv2)", buf):
                        free_form = True
                    tail = buf[-16:]
            if not faces:
                return "OBJ with free-form (NURBS) geometry only, no polygon faces" if free_form else "OBJ without faces"
            return None
        if ext == ".npz":
            with zipfile.ZipFile(path) as z:
                names = {n.removesuffix(".npy") for n in z.namelist()}
            missing = {"vertices", "facets"} - names
            return f"npz lacks array(s) {', '.join(sorted(missing))}" if missing else None
    except (OSError, zipfile.BadZipFile) as e:
        return f"unreadable ({e})"
    return None


def _truth(v: str | None) -> bool | None:
    if v is None or v == "":
        return None
    return v.strip().upper() in ("TRUE", "1", "YES")


def _int(v: str | None) -> int | None:
    try:
        return int(float(v)) if v not in (None, "") else None
    except ValueError:
        return None


def _read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            return list(csv.DictReader(f))
    except OSError as e:
        raise LayoutError(f"thingi10k: cannot read metadata {path} ({e.strerror})") from e


class Metadata:
    """The four Thingi10K metadata tables, joined per file id."""

    def __init__(self, folder: Path | None):
        self.folder = folder
        self.summary: dict[str, dict[str, str]] = {}
        self.geometry: dict[str, dict[str, str]] = {}
        self.context: dict[str, dict[str, str]] = {}
        self.tags: dict[str, list[str]] = {}
        if folder is None:
            return
        if (folder / "input_summary.csv").is_file():
            self.summary = {r["ID"].strip(): r for r in _read_csv(folder / "input_summary.csv") if r.get("ID")}
        if (folder / "geometry_data.csv").is_file():
            self.geometry = {
                r["file_id"].strip(): r for r in _read_csv(folder / "geometry_data.csv") if r.get("file_id")
            }
        if (folder / "contextual_data.csv").is_file():
            self.context = {
                r["Thing ID"].strip(): r for r in _read_csv(folder / "contextual_data.csv") if r.get("Thing ID")
            }
        if (folder / "tag_data.csv").is_file():
            for r in _read_csv(folder / "tag_data.csv"):
                tid, tag = (r.get("Thing ID") or "").strip(), (r.get("Tag") or "").strip()
                if tid and tag:
                    self.tags.setdefault(tid, []).append(tag)

    def facts(self, file_id: str) -> dict[str, Any] | None:
        """Everything known about one file, or None when it has no metadata row."""
        s = self.summary.get(file_id)
        g = self.geometry.get(file_id)
        if s is None and g is None:
            return None
        out: dict[str, Any] = {"file_id": int(file_id) if file_id.isdigit() else file_id}
        thing = (s or {}).get("Thing ID", "").strip()
        if s:
            out.update(
                thing_id=_int(thing),
                license=s.get("License", "").strip() or None,
                link=s.get("Link", "").strip() or None,
                closed=_truth(s.get("Closed")),
                edge_manifold=_truth(s.get("Edge manifold")),
                vertex_manifold=_truth(s.get("Vertex manifold")),
                single_component=_truth(s.get("Single Component")),
                no_degenerate_faces=_truth(s.get("No degenerate faces")),
                no_duplicated_faces=_truth(s.get("No duplicated faces")),
                pwn=_truth(s.get("PWN")),
            )
        if g:
            out.update(
                num_vertices=_int(g.get("num_vertices")),
                num_faces=_int(g.get("num_faces")),
                num_components=_int(g.get("num_connected_components")),
                num_boundary_edges=_int(g.get("num_boundary_edges")),
                num_self_intersections=_int(g.get("num_self_intersections")),
                solid=_truth(g.get("solid")),
            )
        c = self.context.get(thing) if thing else None
        if c:
            out.update(
                name=(c.get("Name") or "").strip() or None,
                category=_none(c.get("Category")),
                sub_category=_none(c.get("Sub-category")),
                author=(c.get("Author") or "").strip() or None,
                date=(c.get("Date") or "").strip() or None,
            )
            if not out.get("license"):
                out["license"] = (c.get("License") or "").strip() or None
        out["tags"] = sorted(set(self.tags.get(thing, []))) if thing else []
        return out


def _none(v: str | None) -> str | None:
    v = (v or "").strip()
    return None if v in ("", "None") else v


@register
class Thingi10KIngestor(Ingestor):
    """One record per Thingi10K file, with its licence, category, tags and geometry facts."""

    NAME = "thingi10k"
    VERSION = "1.0 (2016; metadata CSVs of the thingi10k package)"
    LICENSE = "per file, from the metadata (Creative Commons variants, GPL, public domain, ...)"
    UNITS = "unknown"
    UP_AXIS = "z"
    LAYOUT = (
        "<root>/raw_meshes/<file_id>.stl or <root>/npz/<file_id>.npz, with "
        "metadata/{input_summary,geometry_data,contextual_data,tag_data}.csv"
    )
    HOMEPAGE = "https://ten-thousand-models.appspot.com/"
    OPTIONS = {
        "layout": "raw_meshes, npz or auto (default: raw_meshes when present, else npz)",
        "metadata": "folder holding the metadata CSVs (default: <root>/metadata, beside the meshes, or the root)",
        "closed": "keep only files the metadata marks closed (true/false; default: no filter)",
        "edge_manifold": "keep only edge-manifold files (true/false; default: no filter)",
        "single_component": "keep only single-component files (true/false; default: no filter)",
        "min_faces": "keep only files with at least this many faces (geometry_data.csv)",
        "max_faces": "keep only files with at most this many faces (geometry_data.csv)",
        "licenses": "licence allow-list: exact names or glob patterns, case-insensitive, e.g. "
        "['Creative Commons - Attribution*', 'Public Domain']",
        "require_metadata": "skip files without a metadata row (default true when any filter is set)",
    }

    PATH_OPTIONS = ("metadata",)

    def _base(self) -> Path:
        root = self.root
        if root is None or not root.is_dir():
            raise LayoutError(f"thingi10k: {root} is not a directory (expected {self.LAYOUT})")
        for cand in (root, root / "Thingi10K"):
            if (cand / "raw_meshes").is_dir() or (cand / "npz").is_dir():
                return cand
        raise LayoutError(f"thingi10k: {root} has no raw_meshes/ or npz/ folder (expected {self.LAYOUT})")

    def _filters(self) -> list[tuple[str, Any]]:
        out: list[tuple[str, Any]] = []
        for key in ("closed", "edge_manifold", "single_component"):
            if key in self.options:
                out.append((key, bool(self.options[key])))
        for key in ("min_faces", "max_faces"):
            if key in self.options:
                try:
                    out.append((key, int(self.options[key])))
                except (TypeError, ValueError):
                    raise RecipeError(f"thingi10k: option {key} must be an integer, got {self.options[key]!r}") from None
        if "licenses" in self.options:
            lic = self.options["licenses"]
            lic = [lic] if isinstance(lic, str) else list(lic)
            out.append(("licenses", [str(x).lower() for x in lic]))
        return out

    @staticmethod
    def _rejects(facts: dict[str, Any], filters: list[tuple[str, Any]]) -> str | None:
        for key, want in filters:
            if key in ("closed", "edge_manifold", "single_component"):
                have = facts.get(key)
                if have is None:
                    return f"filtered: metadata has no '{key}' value"
                if have != want:
                    return f"filtered: {key} is {str(have).lower()} (recipe wants {str(want).lower()})"
            elif key == "min_faces":
                n = facts.get("num_faces")
                if n is None or n < want:
                    return f"filtered: fewer faces than min_faces {want}"
            elif key == "max_faces":
                n = facts.get("num_faces")
                if n is None or n > want:
                    return f"filtered: more faces than max_faces {want}"
            elif key == "licenses":
                lic = (facts.get("license") or "").lower()
                if not any(lic == w or fnmatch.fnmatchcase(lic, w) for w in want):
                    return f"filtered: licence {facts.get('license')!r} not in the allow-list"
        return None

    def _metadata_dir(self, base: Path, mesh_dir: Path) -> Path | None:
        if "metadata" in self.options:
            d = Path(str(self.options["metadata"])).expanduser()
            if not d.is_absolute():
                d = base / d
            if not any((d / f).is_file() for f in METADATA_FILES):
                raise LayoutError(f"thingi10k: metadata folder {d} has none of {', '.join(METADATA_FILES)}")
            return d
        for d in (base / "metadata", mesh_dir, base):
            if any((d / f).is_file() for f in METADATA_FILES):
                return d
        return None

    def scan(self) -> Iterator[SourceRecord]:
        base = self._base()
        layout = str(self.options.get("layout", "auto"))
        if layout == "auto":
            layout = "raw_meshes" if (base / "raw_meshes").is_dir() else "npz"
        if layout not in ("raw_meshes", "npz"):
            raise RecipeError(f"thingi10k: layout must be raw_meshes, npz or auto, got {layout!r}")
        mesh_dir = base / layout
        if not mesh_dir.is_dir():
            raise LayoutError(f"thingi10k: {base} has no {layout}/ folder (expected {self.LAYOUT})")
        meta = Metadata(self._metadata_dir(base, mesh_dir))
        filters = self._filters()
        require = bool(self.options.get("require_metadata", bool(filters)))
        found = 0
        for p in sorted(mesh_dir.iterdir(), key=lambda q: q.name):
            if not p.is_file() or p.suffix.lower() == ".csv":
                continue
            ext = p.suffix.lower()
            if layout == "npz" and ext != ".npz" or layout == "raw_meshes" and ext not in MESH_EXTENSIONS:
                self.skip(p, f"not a mesh format the load stage reads ({ext or 'no extension'})")
                continue
            found += 1
            file_id = p.stem
            if file_id in KNOWN_CORRUPT:
                self.skip(p, f"file id {file_id} is listed as corrupt by the Thingi10K maintainers")
                continue
            facts = meta.facts(file_id)
            if facts is None and require:
                self.skip(p, f"no metadata row for file id {file_id}")
                continue
            if facts is not None:
                why = self._rejects(facts, filters)
                if why:
                    self.skip(p, why)
                    continue
            bad = check_mesh_file(p)
            if bad:
                self.skip(p, bad)
                continue
            facts = facts or {"file_id": file_id, "tags": []}
            yield SourceRecord(
                id=f"thingi10k/{file_id}",
                name=facts.get("name") or file_id,
                dataset="thingi10k",
                path=p.resolve(),
                units="unknown",
                up_axis="z",
                license=facts.get("license") or "unknown",
                category=facts.get("category"),
                metadata={k: v for k, v in facts.items() if k not in ("license", "category")},
                rel_path=p.relative_to(base).as_posix(),
            )
        if not found:
            raise LayoutError(f"thingi10k: no mesh files in {mesh_dir} (expected {self.LAYOUT})")
