"""A policy on the episodes of an expert table, paired with the table's passive episode and
its per-episode oracle on each (``curate expert-validate``, ``curate train-chooser``).

Every (object, yaw) unit of the table that has a passive row is run once with the policy, at
the unit's yaw and seed, in the expert's env (:func:`curate.rl.expert.table.expert_env`). Each
evaluation episode is one episode: the policy never tries candidates in the simulator. The
report gives S with its Wilson interval for the policy, passive and the oracle, the paired wins
and losses against passive with the exact McNemar p, and the share of the oracle's gain over
passive that the policy reached (the #29 minimum asks for half).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

_V: dict[str, Any] = {}


def _init(manifest: str, split: str, load: Callable[[str], Any], policy: str) -> None:
    from curate.rl.expert.table import expert_env

    _V["pol"] = load(policy)
    _V["env"] = expert_env(manifest, split, _V["pol"])


def _episode(unit: tuple[str, int, float, int]) -> dict[str, Any]:
    from curate.evaluation.episode import run_episode

    oid, j, yaw, seed = unit
    r = run_episode(_V["env"], _V["pol"], oid, seed, 0, None, None, yaw_deg=yaw)
    return {"object": oid, "yaw_index": j, "success": bool(r["success"]),
            "choice": getattr(_V["pol"], "last_choice", None)}


def table_units(val_table: Path) -> tuple[dict[str, Any], dict[tuple[str, int], dict[str, dict[str, Any]]]]:
    """The table's settings and its rows by unit, then candidate."""
    from curate.rl.expert.table import Table

    meta = json.loads((val_table / "expert.json").read_text())["settings"]
    by: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}
    for r in Table(val_table, 256).load():
        by.setdefault((r["object"], int(r["yaw_index"])), {})[r["candidate"]] = r
    return meta, by


def validate_policy(policy: str, val_table: Path, workers: int, load: Callable[[str], Any]) -> dict[str, Any]:
    """``load(policy)`` on every unit of ``val_table``; returns the report (module docstring)
    with one record per unit. ``load`` is a module-level function (the workers call it):
    ``curate.policies.get_policy`` for any policy, ``load_chooser`` for a chooser folder."""
    from scipy.stats import binomtest

    from curate.build.backends import LOCAL, map_unordered
    from curate.errors import CurateError
    from curate.evaluation.stats import wilson_interval

    pol = load(policy)  # a policy that does not load fails here, not in every worker
    if getattr(pol, "gripper", "pin") != "pin":
        raise CurateError(f"{policy}: a {pol.gripper} policy; an expert table's episodes are pin-gripper episodes")
    if not (val_table / "expert.json").is_file():
        raise CurateError(f"{val_table}: no expert.json; --table takes the folder of a curate expert table")
    meta, by = table_units(val_table)
    keys = sorted(k for k in by if "passive" in by[k])
    if not keys:
        raise CurateError(f"{val_table}: the table has no passive rows to pair with")
    units = [(k[0], k[1], by[k]["passive"]["yaw_deg"], by[k]["passive"]["seed"]) for k in keys]
    got = {(o["object"], o["yaw_index"]): o for o in map_unordered(
        _episode, units, workers, _init, (meta["manifest"], meta["split"], load, policy), LOCAL)}
    n = len(keys)
    ours = [got[k]["success"] for k in keys]
    passive = [bool(by[k]["passive"]["success"]) for k in keys]
    oracle = [any(r["success"] for r in by[k].values()) for k in keys]
    wins = sum(a and not b for a, b in zip(ours, passive))
    losses = sum(b and not a for a, b in zip(ours, passive))
    choices: dict[str, int] = {}
    for k in keys:
        if got[k]["choice"] is not None:
            choices[got[k]["choice"]] = choices.get(got[k]["choice"], 0) + 1

    def s(v: list[bool]) -> dict[str, Any]:
        return {"S": round(100 * sum(v) / n, 1), "ci": [round(100 * x, 1) for x in wilson_interval(sum(v), n)]}

    gain_o = (sum(oracle) - sum(passive)) / n
    gain = (sum(ours) - sum(passive)) / n
    return {"policy_name": policy, "table": str(val_table), "split": meta["split"], "units": n,
            "objects": len({k[0] for k in keys}), "policy": s(ours), "passive": s(passive), "oracle": s(oracle),
            "wins": wins, "losses": losses,
            "mcnemar_p": round(float(binomtest(wins, wins + losses).pvalue), 4) if wins + losses else 1.0,
            "share_of_oracle_gain": round(gain / gain_o, 3) if gain_o > 0 else None,
            "choices": dict(sorted(choices.items(), key=lambda kv: -kv[1])),
            "per_unit": [{"object": k[0], "yaw_index": k[1], "choice": got[k]["choice"], "success": got[k]["success"],
                          "passive": by[k]["passive"]["success"], "oracle": o} for k, o in zip(keys, oracle)]}


def summary_line(v: dict[str, Any]) -> str:
    """One line: S of the policy, passive and oracle, the paired counts, the oracle share."""
    share = v["share_of_oracle_gain"]
    return (f"{v['policy_name']}: {v['units']} episodes on {v['objects']} objects: {v['policy']['S']}% "
            f"{v['policy']['ci']}, passive {v['passive']['S']}%, oracle {v['oracle']['S']}%; "
            f"{v['wins']} wins / {v['losses']} losses against passive, p = {v['mcnemar_p']}; "
            f"{'-' if share is None else share} of the oracle's gain")
