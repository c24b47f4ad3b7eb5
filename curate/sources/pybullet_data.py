"""``pybullet``: the meshes that ship inside the ``pybullet`` wheel (the embedded default).

``random_urdfs/NNN/NNN.obj`` are the 1000 procedurally generated objects used in grasping
research (e.g. by the PyBullet grasping examples); a handful of named meshes (duck, teddy,
bunny, mug, ...) make sense as graspable objects too. Each is drawn by its URDF with a scale
factor, which is recorded as the unit.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

from curate.errors import LayoutError
from curate.sources.base import Ingestor, SourceRecord
from curate.sources.folder import obj_references
from curate.sources.registry import register

# Named meshes that are plausible single graspable objects, with the URDF that scales them.
# Left out on purpose: planes, terrain, robot links, cloth, and jenga (its URDF scales a cube
# per axis, so the OBJ alone is not the object).
NAMED = {
    "duck.obj": "duck_vhacd.urdf",
    "teddy2_VHACD_CHs.obj": "teddy_vhacd.urdf",
    "bunny.obj": None,
    "objects/mug.obj": "objects/mug.urdf",
    "soccerball.obj": "soccerball.urdf",
    "torus/torus_textured.obj": None,
    "lego/lego.obj": "lego/lego.urdf",
    "domino/domino.obj": "domino/domino.urdf",
    "cube.obj": "cube.urdf",
    "sphere_smooth.obj": None,
    "racecar/meshes/cone.obj": None,
}

_SCALE = re.compile(r'<mesh\s+filename="([^"]+)"\s+scale="([^"]+)"')


def default_root() -> Path:
    """The installed ``pybullet_data`` folder."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()).resolve()


def _urdf_scale(urdf: Path, mesh_name: str) -> float | None:
    try:
        text = urdf.read_text(errors="replace")
    except OSError:
        return None
    for fname, scale in _SCALE.findall(text):
        if Path(fname).name == mesh_name:
            parts = [float(x) for x in scale.split()]
            if len(parts) == 3 and max(parts) - min(parts) < 1e-12:
                return parts[0]
    return None


@register
class PybulletDataIngestor(Ingestor):
    """The embedded default: random_urdfs plus named objects from the pybullet wheel."""

    NAME = "pybullet"
    VERSION = "3.2.7"
    LICENSE = "zlib (bullet3 / pybullet_data)"
    UNITS = "URDF scale factor (random_urdfs: 0.015 m per unit)"
    LAYOUT = "<pybullet_data>/random_urdfs/NNN/NNN.obj and named meshes (duck.obj, bunny.obj, objects/mug.obj, ...)"
    HOMEPAGE = "https://github.com/bulletphysics/bullet3/tree/master/examples/pybullet/gym/pybullet_data"
    OPTIONS = {
        "named": "include the named meshes (duck, teddy, bunny, mug, ...); default true",
        "random": "include random_urdfs/NNN/NNN.obj; default true",
    }

    def allowed_roots(self) -> list[Path]:
        return [(self.root or default_root()).resolve()]

    def scan(self) -> Iterator[SourceRecord]:
        root = self.root or default_root()
        rdir = root / "random_urdfs"
        if not rdir.is_dir():
            raise LayoutError(f"pybullet: {root} has no random_urdfs/ folder (expected {self.LAYOUT})")
        if self.options.get("named", True):
            for rel, urdf in NAMED.items():
                p = root / rel
                if not p.is_file():
                    self.skip(p, "not in this pybullet_data release")
                    continue
                scale = _urdf_scale(root / urdf, p.name) if urdf else None
                yield SourceRecord(
                    id=f"pybullet/{Path(rel).stem}",
                    name=Path(rel).stem,
                    dataset="pybullet",
                    path=p,
                    files=tuple(obj_references(p)),
                    units="unknown" if scale is None else "m",
                    scale=scale,
                    license=self.LICENSE,
                    category="named",
                    metadata={"urdf": urdf, "urdf_scale": scale},
                    rel_path=rel,
                )
        if self.options.get("random", True):
            for d in sorted(rdir.iterdir()):
                p = d / f"{d.name}.obj"
                if not p.is_file():
                    continue
                scale = _urdf_scale(d / f"{d.name}.urdf", p.name)
                yield SourceRecord(
                    id=f"pybullet/random_{d.name}",
                    name=f"random_{d.name}",
                    dataset="pybullet",
                    path=p,
                    files=tuple(obj_references(p)),
                    units="m",
                    scale=scale,
                    license=self.LICENSE,
                    category="random_urdfs",
                    metadata={"urdf": f"random_urdfs/{d.name}/{d.name}.urdf", "urdf_scale": scale},
                    rel_path=f"random_urdfs/{d.name}/{d.name}.obj",
                )
