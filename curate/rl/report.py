"""The comparison table of a trained policy: the policy beside the baselines on the same
objects, seeds and settings, with paired tests (``eval.json`` / ``eval.md`` of a policy folder).

    python -m curate.rl.report --policy policies/NAME --manifest M \
        [--splits test tag:chal-h tag:chal-t] [--baselines passive wsg50 random] \
        [--episodes-per-object K] [--yaw-range-deg Y] [--workers 2] [--noise]

A baseline may also be a policy folder (a student's teacher). ``--noise`` runs the policy once
more with the sensor noise on, for a camera student.

Every row runs ``curate.evaluation.eval.evaluate`` with the same ``EnvConfig`` (the documented physics;
only the gripper differs for the WSG50, and the encoder the policy was trained with), the
same run seed and so the same episode seeds and yaws. Each baseline is then paired with the
policy episode by episode (``curate.evaluation.compare``): wins, losses, exact McNemar p and the paired
difference in S with its interval. The per-episode tables are kept under ``eval/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from curate.errors import CurateError
from curate.rl.config import NOISE_FIELDS, SIM2REAL_NOISE


def policy_report(policy: str | Path, manifest: str | Path, *, splits: list[str], baselines: list[str],
                  episodes_per_object: int = 1, yaw_range_deg: float = 0.0, workers: int = 2, seed: int = 0,
                  log_policy: bool = True, progress: bool = True,
                  baseline_tables: str | Path | None = None,
                  noise: dict[str, float] | None = None) -> dict[str, Any]:
    """Evaluate the policy and the baselines on each split; write eval.json, eval.md and the
    per-run tables into the policy folder. Returns the eval.json document.

    ``baseline_tables``: a folder of baseline tables as ``bench/baselines_table.py`` writes
    them (``<baseline>/<split>.json``); a baseline whose table is there with the same episodes
    per object, yaw range and seed is read from it instead of run again (the same episodes:
    the pairing checks their objects and seeds).

    A baseline may be a policy folder (a camera student's teacher, say): it is loaded and run
    like the policy, and its row and pairing carry the folder's name.

    ``noise``: EnvConfig sensor-noise fields (``curate.rl.config.SIM2REAL_NOISE``, say). The
    policy then runs each split a second time with them set, on the same episodes, and the
    split's block gains ``"noise"``: the settings, that row, and its pairing with the noise-free
    policy and with every baseline. The baselines are not re-run: noise only touches the camera
    student's observation, and no baseline reads it."""
    from curate.evaluation.baselines import get_baseline
    from curate.evaluation.compare import compare_tables
    from curate.evaluation.eval import evaluate, run_name
    from curate.evaluation.metrics import write_table
    from curate.rl.policy import load_policy
    from curate.sim.env import EnvConfig

    pdir = Path(policy)
    if not pdir.is_dir():
        raise CurateError(f"{pdir}: not a policy folder")
    out_dir = pdir / "eval"
    doc: dict[str, Any] = {
        "policy": pdir.name, "manifest": str(manifest), "episodes_per_object": episodes_per_object,
        "yaw_range_deg": yaw_range_deg, "seed": seed, "splits": {},
    }
    pol = load_policy(str(pdir))
    runs: dict[str, Any] = {str(pdir): pol}
    labels = {str(pdir): pdir.name}
    for name in baselines:
        runs[name] = get_baseline(name)
        labels[name] = name
        if runs[name] is None and Path(name).is_dir():
            runs[name], labels[name] = load_policy(name), Path(name).name
        if runs[name] is None:
            raise CurateError(f"{name!r} is neither a baseline (curate.evaluation.baselines.BASELINES) "
                              "nor a policy folder")
    if len(set(labels.values())) < len(labels):
        raise CurateError(f"two rows would share a name: {sorted(labels.values())}")
    if noise:
        bad = sorted(set(noise) - set(NOISE_FIELDS))
        if bad:
            raise CurateError(f"not sensor-noise fields: {bad} (choose from {', '.join(NOISE_FIELDS)})")
    for split in splits:
        rows: dict[str, Any] = {}
        paths: dict[str, Path] = {}
        for name in [str(pdir), *baselines]:
            # evaluate() adds the policy's own env settings (its encoder, an ablation's mode).
            gripper = runs[name].gripper
            cfg = EnvConfig(gripper=gripper, yaw_range_deg=yaw_range_deg)
            label = labels[name]
            log_dir = None
            if log_policy and name == str(pdir):
                log_dir = Path("logs") / run_name(label, split, seed, Path(manifest).name.split(".")[0])
            table = _stored_baseline(baseline_tables, name, split, episodes_per_object, yaw_range_deg, seed) \
                if name != str(pdir) else None
            if table is None:
                table, _ = evaluate(manifest, split, runs[name], config=cfg, episodes_per_object=episodes_per_object,
                                    workers=workers, seed=seed, log_dir=log_dir, progress=progress)
            path = out_dir / f"{split.replace(':', '-')}-{label}.json"
            write_table(table, path)
            paths[label] = path
            rows[label] = _row(table)
            if log_dir is not None:
                rows[label]["logs"] = str(log_dir)
        paired = {}
        for b in baselines:
            c = compare_tables(paths[pdir.name], paths[labels[b]])
            paired[labels[b]] = c["overall"]
        doc["splits"][split] = {"rows": rows, "paired_vs": paired, "env": dataclasses.asdict(EnvConfig(yaw_range_deg=yaw_range_deg))}
        if noise:
            doc["splits"][split]["noise"] = _noise_block(
                pol, pdir.name, manifest, split, noise, paths, [labels[b] for b in baselines], out_dir,
                episodes_per_object=episodes_per_object, yaw_range_deg=yaw_range_deg, workers=workers,
                seed=seed, progress=progress)
        if split == "tag:chal-h":
            doc["splits"][split]["height_bands"] = height_bands(manifest, paths)
    (pdir / "eval.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    (pdir / "eval.md").write_text(to_markdown(doc))
    return doc


def _row(table: dict[str, Any]) -> dict[str, Any]:
    """A table's overall figures as eval.json keeps them for one row."""
    return {k: table["overall"].get(k) for k in ("n", "S", "S_ci", "Q1", "T", "GwL", "GtL")}


def _noise_block(pol: Any, label: str, manifest: str | Path, split: str, noise: dict[str, float],
                 paths: dict[str, Path], baselines: list[str], out_dir: Path, *, episodes_per_object: int,
                 yaw_range_deg: float, workers: int, seed: int, progress: bool) -> dict[str, Any]:
    """The policy once more on the split's episodes with the sensor noise on: its row, and its
    pairing with the noise-free run (``label``) and with each baseline."""
    from curate.evaluation.compare import compare_tables
    from curate.evaluation.eval import evaluate
    from curate.evaluation.metrics import write_table
    from curate.sim.env import EnvConfig

    cfg = EnvConfig(gripper=pol.gripper, yaw_range_deg=yaw_range_deg, **noise)
    table, _ = evaluate(manifest, split, pol, config=cfg, episodes_per_object=episodes_per_object,
                        workers=workers, seed=seed, progress=progress)
    path = out_dir / f"{split.replace(':', '-')}-{label}-noise.json"
    write_table(table, path)
    paired = {}
    for other in [label, *baselines]:
        paired[other] = compare_tables(path, paths[other])["overall"]
    return {"settings": dict(sorted(noise.items())),
            "row": _row(table),
            "paired_vs": paired}


def _stored_baseline(folder: str | Path | None, name: str, split: str, episodes_per_object: int,
                     yaw_range_deg: float, seed: int) -> dict[str, Any] | None:
    """A baseline's stored table with these settings, or None."""
    from curate.evaluation.eval import safe_name

    if folder is None:
        return None
    path = Path(folder) / safe_name(name) / f"{safe_name(split)}.json"
    if not path.is_file():
        return None
    table = json.loads(path.read_text())
    want = {"episodes_per_object": episodes_per_object, "yaw_range_deg": yaw_range_deg, "seed": seed}
    return table if table.get("bench_settings") == want else None


def lowest_tip_centre_m(grid: int = 4) -> float:
    """Height of the bottom pin row's tip-sphere centres above the ground at the start (9 mm for
    the default gripper): the tips cannot get under an object lower than this."""
    from curate.sim.gripper import GripperSpec, pin_layout

    spec = GripperSpec(grid=grid)
    faces, _ = pin_layout(spec)
    return float(spec.center_height_m + faces[:, 2].min())


def height_bands(manifest: str | Path, tables: dict[str, Path]) -> dict[str, Any]:
    """S of every row on the objects below and at or above the lowest pin-tip centre (their
    resting height, ``extents_m[2]``): ``{"limit_m", "below": {row: {n, S}}, "above": ...}``."""
    from curate.manifest import load_manifest

    low = lowest_tip_centre_m()
    height = {o["id"]: float(o["extents_m"][2]) for o in load_manifest(Path(manifest)).get("objects") or []}
    out: dict[str, Any] = {"limit_m": low, "below": {}, "above": {}}
    for label, path in tables.items():
        eps = json.loads(Path(path).read_text())["episodes"]
        for band, keep in (("below", lambda h: h < low), ("above", lambda h: h >= low)):
            sel = [e for e in eps if keep(height[e["object_id"]])]
            out[band][label] = {"n": len(sel), "objects": len({e["object_id"] for e in sel}),
                                "S": 100.0 * sum(e["success"] for e in sel) / len(sel) if sel else None}
    return out


def stretch_table(progress: dict[str, Any]) -> str:
    """The training budget of a run, stretch by stretch and in total, as a Markdown table
    (from ``progress.json``'s ``stretches``)."""
    rows = ["| stretch | began (UTC) | from | transitions | updates | episodes | wall | lost on resume |",
            "|---|---|---|---|---|---|---|---|"]
    tot = {"transitions": 0, "updates": 0, "episodes": 0, "wall_s": 0.0}
    for i, st in enumerate(progress.get("stretches") or [], 1):
        for k in tot:
            tot[k] += st.get(k, 0)
        rows.append(f"| {i} | {st.get('began', '')} | {st.get('from', '')} | {st.get('transitions', 0):,} | "
                    f"{st.get('updates', 0):,} | {st.get('episodes', 0):,} | {st.get('wall_s', 0.0) / 3600:.2f} h | "
                    f"{'; '.join(st.get('lost') or []) or 'nothing'} |")
    rows.append(f"| total | | | {tot['transitions']:,} | {tot['updates']:,} | {tot['episodes']:,} | "
                f"{tot['wall_s'] / 3600:.2f} h | |")
    return "\n".join(rows) + "\n"


def _pct(v: Any) -> str:
    return "–" if v is None else f"{v:.1f}"


def _paired_line(name: str, c: dict[str, Any]) -> str:
    """One row of a paired table (``compare_tables``' overall block) in Markdown."""
    return (f"| {name} | {c['wins']} | {c['losses']} | {c['ties']} | {c['diff']:+.1f} | "
            f"[{c['diff_ci'][0]:+.1f}, {c['diff_ci'][1]:+.1f}] | {c['p_mcnemar']:.3g} |")


def to_markdown(doc: dict[str, Any]) -> str:
    """The eval.json document as Markdown tables, one per split."""
    lines = [f"# {doc['policy']}: evaluation", "",
             f"Manifest `{doc['manifest']}`, {doc['episodes_per_object']} episode(s) per object, "
             f"yaw uniform in ±{doc['yaw_range_deg']:g}°, run seed {doc['seed']}; every row ran the same "
             "episodes (objects, seeds, yaws) under the physics of docs/physics.md.", ""]
    for split, block in doc["splits"].items():
        lines += [f"## {split}", "", "| policy | n | S (%) | S 95% CI | Q1 | T (s) | GwL (%) | GtL (%) |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in block["rows"].items():
            ci = r.get("S_ci") or [None, None]
            q1 = "–" if r.get("Q1") is None else f"{r['Q1']:.3f}"
            t = "–" if r.get("T") is None else f"{r['T']:.2f}"
            lines.append(f"| {name} | {r['n']} | {_pct(r['S'])} | [{_pct(ci[0])}, {_pct(ci[1])}] | {q1} | {t} | "
                         f"{_pct(r.get('GwL'))} | {_pct(r.get('GtL'))} |")
        lines += ["", f"Paired with {doc['policy']} (wins = the policy held and the baseline dropped):", "",
                  "| baseline | wins | losses | ties | S diff (points) | 95% CI | McNemar p |", "|---|---|---|---|---|---|---|"]
        lines += [_paired_line(b, c) for b, c in block["paired_vs"].items()]
        nb = block.get("noise")
        if nb:
            r = nb["row"]
            ci = r.get("S_ci") or [None, None]
            settings = ", ".join(f"`{k}` {v:g}" for k, v in nb["settings"].items())
            lines += ["", f"With the sensor noise on ({settings}), the same episodes: "
                      f"{doc['policy']} holds {_pct(r['S'])}% [{_pct(ci[0])}, {_pct(ci[1])}] (n {r['n']}).", "",
                      "| noisy against | wins | losses | ties | S diff (points) | 95% CI | McNemar p |",
                      "|---|---|---|---|---|---|---|"]
            lines += [_paired_line(f"{b} (noise off)" if b == doc["policy"] else b, c)
                      for b, c in nb["paired_vs"].items()]
        hb = block.get("height_bands")
        if hb:
            mm = 1000 * hb["limit_m"]
            lines += ["", f"By resting height, against the lowest pin-tip centre ({mm:.1f} mm):", "",
                      f"| policy | below {mm:.0f} mm: objects | S (%) | {mm:.0f} mm and above: objects | S (%) |",
                      "|---|---|---|---|---|"]
            for name in block["rows"]:
                lo, hi = hb["below"].get(name, {}), hb["above"].get(name, {})
                lines.append(f"| {name} | {lo.get('objects', 0)} | {_pct(lo.get('S'))} | {hi.get('objects', 0)} | "
                             f"{_pct(hi.get('S'))} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m curate.rl.report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--manifest", default=None, help="built manifest (needed unless --stretches)")
    ap.add_argument("--splits", nargs="+", default=["test", "tag:chal-h", "tag:chal-t"])
    ap.add_argument("--baselines", nargs="+", default=["passive", "wsg50", "random"])
    ap.add_argument("--episodes-per-object", type=int, default=1)
    ap.add_argument("--yaw-range-deg", type=float, default=0.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-log", dest="log", action="store_false", help="no MCAP logs of the policy's episodes")
    ap.add_argument("--baseline-tables", default=None,
                    help="folder of stored baseline tables (bench/baselines_table.py --out) to reuse")
    ap.add_argument("--noise", action="store_true",
                    help="run the policy a second time per split with the suggested sim-to-real sensor noise "
                         "(curate.rl.config.SIM2REAL_NOISE, docs/observation.md) and pair it (a camera student)")
    ap.add_argument("--stretches", action="store_true",
                    help="only print the run's budget, stretch by stretch (from its progress.json)")
    a = ap.parse_args(argv)
    if a.stretches:
        print(stretch_table(json.loads((Path(a.policy) / "progress.json").read_text())), end="")
        return 0
    if not a.manifest:
        ap.error("--manifest is required")
    try:
        doc = policy_report(a.policy, a.manifest, splits=a.splits, baselines=a.baselines,
                            episodes_per_object=a.episodes_per_object, yaw_range_deg=a.yaw_range_deg,
                            workers=a.workers, seed=a.seed, log_policy=a.log, baseline_tables=a.baseline_tables,
                            noise=dict(SIM2REAL_NOISE) if a.noise else None)
    except CurateError as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    print(to_markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
