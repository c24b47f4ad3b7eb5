"""The manifest: schema, deterministic read/write, verification and summary.

See ``docs/manifest.md`` for every field. Writing is deterministic: keys sorted, floats rounded
to 9 significant digits, objects and rejections sorted by id, so the same build gives the same
bytes however many workers ran it.
"""

from __future__ import annotations

import argparse
import math
import os
from collections import Counter
from pathlib import Path
from typing import Any

from curate.bullet import import_pybullet
from curate.errors import ManifestError

SCHEMA_VERSION = 1
TOP_LEVEL_KEYS = ("schema_version", "name", "recipe_sha256", "seed", "tool_versions", "objects", "rejected")
OBJECT_KEYS = (
    "id", "name", "source", "urdf", "visual", "collision", "pointcloud", "mass_kg", "com", "inertia",
    "extents_m", "scale_factor", "resting_pose", "collision_stats", "descriptors", "flags", "split", "tags",
)


def _round(x: Any) -> Any:
    if isinstance(x, float):
        if not math.isfinite(x):
            raise ManifestError(f"non-finite number {x!r} cannot be written to a manifest")
        r = float(f"{x:.9g}")
        return 0.0 if r == 0 else r
    if isinstance(x, dict):
        return {str(k): _round(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_round(v) for v in x]
    if hasattr(x, "tolist"):  # numpy scalars and arrays
        return _round(x.tolist())
    return x


def dumps(manifest: dict[str, Any]) -> bytes:
    """The canonical bytes of a manifest."""
    import orjson

    m = dict(manifest)
    m["objects"] = sorted(m.get("objects", []), key=lambda o: o["id"])
    m["rejected"] = sorted(m.get("rejected", []), key=lambda r: (r.get("id") or "", r.get("path", "")))
    return orjson.dumps(_round(m), option=orjson.OPT_SORT_KEYS | orjson.OPT_INDENT_2) + b"\n"


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Write atomically (temporary file then rename)."""
    from curate.fileio import atomic_write_bytes

    atomic_write_bytes(Path(path), dumps(manifest))


def load_manifest(path: Path | str) -> dict[str, Any]:
    """Read and check a manifest.

    Raises:
        ManifestError: unreadable, not JSON, or not a manifest of a known schema version.
    """
    import orjson

    p = Path(path)
    try:
        m = orjson.loads(p.read_bytes())
    except OSError as e:
        raise ManifestError(f"{p}: cannot read manifest ({e.strerror})") from e
    except orjson.JSONDecodeError as e:
        raise ManifestError(f"{p}: not JSON ({e})") from e
    if not isinstance(m, dict):
        raise ManifestError(f"{p}: not a manifest (top level is not an object)")
    missing = [k for k in TOP_LEVEL_KEYS if k not in m]
    if missing:
        raise ManifestError(f"{p}: not a manifest, missing {', '.join(missing)}")
    if m["schema_version"] != SCHEMA_VERSION:
        raise ManifestError(f"{p}: schema_version {m['schema_version']} (this curate reads {SCHEMA_VERSION})")
    return m


def relative_or_absolute(path: Path, manifest_path: Path) -> str:
    """How a file path is written into a manifest: relative to the manifest's folder when it lies
    inside that folder's tree, absolute otherwise (so a store in ~/.cache stays valid when the
    manifest is moved within the repo)."""
    base = manifest_path.resolve().parent
    path = path.resolve()
    try:
        return path.relative_to(base).as_posix()
    except ValueError:
        return str(path)


def resolve_path(manifest_path: Path | str, p: str) -> Path:
    """The absolute path of a file named in a manifest."""
    q = Path(p)
    return q if q.is_absolute() else (Path(manifest_path).resolve().parent / q)


def object_files(obj: dict[str, Any]) -> list[tuple[str, str]]:
    """(role, path) of every file an object entry names."""
    out = [("urdf", obj["urdf"]), ("visual", obj["visual"]), ("pointcloud", obj["pointcloud"])]
    out += [(f"collision[{i}]", c) for i, c in enumerate(obj["collision"])]
    return out


def verify_manifest(path: Path | str, load_urdfs: bool = True) -> list[str]:
    """Every problem found: files missing or whose sha256 differs from the recorded one, source
    files changed since the build, URDFs that fail to load in PyBullet or load with the wrong mass.
    An empty list means the manifest is sound."""
    from curate.fileio import sha256_file

    mpath = Path(path)
    m = load_manifest(mpath)
    problems: list[str] = []
    for obj in m["objects"]:
        oid = obj["id"]
        sums = obj.get("checksums", {})
        for role, rel in object_files(obj):
            f = resolve_path(mpath, rel)
            if not f.is_file():
                problems.append(f"{oid}: {role} file missing: {f}")
                continue
            want = sums.get(role)
            if want is None:
                problems.append(f"{oid}: no recorded checksum for {role}")
            elif sha256_file(f) != want:
                problems.append(f"{oid}: {role} changed since the build: {f}")
        src = obj["source"]
        sp = Path(src["path"])
        if not sp.is_file():
            problems.append(f"{oid}: source file missing: {sp}")
        elif sha256_file(sp) != src["sha256"]:
            problems.append(f"{oid}: source changed since the build: {sp}")
        for ref in src.get("files", []):
            rp = Path(ref["path"])
            if not rp.is_file() or sha256_file(rp) != ref["sha256"]:
                problems.append(f"{oid}: referenced source file missing or changed: {rp}")
    if load_urdfs and m["objects"]:
        problems += _check_urdfs(mpath, m["objects"])
    return problems


def _check_urdfs(mpath: Path, objects: list[dict[str, Any]]) -> list[str]:
    from curate.mesh.verify import body_extents

    pb = import_pybullet()
    problems = []
    cid = pb.connect(pb.DIRECT)
    try:
        for obj in objects:
            urdf = resolve_path(mpath, obj["urdf"])
            if not urdf.is_file():
                continue
            try:
                body = pb.loadURDF(str(urdf), flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
            except pb.error as e:
                problems.append(f"{obj['id']}: URDF does not load in PyBullet: {urdf} ({e})")
                continue
            mass = pb.getDynamicsInfo(body, -1, physicsClientId=cid)[0]
            if abs(mass - obj["mass_kg"]) > 1e-6 * max(1.0, obj["mass_kg"]):
                problems.append(f"{obj['id']}: URDF mass {mass} != manifest {obj['mass_kg']}")
            ext = float(body_extents(pb, cid, body).max())
            want = max(obj["extents_m"])
            if abs(ext - want) > 0.01 * want:
                problems.append(f"{obj['id']}: loaded extent {ext:.5f} m is not the manifest's {want:.5f} m (1%)")
            pb.removeBody(body, physicsClientId=cid)
    finally:
        pb.disconnect(cid)
    return problems


def summarize(m: dict[str, Any]) -> dict[str, Any]:
    """Counts by source, split and tag; rejections by stage and reason; descriptor ranges."""
    objs = m["objects"]
    by_source = Counter(o["source"]["dataset"] for o in objs)
    by_split = Counter(str(o.get("split")) for o in objs)
    by_tag = Counter(t for o in objs for t in o.get("tags", []))
    by_flag = Counter(f for o in objs for f in o.get("flags", []))
    rej = Counter(f"{r['stage']}: {_reason_class(r['reason'])}" for r in m["rejected"])
    ranges: dict[str, tuple[float, float, float]] = {}
    keys = sorted({k for o in objs for k, v in o.get("descriptors", {}).items() if _is_num(v)})
    for k in keys:
        vals = [o["descriptors"][k] for o in objs if _is_num(o["descriptors"].get(k))]
        if vals:
            ranges[k] = (min(vals), sum(vals) / len(vals), max(vals))
    hull_counts = [o["collision_stats"].get("hull_count", 0) for o in objs]
    errs = [o["collision_stats"].get("p95_error_mm") for o in objs if _is_num(o["collision_stats"].get("p95_error_mm"))]
    return {
        "name": m["name"],
        "objects": len(objs),
        "rejected": len(m["rejected"]),
        "by_source": dict(sorted(by_source.items())),
        "by_split": dict(sorted(by_split.items())),
        "by_tag": dict(sorted(by_tag.items())),
        "by_flag": dict(sorted(by_flag.items())),
        "rejections": dict(rej.most_common()),
        "descriptor_ranges": ranges,
        "hulls": (min(hull_counts), sum(hull_counts) / len(hull_counts), max(hull_counts)) if hull_counts else None,
        "p95_error_mm": (min(errs), sum(errs) / len(errs), max(errs)) if errs else None,
    }


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _reason_class(reason: str) -> str:
    # Reasons name the file first ("<path>: why"); group by the why.
    return reason.split(": ", 1)[-1] if os.sep in reason.split(": ", 1)[0] else reason


def format_summary(s: dict[str, Any]) -> str:
    """The text ``curate info`` prints."""
    lines = [f"manifest {s['name']}: {s['objects']} objects, {s['rejected']} rejected"]

    def block(title: str, d: dict[str, Any]) -> None:
        if d:
            lines.append(f"{title}:")
            w = max(len(k) for k in d)
            lines.extend(f"  {k:<{w}}  {v}" for k, v in d.items())

    block("by source", s["by_source"])
    block("by split", s["by_split"])
    block("by tag", s["by_tag"])
    block("by flag", s["by_flag"])
    block("rejections", s["rejections"])
    if s["hulls"]:
        lo, mean, hi = s["hulls"]
        lines.append(f"hulls per object: min {lo}  mean {mean:.1f}  max {hi}")
    if s["p95_error_mm"]:
        lo, mean, hi = s["p95_error_mm"]
        lines.append(f"collision p95 error (mm): min {lo:.3f}  mean {mean:.3f}  max {hi:.3f}")
    if s["descriptor_ranges"]:
        lines.append("descriptors (min / mean / max):")
        w = max(len(k) for k in s["descriptor_ranges"])
        for k, (lo, mean, hi) in s["descriptor_ranges"].items():
            lines.append(f"  {k:<{w}}  {lo:.4g} / {mean:.4g} / {hi:.4g}")
    return "\n".join(lines)


# -- commands -------------------------------------------------------------------------------


def configure_verify(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", type=Path, help="manifest JSON")
    p.add_argument("--no-urdf", action="store_true", help="skip loading the URDFs in PyBullet")


def run_verify(args: argparse.Namespace) -> int:
    problems = verify_manifest(args.manifest, load_urdfs=not args.no_urdf)
    m = load_manifest(args.manifest)
    for pr in problems:
        print(pr)
    if problems:
        print(f"verify: {len(problems)} problem(s) in {args.manifest}")
        return 1
    print(f"verify: {args.manifest}: {len(m['objects'])} objects, every file and URDF checks out")
    return 0


def configure_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", type=Path, help="manifest JSON")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run_info(args: argparse.Namespace) -> int:
    s = summarize(load_manifest(args.manifest))
    if args.json:
        import json

        print(json.dumps(s, indent=2, sort_keys=True))
    else:
        print(format_summary(s))
    return 0
