"""The expert table's summary: the per-episode oracle against passive, coverage, winners, cost.

Written as ``summary.md``, ``summary.json`` and ``summary.png`` beside the table.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any


def _units(rows: list[dict[str, Any]]) -> dict[tuple[str, int], list[dict[str, Any]]]:
    by: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[(r["object"], r["yaw_index"])].append(r)
    return by


def _rates(units: dict[tuple[str, int], list[dict[str, Any]]], keys: list[tuple[str, int]]) -> dict[str, Any]:
    from curate.evaluation.stats import wilson_interval

    with_passive = [k for k in keys if any(r["candidate"] == "passive" for r in units[k])]
    n = len(with_passive)
    kp = sum(any(r["candidate"] == "passive" and r["success"] for r in units[k]) for k in with_passive)
    ko = sum(any(r["success"] for r in units[k]) for k in with_passive)
    ks = sum(any(r["success"] and not r["candidate"].startswith("pattern:") for r in units[k]) for k in with_passive)
    if n == 0:
        return {"units": 0}
    return {"units": n, "passive_S": round(100 * kp / n, 1), "oracle_S": round(100 * ko / n, 1),
            "oracle_no_search_S": round(100 * ks / n, 1),
            "passive_ci": [round(100 * x, 1) for x in wilson_interval(kp, n)],
            "oracle_ci": [round(100 * x, 1) for x in wilson_interval(ko, n)],
            "passive_lost": n - kp, "rescued": ko - kp}


def summarise(rows: list[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    """The numbers of ``summary.md`` from the table's rows and its ``expert.json``."""
    from curate.rl.expert.candidates import best_first

    units = _units(rows)
    keys = sorted(units)
    datasets = sorted({r["dataset"] for r in rows})
    per_object: dict[str, list[bool]] = defaultdict(list)
    for (oid, _j), rs in units.items():
        per_object[oid].append(any(r["success"] for r in rs))
    winners: Counter[str] = Counter()
    families: Counter[str] = Counter()
    fam = {r["candidate"]: r["family"] for r in rows}
    for k in keys:
        if any(r["success"] for r in units[k]):
            w = best_first(units[k])[0]
            winners["pattern:search" if w.startswith("pattern:") else w] += 1
            families[fam[w]] += 1
    wall = sum(s["wall_s"] for s in meta.get("stretches", []))
    core_min = sum(s["wall_s"] * s["workers"] for s in meta.get("stretches", [])) / 60.0
    return {
        "all": _rates(units, keys),
        "per_dataset": {d: _rates(units, [k for k in keys if units[k][0]["dataset"] == d]) for d in datasets},
        "coverage": {"objects": len(per_object),
                     "held_at_every_yaw": sum(all(v) for v in per_object.values()),
                     "held_at_some_yaw": sum(any(v) and not all(v) for v in per_object.values()),
                     "held_at_none": sum(not any(v) for v in per_object.values())},
        "winners": dict(winners.most_common()),
        "winner_families": dict(families.most_common()),
        "episodes": len(rows),
        "searched_units": len({(r["object"], r["yaw_index"]) for r in rows if r["candidate"].startswith("pattern:")}),
        "wall_s": round(wall, 1),
        "episodes_per_core_minute": round(len(rows) / core_min, 1) if core_min > 0 else None,
        "stretches": meta.get("stretches", []),
    }


def _candidates_by_stretch(stretches: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    """"library search:32, keep 0" when every stretch ran the same candidates, else the list of
    each run of stretches with the same ones (stretches before the per-stretch record ran the
    table's first settings)."""
    def spec(st: dict[str, Any]) -> str:
        c = st.get("candidates", settings["candidates"])
        return f"{' '.join(c)}, keep {st.get('keep', settings['keep'])}"

    runs: list[tuple[str, list[int]]] = []
    for i, st in enumerate(stretches or [{}], 1):
        if runs and runs[-1][0] == spec(st):
            runs[-1][1].append(i)
        else:
            runs.append((spec(st), [i]))
    if len(runs) == 1:
        return runs[0][0]
    return "; ".join(f"stretch{'es' if len(ix) > 1 else ''} {ix[0]}{f'–{ix[-1]}' if len(ix) > 1 else ''}: {sp}"
                     for sp, ix in runs)


def to_markdown(s: dict[str, Any], settings: dict[str, Any]) -> str:
    a = s["all"]
    lines = [f"# Expert table: {Path(settings['manifest']).name}, split {settings['split']}", "",
             f"{settings['yaws']} unit(s) per object (unit 0 at 0 deg, the others uniform in "
             f"±{settings['yaw_range_deg']:g} deg), seed {settings['seed']}, candidates "
             f"{_candidates_by_stretch(s['stretches'], settings)}.", "",
             "| rows | units | passive S | oracle S | oracle without search | rescued / lost |",
             "|---|---|---|---|---|---|"]
    for name, b in [("all", a), *s["per_dataset"].items()]:
        if not b.get("units"):
            continue
        lines.append(f"| {name} | {b['units']} | {b['passive_S']} [{b['passive_ci'][0]}–{b['passive_ci'][1]}] | "
                     f"{b['oracle_S']} [{b['oracle_ci'][0]}–{b['oracle_ci'][1]}] | {b['oracle_no_search_S']} | "
                     f"{b['rescued']} / {b['passive_lost']} |")
    c = s["coverage"]
    lines += ["", f"Coverage over {c['objects']} objects: held at every yaw {c['held_at_every_yaw']}, "
              f"at some yaw {c['held_at_some_yaw']}, at none {c['held_at_none']}.", "",
              "Winning candidate per held unit (held, then the highest Q1, then the shortest T):", "",
              "| family | units |", "|---|---|"]
    lines += [f"| {f} | {n} |" for f, n in s["winner_families"].items()]
    lines += ["", "| candidate | units won |", "|---|---|"]
    lines += [f"| {w} | {n} |" for w, n in list(s["winners"].items())[:20]]
    lines += ["", f"{s['episodes']} episodes ({s['searched_units']} units searched per pin) in "
              f"{s['wall_s']:.0f} s over {len(s['stretches'])} stretch(es): "
              f"{s['episodes_per_core_minute']} episodes per core-minute.", "", "![summary](summary.png)", ""]
    return "\n".join(lines)


def plot(s: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4))
    rows = [("all", s["all"]), *s["per_dataset"].items()]
    rows = [(n, b) for n, b in rows if b.get("units")]
    x = range(len(rows))
    ax1.bar([i - 0.2 for i in x], [b["passive_S"] for _, b in rows], 0.4, label="passive")
    ax1.bar([i + 0.2 for i in x], [b["oracle_S"] for _, b in rows], 0.4, label="oracle")
    ax1.set_xticks(list(x), [n for n, _ in rows])
    ax1.set_ylim(0, 100)
    ax1.set_ylabel("S (%)")
    ax1.legend(fontsize=8)
    fams = s["winner_families"]
    ax2.barh(list(fams), list(fams.values()))
    ax2.set_xlabel("units won")
    ax2.set_title("winning family", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": "curate"})
    plt.close(fig)


def write_summary(out: Path, rows: list[dict[str, Any]], meta: dict[str, Any], ids: list[str],
                  cfg: Any) -> dict[str, Any]:
    """Summarise the rows of the objects ``ids`` into ``out/summary.{md,json,png}``."""
    keep = set(ids)
    s = summarise([r for r in rows if r["object"] in keep], meta)
    (out / "summary.json").write_text(json.dumps(s, indent=1, sort_keys=True) + "\n")
    (out / "summary.md").write_text(to_markdown(s, meta["settings"]))
    if s["all"].get("units"):
        plot(s, out / "summary.png")
    return s
