"""``curate eval`` on the command line: flags, name resolution, and the printed table.

The command resolves each ``--policy`` with the registry (``curate.policies``) and hands the
object to :func:`curate.evaluation.eval.evaluate` or :func:`~curate.evaluation.eval.sweep`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from curate.errors import CurateError
from curate.evaluation.eval import (
    _OWN_FLAGS,
    SPLIT_HELP,
    SWEEPS,
    evaluate,
    run_name,
    sweep,
    sweep_policies,
)
from curate.policies import POLICY_HELP, get_policy


def _env_config_cls() -> type:
    from curate.sim.env import EnvConfig

    return EnvConfig


def configure_eval(p: argparse.ArgumentParser) -> None:
    from curate.cliutil import add_dataclass_args

    p.add_argument("--manifest", required=True, help="manifest JSON built by `curate build`")
    p.add_argument("--split", default="test", help=f"{SPLIT_HELP} (default: test)")
    p.add_argument("--policy", required=True, action="append",
                   help=f"{POLICY_HELP}; with --sweep it may be given more than "
                   "once to draw several policies in one plot")
    p.add_argument("--episodes", type=int, default=None, help="episodes to run (default: one per object)")
    p.add_argument("--episodes-per-object", type=int, default=None, metavar="K",
                   help="run K episodes per object, each with its own seed, and report per-object "
                   "success rates (the yaw differs between them only with --yaw-range-deg)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: 1; with --backend ray: the cluster's CPUs)")
    from curate.build.backends import add_backend_args

    add_backend_args(p)
    p.add_argument("--seed", type=int, default=0, help="run seed (default: 0)")
    p.add_argument("--log-dir", default=None, help="MCAP log folder (default: logs/<manifest>-<policy>-<split>-s<seed>)")
    p.add_argument("--no-log", dest="log", action="store_false", help="do not write MCAP logs")
    p.add_argument("--log-hz", type=float, default=20.0,
                   help="rate of the /motion and /tf messages between control steps, so the lift "
                   "plays in Foxglove (sim Hz; 0: control steps only; 240: every physics step; "
                   "default: 20)")
    p.add_argument("--log-camera", action="store_true",
                   help="log the in-hand camera (/camera/depth, /camera/rgb) in a state env too; a "
                   "student env (--observation student) always logs it")
    p.add_argument("--out", default=None, help="table JSON path; .md and .png go beside it "
                   "(default: <log-dir>/table.json)")
    p.add_argument("--sweep", choices=sorted(SWEEPS), default=None,
                   help="repeat the evaluation over one env setting: yaw (object rotation about z), "
                   "friction (object lateral friction), force (grasp force), grid (pin density)")
    p.add_argument("--sweep-values", type=float, nargs="+", default=None,
                   help="values of the swept setting (defaults: " + "; ".join(
                       f"{k}: {' '.join(f'{v:g}' for v in d)}" for k, (_, d, _) in SWEEPS.items()) + ")")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    g = p.add_argument_group("environment (EnvConfig)")
    cls = _env_config_cls()
    add_dataclass_args(g, cls, skip=_OWN_FLAGS)
    # None: take the gripper the policy drives.
    p.set_defaults(gripper=None)


def run_eval(args: argparse.Namespace) -> int:
    from curate.cliutil import dataclass_from_args
    from curate.evaluation.metrics import ci_width_line, to_text, write_table

    cls = _env_config_cls()
    policies = list(dict.fromkeys(args.policy))
    if len(policies) > 1 and not args.sweep:
        raise CurateError("several --policy values need --sweep (one table per policy otherwise: "
                          "run `curate eval` once per policy, then `curate compare`)")
    # Each policy drives its own gripper unless --gripper says otherwise.
    objs = {spec: get_policy(spec) for spec in policies}
    configs = {spec: dataclass_from_args(cls, args, gripper=args.gripper or pol.gripper)
               for spec, pol in objs.items()}
    from curate.build.backends import backend_from_args

    backend = backend_from_args(args)
    workers = args.workers or (backend.workers(None) if backend.is_ray else 1)
    mname = Path(args.manifest).name.split(".")[0]
    if getattr(args, "engine", "pybullet") != "pybullet":
        # A MuJoCo run must not overwrite the PyBullet run's default log folder.
        mname = f"{mname}-{args.engine}"
    name = run_name(policies[0] if len(policies) == 1 else "+".join(policies), args.split, args.seed,
                    manifest=mname)
    log_dir = Path(args.log_dir) if args.log_dir else Path("logs") / name
    if args.sweep:
        out_dir = Path(args.out).with_suffix("") if args.out else log_dir
        kw = dict(out_dir=out_dir, episodes=args.episodes, workers=workers, seed=args.seed,
                  log=args.log, progress=args.progress, episodes_per_object=args.episodes_per_object,
                  backend=backend, log_hz=args.log_hz, log_camera=args.log_camera)
        if len(policies) == 1:
            summary = sweep(args.sweep, args.sweep_values, configs[policies[0]], args.manifest,
                            args.split, objs[policies[0]], **kw)
            runs = {policies[0]: summary["tables"]}
        else:
            summary = sweep_policies(args.sweep, args.sweep_values,
                                     {s: (objs[s], configs[s]) for s in policies}, args.manifest,
                                     args.split, **kw)
            runs = summary["policies"]
        for pol, tables in runs.items():
            for t in tables:
                print(f"{pol}: {summary['field']} = {t['sweep']['value']}")
                print(to_text(t))
                print(ci_width_line(t))
                print()
        _warn_small([t for tables in runs.values() for t in tables])
        print(f"wrote {out_dir / f'sweep-{args.sweep}.json'}")
        return 0
    table, _ = evaluate(args.manifest, args.split, objs[policies[0]], config=configs[policies[0]],
                        episodes=args.episodes, workers=workers, seed=args.seed,
                        log_dir=log_dir if args.log else None, progress=args.progress,
                        log_hz=args.log_hz, episodes_per_object=args.episodes_per_object,
                        backend=backend, log_camera=args.log_camera)
    out = Path(args.out) if args.out else log_dir / "table.json"
    paths = write_table(table, out)
    print(to_text(table))
    print(ci_width_line(table))
    _warn_small([table])
    print("wrote " + ", ".join(map(str, paths)) + (f"; logs in {log_dir}" if args.log else ""))
    return 0


def _warn_small(tables: list[dict[str, Any]]) -> None:
    """One warning on stderr for the smallest of ``tables`` if it is under 30 episodes (the
    tables of a sweep share their episodes, so one warning says it for all)."""
    from curate.evaluation.metrics import small_table_warning

    if not tables:
        return
    msg = small_table_warning(min(tables, key=lambda t: t["overall"]["n"]))
    if msg:
        print(msg, file=sys.stderr)
