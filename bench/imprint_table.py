"""Issue #31's comparison: imprint fingers against the WSG50, passive pins and the shipped policy.

    python bench/imprint_table.py --manifest manifests/paper_embedded.manifest.json \
        [--splits test tag:chal-h tag:chal-t] [--offsets 0 -5 5 -15 15 -45 45] \
        [--policies imprint imprint-f2f wsg50 wsg50-f2f passive policies/pin4x4-sac] \
        [--workers 2] [--out docs/benchmark/paper_embedded/imprint]

Every row runs one episode per object at each yaw offset (the object turned by the offset, the
fingers designed at 0 deg), seed 0, through ``curate eval --sweep yaw-offset``
(``EnvConfig.yaw_offset_deg``): the same objects, yaws
and seeds for every row. The fingers must have been built first
(``curate fingers imprint M --split S``). For each split it writes the sweep (tables, no logs) under
``OUT/<split>/<row>/yaw_offset_deg=V/`` and prints, and writes as ``OUT/README.md`` and ``OUT/imprint.json``:

- S [95% Wilson interval] per row and offset;
- paired tests per offset (the same object, seed and yaw): imprint against wsg50, and
  imprint-f2f against wsg50-f2f, as wins / losses and an exact McNemar p.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

PAIRS = [("imprint", "wsg50"), ("imprint-f2f", "wsg50-f2f")]


def _safe(split: str) -> str:
    return split.replace(":", "-").replace("/", "-").replace("+", "-")


def run_split(args: argparse.Namespace, split: str) -> dict[str, list[dict[str, Any]]]:
    """Each row's tables over the offsets, by the policy name the tables carry. The sweep is
    run unless every row's ``<row>/yaw_offset_deg=V/table.json`` is there already; the
    sweep's own summary JSON, a copy of those tables, is not kept."""
    from curate.evaluation.eval import safe_name

    out = Path(args.out) / _safe(split)
    paths = {pol: [out / safe_name(pol) / safe_name(f"yaw_offset_deg={float(v)}") / "table.json" for v in args.offsets]
             for pol in args.policies}
    if args.rerun or not all(p.is_file() for ps in paths.values() for p in ps):
        cmd = [sys.executable, "-m", "curate.cli", "eval", "--manifest", args.manifest, "--split", split,
               *[a for pol in args.policies for a in ("--policy", pol)], "--sweep", "yaw-offset",
               "--sweep-values", *map(str, args.offsets), "--no-log",
               "--workers", str(args.workers), "--seed", "0", "--out", str(out), "--no-progress"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        for junk in [out / "sweep-yaw-offset.json", *out.glob("*/sweep-yaw-offset.json")]:
            junk.unlink(missing_ok=True)
    runs: dict[str, list[dict[str, Any]]] = {}
    for ps in paths.values():
        tables = [json.loads(p.read_text()) for p in ps]
        runs[tables[0]["policy"]] = tables
    return runs


def outcomes(table: dict[str, Any]) -> dict[tuple[str, int], bool]:
    return {(e["object_id"], int(e["seed"])): bool(e["success"]) for e in table["episodes"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--splits", nargs="+", default=["test", "tag:chal-h", "tag:chal-t"])
    ap.add_argument("--offsets", type=float, nargs="+", default=[0, -5, 5, -15, 15, -45, 45])
    ap.add_argument("--policies", nargs="+",
                    default=["imprint", "imprint-f2f", "wsg50", "wsg50-f2f", "passive", "policies/pin4x4-sac"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="docs/benchmark/paper_embedded/imprint")
    ap.add_argument("--rerun", action="store_true", help="run the sweeps again even where their output exists")
    args = ap.parse_args()

    from scipy.stats import binomtest

    from curate.evaluation.stats import wilson_interval

    res: dict[str, Any] = {"manifest": args.manifest, "offsets_deg": args.offsets, "splits": {}}
    lines = ["# Imprint fingers against the WSG50, passive pins and the shipped policy", "",
             f"`python bench/imprint_table.py --manifest {args.manifest}`: one episode per object at each "
             "yaw offset, seed 0, the fingers designed at 0 deg with 1 mm clearance; every row on the same "
             "objects, yaws and seeds.", ""]
    for split in args.splits:
        runs = run_split(args, split)
        by_val = {pol: {float(t["sweep"]["value"]): t for t in tables} for pol, tables in runs.items()}
        block: dict[str, Any] = {"rows": {}, "pairs": {}}
        head = "| row | " + " | ".join(f"{v:+g}°" for v in args.offsets) + " |"
        lines += [f"## {split}", "", head, "|---|" + "---|" * len(args.offsets)]
        for pol in runs:
            cells, row = [], {}
            for v in args.offsets:
                t = by_val[pol][float(v)]
                o = outcomes(t)
                k, n = sum(o.values()), len(o)
                lo, hi = wilson_interval(k, n)
                row[str(v)] = {"S": round(100 * k / n, 1), "ci": [round(100 * lo, 1), round(100 * hi, 1)], "n": n}
                cells.append(f"{100 * k / n:.1f} [{100 * lo:.0f}–{100 * hi:.0f}]")
            block["rows"][pol] = row
            lines.append(f"| {pol} | " + " | ".join(cells) + " |")
        lines += ["", "Paired (wins / losses, exact McNemar p):", "",
                  "| pair | " + " | ".join(f"{v:+g}°" for v in args.offsets) + " |",
                  "|---|" + "---|" * len(args.offsets)]
        for a, b in PAIRS:
            if a not in by_val or b not in by_val:
                continue
            cells, pair = [], {}
            for v in args.offsets:
                oa, ob = outcomes(by_val[a][float(v)]), outcomes(by_val[b][float(v)])
                keys = sorted(set(oa) & set(ob))
                w = sum(oa[k] and not ob[k] for k in keys)
                lo_ = sum(ob[k] and not oa[k] for k in keys)
                p = float(binomtest(w, w + lo_).pvalue) if w + lo_ else 1.0
                pair[str(v)] = {"wins": w, "losses": lo_, "p": round(p, 5), "n": len(keys)}
                cells.append(f"{w} / {lo_}, p = {p:.2g}")
            block["pairs"][f"{a} vs {b}"] = pair
            lines.append(f"| {a} vs {b} | " + " | ".join(cells) + " |")
        lines.append("")
        res["splits"][split] = block
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "imprint.json").write_text(json.dumps(res, indent=1) + "\n")
    (out / "table.md").write_text(text)


if __name__ == "__main__":
    main()
