"""``curate gallery MANIFEST --out DIR``: a static HTML page with a thumbnail of every object.

Thumbnails are rendered on the CPU with PyBullet's TinyRenderer in DIRECT mode (no display, no
GPU), from each object's visual mesh at its resting pose, coloured by challenge tag. They are
named by the object's store key, so re-running over a rebuilt manifest renders only what
changed. The page groups objects by split, then tag, shows source, licence and key
descriptors under each picture, and lists the rejected objects with their reasons.

Where ``curate fingers imprint`` has built an object's imprint finger pair (docs/fingers.md), its
card shows the pair beside the object: the two fingers at their design pose, pulled apart along
the closing axis so the cavities show. The pairs are found in the manifest's store by reading
its ``fingers/*/*/result.json`` files (plain data: this layer does not import the bench), the
pair designed at yaw 0 and 1 mm clearance first.
"""

from __future__ import annotations

import argparse
import html
import logging
import math
from pathlib import Path
from typing import Any

from curate.bullet import import_pybullet

log = logging.getLogger(__name__)

THUMB_PX = 160
TAG_COLOURS = {
    "chal-h": (0.25, 0.45, 0.85, 1.0),
    "chal-t": (0.90, 0.50, 0.15, 1.0),
}
DEFAULT_COLOUR = (0.62, 0.64, 0.66, 1.0)
KEY_DESCRIPTORS = (
    ("flat_ratio", "flat"),
    ("height_ratio", "height"),
    ("incline_share", "incline"),
    ("hull_planes", "planes"),
    ("convexity", "convexity"),
)
SPLIT_ORDER = ("train", "test", "challenge")


class Renderer:
    """One DIRECT-mode PyBullet client that renders meshes to PNG thumbnails."""

    def __init__(self, size: int = THUMB_PX):
        p = import_pybullet()
        self.p = p
        self.size = size
        self.cid = p.connect(p.DIRECT)
        ground = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.6, 0.6, 0.0005],
                                     rgbaColor=[0.93, 0.93, 0.90, 1.0], physicsClientId=self.cid)
        p.createMultiBody(baseMass=0, baseVisualShapeIndex=ground, basePosition=[0, 0, -0.0005],
                          physicsClientId=self.cid)

    def close(self) -> None:
        self.p.disconnect(self.cid)

    def render_scene(self, parts: list[tuple[Path, list[float], list[float], tuple[float, ...]]],
                     out_png: Path, target: list[float], distance: float = 0.2) -> None:
        """Render meshes placed in the world (``(mesh, position, quaternion xyzw, colour)``
        each) into ``out_png``, looking at ``target``."""

        p = self.p
        bodies = []
        try:
            for mesh, pos, quat, colour in parts:
                if not Path(mesh).is_file():
                    raise FileNotFoundError(f"{mesh} does not exist")
                vis = p.createVisualShape(p.GEOM_MESH, fileName=str(mesh), rgbaColor=list(colour),
                                          physicsClientId=self.cid)
                if vis < 0:
                    raise RuntimeError(f"pybullet could not load {mesh}")
                bodies.append(p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, basePosition=list(pos),
                                                baseOrientation=list(quat), physicsClientId=self.cid))
            self._shoot(out_png, target, distance, 55.0, -25.0)
        finally:
            for b in bodies:
                p.removeBody(b, physicsClientId=self.cid)

    def _shoot(self, out_png: Path, target: list[float], distance: float, yaw: float, pitch: float) -> None:
        """The current scene from ``distance`` at ``yaw`` / ``pitch`` (degrees) around
        ``target``, with the tiny renderer, written atomically to ``out_png``."""
        import numpy as np
        from PIL import Image

        p = self.p
        view = p.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0.0, 2, physicsClientId=self.cid)
        proj = p.computeProjectionMatrixFOV(40.0, 1.0, 0.01, 1.0, physicsClientId=self.cid)
        _, _, rgba, _, _ = p.getCameraImage(
            self.size, self.size, view, proj, renderer=p.ER_TINY_RENDERER,
            lightDirection=[0.4, -0.6, 1.0], shadow=1, physicsClientId=self.cid,
        )
        img = np.asarray(rgba, dtype=np.uint8).reshape(self.size, self.size, 4)[:, :, :3]
        out_png.parent.mkdir(parents=True, exist_ok=True)
        tmp = out_png.with_name(out_png.name + ".tmp")
        Image.fromarray(img).save(tmp, format="PNG")
        tmp.replace(out_png)

    def render(self, mesh_path: Path, out_png: Path, colour: tuple[float, ...], height_m: float) -> None:
        """Render ``mesh_path`` (object frame, z up, resting on z = 0) into ``out_png``."""

        p = self.p
        if not Path(mesh_path).is_file():
            # pybullet reports a missing mesh only on stdout and draws nothing
            raise FileNotFoundError(f"{mesh_path} does not exist")
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(mesh_path), rgbaColor=list(colour),
                                  physicsClientId=self.cid)
        if vis < 0:
            raise RuntimeError(f"pybullet could not load {mesh_path}")
        body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, physicsClientId=self.cid)
        try:
            self._shoot(out_png, [0.0, 0.0, max(0.005, 0.5 * height_m)], 0.13, 35.0, -30.0)
        finally:
            p.removeBody(body, physicsClientId=self.cid)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if math.isfinite(v) else str(v)
    return str(v)


FINGER_COLOUR = (0.2, 0.4, 0.8, 1.0)
FINGER_SPREAD_M = 0.02
"""How far each finger is drawn pulled back from its design pose along the closing axis."""


def finger_pairs(manifest_path: Path, m: dict[str, Any]) -> dict[str, tuple[Path, dict[str, Any]]]:
    """object id -> (pair folder, its ``result.json``) for the objects of ``m`` whose imprint
    pair is in the manifest's store (``curate fingers imprint``); the design at yaw 0 and
    1 mm clearance first, else the smallest yaw. Pairs whose files are gone are left out."""
    import json

    root = m.get("store")
    if not root:
        return {}
    root = Path(root) if Path(root).is_absolute() else Path(manifest_path).resolve().parent / root
    by_key = {e.get("key"): e["id"] for e in m.get("objects", []) if e.get("key")}
    found: dict[str, list[tuple[tuple[float, float], Path, dict[str, Any]]]] = {}
    for res in sorted((root / "fingers").glob("*/*/result.json")):
        try:
            doc = json.loads(res.read_text())
        except (OSError, ValueError):
            continue
        oid = by_key.get(doc.get("object_key"))
        if oid is None or doc.get("status") != "ok":
            continue
        entry = doc.get("entry") or {}
        if not all((res.parent / n).is_file() for n in (entry.get("files") or {})):
            continue
        d = doc.get("design") or {}
        rank = (abs(float(d.get("yaw_deg", 0.0))) + (0 if d.get("clearance_mm") == 1.0 else 0.5),
                float(d.get("clearance_mm", 0.0)))
        found.setdefault(oid, []).append((rank, res.parent, doc))
    return {oid: min(c, key=lambda x: x[0])[1:] for oid, c in found.items()}


def _render_pair(renderer: Renderer, e: dict[str, Any], visual: Path, folder: Path, doc: dict[str, Any],
                 png: Path, colour: tuple[float, ...]) -> None:
    """The object at its design pose between its two fingers, each pulled back
    ``FINGER_SPREAD_M`` along the closing axis."""
    entry = doc["entry"]
    pose = entry["object_pose"]
    parts = [(visual, pose["position"], pose["quaternion"], colour)]
    for j, jaw in enumerate(entry["jaws"]):
        s = 1.0 if j == 0 else -1.0
        o = list(jaw["origin_m"])
        o[1] += s * FINGER_SPREAD_M
        parts.append((folder / jaw["visual"], o, [0.0, 0.0, 0.0, 1.0], FINGER_COLOUR))
    height = float((e.get("extents_m") or [0, 0, 0.05])[2])
    renderer.render_scene(parts, png, [0.0, 0.0, max(0.02, 0.5 * height)], distance=0.22)


def _card(e: dict[str, Any], thumb: str | None, error: str | None,
          fingers: tuple[str | None, str] | None = None) -> str:
    esc = html.escape
    src = e.get("source") or {}
    d = e.get("descriptors") or {}
    facts = " · ".join(f"{label} {_fmt(d[k])}" for k, label in KEY_DESCRIPTORS if k in d)
    tags = " ".join(f'<span class="tag {esc(t)}">{esc(t)}</span>' for t in e.get("tags") or [])
    dup = e.get("duplicate_group")
    img = (f'<img src="{esc(thumb)}" alt="{esc(e["id"])}" width="{THUMB_PX}" height="{THUMB_PX}">'
           if thumb else f'<div class="noimg">{esc(error or "no thumbnail")}</div>')
    wide = ""
    if fingers is not None:
        fthumb, label = fingers
        img = (f'<div class="pair">{img}'
               + (f'<img class="fingers" src="{esc(fthumb)}" alt="{esc(e["id"])} imprint fingers" '
                  f'width="{THUMB_PX}" height="{THUMB_PX}">' if fthumb
                  else f'<div class="noimg">{esc(label)}</div>')
               + "</div>")
        wide = " wide"
    return (
        f'<figure class="obj{wide}" data-id="{esc(e["id"])}">{img}<figcaption>'
        f'<b>{esc(e["id"])}</b> {tags}<br>'
        f'{esc(str(src.get("dataset", "")))} · {esc(str(src.get("license", "unknown")))}<br>'
        f'<small>{esc(facts)}</small>'
        + (f'<br><small>duplicate group {esc(dup)}</small>' if dup else "")
        + (f'<br><small class="fingers">{esc(fingers[1])}</small>' if fingers is not None else "")
        + "</figcaption></figure>"
    )


_CSS = """
body{font-family:sans-serif;margin:1.5em;color:#222}
h2{border-bottom:1px solid #ccc;padding-bottom:.2em}
.grid{display:flex;flex-wrap:wrap;gap:10px}
figure.obj{margin:0;width:180px;border:1px solid #ddd;padding:6px;font-size:12px;overflow-wrap:anywhere}
figure.obj img{display:block;margin:auto}
figure.obj.wide{width:350px}.pair{display:flex;gap:6px;justify-content:center}
.noimg{width:160px;height:160px;background:#eee;font-size:11px;display:flex;align-items:center}
.tag{border-radius:3px;padding:0 3px;color:#fff;background:#777}
.tag.chal-h{background:#3f73d9}.tag.chal-t{background:#e68026}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px;text-align:left}
.warn{color:#a40}
"""

_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('figure.obj img');
  var ok = 0;
  imgs.forEach(function (im) { if (im.complete && im.naturalWidth > 0) ok++; });
  var s = document.getElementById('status');
  s.setAttribute('data-objects', document.querySelectorAll('figure.obj').length);
  s.setAttribute('data-images-loaded', ok);
  s.textContent = ok + ' of ' + imgs.length + ' thumbnails loaded';
});
"""


def _split_key(s: str) -> tuple[int, str]:
    if s in SPLIT_ORDER:
        return SPLIT_ORDER.index(s), s
    return (len(SPLIT_ORDER) + (1 if s == "none" else 0), s)


def write_gallery(manifest_path: Path, out_dir: Path, force: bool = False) -> Path:
    """Render thumbnails and write ``out_dir/index.html``; returns the page's path.

    Objects whose thumbnail cannot be rendered still get a card, with the reason.
    """
    from curate.manifest import load_manifest, resolve_path

    manifest_path = Path(manifest_path)
    m = load_manifest(manifest_path)
    out_dir = Path(out_dir)
    thumbs = out_dir / "thumbs"
    thumbs.mkdir(parents=True, exist_ok=True)
    objects = sorted(m.get("objects", []), key=lambda e: e["id"])
    cards: dict[str, dict[str, list[str]]] = {}
    pairs = finger_pairs(manifest_path, m)
    renderer = None
    try:
        for e in objects:
            tags = e.get("tags") or []
            colour = next((TAG_COLOURS[t] for t in tags if t in TAG_COLOURS), DEFAULT_COLOUR)
            name = f"{(e.get('key') or e['id'].replace('/', '_'))[:20]}-{'-'.join(tags) or 'none'}.png"
            png = thumbs / name
            thumb, error = f"thumbs/{name}", None
            if force or not png.is_file():
                try:
                    if renderer is None:
                        renderer = Renderer()
                    height = float((e.get("extents_m") or [0, 0, 0.05])[2])
                    renderer.render(resolve_path(manifest_path, e["visual"]), png, colour, height)
                except Exception as err:  # noqa: BLE001 - one bad mesh leaves a card without picture
                    thumb, error = None, f"render failed: {err}"
                    log.warning("%s: %s", e["id"], error)
            fingers = None
            if e["id"] in pairs:
                folder, doc = pairs[e["id"]]
                d = doc.get("design") or {}
                label = f"imprint fingers: yaw {d.get('yaw_deg', 0):g} deg, clearance {d.get('clearance_mm', 0):g} mm"
                fname = f"{doc['key'][:20]}-fingers.png"
                fpng = thumbs / fname
                fingers = (f"thumbs/{fname}", label)
                if force or not fpng.is_file():
                    try:
                        if renderer is None:
                            renderer = Renderer()
                        _render_pair(renderer, e, resolve_path(manifest_path, e["visual"]), folder, doc, fpng, colour)
                    except Exception as err:  # noqa: BLE001 - a card without the pair's picture
                        fingers = (None, f"{label} (render failed: {err})")
                        log.warning("%s fingers: %s", e["id"], err)
            split = str(e.get("split")) if e.get("split") is not None else "none"
            group = " + ".join(t for t in tags) or "untagged"
            cards.setdefault(split, {}).setdefault(group, []).append(_card(e, thumb, error, fingers))
    finally:
        if renderer is not None:
            renderer.close()

    esc = html.escape
    sets = m.get("sets") or {}
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{esc(str(m.get('name', 'manifest')))} gallery</title><style>{_CSS}</style></head><body>",
        f"<h1>{esc(str(m.get('name', '')))}</h1>",
        f"<p>{len(objects)} objects, {len(m.get('rejected', []))} rejected · seed {esc(str(m.get('seed')))} · "
        f"manifest {esc(str(manifest_path.name))}</p>",
        '<p id="status">thumbnails loading</p>',
    ]
    counts = (sets.get("counts") or {})
    if counts:
        row = " · ".join(f"{esc(k)}: {v}" for k, v in (counts.get("split") or {}).items())
        row += " · " + " · ".join(f"{esc(k)}: {v}" for k, v in (counts.get("tag") or {}).items())
        parts.append(f"<p>{row}</p>")
    for w in sets.get("warnings") or []:
        parts.append(f'<p class="warn">{esc(str(w))}</p>')
    for split in sorted(cards, key=_split_key):
        n = sum(len(v) for v in cards[split].values())
        parts.append(f'<section class="split" data-split="{esc(split)}"><h2>{esc(split)} ({n})</h2>')
        for group in sorted(cards[split], key=lambda g: (g == "untagged", g)):
            parts.append(f"<h3>{esc(group)} ({len(cards[split][group])})</h3><div class='grid'>")
            parts.extend(cards[split][group])
            parts.append("</div>")
        parts.append("</section>")
    rejected = sorted(m.get("rejected", []), key=lambda r: (r.get("id") or "", r.get("path", "")))
    parts.append(f'<section id="rejected"><h2>rejected ({len(rejected)})</h2>')
    if rejected:
        parts.append("<table><tr><th>id</th><th>stage</th><th>reason</th></tr>")
        for r in rejected:
            parts.append(f'<tr class="rejected" data-id="{esc(str(r.get("id") or r.get("path")))}">'
                         f"<td>{esc(str(r.get('id') or r.get('path')))}</td><td>{esc(str(r.get('stage')))}</td>"
                         f"<td>{esc(str(r.get('reason')))}</td></tr>")
        parts.append("</table>")
    parts.append(f"</section><script>{_SCRIPT}</script></body></html>\n")
    page = out_dir / "index.html"
    page.write_text("\n".join(parts), encoding="utf-8")
    return page


def configure_gallery(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", type=Path, help="manifest JSON written by curate build")
    p.add_argument("--out", type=Path, required=True, help="output folder (index.html and thumbs/)")
    p.add_argument("--force", action="store_true", help="re-render thumbnails that already exist")


def run_gallery(args: argparse.Namespace) -> int:
    page = write_gallery(args.manifest, args.out, force=args.force)
    print(page)
    return 0
