"""``curate export mjcf``: a manifest's objects and the grippers as MuJoCo files.

The MJCF text itself comes from the scene writer both this exporter and the MuJoCo engine
call (``curate.sim.mjcf``), so what users load is what the bench simulates; its conventions
(frames, collision groups, the friction mapping) are documented there and in docs/sim2sim.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.sim.mjcf import (
    ContactSettings,
    gripper_actuators_xml,
    gripper_body_xml,
    gripper_mjcf,
    object_assets_xml,
    object_body_xml,
    safe_name,
)

GRID_SPACING_M = 0.1
"""Distance between neighbouring objects in ``objects.xml`` (every object fits 5.5 cm)."""
SCENE_GAP_M = 0.03
"""Free space between neighbouring objects' footprints (and the gripper's) in ``scene.xml``."""
SCENE_FILE = "scene.xml"


@dataclass
class ExportResult:
    """What :func:`export_manifest` wrote."""

    out_dir: Path
    """The folder named by ``--out``."""
    objects: list[dict[str, Any]]
    """Per object: ``id``, ``name`` (body), ``file`` (its MJCF, relative to ``out_dir``)."""
    grippers: list[str]
    """Gripper MJCF files, relative to ``out_dir``."""
    fingers: list[str] = field(default_factory=list)
    """Imprint finger scenes (``<name>-fingers.xml``, relative to ``out_dir``), one per object
    whose pair (yaw 0, clearance 1 mm) is in the store."""
    scene: str = SCENE_FILE
    """The scene that stands up (floor, lights, the pin gripper, every object at rest),
    relative to ``out_dir``."""


@dataclass
class _Object:
    """One exported object: what both ``objects.xml`` and ``scene.xml`` place."""

    name: str
    entry: dict[str, Any]
    assets: str
    hulls: list[Path]
    """The copied hull files in ``out_dir``."""
    visual: bool
    pos: np.ndarray
    quat: list[float]


def _object_files(entry: dict[str, Any], manifest_path: Path) -> tuple[Path | None, list[Path]]:
    from curate.manifest import resolve_path

    where = f"{manifest_path}: object {entry.get('id')}"
    hulls = [Path(resolve_path(manifest_path, f)) for f in entry.get("collision") or []]
    if not hulls:
        raise CurateError(f"{where} lists no collision hulls")
    for h in hulls:
        if not h.is_file():
            raise CurateError(f"{where}: collision hull {h} not found")
    visual = Path(resolve_path(manifest_path, entry["visual"])) if entry.get("visual") else None
    if visual is not None and not visual.is_file():
        raise CurateError(f"{where}: visual mesh {visual} not found")
    return visual, hulls


def _copy_meshes(prefix: str, visual: Path | None, hulls: list[Path], out_dir: Path) -> tuple[str | None, list[str]]:
    """Copy the meshes into ``out_dir/meshes/<prefix>/``; return their paths relative to ``out_dir``."""
    import shutil

    d = out_dir / "meshes" / prefix
    d.mkdir(parents=True, exist_ok=True)
    rel = []
    for i, h in enumerate(hulls):
        shutil.copyfile(h, d / f"hull_{i:03d}.obj")
        rel.append(f"meshes/{prefix}/hull_{i:03d}.obj")
    vis = None
    if visual is not None:
        shutil.copyfile(visual, d / f"visual{visual.suffix.lower()}")
        vis = f"meshes/{prefix}/visual{visual.suffix.lower()}"
    return vis, rel


def _resting(entry: dict[str, Any]) -> tuple[np.ndarray, list[float]]:
    rp = entry.get("resting_pose") or {}
    return (np.asarray(rp.get("position", [0.0, 0.0, 0.0]), dtype=np.float64),
            list(rp.get("quaternion", [0.0, 0.0, 0.0, 1.0])))


def _model(name: str, assets: str, bodies: str) -> str:
    return (f'<mujoco model="{name}">\n  <compiler angle="radian" autolimits="true"/>\n'
            f"  <asset>\n{assets}  </asset>\n  <worldbody>\n{bodies}  </worldbody>\n</mujoco>\n")


def _include_comment(name: str) -> str:
    """The comment at the top of an object's file: how to put it into a scene."""
    return (f"<!-- One curated object: the free body \"{name}\", its frame at its resting pose over\n"
            "     the origin. It loads on its own (mujoco.MjModel.from_xml_path), but nothing holds\n"
            "     it up: for a floor, lights and the gripper, see scene.xml in this folder. To put it\n"
            "     into a scene of your own, save the scene in this folder (mesh paths are relative\n"
            "     to it) and write, as a direct child of <mujoco>:\n"
            f'       <include file="{name}.xml"/>\n'
            "     with a floor whose top is at z = 0. Include it once: it keeps its name and pose\n"
            "     (objects.xml holds every object, apart on a grid). -->\n")


def _export_object(entry: dict[str, Any], manifest: Path, out: Path, contact: ContactSettings) -> _Object:
    """Copy one object's meshes and write ``<name>.xml``."""
    name = safe_name(entry["id"])
    visual, hulls = _object_files(entry, manifest)
    vis, rel = _copy_meshes(name, visual, hulls, out)
    pos, quat = _resting(entry)
    obj = _Object(name=name, entry=entry, assets=object_assets_xml(name, rel, vis),
                  hulls=[out / r for r in rel], visual=vis is not None, pos=pos, quat=quat)
    body = object_body_xml(name, entry, len(rel), pos, quat, contact, visual=obj.visual)
    (out / f"{name}.xml").write_text(_include_comment(name) + _model(name, obj.assets, body))
    return obj


def export_manifest(manifest: str | Path, out_dir: str | Path, contact: ContactSettings | None = None,
                    split: str = "all") -> ExportResult:
    """Write every object of ``manifest`` (in ``split``) and the bench's grippers as MJCF.

    Layout of ``out_dir``:

    - ``<name>.xml``: one object, its frame at its resting pose over the origin (a free body
      named ``<name>``, ``name`` = the id with ``/`` and other symbols made ``_``), with a
      comment on how to include it in a scene;
    - ``objects.xml``: every object, on a grid ``GRID_SPACING_M`` apart, to ``<include>``;
    - ``scene.xml``: a scene that stands up: a floor, lights, the pin gripper (4x4) and every
      object at its resting pose, apart on a grid, with the bench's MuJoCo settings
      (:func:`_scene_xml`);
    - ``meshes/<name>/``: ``visual.*`` and ``hull_NNN.obj`` (the manifest's verified hulls);
    - ``grippers/pin3x3.xml``, ``pin4x4.xml``, ``pin5x5.xml``, ``wsg50.xml``: the grippers at
      the bench's drive forces (0.5 N per pin, 8 N per jaw);
    - ``index.json``: what was written, per object.

    Mesh paths are relative to ``out_dir``, so a scene saved in ``out_dir`` can include these.
    """
    import json

    from curate.manifest import load_manifest
    from curate.sim.env import select_objects

    manifest = Path(manifest).resolve()
    if not manifest.is_file():
        raise CurateError(f"{manifest}: no such manifest")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    contact = contact or ContactSettings()
    doc = load_manifest(manifest)
    objects: list[_Object] = []
    for entry in select_objects(doc, split, str(manifest)):
        if safe_name(entry["id"]) in {o.name for o in objects}:
            raise CurateError(f"{manifest}: two objects map to the MJCF name {safe_name(entry['id'])!r}")
        objects.append(_export_object(entry, manifest, out, contact))
    written = _write_objects_xml(doc.get("name", "objects"), objects, contact, out)
    (out / SCENE_FILE).write_text(_scene_xml(doc.get("name", "objects"), objects, contact))
    grippers = _write_grippers(out)
    fingers = []
    for o, row in zip(objects, written):
        f = _export_fingers(o, manifest, doc, out, contact)
        if f is not None:
            row["fingers"] = f
            fingers.append(f)
    index = {"manifest": str(manifest), "manifest_name": doc.get("name"), "split": split,
             "contact": {"sliding": contact.sliding, "torsional": contact.torsional,
                         "rolling": contact.rolling, "condim": contact.condim},
             "objects": written, "grippers": grippers, "scene": SCENE_FILE}
    (out / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True))
    return ExportResult(out_dir=out, objects=written, grippers=grippers, fingers=fingers)


def _export_fingers(o: _Object, manifest: Path, doc: dict[str, Any], out: Path, contact: ContactSettings) -> str | None:
    """``<name>-fingers.xml`` when the object's imprint pair (the default design) is in the
    store: a floor, the object where the bench puts it at the design yaw, and the WSG50 with
    the pair's fingers at its start pose and 8 N per jaw (the fingers' meshes copied to
    ``meshes/<name>/fingers/``). None when the object has no pair."""
    import dataclasses
    import shutil

    from curate.sim.env import EnvConfig
    from curate.sim.fingers.imprint import FingerConfig, design_object_pose, find_pair, store_for
    from curate.sim.mjcf import gripper_assets_xml

    design = FingerConfig()
    pair = find_pair(o.entry, manifest, design, store_for(manifest, doc))
    if pair is None or pair.status != "ok":
        return None
    d = out / "meshes" / o.name / "fingers"
    d.mkdir(parents=True, exist_ok=True)
    jaws = []
    for visual, hulls in pair.finger_meshes():
        rel = []
        for h in (visual, *hulls):
            shutil.copyfile(h, d / Path(h).name)
            rel.append(f"meshes/{o.name}/fingers/{Path(h).name}")
        jaws.append((rel[0], tuple(rel[1:])))
    cfg = EnvConfig(gripper="wsg50")
    spec = dataclasses.replace(cfg.gripper_spec(), finger_meshes=tuple(jaws))
    pos, quat = design_object_pose(o.entry, manifest, design)
    body = object_body_xml(o.name, o.entry, len(o.hulls), pos, quat, contact, visual=o.visual)
    name = f"{o.name}-fingers"
    text = (f"<!-- The imprint fingers of {o.entry['id']} ({design.label()}): the WSG50 with the pair in\n"
            "     place of its flat pads, open, over the object where the bench puts it. Close the jaws\n"
            "     (actuators jaw_0, jaw_1 to 0.055) and the fingers meet the object. -->\n"
            f'<mujoco model="{name}">\n  <compiler angle="radian" autolimits="true"/>\n'
            f"  <asset>\n{o.assets}{gripper_assets_xml(spec)}  </asset>\n  <worldbody>\n"
            '    <geom name="floor" type="plane" size="0.5 0.5 0.05"/>\n'
            + body + gripper_body_xml(spec, (0.0, 0.0, spec.center_height_m))
            + "  </worldbody>\n  <actuator>\n" + gripper_actuators_xml(spec, cfg.drive_force())
            + "  </actuator>\n</mujoco>\n")
    (out / f"{name}.xml").write_text(text)
    return f"{name}.xml"


def _write_objects_xml(model: str, objects: list[_Object], contact: ContactSettings, out: Path) -> list[dict[str, Any]]:
    """``objects.xml`` (every object on a ``GRID_SPACING_M`` grid); returns the index rows."""
    side = max(1, int(np.ceil(np.sqrt(len(objects)))))
    bodies, written = [], []
    for k, o in enumerate(objects):
        cell = np.array([(k % side) * GRID_SPACING_M, (k // side) * GRID_SPACING_M, 0.0])
        bodies.append(object_body_xml(o.name, o.entry, len(o.hulls), o.pos + cell, o.quat, contact, visual=o.visual))
        written.append({"id": o.entry["id"], "name": o.name, "file": f"{o.name}.xml", "hulls": len(o.hulls),
                        "mass_kg": o.entry["mass_kg"], "grid_position": cell.tolist()})
    (out / "objects.xml").write_text(_model(model, "".join(o.assets for o in objects), "".join(bodies)))
    return written


def _write_grippers(out: Path) -> list[str]:
    from curate.sim.env import EnvConfig

    grippers = []
    (out / "grippers").mkdir(exist_ok=True)
    for cfg in (EnvConfig(grid=3), EnvConfig(grid=4), EnvConfig(grid=5), EnvConfig(gripper="wsg50")):
        spec = cfg.gripper_spec()
        rel_g = f"grippers/{spec.name()}.xml"
        (out / rel_g).write_text(gripper_mjcf(spec))
        grippers.append(rel_g)
    return grippers


# --------------------------------------------------------------------------- scene.xml
def _quat_matrix(q_xyzw: Any) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion given xyzw."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _obj_vertices(path: Path) -> np.ndarray:
    """(n, 3) vertices of an OBJ file (its ``v`` lines)."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        rows = [line.split()[1:4] for line in fh if line.startswith("v ")]
    if not rows:
        raise CurateError(f"{path}: no vertices")
    return np.asarray(rows, dtype=np.float64)


def _footprint(o: _Object) -> tuple[np.ndarray, np.ndarray]:
    """The xy box (lo, hi) of the object's hulls at its resting pose, in the world."""
    pts = np.concatenate([_obj_vertices(h) for h in o.hulls]) @ _quat_matrix(o.quat).T + o.pos
    return pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)


def _scene_positions(objects: list[_Object]) -> tuple[list[np.ndarray], float, int]:
    """Each object's frame position in ``scene.xml``: its resting pose, shifted in xy so its
    footprint is centred on a grid cell; cells are the widest footprint plus ``SCENE_GAP_M``
    apart, so no two objects touch. Also returns the cell size and the grid's side."""
    boxes = [_footprint(o) for o in objects]
    cell = max([float((hi - lo).max()) for lo, hi in boxes] or [0.0]) + SCENE_GAP_M
    side = max(1, int(np.ceil(np.sqrt(len(objects)))))
    out = []
    for k, (o, (lo, hi)) in enumerate(zip(objects, boxes)):
        centre = np.array([(k % side) * cell, (k // side) * cell])
        pos = o.pos.copy()
        pos[:2] += centre - (lo + hi) / 2
        out.append(pos)
    return out, cell, side


def _scene_xml(model: str, objects: list[_Object], contact: ContactSettings) -> str:
    """``scene.xml``: what the bench simulates, standing up.

    - The bench's MuJoCo settings: ``MujocoConfig``'s ``<option>`` (integrator, solver, cone,
      impratio, iterations) at ``MUJOCO_HZ``, and its ``solref``/``solimp`` on the objects'
      hulls.
    - A floor (z = 0) that collides with everything. The hulls' ``priority`` 1 makes each
      object-floor contact use the object's friction, condim, solref and solimp: the bench's
      explicit ground pairs (object friction x ground's 1.0) give the same numbers.
    - Two lights and the pin gripper (4x4, 0.5 N per pin) at its start height, in front of
      the grid (y < 0), with its actuators; every object at its resting pose, centred on a
      cell of a grid whose cells are the widest footprint plus ``SCENE_GAP_M``.
    """
    from curate.sim.engines.mujoco import MujocoConfig
    from curate.sim.env import MUJOCO_HZ, EnvConfig

    cfg = MujocoConfig(condim=contact.condim)
    spec = EnvConfig().gripper_spec()
    positions, cell, side = _scene_positions(objects)
    bodies = "".join(object_body_xml(o.name, o.entry, len(o.hulls), p, o.quat, contact, visual=o.visual,
                                     contact_params=cfg.contact_params()) for o, p in zip(objects, positions))
    # The gripper's plates reach travel + plate thickness to either side of its axis (y).
    reach = spec.travel_m + spec.plate_thickness_m
    grip = ((side - 1) * cell / 2, -(cell / 2 + SCENE_GAP_M + reach), spec.center_height_m)
    return (
        f'<mujoco model="{model}-scene">\n'
        '  <compiler angle="radian" autolimits="true"/>\n'
        + cfg.option_xml(1.0 / MUJOCO_HZ)
        + '  <visual><headlight ambient="0.3 0.3 0.3"/></visual>\n'
        "  <asset>\n"
        '    <texture name="floor" type="2d" builtin="checker" rgb1="0.75 0.75 0.75" rgb2="0.6 0.6 0.6" '
        'width="256" height="256"/>\n'
        '    <material name="floor" texture="floor" texrepeat="20 20"/>\n'
        + "".join(o.assets for o in objects) + "  </asset>\n"
        "  <worldbody>\n"
        + _stage_xml((side - 1) * cell / 2, side * cell / 2 + 0.5)
        + bodies + gripper_body_xml(spec, grip)
        + "  </worldbody>\n  <actuator>\n"
        + gripper_actuators_xml(spec, spec.pin_force_n, cfg.drive_stiffness_m, cfg.lift_kp)
        + "  </actuator>\n</mujoco>\n")


def _stage_xml(centre: float, half: float) -> str:
    """The lights and the floor of ``scene.xml``, over the grid centred at (centre, centre);
    the floor reaches ``half`` from it (for the view: a plane collides everywhere)."""
    c = f"{centre:.6g}"
    return (f'    <light name="sun" directional="true" pos="{c} {c} 3" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>\n'
            f'    <light name="key" pos="{centre - 0.5:.6g} {centre - 1.0:.6g} 1.5" dir="0.3 0.6 -0.75" '
            'diffuse="0.4 0.4 0.4"/>\n'
            f'    <geom name="floor" type="plane" pos="{c} {c} 0" size="{half:.6g} {half:.6g} 0.05" '
            'material="floor"/>\n')
