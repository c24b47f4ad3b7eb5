"""How much room does active pressing have over passive, under a reading of the simulator
(issue #28, item 4)?

On the same episodes (one per object, yaw uniform in +-45 deg, seed 0, episode k = object k
with ``derive_seed(seed, "episode", k)`` as ``curate eval`` seeds it), passive runs first; then
every candidate runs on each episode passive lost:

- the 11 scripted strategies of ``curate.evaluation.scripted.STRATEGIES``;
- ``--patterns`` seeded random per-pin patterns (``random_patterns``: each pin off, or its ray
  distance plus a random press up to 3.5 cm; 2 or 3 ground steps; grasp-then-lift).

The per-episode oracle holds an episode when passive or any candidate holds it, so running the
candidates on passive's losses alone gives it exactly. The report: passive's S, the oracle's,
the episodes each candidate rescues, per dataset.

    .venv/bin/python bench/headroom.py --reading default --out /tmp/headroom
    .venv/bin/python bench/headroom.py --reading f2f-lift-check --out /tmp/headroom
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from multiprocessing import get_context
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

SETS = {
    "embedded-test": ("manifests/paper_embedded.manifest.json", "test"),
    "real-test": ("manifests/paper_real.manifest.json", "test"),
    "real-all": ("manifests/paper_real.manifest.json", "all"),
}
_W: dict[str, Any] = {}


def candidates(n_patterns: int, seed: int) -> dict[str, Any]:
    """Candidate name -> policy, scripted first."""
    from curate.evaluation.scripted import (
        STRATEGIES,
        PatternPolicy,
        ScriptedPolicy,
        random_patterns,
    )

    out: dict[str, Any] = {f"scripted:{n}": ScriptedPolicy(n) for n in STRATEGIES}
    for pat in random_patterns(n_patterns, seed):
        pol = PatternPolicy(pat)
        out[pol.name] = pol
    return out


def _init(manifest: str, split: str, cfg: Any, n_patterns: int, seed: int) -> None:
    from curate.policies import get_policy
    from curate.sim.env import PinPressionEnv

    _W["env"] = PinPressionEnv(manifest, split=split, config=cfg)
    _W["pols"] = {"passive": get_policy("passive"), **candidates(n_patterns, seed)}


def _run(task: tuple[str, int, str, int]) -> tuple[str, int, bool]:
    from curate.evaluation.episode import run_episode

    name, k, oid, s = task
    r = run_episode(_W["env"], _W["pols"][name], oid, s, k, None, None)
    return name, k, bool(r["success"])


def run_set(key: str, cfg: Any, args: argparse.Namespace) -> dict[str, Any]:
    """Passive, then every candidate on passive's losses, on one set's episodes."""
    from curate.evaluation.eval import episode_seed
    from curate.evaluation.stats import wilson_interval
    from curate.sim.env import PinPressionEnv

    manifest, split = SETS[key]
    env = PinPressionEnv(manifest, split=split, config=cfg)
    ids = sorted(env.object_ids)
    dataset = {o: env._dataset(env._by_id[o]) for o in ids}
    env.close()
    eps = [(k, oid, episode_seed(args.seed, k)) for k, oid in enumerate(ids)]
    names = list(candidates(args.patterns, args.seed))
    ctx = get_context("forkserver")
    t0 = time.perf_counter()
    with ctx.Pool(args.workers, _init, (manifest, split, cfg, args.patterns, args.seed)) as pool:
        passive = {k: ok for _, k, ok in pool.imap_unordered(_run, [("passive", k, o, s) for k, o, s in eps])}
        lost = [(k, o, s) for k, o, s in eps if not passive[k]]
        tasks = [(n, k, o, s) for k, o, s in lost for n in names]
        held: dict[str, set[int]] = {n: set() for n in names}
        for n, k, ok in pool.imap_unordered(_run, tasks, chunksize=4):
            if ok:
                held[n].add(k)
    wall = time.perf_counter() - t0
    rescued = set().union(*held.values()) if held else set()

    def block(keep: list[int]) -> dict[str, Any]:
        n = len(keep)
        kp = sum(passive[k] for k in keep)
        ko = kp + sum(1 for k in keep if k in rescued)
        sc = {k for k in rescued if k in keep and any(k in held[c] for c in names if c.startswith("scripted:"))}
        return {"episodes": n, "passive_S": round(100 * kp / n, 1), "oracle_S": round(100 * ko / n, 1),
                "passive_ci": [round(100 * x, 1) for x in wilson_interval(kp, n)],
                "oracle_ci": [round(100 * x, 1) for x in wilson_interval(ko, n)],
                "gain_points": round(100 * (ko - kp) / n, 1), "passive_lost": n - kp,
                "rescued": ko - kp, "rescued_by_scripted": len(sc),
                "oracle_scripted_only_S": round(100 * (kp + len(sc)) / n, 1)}

    ks = [k for k, _, _ in eps]
    res = {"set": key, "manifest": manifest, "split": split, "all": block(ks),
           "per_dataset": {d: block([k for k, o, _ in eps if dataset[o] == d]) for d in sorted(set(dataset.values()))},
           "rescues_by_candidate": {n: len(held[n]) for n in names if held[n]},
           "rescued_episodes": {str(k): [n for n in names if k in held[n]] for k in sorted(rescued)},
           "wall_s": round(wall, 1), "candidate_episodes": len(tasks) + len(eps)}
    return res


def main(argv: list[str] | None = None) -> int:
    import dataclasses

    from calibrate import READING_NAMES, READINGS, row_setup

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reading", default="default", choices=READING_NAMES)
    ap.add_argument("--sets", nargs="+", default=["embedded-test", "real-test"], choices=sorted(SETS))
    ap.add_argument("--patterns", type=int, default=16)
    ap.add_argument("--yaw-range-deg", type=float, default=45.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    reading = {r.name: r for r in READINGS}[args.reading]
    if reading.same_as:
        reading = {r.name: r for r in READINGS}[reading.same_as]
    _, cfg = row_setup(reading, "passive", args.yaw_range_deg)
    cfg = dataclasses.replace(cfg, mode="gwl")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for key in args.sets:
        path = out / f"{args.reading}-{key}.json"
        if path.is_file():
            results[key] = json.loads(path.read_text())
            continue
        r = run_set(key, cfg, args)
        r["reading"] = args.reading
        path.write_text(json.dumps(r, indent=1, sort_keys=True) + "\n")
        results[key] = r
    print("| reading | set | rows | episodes | passive S | oracle S | gain | rescued / lost | by scripted |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, r in results.items():
        for name, b in [("all", r["all"]), *r["per_dataset"].items()]:
            print(f"| {args.reading} | {key} | {name} | {b['episodes']} | {b['passive_S']} | {b['oracle_S']} | "
                  f"+{b['gain_points']} | {b['rescued']} / {b['passive_lost']} | {b['rescued_by_scripted']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
