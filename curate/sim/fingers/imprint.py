"""One object's imprint finger pair: the design, the boolean, the collision hulls, the store.

The design (docs/fingers.md, with the reasons):

1. The object is placed as the bench places it for the WSG50: its resting pose from the
   manifest, turned by the design yaw, centred on the grasp axis
   (:func:`curate.sim.scene.object_start_pose`, the env's own call), and the gripper at its
   start pose (palm frame at ``GripperSpec.center_height_m``).
2. Each jaw's block is the flat WSG50 jaw (:func:`curate.sim.gripper.jaw_box`: 30 mm along x,
   23 mm along y, the closing axis, 73 mm along z) in that jaw's link frame. It closes along y
   to the design opening: its face ``clearance + FACE_GAP_MM`` from the centre plane, or
   farther where the cavity would otherwise leave less than ``BACK_WALL_MM`` of block behind
   it (so a long object does not cut through the back). At the design pose every point of the
   finger is at least the clearance from the object.
3. The cavity is the object, as the bench collides with it (the union of its collision hulls),
   grown by the clearance and swept along the closing axis from the open jaw to the design
   pose: the Minkowski sum of each convex hull with a polytope circumscribing the ball of
   radius ``clearance`` and with the closing segment, which is the convex hull of the sums of
   their vertices (exact for convex parts; the union of the parts' sums is the sum of the
   union). The sweep fills undercuts a jaw could not slide past on its way in; the
   circumscribing polytope makes the growth at least the clearance everywhere (at most 5%
   more at its corners).
4. ``finger = block - cavity`` with manifold3d (``trimesh.boolean.difference(...,
   engine="manifold")``). A boolean that fails, an empty result, or a finger in more than one
   piece (pieces under ``DUST_M3`` are numerical dust and dropped) is a rejection with its
   reason.
5. Each finger is decomposed with the build's collision stage
   (:func:`curate.mesh.decompose.decompose` with a ``DecomposeConfig``, the recipe defaults unless
   given) and its hulls clipped to the block (:func:`curate.build.pipeline.clip_hulls_to_bounds`);
   its CoACD error and the clearance its visual mesh and its hulls really leave are recorded.

The pair lives in ``<store>/fingers/<key[:2]>/<key>/`` of the manifest's store, with a
``result.json`` as objects have: the key hashes the object's key, the block, the design, the
decomposition settings, :data:`FINGER_VERSION` and the tool versions, so a warm rebuild reads
every pair back and recomputes nothing. Rejections are stored too (they are deterministic).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from curate.build.store import Store, default_store, sha256_file, tool_versions
from curate.config import DecomposeConfig
from curate.errors import CurateError
from curate.sim.gripper import GripperSpec, jaw_box

FINGER_VERSION = "2"
"""Bumped when the design or the files written change (part of every key). 2: a cavity part
whose qhull hull is not a closed volume is taken from manifold3d's hull instead."""
FACE_GAP_MM = 2.0
"""Each face stops ``clearance + FACE_GAP_MM`` from the centre plane at the design pose: after
the jaws close the clearance onto the object, the faces are still 2 x this apart, so the jaws
squeeze the object, not each other."""
BACK_WALL_MM = 2.0
"""Block left behind the deepest point of the cavity at least (the face stops farther out for
objects long along the closing axis)."""
DUST_M3 = 1e-9
"""Pieces of a boolean's result under this volume (1 mm^3) are numerical dust, dropped."""
PAIR_JAW_FORCE_N = 8.0
"""Jaw force written into the pair's own URDF (the WSG50 bench's, ``wsg50`` / ``imprint``)."""
RESULT = "result.json"


@dataclass
class FingerConfig:
    """The design of one imprint finger pair (``curate fingers imprint``)."""

    yaw_deg: float = 0.0
    """Object yaw about the vertical the fingers are designed at, degrees (the bench's yaw: the
    object's resting pose turned by this before it is centred between the jaws)."""
    clearance_mm: float = 1.0
    """Clearance the fingers leave around the object at the design pose, mm: the object grown
    by this much is cut out of the blocks, which close until they are this far from it."""

    def validate(self) -> None:
        if not (math.isfinite(self.yaw_deg) and math.isfinite(self.clearance_mm)):
            raise CurateError("the finger design's yaw and clearance must be finite")
        if not 0.0 < self.clearance_mm <= 10.0:
            raise CurateError(f"clearance must be in (0, 10] mm, not {self.clearance_mm}")

    def label(self) -> str:
        return f"yaw {self.yaw_deg:g} deg, clearance {self.clearance_mm:g} mm"


def bench_spec() -> GripperSpec:
    """The WSG50 as the bench builds it by default (its jaw geometry and start height)."""
    return GripperSpec(kind="wsg50", pin_force_n=PAIR_JAW_FORCE_N)


def design_params(cfg: FingerConfig, spec: GripperSpec | None = None) -> dict[str, Any]:
    """Everything of the design that shapes a pair (part of its key and of its result)."""
    spec = spec or bench_spec()
    return {
        "yaw_deg": float(cfg.yaw_deg), "clearance_mm": float(cfg.clearance_mm),
        "face_gap_mm": FACE_GAP_MM, "back_wall_mm": BACK_WALL_MM,
        "block_m": [spec.jaw_width_m, spec.jaw_thickness_m, spec.jaw_height_m],
        "travel_m": spec.travel_m, "finger_area_m": spec.finger_area_m,
        "ground_clearance_m": spec.ground_clearance_m,
    }


def finger_key(entry: dict[str, Any], cfg: FingerConfig, dcfg: DecomposeConfig | None = None) -> str:
    """The store key of ``entry``'s pair: sha256 over the object's key, the design (block,
    clearance, yaw), the decomposition settings, the finger version and the tool versions."""
    if not entry.get("key"):
        raise CurateError(f"object {entry.get('id')}: the manifest entry has no store key")
    doc = {"object_key": entry["key"], "design": design_params(cfg),
           "decompose": asdict(dcfg or DecomposeConfig()), "finger_version": FINGER_VERSION,
           "tools": tool_versions()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class FingerStore(Store):
    """The manifest's store, its ``fingers/`` side: the same atomic commits and locks as
    objects, a result used only when every file it lists matches its sha256."""

    def object_dir(self, key: str) -> Path:
        return self.root / "fingers" / key[:2] / key

    @staticmethod
    def _read(odir: Path) -> dict[str, Any] | None:
        doc = Store._read(odir)
        if doc is None or doc.get("status") != "ok":
            return doc
        files = (doc.get("entry") or {}).get("files") or {}
        for name, want in files.items():
            try:
                if sha256_file(odir / name) != want:
                    return None
            except OSError:
                return None
        return doc if files else None


def store_for(manifest_path: Path, doc: dict[str, Any] | None = None) -> FingerStore:
    """The finger store of a manifest: the store its objects live in (``store``), else the
    default store."""
    if doc is None:
        from curate.manifest import load_manifest

        doc = load_manifest(manifest_path)
    root = doc.get("store")
    if root:
        r = Path(root)
        return FingerStore(r if r.is_absolute() else Path(manifest_path).resolve().parent / r)
    return FingerStore(default_store())


@dataclass
class PairResult:
    """What :func:`imprint_pair` did for one object."""

    object_id: str
    key: str
    status: str
    """``"ok"`` or ``"rejected"``."""
    reason: str = ""
    """Why it was rejected."""
    folder: Path | None = None
    """The pair's store folder (ok only)."""
    doc: dict[str, Any] = field(default_factory=dict)
    """The stored ``result.json``."""
    cached: bool = False
    """Read back from the store (nothing recomputed)."""

    def finger_meshes(self) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """``GripperSpec.finger_meshes``: absolute paths of each jaw's visual and hulls."""
        if self.status != "ok" or self.folder is None:
            raise CurateError(f"object {self.object_id}: its imprint fingers were rejected ({self.reason})")
        return tuple((str(self.folder / j["visual"]), tuple(str(self.folder / h) for h in j["collision"]))
                     for j in self.doc["entry"]["jaws"])


# --------------------------------------------------------------------------- geometry
def design_object_pose(entry: dict[str, Any], manifest_path: Path, cfg: FingerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where the bench's reset puts the object at the design yaw: the URDF link frame's world
    position (3,) and quaternion (4,) xyzw (:func:`curate.sim.scene.object_start_pose` on the
    object's point cloud, over the bench's grasp centre)."""
    from curate.manifest import resolve_path
    from curate.sim.encoder import load_pointcloud
    from curate.sim.scene import PhysicsConfig, object_start_pose

    if not entry.get("pointcloud"):
        raise CurateError(f"object {entry.get('id')}: the manifest entry has no point cloud")
    pts, _ = load_pointcloud(resolve_path(manifest_path, entry["pointcloud"]))
    return object_start_pose(entry, pts, cfg.yaw_deg, PhysicsConfig().grasp_xy)


def object_hulls_at_design(entry: dict[str, Any], manifest_path: Path, cfg: FingerConfig,
                           spec: GripperSpec | None = None) -> list[np.ndarray]:
    """The object's collision hulls' vertices, (n_i, 3) each, in the palm frame at the gripper's
    start pose (world axes, origin on the grasp axis at the palm's height), the object where
    the bench's reset puts it at ``cfg.yaw_deg``."""
    import trimesh

    from curate.bullet import import_pybullet
    from curate.manifest import resolve_path
    from curate.sim.scene import PhysicsConfig

    spec = spec or bench_spec()
    where = f"object {entry.get('id')}"
    if not entry.get("collision"):
        raise CurateError(f"{where}: the manifest entry lists no collision hulls")
    pos, quat = design_object_pose(entry, manifest_path, cfg)
    grasp = PhysicsConfig().grasp_xy
    p = import_pybullet()
    rot = np.asarray(p.getMatrixFromQuaternion(quat.tolist()), dtype=np.float64).reshape(3, 3)
    palm = np.array([grasp[0], grasp[1], spec.center_height_m])
    out = []
    for f in entry["collision"]:
        path = resolve_path(manifest_path, f)
        try:
            m = trimesh.load(path, force="mesh", process=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file is this object's problem
            raise CurateError(f"{where}: collision hull {path} unreadable ({e})") from e
        v = np.asarray(m.vertices, dtype=np.float64)
        if len(v) < 4 or not np.isfinite(v).all():
            raise CurateError(f"{where}: collision hull {path} has no usable vertices")
        out.append(v @ rot.T + pos - palm)
    return out


def ball_polytope(radius: float) -> np.ndarray:
    """Vertices of an icosphere (42) scaled so that its faces are at least ``radius`` from
    the centre: it contains the ball, so a Minkowski sum with it grows a shape by at least
    ``radius`` everywhere."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    d = np.abs(np.einsum("ij,ij->i", ico.face_normals, ico.vertices[ico.faces[:, 0]]))
    return np.asarray(ico.vertices) * (radius / float(d.min()))


def face_offset(hulls_palm: list[np.ndarray], jaw: int, clearance_m: float, spec: GripperSpec) -> float:
    """How far from the centre plane jaw ``jaw``'s face stops at the design pose, metres."""
    s = 1.0 if jaw == 0 else -1.0
    reach = max(float((s * h[:, 1]).max()) for h in hulls_palm)
    return max(clearance_m + FACE_GAP_MM / 1000, reach + clearance_m + BACK_WALL_MM / 1000 - spec.jaw_thickness_m)


def cavity_parts(hulls_palm: list[np.ndarray], jaw: int, offset_m: float, clearance_m: float,
                 spec: GripperSpec) -> list[Any]:
    """The cavity of jaw ``jaw`` in its link frame at the design pose: per object hull that
    reaches the block, the convex hull of (hull + ball polytope + closing segment)."""

    s = 1.0 if jaw == 0 else -1.0
    origin = np.array([0.0, s * offset_m, 0.0])
    centre, size = jaw_box(spec, jaw)
    lo, hi = centre - size / 2, centre + size / 2
    ball = ball_polytope(clearance_m)
    sweep = np.array([0.0, -s * (spec.travel_m - offset_m), 0.0])
    parts = []
    for h in hulls_palm:
        v = h - origin
        grown = (v[:, None, :] + ball[None, :, :]).reshape(-1, 3)
        pts = np.concatenate([grown, grown + sweep])
        if (pts.max(axis=0) <= lo).any() or (pts.min(axis=0) >= hi).any():
            continue  # does not reach this block
        parts.append(convex_volume(pts))
    return parts


def convex_volume(pts: np.ndarray) -> Any:
    """The convex hull of ``pts`` (n, 3) as a closed trimesh volume.

    qhull through trimesh, which on some grown hulls (hundreds of nearly coincident points,
    e.g. ``pybullet/random_088``) returns a surface that is not closed, and manifold3d's
    boolean then refuses it ("Not all meshes are volumes"); manifold3d's own hull of the same
    points is closed, and is taken in that case."""
    import manifold3d
    import trimesh

    hull = trimesh.convex.convex_hull(pts)
    if hull.is_volume:
        return hull
    m = manifold3d.Manifold.hull_points(np.ascontiguousarray(pts, dtype=np.float64)).to_mesh()
    out = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts))
    if not out.is_volume:
        raise CurateError("a grown object hull is not a closed volume under qhull or manifold3d")
    return out


def carve(jaw: int, parts: list[Any], spec: GripperSpec) -> Any:
    """``block - union(parts)`` with manifold3d, as one watertight piece.

    Raises: CurateError with the reason when the boolean fails, nothing is left, or the finger
    falls apart into several pieces."""
    import trimesh

    centre, size = jaw_box(spec, jaw)
    block = trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(centre))
    if not parts:
        return block
    try:
        out = trimesh.boolean.difference([block, *parts], engine="manifold")
    except Exception as e:  # noqa: BLE001 - the boolean library's own errors vary
        raise CurateError(f"jaw {jaw}: the boolean failed ({type(e).__name__}: {e})") from e
    if out is None or out.is_empty or len(out.faces) == 0:
        raise CurateError(f"jaw {jaw}: nothing is left of the block (the object fills it)")
    pieces = [m for m in out.split(only_watertight=False) if abs(m.volume) > DUST_M3]
    if not pieces:
        raise CurateError(f"jaw {jaw}: nothing is left of the block but dust")
    if len(pieces) > 1:
        vols = ", ".join(f"{abs(m.volume) * 1e9:.0f}" for m in sorted(pieces, key=lambda m: -abs(m.volume)))
        raise CurateError(f"jaw {jaw}: the finger falls apart into {len(pieces)} pieces ({vols} mm^3)")
    finger = pieces[0]
    if not finger.is_watertight or finger.volume <= 0:
        raise CurateError(f"jaw {jaw}: the boolean's result is not a watertight solid")
    return finger


def measured_clearance(object_parts: list[np.ndarray], finger: Any, hulls: list[Any], seed: int,
                       samples: int = 3000) -> dict[str, float]:
    """The smallest distance from the object (points on its hulls' surfaces, and their
    vertices) to the finger's visual mesh and to its collision hulls, mm; negative where the
    object is inside. The design promises at least the clearance for the visual mesh; the
    hulls' CoACD overshoot eats into it."""
    import open3d as o3d
    import trimesh

    rng = np.random.default_rng(seed)
    pts = []
    meshes = [trimesh.convex.convex_hull(v) for v in object_parts]
    area = np.array([m.area for m in meshes])
    for m, k in zip(meshes, np.maximum(8, (samples * area / area.sum()).astype(int))):
        pts.append(np.asarray(trimesh.sample.sample_surface(m, int(k), seed=rng)[0]))
        pts.append(np.asarray(m.vertices))
    q = np.concatenate(pts).astype(np.float32)

    def signed(mesh: Any) -> np.ndarray:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        return scene.compute_signed_distance(o3d.core.Tensor(q)).numpy().astype(np.float64)

    visual = float(signed(finger).min()) * 1000
    coll = min(float(signed(h).min()) for h in hulls) * 1000
    return {"visual_mm": round(visual, 4), "collision_mm": round(coll, 4), "points": int(len(q))}


# --------------------------------------------------------------------------- one pair
def _finger_files(odir: Path, jaw: int, finger: Any, hulls: list[Any]) -> tuple[str, list[str]]:
    from curate.mesh.urdf import write_obj

    visual = f"finger_{jaw}.obj"
    write_obj(odir / visual, finger, header=f"imprint finger, jaw {jaw}, link frame, metres")
    names = []
    for i, h in enumerate(hulls):
        n = f"finger_{jaw}_hull_{i:03d}.obj"
        write_obj(odir / n, h)
        names.append(n)
    return visual, names


def _design_one(entry: dict[str, Any], manifest_path: Path, cfg: FingerConfig, dcfg: DecomposeConfig,
                key: str, odir: Path) -> dict[str, Any]:
    """Build both fingers into ``odir``; returns the result's ``entry``. CurateError (or a
    StageError from the decomposition) rejects the object."""
    from curate.build.pipeline import clip_hulls_to_bounds
    from curate.errors import StageError
    from curate.mesh.decompose import decompose
    from curate.seeding import derive_seed
    from curate.sim.gripper import wsg50_urdf

    spec = bench_spec()
    c = cfg.clearance_mm / 1000
    hulls_palm = object_hulls_at_design(entry, manifest_path, cfg, spec)
    jaws = []
    meshes: list[tuple[str, tuple[str, ...]]] = []
    for j in (0, 1):
        g = face_offset(hulls_palm, j, c, spec)
        reach = max(float(((1.0 if j == 0 else -1.0) * h[:, 1]).max()) for h in hulls_palm)
        if reach + c > spec.travel_m:
            raise CurateError(f"jaw {j}: the object reaches {reach * 1000:.1f} mm from the centre plane: it does "
                              f"not fit between the open jaws ({spec.travel_m * 1000:.0f} mm) with the clearance")
        parts = cavity_parts(hulls_palm, j, g, c, spec)
        finger = carve(j, parts, spec)
        try:
            hulls, stats = decompose(finger, dcfg, seed=derive_seed(0, "finger-coacd", key, str(j)),
                                     source_rotation=np.eye(3))
        except StageError as e:
            raise CurateError(f"jaw {j}: the collision decomposition failed ({e})") from e
        hulls, clipped = clip_hulls_to_bounds(hulls, finger.bounds)
        if not hulls:
            raise CurateError(f"jaw {j}: no collision hull left inside the finger's box")
        s = 1.0 if j == 0 else -1.0
        link = [h - np.array([0.0, s * g, 0.0]) for h in hulls_palm]
        clear = measured_clearance(link, finger, hulls, derive_seed(0, "finger-clearance", key, str(j)))
        visual, names = _finger_files(odir, j, finger, hulls)
        meshes.append((visual, tuple(names)))
        block = float(np.prod(jaw_box(spec, j)[1]))
        jaws.append({
            "visual": visual, "collision": names, "face_offset_m": round(g, 9),
            "origin_m": [0.0, s * round(g, 9), spec.center_height_m],
            "volume_m3": float(finger.volume), "block_volume_m3": block,
            "cavity_volume_m3": block - float(finger.volume), "faces": int(len(finger.faces)),
            "flat": not parts,
            "collision_stats": {k: v for k, v in stats.items() if k != "attempts"} | {
                "attempts": len(stats.get("attempts") or []), "clipped": bool(clipped),
                "hull_count": len(hulls)},
            "clearance": clear,
        })
    urdf_spec = GripperSpec(kind="wsg50", pin_force_n=PAIR_JAW_FORCE_N, finger_meshes=tuple(meshes))
    (odir / "pair.urdf").write_text(wsg50_urdf(urdf_spec))
    files = {}
    for jw in jaws:
        for n in [jw["visual"], *jw["collision"]]:
            files[n] = sha256_file(odir / n)
    files["pair.urdf"] = sha256_file(odir / "pair.urdf")
    pos, quat = design_object_pose(entry, manifest_path, cfg)
    return {"jaws": jaws, "pair_urdf": "pair.urdf", "files": files,
            "object_pose": {"position": [float(v) for v in pos], "quaternion": [float(v) for v in quat]}}


def find_pair(entry: dict[str, Any], manifest_path: Path, cfg: FingerConfig | None = None,
              store: FingerStore | None = None, dcfg: DecomposeConfig | None = None) -> PairResult | None:
    """The stored pair of ``entry`` for ``cfg`` (ok or rejected), or None when never built."""
    cfg = cfg or FingerConfig()
    store = store or store_for(Path(manifest_path))
    key = finger_key(entry, cfg, dcfg)
    doc = store.get(key)
    if doc is None:
        return None
    return PairResult(object_id=entry["id"], key=key, status=doc.get("status", "rejected"),
                      reason=doc.get("reason", ""), folder=store.object_dir(key) if doc.get("status") == "ok" else None,
                      doc=doc, cached=True)


def require_pair(entry: dict[str, Any], manifest_path: Path, cfg: FingerConfig | None = None,
                 store: FingerStore | None = None) -> PairResult:
    """:func:`find_pair`, or a CurateError naming the object when its pair was not built or was
    rejected (what the bench raises for ``--policy imprint``)."""
    cfg = cfg or FingerConfig()
    res = find_pair(entry, manifest_path, cfg, store)
    if res is None:
        raise CurateError(
            f"object {entry['id']} has no imprint fingers ({cfg.label()}) in the store of "
            f"{manifest_path}: build them with `curate fingers imprint {manifest_path} --split SPLIT"
            + (f" --yaw-deg {cfg.yaw_deg:g}" if cfg.yaw_deg else "")
            + (f" --clearance-mm {cfg.clearance_mm:g}" if cfg.clearance_mm != 1.0 else "") + "`")
    if res.status != "ok":
        raise CurateError(f"object {entry['id']}: its imprint fingers ({cfg.label()}) were rejected: {res.reason}")
    return res


def imprint_pair(entry: dict[str, Any], manifest_path: Path, cfg: FingerConfig | None = None,
                 store: FingerStore | None = None, dcfg: DecomposeConfig | None = None) -> PairResult:
    """Build (or read back) ``entry``'s pair for ``cfg``: a stored result is returned as it is
    (``cached``), else both fingers are designed, decomposed and committed, or the object's
    rejection is, with its reason."""
    cfg = cfg or FingerConfig()
    cfg.validate()
    dcfg = dcfg or DecomposeConfig()
    manifest_path = Path(manifest_path)
    store = store or store_for(manifest_path)
    key = finger_key(entry, cfg, dcfg)
    hit = find_pair(entry, manifest_path, cfg, store, dcfg)
    if hit is not None:
        return hit
    with store.lock(key):
        hit = find_pair(entry, manifest_path, cfg, store, dcfg)
        if hit is not None:
            return hit
        start = time.perf_counter()
        with store.staging(key) as tmp:
            base = {"object_id": entry["id"], "object_key": entry["key"], "key": key,
                    "design": design_params(cfg), "finger_version": FINGER_VERSION}
            try:
                body = _design_one(entry, manifest_path, cfg, dcfg, key, tmp)
                result = {**base, "status": "ok", "entry": body,
                          "seconds": round(time.perf_counter() - start, 3)}
            except CurateError as e:
                for f in tmp.iterdir():
                    f.unlink()
                result = {**base, "status": "rejected", "reason": str(e)}
            store.commit(key, tmp, result)
    res = find_pair(entry, manifest_path, cfg, store, dcfg)
    if res is None:
        raise CurateError(f"object {entry['id']}: the finger pair just stored cannot be read back from {store.root}")
    res.cached = False
    return res
