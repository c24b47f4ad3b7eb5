"""Set-level steps on built objects: dedup, challenge tags, splits (issue #4).

:func:`apply_sets` runs inside ``curate build`` after every object is built and before the
manifest is written. Order matters and is fixed:

1. exact duplicates (same source sha256) collapse to the smallest id; the rest are rejected
   at stage ``dedup``;
2. near-duplicates are grouped (``duplicate_group``), see :mod:`curate.sets.dedup`;
3. each unit (an object, or a whole group) is judged for Chal-H, then Chal-T, from the
   recipe's ``[challenge]`` thresholds; the most challenging units fill each set, then the
   procedural reserve when ``procedural_fill`` is on;
4. the remaining units are split into train/test, stratified by dataset and tags; left-overs
   and ``holdout_datasets`` go to ``unseen:<dataset>`` when asked, else to no split.

Nothing here fails the build for lack of objects: counts scale down with a warning.
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from curate.config import Recipe
    from curate.sets.split import Unit

log = logging.getLogger(__name__)

CHAL_H = "chal-h"
CHAL_T = "chal-t"
CHALLENGE_SPLIT = "challenge"
"""Split of challenge-set objects kept out of train/test (``[split] challenge_in_train = false``)."""
PROCEDURAL = "procedural"


def _dataset(entry: dict[str, Any]) -> str:
    src = entry.get("source") or {}
    return str(src.get("dataset") or entry["id"].split("/", 1)[0])


def _resolve(manifest_dir: Path, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else Path(manifest_dir) / q


def _ensure_measures(entry: dict[str, Any], manifest_dir: Path, warnings: list[str]) -> bool:
    """Make sure this version's challenge measures are in ``descriptors``; store entries that
    lack them or carry another ``challenge_version`` are re-measured from the visual mesh.
    False when they cannot be had."""
    from curate.sets.tags import MEASURES_VERSION, challenge_descriptors

    desc = entry.setdefault("descriptors", {})
    if desc.get("challenge_version") == MEASURES_VERSION:
        return True
    try:
        import trimesh

        mesh = trimesh.load(_resolve(manifest_dir, entry["visual"]), force="mesh", process=False)
        desc.update(challenge_descriptors(mesh))
        return True
    except Exception as e:  # noqa: BLE001 - one unreadable object must not stop the build
        warnings.append(f"{entry['id']}: no challenge measures ({type(e).__name__}: {e}); not tagged")
        return False


def _exact_dedup(objects: list[dict[str, Any]], rejected: list[dict[str, Any]]) -> int:
    from curate.sets.dedup import exact_groups

    drop: dict[str, tuple[str, str]] = {}
    for h, ids in exact_groups(objects).items():
        for other in ids[1:]:
            drop[other] = (ids[0], h)
    if not drop:
        return 0
    kept = []
    for e in objects:
        if e["id"] in drop:
            rep, h = drop[e["id"]]
            rejected.append({
                "id": e["id"],
                "path": str((e.get("source") or {}).get("path", "")),
                "stage": "dedup",
                "reason": f"exact duplicate of {rep} (same source sha256 {h[:16]})",
            })
        else:
            kept.append(e)
    objects[:] = kept
    return len(drop)


def _near_dup(objects: list[dict[str, Any]], recipe: Recipe, manifest_dir: Path,
              warnings: list[str]) -> tuple[dict[str, str], int]:
    import numpy as np

    from curate.sets.dedup import near_duplicate_groups, normalise_cloud

    clouds: dict[str, tuple[Any, Any]] = {}
    ratio: dict[str, float] = {}
    box = recipe.normalize.box_size_m
    for e in objects:
        path = _resolve(manifest_dir, e.get("pointcloud", ""))
        try:
            with np.load(path) as z:
                pts = np.asarray(z["points"], dtype=np.float64)
                nrm = np.asarray(z["normals"], dtype=np.float64) if "normals" in z.files else None
            if len(pts) < 16 or not np.isfinite(pts).all():
                raise ValueError(f"{len(pts)} points or non-finite values")
            _, rms = normalise_cloud(pts)
        except Exception as err:  # noqa: BLE001 - a bad cloud excludes one object from dedup only
            warnings.append(f"{e['id']}: point cloud {path} unusable for dedup ({err})")
            continue
        clouds[e["id"]] = (pts, nrm)
        ratio[e["id"]] = rms / box
    groups, checked = near_duplicate_groups(
        clouds, recipe.dedup.descriptor_threshold, recipe.dedup.chamfer_threshold, ratio,
        hausdorff_ratio=recipe.dedup.hausdorff_ratio,
    )
    for c in checked:
        log.info("dedup pair %s %s: descriptor %.4f chamfer %.4f hausdorff ratio %.2f -> %s",
                 c["a"], c["b"], c["descriptor_distance"], c["chamfer"], c["hausdorff_ratio"], c["confirmed"])
    return groups, len(checked)


def _reset(objects: list[dict[str, Any]]) -> None:
    """Sort by id and clear what a previous pass set, so a rebuild starts from the same state."""
    objects.sort(key=lambda e: e["id"])
    for e in objects:
        e["split"] = None
        e["tags"] = sorted(t for t in e.get("tags") or [] if t not in (CHAL_H, CHAL_T))
        e["duplicate_group"] = None


def _dedup(objects: list[dict[str, Any]], rejected: list[dict[str, Any]], recipe: Recipe,
           manifest_dir: Path, warnings: list[str]) -> tuple[dict[str, str], int, int]:
    """Exact and near duplicates, then part groups: (id -> group, exact removed, pairs checked)."""
    dc = recipe.dedup
    exact_removed = _exact_dedup(objects, rejected) if dc.enabled else 0
    groups: dict[str, str] = {}
    pairs_checked = 0
    if dc.enabled and len(objects) > 1:
        groups, pairs_checked = _near_dup(objects, recipe, manifest_dir, warnings)
    from curate.sets.dedup import with_part_groups

    # Always, dedup or not: the parts of one split mesh must never straddle two splits.
    groups = with_part_groups(objects, groups)
    return groups, exact_removed, pairs_checked


def _measure(objects: list[dict[str, Any]], cc: Any, manifest_dir: Path,
             warnings: list[str]) -> dict[str, bool]:
    """Challenge measures and scores into each entry's descriptors: id -> whether it was measured."""
    from curate.sets.tags import chal_h_score, chal_t_score, incline_share, tetra_like

    # Every measured value is kept in the manifest.
    measured: dict[str, bool] = {}
    for e in objects:
        ok = _ensure_measures(e, manifest_dir, warnings)
        measured[e["id"]] = ok
        if ok:
            d = e["descriptors"]
            d["incline_share"] = incline_share(d, cc.incline_deg)
            d["tetra_like"] = tetra_like(d, cc)
            d["chal_h_score"] = chal_h_score(d, cc)
            d["chal_t_score"] = chal_t_score(d, cc)
    return measured


def _units(objects: list[dict[str, Any]], groups: dict[str, str],
           by_id: dict[str, dict[str, Any]]) -> list[Unit]:
    """One unit per lone object or group, sorted by representative id."""
    from curate.sets.split import Unit

    members: dict[str, list[str]] = {}
    for e in objects:
        members.setdefault(groups.get(e["id"], e["id"]), []).append(e["id"])
    units = []
    for rep in sorted(members):
        ids = sorted(members[rep])
        units.append(Unit(rep=rep, members=ids, dataset=_dataset(by_id[rep]),
                          datasets=sorted({_dataset(by_id[i]) for i in ids})))
    return units


def _is_reserve(u: Unit, cc: Any) -> bool:
    return cc.procedural_fill and u.datasets == [PROCEDURAL]


def _challenge_sets(units: list[Unit], by_id: dict[str, dict[str, Any]], measured: dict[str, bool],
                    cc: Any, warnings: list[str]) -> tuple[dict[str, int], dict[str, int]]:
    """Tag the Chal-H and Chal-T units: (candidates per tag, units filled from the reserve per tag)."""
    from curate.sets.tags import chal_h_score, chal_t_score, select_challenge

    unit_of = {u.rep: u for u in units}
    # Chal-H picks first (flatness is the narrower criterion), Chal-T from the rest, so the two
    # sets never share an object.
    chosen: dict[str, list[str]] = {}
    filled: dict[str, int] = {}
    n_candidates: dict[str, int] = {}
    taken: set[str] = set()
    for tag, want, score_of in ((CHAL_H, cc.chal_h, chal_h_score), (CHAL_T, cc.chal_t, chal_t_score)):
        real, reserve = [], []
        for u in units:
            if u.rep in taken or not measured[u.rep]:
                continue
            s = score_of(by_id[u.rep]["descriptors"], cc)
            if s >= 0:
                (reserve if _is_reserve(u, cc) else real).append((s, u.rep, u.size))
        n_candidates[tag] = len(real)
        picked, from_reserve = select_challenge(real, want, reserve if cc.procedural_fill else None)
        chosen[tag], filled[tag] = picked, from_reserve
        taken.update(picked)
        got = sum(unit_of[r].size for r in picked)
        if got < want:
            warnings.append(
                f"{tag}: {got} of {want} objects ({len(real)} candidate(s) in the pool"
                + (f", {len(reserve)} procedural" if cc.procedural_fill else ", procedural_fill off")
                + ")"
            )
        for r in picked:
            u = unit_of[r]
            u.tags = tuple(sorted(set(u.tags) | {tag}))
            for oid in u.members:
                by_id[oid]["tags"] = sorted(set(by_id[oid]["tags"]) | {tag})
    return n_candidates, filled


def _tag_datasets(units: list[Unit], by_id: dict[str, dict[str, Any]]) -> None:
    """Give every object its own source dataset's name as a tag (``[split] dataset_tags``).

    A unit's tags become the union of its members' datasets, so a cross-dataset duplicate
    group stays one stratum in the split; the challenge sets have already been picked, so the
    new tags cannot move an object into or out of them.
    """
    for u in units:
        for oid in u.members:
            by_id[oid]["tags"] = sorted(set(by_id[oid]["tags"]) | {_dataset(by_id[oid])})
        u.tags = tuple(sorted(set(u.tags) | set(u.datasets)))


def _split(units: list[Unit], by_id: dict[str, dict[str, Any]], recipe: Recipe,
           warnings: list[str]) -> tuple[dict[str, str | None], int, int]:
    """Each unit's split, written to its members: (rep -> split, train target, test target)."""
    from curate.sets.split import assign_splits, split_targets

    sc, cc = recipe.split, recipe.challenge
    split_of: dict[str, str | None] = {}
    holdout = set(sc.holdout_datasets)
    pool = []
    for u in units:
        held = [d for d in u.datasets if d in holdout]
        if (CHAL_H in u.tags or CHAL_T in u.tags) and not sc.challenge_in_train:
            split_of[u.rep] = CHALLENGE_SPLIT
        elif held:
            split_of[u.rep] = f"unseen:{u.dataset if u.dataset in holdout else held[0]}"
        elif _is_reserve(u, cc) and not (CHAL_H in u.tags or CHAL_T in u.tags):
            split_of[u.rep] = None
        else:
            pool.append(u)
    n_pool = sum(u.size for u in pool)
    n_train, n_test, w = split_targets(n_pool, sc.train, sc.test, sc.test_fraction)
    warnings += w
    split_of.update(assign_splits(pool, n_train, n_test, recipe.seed))
    for u in pool:
        if split_of[u.rep] is None and sc.unseen_per_dataset:
            split_of[u.rep] = f"unseen:{u.dataset}"
    for u in units:
        for oid in u.members:
            by_id[oid]["split"] = split_of[u.rep]
    return split_of, n_train, n_test


def _counts(objects: list[dict[str, Any]], n_train: int, n_test: int, warnings: list[str]) -> dict[str, Any]:
    """The summary's ``counts``; warns when duplicate groups kept the split off its targets."""
    split_counts = Counter(str(e["split"]) if e["split"] is not None else "none" for e in objects)
    tag_counts = Counter(t for e in objects for t in e["tags"])
    by_dataset: dict[str, Counter] = {}
    for e in objects:
        by_dataset.setdefault(str(e["split"]) if e["split"] is not None else "none", Counter())[_dataset(e)] += 1
    have_train, have_test = split_counts.get("train", 0), split_counts.get("test", 0)
    if (have_train, have_test) != (n_train, n_test):
        warnings.append(f"split: duplicate groups allowed {have_train} train / {have_test} test "
                        f"of the {n_train} / {n_test} targeted")
    return {
        "split": dict(sorted(split_counts.items())),
        "tag": {t: int(tag_counts.get(t, 0)) for t in (CHAL_H, CHAL_T, *sorted(set(tag_counts) - {CHAL_H, CHAL_T}))},
        "split_by_dataset": {s: dict(sorted(c.items())) for s, c in sorted(by_dataset.items())},
    }


def apply_sets(objects: list[dict], rejected: list[dict], recipe: Recipe, manifest_dir: Path) -> dict:
    """Dedup, challenge tags and splits on the built object entries, in place.

    Args:
        objects: object entries (docs/manifest.md); ``split``, ``tags``, ``duplicate_group``
            and ``descriptors`` are set here; exact duplicates are removed from the list.
        rejected: rejection list; exact duplicates are appended with stage ``dedup``.
        recipe: its ``[split]``, ``[challenge]``, ``[dedup]`` sections and ``seed`` drive this.
        manifest_dir: folder that relative paths in the entries are relative to.

    Returns:
        The manifest's ``sets`` summary: ``counts`` (per split, per tag, per split and
        dataset), ``targets``, ``candidates``, ``duplicates``, ``procedural_fill`` and
        ``warnings``. Same inputs and ``recipe.seed`` give the same result.
    """
    warnings: list[str] = []
    cc = recipe.challenge
    _reset(objects)
    groups, exact_removed, pairs_checked = _dedup(objects, rejected, recipe, Path(manifest_dir), warnings)
    by_id = {e["id"]: e for e in objects}
    for oid, g in groups.items():
        by_id[oid]["duplicate_group"] = g
    measured = _measure(objects, cc, Path(manifest_dir), warnings)
    units = _units(objects, groups, by_id)
    n_candidates, filled = _challenge_sets(units, by_id, measured, cc, warnings)
    if recipe.split.dataset_tags:
        _tag_datasets(units, by_id)
    split_of, n_train, n_test = _split(units, by_id, recipe, warnings)
    counts = _counts(objects, n_train, n_test, warnings)
    unused_reserve = sum(u.size for u in units if _is_reserve(u, cc) and split_of[u.rep] is None)
    return {
        "counts": counts,
        "targets": {"train": n_train, "test": n_test, CHAL_H: cc.chal_h, CHAL_T: cc.chal_t},
        "candidates": n_candidates,
        "duplicates": {
            "exact_removed": exact_removed,
            "groups": len(set(groups.values())),
            "grouped_objects": len(groups),
            "pairs_checked": pairs_checked,
        },
        "procedural_fill": {"enabled": bool(cc.procedural_fill), CHAL_H: filled[CHAL_H],
                            CHAL_T: filled[CHAL_T], "unused": unused_reserve},
        "warnings": warnings,
    }
