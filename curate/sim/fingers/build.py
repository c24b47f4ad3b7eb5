"""Imprint fingers for every object of a manifest split, on a local worker pool.

Each object is one task (:func:`curate.sim.fingers.imprint.imprint_pair`); a pair already in
the store is read back, not recomputed. One object's failure is its own rejection: the others'
pairs are built and kept whatever it does (an unexpected exception in a task is reported as that
object's rejection and not stored, so the next run tries it again).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from curate.config import DecomposeConfig
from curate.errors import CurateError
from curate.sim.fingers.imprint import FingerConfig, PairResult, finger_key, imprint_pair, store_for


def _task(item: tuple[dict[str, Any], str, dict[str, Any], dict[str, Any]]) -> dict[str, Any]:
    entry, manifest, cfg, dcfg = item
    fcfg, dc = FingerConfig(**cfg), DecomposeConfig(**dcfg)
    try:
        r = imprint_pair(entry, Path(manifest), fcfg, dcfg=dc)
    except Exception as e:  # noqa: BLE001 - one object's failure must not end the others
        return {"object_id": entry["id"], "key": finger_key(entry, fcfg, dc), "status": "rejected",
                "reason": f"unexpected {type(e).__name__}: {e}", "folder": None, "doc": {}, "cached": False}
    return {"object_id": r.object_id, "key": r.key, "status": r.status, "reason": r.reason,
            "folder": str(r.folder) if r.folder else None, "doc": r.doc, "cached": r.cached}


def imprint_split(
    manifest: str | Path,
    split: str,
    cfg: FingerConfig | None = None,
    workers: int = 1,
    dcfg: DecomposeConfig | None = None,
    on_result: Callable[[PairResult], None] | None = None,
) -> list[PairResult]:
    """Build the imprint pairs of every object of ``split`` (``curate.sim.env.select_objects``'s
    forms); returns them sorted by object id. ``on_result`` is called as each one ends."""
    from curate.build.backends import map_unordered
    from curate.manifest import load_manifest
    from curate.sim.env import select_objects

    cfg = cfg or FingerConfig()
    cfg.validate()
    dcfg = dcfg or DecomposeConfig()
    manifest = Path(manifest).resolve()
    if not manifest.is_file():
        raise CurateError(f"{manifest}: no such manifest")
    doc = load_manifest(manifest)
    store_for(manifest, doc).root.mkdir(parents=True, exist_ok=True)
    items = [(e, str(manifest), asdict(cfg), asdict(dcfg)) for e in select_objects(doc, split, str(manifest))]
    results: list[PairResult] = []

    def take(d: dict[str, Any]) -> None:
        r = PairResult(object_id=d["object_id"], key=d["key"], status=d["status"], reason=d["reason"],
                       folder=Path(d["folder"]) if d["folder"] else None, doc=d["doc"], cached=d["cached"])
        results.append(r)
        if on_result is not None:
            on_result(r)

    if workers <= 1 or len(items) <= 1:
        for it in items:
            take(_task(it))
    else:
        for d in map_unordered(_task, items, workers):
            take(d)
    return sorted(results, key=lambda r: r.object_id)
