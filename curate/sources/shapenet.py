"""``shapenet``: ShapeNetCore v1 and v2 (Chang et al. 2015), CAD models by WordNet synset.

Layouts::

    v2: <root>/<synset>/<model>/models/model_normalized.obj   (+ .mtl, ../images/ textures)
    v1: <root>/<synset>/<model>/model.obj                     (+ model.mtl, images/)
    <root>/taxonomy.json     [{"synsetId": "02691156", "name": "airplane,aeroplane,plane", ...}, ...]

Models are y-up (the load stage turns them to z-up) and normalised to a unit diagonal, so the
units are ``unknown``. Category names come from ``taxonomy.json`` (the first of the synonyms).
Use of ShapeNet is governed by its terms of use, recorded as each object's licence.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

from curate.errors import LayoutError
from curate.sources.base import Ingestor, SourceRecord
from curate.sources.folder import obj_references
from curate.sources.registry import register

SYNSET = re.compile(r"^\d{8}$")
"""A WordNet synset offset, the name of a ShapeNet category folder."""

MESH_FILES = {"v2": "models/model_normalized.obj", "v1": "model.obj"}


def read_taxonomy(path: Path) -> dict[str, str]:
    """synset id -> category name (first synonym) from a ShapeNet ``taxonomy.json``.

    Raises:
        LayoutError: the file is not JSON or not a list of ``{synsetId, name}`` entries.
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LayoutError(f"shapenet: cannot read {path} ({e})") from e
    if not isinstance(data, list):
        raise LayoutError(f"shapenet: {path} is not a list of synset entries")
    out: dict[str, str] = {}
    for entry in data:
        if not isinstance(entry, dict) or "synsetId" not in entry or "name" not in entry:
            raise LayoutError(f"shapenet: {path} has an entry without synsetId/name: {str(entry)[:80]}")
        out[str(entry["synsetId"])] = str(entry["name"]).split(",")[0].strip()
    return out


@register
class ShapeNetIngestor(Ingestor):
    """One record per ShapeNetCore model, with its category from taxonomy.json."""

    NAME = "shapenet"
    VERSION = "ShapeNetCore v1 / v2"
    LICENSE = "ShapeNet Terms of Use (non-commercial research and educational use only)"
    UNITS = "unknown (normalised)"
    UP_AXIS = "y"
    LAYOUT = (
        "<root>/taxonomy.json and <root>/<synset>/<model>/models/model_normalized.obj (v2) "
        "or <root>/<synset>/<model>/model.obj (v1)"
    )
    HOMEPAGE = "https://shapenet.org/"
    OPTIONS = {
        "synsets": "keep only these synset ids or category names (default: all)",
        "taxonomy": "path of taxonomy.json (default <root>/taxonomy.json)",
    }

    PATH_OPTIONS = ("taxonomy",)

    def scan(self) -> Iterator[SourceRecord]:
        root = self.root
        if root is None or not root.is_dir():
            raise LayoutError(f"shapenet: {root} is not a directory (expected {self.LAYOUT})")
        tax_path = Path(str(self.options.get("taxonomy", root / "taxonomy.json"))).expanduser()
        if not tax_path.is_absolute():
            tax_path = root / tax_path
        synset_dirs = [p for p in sorted(root.iterdir()) if p.is_dir() and SYNSET.match(p.name)]
        if not synset_dirs:
            raise LayoutError(f"shapenet: {root} has no <8-digit synset>/ folders (expected {self.LAYOUT})")
        taxonomy = read_taxonomy(tax_path) if tax_path.is_file() else {}
        if not taxonomy:
            self.skip(tax_path, "no taxonomy.json: categories are the synset ids")
        want = self.options.get("synsets")
        want = None if want is None else {want} if isinstance(want, str) else {str(w) for w in want}
        for sdir in synset_dirs:
            category = taxonomy.get(sdir.name, sdir.name)
            if want is not None and sdir.name not in want and category not in want:
                continue
            for mdir in sorted(sdir.iterdir()):
                if not mdir.is_dir():
                    continue
                version = next((v for v, f in MESH_FILES.items() if (mdir / f).is_file()), None)
                if version is None:
                    self.skip(mdir, "no models/model_normalized.obj (v2) or model.obj (v1)")
                    continue
                p = mdir / MESH_FILES[version]
                yield SourceRecord(
                    id=f"shapenet/{sdir.name}/{mdir.name}",
                    name=f"{category}/{mdir.name}",
                    dataset="shapenet",
                    path=p.resolve(),
                    files=tuple(obj_references(p)),
                    units="unknown",
                    up_axis="y",
                    license=self.LICENSE,
                    category=category,
                    metadata={"synset": sdir.name, "model": mdir.name, "shapenet_version": version},
                    rel_path=p.relative_to(root).as_posix(),
                )
