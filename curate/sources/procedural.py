"""``procedural``: seeded challenge shapes (wedges, trapezoid prisms, tetrahedra, thin plates,
coins, slender rods, ramps).

Real datasets hold few flat or inclined objects, so a pool may lack enough Chal-H / Chal-T
candidates; these shapes fill the sets (``[challenge] procedural_fill``). Every shape is drawn
from ``rng_for(seed, "procedural", shape, index)`` and written as an OBJ whose bytes depend
only on its parameters, into a cache folder named by the hash of the options (or into the
source ``path``). Each record carries its shape name and parameters in ``metadata``.

Sizes are in metres around the paper's 5.5 cm box; the pipeline rescales anyway.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import LayoutError
from curate.seeding import rng_for
from curate.sources.base import Ingestor, SourceRecord
from curate.sources.registry import register

SHAPES = ("wedge", "trapezoid_prism", "tetrahedron", "thin_plate", "coin", "slender_rod", "ramp")
"""Shape names, in the order they are cycled through."""
GENERATOR_VERSION = "1"
"""Bumped when a shape's construction changes, so cached files are never stale."""
BOX_M = 0.055


def _prism(section: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """A prism of a convex polygon ``section: (k, 2)`` given in the xz plane, counter-clockwise
    seen from -y, extruded along y over ``length`` and centred on y = 0.

    Returns:
        vertices: (2k, 3) float64; faces: (n, 3) int64, outward-wound.
    """
    k = len(section)
    y = length / 2.0
    front = np.column_stack([section[:, 0], np.full(k, -y), section[:, 1]])
    back = np.column_stack([section[:, 0], np.full(k, y), section[:, 1]])
    verts = np.vstack([front, back])
    faces = []
    for i in range(1, k - 1):
        faces.append([0, i, i + 1])  # front cap; winding fixed below
        faces.append([k, k + i + 1, k + i])
    for i in range(k):
        j = (i + 1) % k
        faces.append([i, j, k + j])
        faces.append([i, k + j, k + i])
    return verts, np.asarray(faces, dtype=np.int64)


def _cylinder(radius: float, height: float, sections: int, axis: str) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder of ``sections`` sides, along ``axis`` ("z" or "x"), base at 0."""
    ang = np.arange(sections) * (2.0 * math.pi / sections)
    ring = np.column_stack([radius * np.cos(ang), radius * np.sin(ang)])
    bottom = np.column_stack([ring, np.zeros(sections)])
    top = np.column_stack([ring, np.full(sections, height)])
    verts = np.vstack([bottom, top, [[0.0, 0.0, 0.0], [0.0, 0.0, height]]])
    cb, ct = 2 * sections, 2 * sections + 1
    faces = []
    for i in range(sections):
        j = (i + 1) % sections
        faces += [[i, j, sections + j], [i, sections + j, sections + i], [cb, j, i], [ct, sections + i, sections + j]]
    if axis == "x":
        verts = verts[:, [2, 1, 0]]
    return verts, np.asarray(faces, dtype=np.int64)


def _box(sx: float, sy: float, sz: float) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (0, sx) for y in (0, sy) for z in (0, sz)], dtype=np.float64)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        dtype=np.int64,
    )
    return corners, faces


def make_shape(shape: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Draw one shape.

    Returns:
        vertices: (n, 3) float64 metres, z up, resting on z = 0.
        faces: (m, 3) int64, consistently outward-wound.
        params: the drawn parameters (metres, degrees, ratios), for the record's metadata.
    """
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731 - a short local sampler
    if shape == "wedge":
        # isosceles triangle section lying on its base: both long faces inclined
        base, length = BOX_M, u(0.5, 1.0) * BOX_M
        angle = u(35.0, 65.0)
        height = 0.5 * base * math.tan(math.radians(angle))
        height = min(height, BOX_M)
        sec = np.array([[0.0, 0.0], [base, 0.0], [0.5 * base, height]])
        v, f = _prism(sec, length)
        params = {"base_m": base, "length_m": length, "height_m": height, "base_angle_deg": angle}
    elif shape == "ramp":
        # right triangle section: one shallow slope, one vertical back
        run, length = BOX_M, u(0.4, 1.0) * BOX_M
        slope = u(15.0, 40.0)
        rise = run * math.tan(math.radians(slope))
        sec = np.array([[0.0, 0.0], [run, 0.0], [0.0, rise]])
        v, f = _prism(sec, length)
        params = {"run_m": run, "length_m": length, "rise_m": rise, "slope_deg": slope}
    elif shape == "trapezoid_prism":
        base, length = BOX_M, u(0.5, 1.0) * BOX_M
        angle = u(50.0, 75.0)
        height = u(0.25, 0.45) * base
        inset = height / math.tan(math.radians(angle))
        sec = np.array([[0.0, 0.0], [base, 0.0], [base - inset, height], [inset, height]])
        v, f = _prism(sec, length)
        params = {"base_m": base, "top_m": base - 2 * inset, "length_m": length, "height_m": height,
                  "side_angle_deg": angle}
    elif shape == "tetrahedron":
        # base triangle on the ground, apex over a point near its centroid
        a = np.array([0.0, 0.0])
        b = np.array([BOX_M, 0.0])
        c = np.array([u(0.2, 0.8) * BOX_M, u(0.6, 1.0) * BOX_M])
        centroid = (a + b + c) / 3.0
        apex_xy = centroid + rng.uniform(-0.1, 0.1, size=2) * BOX_M
        height = u(0.5, 1.0) * BOX_M
        v = np.array([[*a, 0.0], [*b, 0.0], [*c, 0.0], [*apex_xy, height]])
        f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]], dtype=np.int64)
        params = {"apex_height_m": height, "c_x_m": float(c[0]), "c_y_m": float(c[1]),
                  "apex_x_m": float(apex_xy[0]), "apex_y_m": float(apex_xy[1])}
    elif shape == "thin_plate":
        ratio = u(0.04, 0.2)
        sy = u(0.5, 1.0) * BOX_M
        v, f = _box(BOX_M, sy, ratio * BOX_M)
        params = {"length_m": BOX_M, "width_m": sy, "thickness_m": ratio * BOX_M, "thickness_ratio": ratio}
    elif shape == "coin":
        ratio = u(0.05, 0.2)
        v, f = _cylinder(BOX_M / 2.0, ratio * BOX_M, 48, "z")
        params = {"diameter_m": BOX_M, "thickness_m": ratio * BOX_M, "thickness_ratio": ratio}
    elif shape == "slender_rod":
        ratio = u(0.06, 0.18)
        radius = ratio * BOX_M / 2.0
        v, f = _cylinder(radius, BOX_M, 24, "x")
        v = v + np.array([0.0, 0.0, radius])  # lying on its side
        params = {"length_m": BOX_M, "diameter_m": 2 * radius, "diameter_ratio": ratio}
    else:
        raise ValueError(f"unknown procedural shape {shape!r}; known: {', '.join(SHAPES)}")
    v = v - np.array([0.0, 0.0, v[:, 2].min()])
    f = _outward(v, f)
    return v, f, {k: float(x) for k, x in params.items()}


def _outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Wind every face of a convex solid outward (normal pointing away from the centroid)."""
    c = verts.mean(axis=0)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", n, tri.mean(axis=1) - c) < 0
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def obj_bytes(verts: np.ndarray, faces: np.ndarray, comment: str) -> bytes:
    """A minimal OBJ with fixed number formatting, so equal shapes give equal bytes."""
    lines = [f"# {comment}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    return ("\n".join(lines) + "\n").encode("ascii")


def default_cache() -> Path:
    """``$CURATE_CACHE/procedural``, else ``$XDG_CACHE_HOME/curate/procedural``, else
    ``~/.cache/curate/procedural`` (the same roots as the archive extraction cache)."""
    if os.environ.get("CURATE_CACHE"):
        return Path(os.environ["CURATE_CACHE"]).expanduser() / "procedural"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "curate" / "procedural"


def _write_if_changed(path: Path, data: bytes) -> None:
    # A link in the folder is replaced, never read or written through: it may lead anywhere.
    if path.is_file() and not path.is_symlink() and path.read_bytes() == data:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


@register
class ProceduralIngestor(Ingestor):
    """Seeded challenge shapes, generated into a cache folder on scan."""

    NAME = "procedural"
    VERSION = GENERATOR_VERSION
    LICENSE = "CC0-1.0 (generated by curate)"
    UNITS = "m"
    LAYOUT = "<root>/<shape>_<NNN>.obj, generated (root default: ~/.cache/curate/procedural/<params hash>)"
    HOMEPAGE = ""
    OPTIONS = {
        "count": "number of shapes (default 14: two of each shape)",
        "shapes": f"shape names to cycle through (default all: {', '.join(SHAPES)})",
        "seed": "seed of the shape parameters (default 0)",
    }

    def params(self) -> dict[str, Any]:
        """The options with their defaults filled in (recorded in every record's metadata)."""
        count = int(self.options.get("count", 2 * len(SHAPES)))
        shapes = list(self.options.get("shapes", SHAPES))
        seed = int(self.options.get("seed", 0))
        if count < 0:
            raise LayoutError(f"procedural: count must be >= 0, got {count}")
        bad = [s for s in shapes if s not in SHAPES]
        if bad or not shapes:
            raise LayoutError(f"procedural: unknown shape(s) {', '.join(bad) or '(none given)'}; known: {', '.join(SHAPES)}")
        return {"count": count, "shapes": shapes, "seed": seed, "version": GENERATOR_VERSION}

    def folder(self) -> Path:
        """Where the OBJs go: the source path, or the cache folder named by the params hash."""
        if self.root is not None:
            return self.root
        key = hashlib.sha256(json.dumps(self.params(), sort_keys=True).encode()).hexdigest()[:16]
        return default_cache() / key

    def allowed_roots(self) -> list[Path]:
        return [self.folder().resolve()]

    def scan(self) -> Iterator[SourceRecord]:
        p = self.params()
        folder = self.folder()
        if folder.exists() and not folder.is_dir():
            raise LayoutError(f"procedural: {folder} exists and is not a directory")
        per_shape: dict[str, int] = {}
        for i in range(p["count"]):
            shape = p["shapes"][i % len(p["shapes"])]
            n = per_shape.get(shape, 0)
            per_shape[shape] = n + 1
            verts, faces, params = make_shape(shape, rng_for(p["seed"], "procedural", shape, str(n)))
            local = f"{shape}_{n:03d}"
            path = folder / f"{local}.obj"
            _write_if_changed(path, obj_bytes(verts, faces, f"curate procedural {local} seed {p['seed']}"))
            yield SourceRecord(
                id=f"procedural/{local}",
                name=local,
                dataset=self.NAME,
                path=path.resolve(),
                units="m",
                up_axis="z",
                license=self.LICENSE,
                category=shape,
                metadata={"shape": shape, "index": n, "seed": p["seed"], "generator_version": GENERATOR_VERSION,
                          "params": params},
                rel_path=f"{local}.obj",
            )
