"""Baselines and scripted strategies on a training run's own validation episodes.

    .venv/bin/python bench/val_strategies.py policies/RUN [--policies passive scripted:all-2 ...]
                                             [--workers 2] [--out episodes.json]

A run validates on each of its validation objects at each of its validation yaws, seeded as
``curate train`` seeds them (``curate.rl.validation.val_seed``), in ``gwl`` mode, under
the env settings in its ``config.json``. This script runs other policies on exactly those
episodes, so that their rates sit beside the run's validation curve: passive reproduces the
``passive_val_S`` of the run's ``progress.json`` (the script says whether it does). It prints:

- each policy's S and its paired wins / losses against passive, with the exact McNemar p;
- the best of the scripted strategies per episode, and per object (one strategy for all of an
  object's yaws, chosen on these same episodes: a ceiling, not a policy).

A policy is a baseline name or ``scripted:NAME``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from multiprocessing import get_context
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DEFAULT_POLICIES = ["passive", "scripted:all-2", "scripted:all-3", "scripted:bottom1-2",
                    "scripted:bottom2-2", "scripted:press10-2"]
_ENV: dict = {}


def _env_config(cfg: dict):
    from curate.sim.env import EnvConfig

    names = {f.name for f in dataclasses.fields(EnvConfig)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in cfg["env"].items() if k in names}
    return dataclasses.replace(EnvConfig(**kw), mode="gwl")


def _init(manifest: str, cfg: dict) -> None:
    from curate.sim.env import PinPressionEnv

    _ENV["env"] = PinPressionEnv(manifest, split="all", config=_env_config(cfg))


def _run(task: tuple[str, str, float, int]) -> tuple[str, str, float, bool]:
    from curate.evaluation.episode import run_episode
    from curate.policies import get_policy

    name, oid, yaw, seed = task
    r = run_episode(_ENV["env"], get_policy(name), oid, seed, 0, None, None, yaw_deg=yaw)
    return name, oid, yaw, bool(r["success"])


def main(argv: list[str] | None = None) -> int:
    from curate.evaluation.stats import mcnemar_exact
    from curate.rl.validation import paired_counts, val_seed

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a training run's folder (its config.json)")
    ap.add_argument("--policies", nargs="+", default=DEFAULT_POLICIES)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="every episode's success, as JSON")
    a = ap.parse_args(argv)
    cfg = json.loads((a.run / "config.json").read_text())
    seed, ids, yaws = int(cfg["train"]["seed"]), cfg["val_objects"], cfg["train"]["val_yaws"]
    if not ids:
        print(f"{a.run}: the run has no validation objects", file=sys.stderr)
        return 2
    names = list(dict.fromkeys(["passive", *a.policies]))
    tasks = [(p, oid, float(y), val_seed(seed, oid, y)) for p in names for oid in ids for y in yaws]
    with get_context("spawn").Pool(max(1, a.workers), initializer=_init,
                                   initargs=(str(ROOT / cfg["train"]["manifest"]), cfg)) as pool:
        done = pool.map(_run, tasks, chunksize=4)
    res: dict[str, dict[tuple[str, float], bool]] = {p: {} for p in names}
    for p, oid, y, ok in done:
        res[p][(oid, y)] = ok
    keys = [(oid, float(y)) for oid in ids for y in yaws]
    rate = {p: 100.0 * sum(res[p][k] for k in keys) / len(keys) for p in names}
    progress = json.loads((a.run / "progress.json").read_text()) if (a.run / "progress.json").is_file() else {}
    logged = next((h.get("passive_val_S") for h in progress.get("history", []) if "passive_val_S" in h), None)
    print(f"{len(keys)} validation episodes ({len(ids)} objects x yaws {', '.join(f'{y:g}' for y in yaws)})")
    if logged is not None:
        same = abs(logged - rate["passive"]) < 1e-9
        print(f"passive: {rate['passive']:.1f}% (the run logged {logged:.1f}%: "
              f"{'the same episodes' if same else 'NOT the same episodes'})")
    for p in names[1:]:
        w, lo = paired_counts([res[p][k] for k in keys], [res["passive"][k] for k in keys])
        print(f"{p}: {rate[p]:.1f}%  vs passive {w} / {lo}, p = {mcnemar_exact(w, lo):.3g}")
    scripted = [p for p in names if p.startswith("scripted:")]
    if scripted:
        per_ep = 100.0 * sum(any(res[p][k] for p in scripted) for k in keys) / len(keys)
        per_obj = 100.0 * sum(max(sum(res[p][(oid, float(y))] for y in yaws) for p in scripted)
                              for oid in ids) / len(keys)
        print(f"best of the {len(scripted)} scripted strategies: per episode {per_ep:.1f}%, per object {per_obj:.1f}%")
    if a.out:
        a.out.write_text(json.dumps({p: {f"{oid}@{y:g}": v for (oid, y), v in d.items()} for p, d in res.items()},
                                    indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
