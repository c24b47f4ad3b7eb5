"""Which reading of the paper's simulator explains its baseline rows (issue #28)?

Runs the baselines ``passive``, ``wsg50``, ``wsg50-f2f`` and ``random`` under each candidate
reading in :data:`READINGS`, on the same episodes (one per object, yaw uniform in +-45 deg,
seed 0), and prints S per dataset against the paper's Table 1, with each reading's squared
error. Every reading rests on the paper's text, Fit2Form's released code
(real-stanford/fit2form) or PyBullet's defaults; its ``source`` says which, and
docs/physics.md ("Calibration") has the table and the verdict.

    .venv/bin/python bench/calibrate.py --out /tmp/calibrate --sets real            # stage 1
    .venv/bin/python bench/calibrate.py --out /tmp/calibrate --sets real embedded \\
        --readings default f2f-lift-check ...                                      # stage 2

Stage 1 runs every reading on ``paper_real`` (YCB and KIT, the datasets the paper names);
stage 2 runs the readings that keep passive where it is on ``paper_embedded`` test, Chal-H and
Chal-T as well. Each evaluation is cached under ``OUT/cache`` by a hash of what decides its
episodes (the policy, its full EnvConfig, the manifest's sha256, the split, seed and episode
count): a reading that leaves a row's settings as they are reuses that row's episodes, since
fresh PyBullet worlds are bitwise deterministic, and an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ROWS = ("passive", "wsg50", "wsg50-f2f", "random")
"""The baseline rows of every reading."""

PAPER: dict[str, dict[str, tuple[int, int]]] = {
    # The paper's Table 1 as successes / episodes: its percentages are exact fractions of 79 YCB
    # and 129 KIT episodes (60.76% = 48/79, 55.81% = 72/129, ...), and of 97 on its own test set.
    "ycb": {"passive": (48, 79), "wsg50": (46, 79), "random": (28, 79), "policy": (64, 79)},
    "kit": {"passive": (72, 129), "wsg50": (53, 129), "random": (31, 129), "policy": (113, 129)},
    "test": {"passive": (59, 97), "wsg50": (35, 97)},
}
"""Paper rows: dataset -> row -> (successes, episodes). Its WSG50 row "closely follows the
implementation from Fit2Form"; both our WSG50 rows are set against it."""

SETS: dict[str, list[tuple[str, str, str]]] = {
    # group -> (manifest, split, the key its row has in PAPER and in the table)
    "real": [("manifests/paper_real.manifest.json", "tag:ycb", "ycb"),
             ("manifests/paper_real.manifest.json", "tag:kit", "kit")],
    "embedded": [("manifests/paper_embedded.manifest.json", "test", "test"),
                 ("manifests/paper_embedded.manifest.json", "tag:chal-h", "chal-h"),
                 ("manifests/paper_embedded.manifest.json", "tag:chal-t", "chal-t")],
}


@dataclass(frozen=True)
class Reading:
    """One candidate reading of the paper's simulator."""

    name: str
    """Stable name, used on the command line and in the tables."""
    source: str
    """What it rests on: the paper's text, a file of Fit2Form's code, or a PyBullet default."""
    env: dict[str, Any] = field(default_factory=dict)
    """EnvConfig fields every row runs under (a row's own definition still wins, so
    ``wsg50-f2f`` keeps Fit2Form's finger frictions and 1 N)."""
    per_row: dict[str, dict[str, Any]] = field(default_factory=dict)
    """EnvConfig fields for one row only, over its own definition."""
    swap: dict[str, str] = field(default_factory=dict)
    """Row -> the policy that stands for it under this reading."""
    same_as: str = ""
    """A reading that the simulator cannot tell from another: ``check`` proves it, and its rows
    are that reading's episodes."""


READINGS: tuple[Reading, ...] = (
    Reading("default", "the bench as documented (docs/physics.md): 0.5 N per pin, gripper "
            "friction 1.0 so each contact's coefficient is the paper's 0.2"),
    Reading("pybullet-mu-0.5", "PyBullet's default lateral friction, 0.5, on every gripper body "
            "(a URDF link with no <contact> gets btCollisionObject's 0.5): contact mu 0.1",
            env={"pin_lateral_friction": 0.5}),
    Reading("mu-0.2-both", "the paper's 'lateral friction 0.2' read as every body's, the gripper's "
            "too: contact mu 0.04", env={"pin_lateral_friction": 0.2}),
    Reading("f2f-finger-friction", "Fit2Form's finger <contact>: lateral 1, rolling 1, spinning 1 "
            "(environment/urdfTemplates.py, wsg50_template), on every gripper body",
            env={"pin_rolling_friction": 1.0, "pin_spinning_friction": 1.0}),
    Reading("force-per-finger", "the paper's 0.5 N read as each finger's total, shared by its "
            "pins (the WSG50 then gets 0.5 N per jaw)", env={"force_mode": "total"}),
    Reading("f2f-contact-erp", "Fit2Form's object <contact>: contact_erp 1.0, contact_cfm 0.0 "
            "(environment/urdfTemplates.py, grasp_object_template)", same_as="default"),
    Reading("f2f-lift-check", "Fit2Form's lift and success test: the gripper rises 0.02 units "
            "per physics step in its 10x world (WSG50.move_to_height; 0.48 m/s here), then "
            "check_grasp steps 200 times and asks only that the object still touch the gripper "
            "(GraspSimulationEnv.check_grasp)",
            env={"lift_speed_mps": 0.48, "hold_s": 200 / 240, "success_rule": "touching"}),
    Reading("friction-anchor", "PyBullet's friction anchor on every gripper body "
            "(changeDynamics frictionAnchor=1; URDF <friction_anchor/>)",
            env={"pin_friction_anchor": True}),
    Reading("f2f-floor", "Fit2Form's approach: WSG50.move_to_floor lowers the gripper until it "
            "touches the floor, then raises it in 0.01-unit steps (1 mm here) until it is free: "
            "the fingers' bottom at most 1 mm up, against the bench's 2 mm",
            env={"ground_clearance_m": 0.001}),
    Reading("f2f-class-force", "Fit2Form's WSG50 class default, max_grasp_force=3 N per jaw "
            "(environment/WSG50.py; its configs pass 1.0)", per_row={"wsg50-f2f": {"force_n": 3.0}}),
    Reading("random-gtl", "the paper's random baseline read as random pin positions: each pin's "
            "target uniform in its travel, held for two ground steps, then grasp-then-lift "
            "(random-gtl:2), against today's random motion at every step",
            swap={"random": "random-gtl:2"}),
)
READING_NAMES = tuple(r.name for r in READINGS)


def urdf_contact_erp_ignored() -> bool:
    """True when PyBullet gives bitwise the same trajectory for a URDF whose <contact> carries
    contact_erp / contact_cfm as for one without (so Fit2Form's ERP 1 / CFM 0 is a no-op).

    A 4 cm, 50 g box dropped tilted onto plane.urdf, 300 steps, with no tags, with ERP 1 / CFM
    0, and with ERP 0.01 (a value far enough off that any effect would show)."""
    import tempfile

    import pybullet as p
    import pybullet_data

    def drop(extra: str) -> list[Any]:
        urdf = ('<robot name="b"><link name="l"><contact><lateral_friction value="0.2"/>'
                f'{extra}</contact><inertial><mass value="0.05"/><inertia ixx="1e-5" iyy="1e-5" '
                'izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial><collision><geometry>'
                '<box size="0.04 0.04 0.04"/></geometry></collision></link></robot>')
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "b.urdf"
            path.write_text(urdf)
            c = p.connect(p.DIRECT)
            try:
                p.setGravity(0, 0, -9.81, physicsClientId=c)
                p.loadURDF(str(Path(pybullet_data.getDataPath()) / "plane.urdf"), physicsClientId=c)
                b = p.loadURDF(str(path), [0, 0, 0.05], [0.1, 0.2, 0, 1], physicsClientId=c)
                out = []
                for _ in range(300):
                    p.stepSimulation(physicsClientId=c)
                    out.append(p.getBasePositionAndOrientation(b, physicsClientId=c))
                return out
            finally:
                p.disconnect(physicsClientId=c)

    plain = drop("")
    return all(drop(x) == plain for x in ('<contact_erp value="1.0"/><contact_cfm value="0.0"/>',
                                         '<contact_erp value="0.01"/>'))


def row_setup(reading: Reading, row: str, yaw_range_deg: float) -> tuple[Any, Any]:
    """(policy, EnvConfig) of ``row`` under ``reading``."""
    from curate.policies import get_policy
    from curate.sim.env import EnvConfig

    pol = get_policy(reading.swap.get(row, row))
    cfg = EnvConfig(gripper=pol.gripper, yaw_range_deg=yaw_range_deg, **reading.env)
    # A row's own definition (wsg50-f2f: Fit2Form's 1 N and finger frictions) is not a reading
    # of the paper's simulator, so it wins over the reading's env.
    cfg = dataclasses.replace(cfg, **(getattr(pol, "env_overrides", {}) or {}))
    cfg = dataclasses.replace(cfg, **reading.per_row.get(row, {}))
    return pol, cfg


def cache_key(pol: Any, cfg: Any, manifest: str, split: str, seed: int, epo: int) -> str:
    """Hash of what decides an evaluation's episodes."""
    from curate.evaluation.eval import env_config_dict
    from curate.fileio import sha256_file

    doc = {"policy": pol.name, "env": env_config_dict(cfg), "manifest": sha256_file(manifest),
           "split": split, "seed": seed, "episodes_per_object": epo}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:20]


def run_cell(reading: Reading, row: str, manifest: str, split: str, args: argparse.Namespace) -> dict[str, Any]:
    """One row's table under one reading on one split (cached)."""
    from curate.evaluation.eval import evaluate
    from curate.evaluation.metrics import write_table

    pol, cfg = row_setup(reading, row, args.yaw_range_deg)
    key = cache_key(pol, cfg, manifest, split, args.seed, args.episodes_per_object)
    path = Path(args.out) / "cache" / f"{key}.json"
    if path.is_file():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    table, _ = evaluate(manifest, split, pol, config=cfg, workers=args.workers, seed=args.seed,
                        episodes_per_object=args.episodes_per_object, log_dir=None, progress=False)
    wall = time.perf_counter() - t0
    table = {**table, "calibrate": {"reading": reading.name, "row": row, "key": key,
                                     "wall_s": round(wall, 1)}}
    write_table(table, path)
    print(f"  {reading.name:20s} {row:10s} {split:12s} S {table['overall']['S']:5.1f}% "
          f"n {len(table['episodes'])} ({wall:.0f} s)", flush=True)
    return table


def _counts(table: dict[str, Any]) -> tuple[int, int]:
    eps = table["episodes"]
    return sum(bool(e["success"]) for e in eps), len(eps)


def fisher_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact p of two independent proportions."""
    from scipy.stats import fisher_exact

    return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]])[1])


def paired_p(a: dict[str, Any], b: dict[str, Any]) -> tuple[int, int, float]:
    """Wins of a, wins of b and the exact McNemar p over the same episodes."""
    from curate.evaluation.stats import mcnemar_exact

    sb = {e["episode"]: bool(e["success"]) for e in b["episodes"]}
    wa = wb = 0
    for e in a["episodes"]:
        x, y = bool(e["success"]), sb[e["episode"]]
        wa += x and not y
        wb += y and not x
    return wa, wb, mcnemar_exact(wa, wb)


def summarise(cells: dict[tuple[str, str, str], dict[str, Any]], readings: list[Reading],
              keys: list[str]) -> dict[str, Any]:
    """Per reading: S per (set, row), squared errors against the paper, and the fit tests."""
    out: dict[str, Any] = {}
    for r in readings:
        rows: dict[str, dict[str, Any]] = {}
        for k in keys:
            for row in ROWS:
                t = cells.get((r.name, k, row))
                if t is None:
                    continue
                s, n = _counts(t)
                cell: dict[str, Any] = {"S": round(100.0 * s / n, 2), "k": s, "n": n,
                                        "S_ci": t["overall"]["S_ci"]}
                prow = "wsg50" if row.startswith("wsg50") else row
                if k in PAPER and prow in PAPER[k]:
                    pk, pn = PAPER[k][prow]
                    cell["paper"] = round(100.0 * pk / pn, 2)
                    cell["sq_err"] = round((cell["S"] - cell["paper"]) ** 2, 2)
                    cell["fisher_p"] = fisher_p(s, n, pk, pn)
                base = cells.get(("default", k, row))
                if base is not None and r.name != "default":
                    wa, wb, p = paired_p(t, base)
                    cell["vs_default"] = {"wins": wa, "losses": wb, "p": p}
                rows[f"{k}/{row}"] = cell
        out[r.name] = {"source": r.source, "cells": rows, **_errors(rows)}
    return out


def _errors(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Squared errors over YCB and KIT: passive + random + one WSG50 row (ours at 8 N, or
    Fit2Form's), and whether every such cell is within the paper's sampling error."""
    res: dict[str, Any] = {}
    for wsg in ("wsg50", "wsg50-f2f"):
        names = [f"{d}/{row}" for d in ("ycb", "kit") for row in ("passive", wsg, "random")]
        have = [rows[c] for c in names if c in rows and "sq_err" in rows[c]]
        if len(have) == len(names):
            res[f"sse_{wsg}"] = round(sum(c["sq_err"] for c in have), 1)
            res[f"fits_{wsg}"] = all(c["fisher_p"] >= 0.05 for c in have)
    # "Keeps passive where it is": today's passive is the row that agrees with the paper, so a
    # reading must not move it, paired on the same episodes (exact McNemar p >= 0.05 on each
    # dataset). Its distance from the paper's passive is in the squared error.
    passive = [rows[c] for c in ("ycb/passive", "kit/passive") if c in rows]
    res["passive_kept"] = bool(passive) and all(c.get("vs_default", {}).get("p", 1.0) >= 0.05 for c in passive)
    return res


def to_markdown(summary: dict[str, Any], keys: list[str]) -> str:
    """The calibration table: one line per reading, S per (set, row), the errors."""
    lines = []
    cols = [f"{k}/{row}" for k in keys for row in ROWS]
    paper = ["**paper**"] + [_paper_cell(c) for c in cols] + ["", "", ""]
    lines.append("| reading | " + " | ".join(cols) + " | SSE (wsg50) | SSE (wsg50-f2f) | passive kept |")
    lines.append("|" + "---|" * (len(cols) + 4))
    lines.append("| " + " | ".join(paper) + " |")
    for name, r in summary.items():
        cells = []
        for c in cols:
            x = r["cells"].get(c)
            if x is None:
                cells.append("–")
                continue
            mark = "" if "fisher_p" not in x else (" ✓" if x["fisher_p"] >= 0.05 else "")
            cells.append(f"{x['S']:.1f}{mark}")
        lines.append(f"| {name} | " + " | ".join(cells)
                     + f" | {r.get('sse_wsg50', '–')} | {r.get('sse_wsg50-f2f', '–')} | "
                     + ("yes" if r.get("passive_kept") else "no") + " |")
    return "\n".join(lines) + "\n"


def _paper_cell(col: str) -> str:
    k, row = col.split("/")
    prow = "wsg50" if row.startswith("wsg50") else row
    if k in PAPER and prow in PAPER[k]:
        pk, pn = PAPER[k][prow]
        return f"{100.0 * pk / pn:.1f}"
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder of the cached tables and the summary")
    ap.add_argument("--sets", nargs="+", default=["real"], choices=sorted(SETS))
    ap.add_argument("--readings", nargs="+", default=list(READING_NAMES), choices=READING_NAMES)
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    ap.add_argument("--episodes-per-object", type=int, default=1)
    ap.add_argument("--yaw-range-deg", type=float, default=45.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--md", help="also write the markdown table here")
    ap.add_argument("--screen", action="store_true",
                    help="run the sets after 'real' only for the readings that keep passive on it")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    by_name = {r.name: r for r in READINGS}
    readings = [by_name[n] for n in args.readings]
    if "default" not in args.readings:
        readings.insert(0, by_name["default"])
    erp_ignored = urdf_contact_erp_ignored()
    print(f"PyBullet ignores URDF contact_erp / contact_cfm: {erp_ignored}", flush=True)
    cells: dict[tuple[str, str, str], dict[str, Any]] = {}
    keys: list[str] = []
    t0 = time.perf_counter()
    for group in args.sets:
        active = readings
        if args.screen and group != "real" and "real" in args.sets:
            # Successive halving: a reading that moves passive on the paper's own datasets has
            # failed already; only the others are worth the paper-scale splits.
            real = summarise(cells, readings, [k for _, _, k in SETS["real"]])
            active = [r for r in readings if r.name == "default" or real[r.name].get("passive_kept")]
            print(f"screened for {group}: {', '.join(r.name for r in active)}", flush=True)
        for manifest, split, key in SETS[group]:
            keys.append(key)
            for r in active:
                if r.same_as:
                    if not erp_ignored:
                        print(f"  {r.name}: PyBullet reads these tags here; not modelled, skipped")
                        continue
                    src = by_name[r.same_as]
                else:
                    src = r
                for row in args.rows:
                    cells[(r.name, key, row)] = run_cell(src, row, manifest, split, args)
    summary = summarise(cells, readings, keys)
    doc = {"settings": {"episodes_per_object": args.episodes_per_object, "yaw_range_deg": args.yaw_range_deg,
                        "seed": args.seed, "sets": args.sets, "screen": args.screen,
                        "urdf_contact_erp_ignored": erp_ignored},
           "paper": PAPER, "readings": summary, "wall_s": round(time.perf_counter() - t0, 1)}
    (out / "calibrate.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    md = to_markdown(summary, keys)
    print(md)
    if args.md:
        Path(args.md).write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
