"""Do the expert's rescues survive a small change of the episode? A check on the oracle.

    python bench/expert_stability.py --table DIR --manifest M --split train \
        [--offsets -2 -1 1 2] [--controls 20] [--workers 2] [--out docs/benchmark/...]

The per-episode oracle of ``curate expert`` takes, for each (object, yaw), the best of some 60
candidates. Where the outcome of one episode flips under a small change (the object placed
1 degree further round), the best of 60 draws holds more often than any candidate does, and
the oracle's gain over passive is partly the maximum of noisy draws, which no chooser can
learn. This script measures how much.

For every *rescued* unit (passive lost it, some other candidate held it) it reruns the
winning candidate and passive at each yaw offset (degrees, added to the unit's yaw; physics
is deterministic given the yaw, so an offset is the smallest change there is). For
``--controls`` seeded units that passive held, and as many that no candidate held, it reruns
passive at the same offsets, which gives passive's own flip rate. It prints, and writes as
``stability.json`` / ``stability.md`` under ``--out``:

- rescued units: the winner's hold rate and passive's over the offsets, paired (the winner
  held and passive lost, and the reverse), with an exact sign test;
- how many rescues the winner keeps at a majority of the offsets;
- passive's flip rate on the control units.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

_W: dict[str, Any] = {}


def _init(manifest: str, split: str) -> None:
    from curate.rl.expert.table import expert_env

    _W["env"] = expert_env(manifest, split)
    _W["pols"] = {}


def _work(task: tuple[str, str, float, int, str]) -> dict[str, Any]:
    from curate.evaluation.episode import run_episode
    from curate.rl.expert.candidates import make_policy, pattern_policy

    oid, candidate, yaw, seed, press = task
    if candidate not in _W["pols"]:
        if candidate.startswith("pattern:"):
            p = json.loads(press)
            _W["pols"][candidate] = pattern_policy(p["press"], p["steps"], candidate[8:])
        else:
            _W["pols"][candidate] = make_policy(candidate)
    r = run_episode(_W["env"], _W["pols"][candidate], oid, seed, 0, None, None, yaw_deg=yaw)
    return {"object": oid, "candidate": candidate, "yaw": yaw, "success": bool(r["success"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--table", required=True, help="a curate expert --out folder")
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--offsets", type=float, nargs="+", default=[-2.0, -1.0, 1.0, 2.0])
    ap.add_argument("--controls", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    import numpy as np
    from scipy.stats import binomtest

    from curate.build.backends import LOCAL, map_unordered
    from curate.rl.expert.candidates import best_first
    from curate.rl.expert.table import Table

    rows = Table(Path(args.table), 256).load()
    units: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        units[(r["object"], r["yaw_index"])].append(r)
    units = {k: v for k, v in units.items() if any(r["candidate"] == "passive" for r in v)}
    rescued, held, lost = [], [], []
    for k, v in sorted(units.items()):
        p = next(r for r in v if r["candidate"] == "passive")
        others = [r for r in v if r["candidate"] != "passive"]
        if p["success"]:
            held.append((k, p))
        elif any(r["success"] for r in others):
            win = best_first(others)[0]
            rescued.append((k, p, next(r for r in others if r["candidate"] == win)))
        else:
            lost.append((k, p))
    rng = np.random.default_rng(args.seed)
    pick = lambda xs: [xs[i] for i in sorted(rng.choice(len(xs), min(args.controls, len(xs)), replace=False))]  # noqa: E731
    controls = pick(held) + pick(lost)

    def press_of(r: dict[str, Any]) -> str:
        return json.dumps({"press": r["press"], "steps": r["ground_steps"]}) if r["candidate"].startswith("pattern:") else ""

    tasks = []
    for (_oid, _j), p, w in rescued:
        for d in args.offsets:
            tasks.append((p["object"], "passive", p["yaw_deg"] + d, p["seed"], ""))
            tasks.append((w["object"], w["candidate"], w["yaw_deg"] + d, w["seed"], press_of(w)))
    for _k, p in controls:
        for d in args.offsets:
            tasks.append((p["object"], "passive", p["yaw_deg"] + d, p["seed"], ""))
    print(f"{len(rescued)} rescued units, {len(controls)} control units, {len(tasks)} episodes", flush=True)
    out = list(map_unordered(_work, tasks, args.workers, _init, (args.manifest, args.split), LOCAL))
    got = {(o["object"], o["candidate"], round(o["yaw"], 4)): o["success"] for o in out}

    per_unit, w_only, p_only, kept = [], 0, 0, 0
    for (_oid, _j), p, w in rescued:
        ws = [got[(w["object"], w["candidate"], round(w["yaw_deg"] + d, 4))] for d in args.offsets]
        ps = [got[(p["object"], "passive", round(p["yaw_deg"] + d, 4))] for d in args.offsets]
        w_only += sum(a and not b for a, b in zip(ws, ps))
        p_only += sum(b and not a for a, b in zip(ws, ps))
        kept += sum(a and not b for a, b in zip(ws, ps)) > len(args.offsets) / 2
        per_unit.append({"object": p["object"], "yaw_deg": p["yaw_deg"], "winner": w["candidate"],
                         "winner_held": sum(ws), "passive_held": sum(ps)})
    flips = {"held": [], "lost": []}
    for _k, p in controls:
        s = [got[(p["object"], "passive", round(p["yaw_deg"] + d, 4))] for d in args.offsets]
        flips["held" if p["success"] else "lost"].append(sum(x != p["success"] for x in s))
    n_off = len(args.offsets)
    res = {
        "table": args.table, "split": args.split, "offsets_deg": args.offsets,
        "units": len(units), "rescued": len(rescued),
        "rescued_winner_S": round(100 * sum(u["winner_held"] for u in per_unit) / max(1, n_off * len(per_unit)), 1),
        "rescued_passive_S": round(100 * sum(u["passive_held"] for u in per_unit) / max(1, n_off * len(per_unit)), 1),
        "paired_winner_only": w_only, "paired_passive_only": p_only,
        "sign_test_p": round(binomtest(w_only, w_only + p_only).pvalue, 4) if w_only + p_only else 1.0,
        "rescues_kept_at_majority": kept,
        "passive_flip_rate_on_held": round(sum(flips["held"]) / max(1, n_off * len(flips["held"])), 3),
        "passive_flip_rate_on_lost": round(sum(flips["lost"]) / max(1, n_off * len(flips["lost"])), 3),
        "control_units": {k: len(v) for k, v in flips.items()},
        "per_unit": per_unit,
    }
    lines = [f"# Stability of the expert's rescues: {Path(args.table).name}", "",
             f"{len(rescued)} rescued units of {len(units)}; each rerun at yaw offsets {args.offsets} deg.", "",
             "| | winner | passive |", "|---|---|---|",
             f"| S on the rescued units' reruns | {res['rescued_winner_S']} | {res['rescued_passive_S']} |",
             f"| reruns held by one only | {w_only} | {p_only} |", "",
             f"Sign test p = {res['sign_test_p']}; rescues the winner keeps at a majority of offsets: "
             f"{kept} of {len(rescued)}.", "",
             f"Passive's own flip rate at those offsets: {res['passive_flip_rate_on_held']:.3f} on "
             f"{len(flips['held'])} units it held, {res['passive_flip_rate_on_lost']:.3f} on "
             f"{len(flips['lost'])} that no candidate held.", "",
             "| object | yaw | winner | winner held | passive held |", "|---|---|---|---|---|"]
    lines += [f"| {u['object']} | {u['yaw_deg']:.1f} | {u['winner']} | {u['winner_held']}/{n_off} | "
              f"{u['passive_held']}/{n_off} |" for u in per_unit]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        o = Path(args.out)
        o.mkdir(parents=True, exist_ok=True)
        (o / "stability.json").write_text(json.dumps(res, indent=1) + "\n")
        (o / "stability.md").write_text(text)


if __name__ == "__main__":
    main()
