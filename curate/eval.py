"""``curate eval``: run a policy over a manifest split and print the paper's table.

Episodes are spread over worker processes (each builds its own env and policy once). Episode k
evaluates object ``ids[k % len(ids)]`` of the split (ids sorted) with seed
``derive_seed(seed, "episode", k)``, so the table does not depend on the number of workers.
``--episodes-per-object K`` runs ``K * len(ids)`` episodes, so each object gets K of them, each
with its own seed.
Every episode is logged to ``<log-dir>/<k>-<object>.mcap`` unless ``--no-log``.

Sweeps (``--sweep yaw|friction|force|grid``) repeat the evaluation for each value of one
``EnvConfig`` field and write one table per value plus a summary JSON and plot.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.seeding import derive_seed
from curate.store import sha256_file

log = logging.getLogger(__name__)

SPLIT_HELP = "train, test, tag:chal-h, tag:chal-t, all, or any split name in the manifest"

# name -> (EnvConfig field, default values, unit for the plot)
SWEEPS: dict[str, tuple[str, tuple[float, ...], str]] = {
    "yaw": ("yaw_range_deg", (0.0, 10.0, 20.0, 30.0, 40.0, 50.0), "object yaw range (± deg)"),
    "friction": ("object_lateral_friction", (0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0), "object lateral friction"),
    "force": ("force_n", (0.1, 0.25, 0.5, 1.0, 2.0), "grasp force (N)"),
    "grid": ("grid", (3, 4, 5), "pins per finger side"),
}

# Flags of `curate eval` itself: EnvConfig fields with these names are not turned into flags.
_OWN_FLAGS = {"manifest", "split", "policy", "episodes", "episodes_per_object", "workers", "seed",
              "log_dir", "out", "sweep", "sweep_values", "log", "progress", "backend", "address"}


# --------------------------------------------------------------------------- helpers
def code_version() -> str:
    """curate's version, plus the git commit when run from a checkout."""
    from curate import __version__

    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=5)
        if rev.returncode == 0 and rev.stdout.strip():
            return f"{__version__}+g{rev.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return __version__




def safe_name(s: str) -> str:
    """A file-name-safe version of ``s`` ("tag:chal-h" -> "tag-chal-h")."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "-", s).strip("-") or "x"


def run_name(policy: str, split: str, seed: int, manifest: str | None = None) -> str:
    """The default run folder name: ``[<manifest>-]<policy>-<split>-s<seed>``."""
    pol = Path(policy).stem if "/" in policy else policy
    return safe_name(f"{manifest + '-' if manifest else ''}{pol}-{split}-s{seed}")


def episode_seed(seed: int, episode: int) -> int:
    return derive_seed(seed, "episode", str(episode))


def env_config_dict(config: Any) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# --------------------------------------------------------------------------- one episode
def run_episode(
    env: Any,
    policy: Any,
    object_id: str,
    seed: int,
    episode: int,
    writer_factory: Callable[[dict[str, Any]], Any] | None = None,
    metadata: dict[str, Any] | None = None,
    on_step: Callable[[np.ndarray, np.ndarray, float, np.ndarray, bool, dict[str, Any]], None] | None = None,
    yaw_deg: float | None = None,
) -> dict[str, Any]:
    """Run one episode and return its result (``curate.metrics.episode_result``).

    A policy with a ``begin_episode(info)`` method gets the reset's ``info`` (object id,
    point cloud) before its first action. ``on_step(obs, action, reward, next_obs,
    terminated, info)`` is called after every step (the RL trainer collects transitions so).
    ``yaw_deg`` fixes the object's yaw (else the env's seeded draw).

    Args:
        env: a ``PinPressionEnv``.
        policy: a ``curate.baselines.Policy``.
        object_id: manifest id of the object to grasp.
        seed: the env reset seed (the policy is reset with a seed derived from it).
        episode: the episode index (recorded in the result).
        writer_factory: called with the episode's metadata, returns an ``EpisodeWriter``;
            None logs nothing.
        metadata: run-level metadata merged into the episode's metadata record.
    """
    from curate.metrics import episode_result

    obs, info = env.reset(seed=int(seed), options={"object": object_id, "yaw_deg": yaw_deg})
    policy.reset(derive_seed(seed, "policy"))
    if hasattr(policy, "begin_episode"):
        policy.begin_episode(info)
    writer = None
    if writer_factory is not None:
        meta = dict(metadata or {})
        meta.update({"episode": int(episode), "seed": int(seed), "object_id": object_id,
                     "dataset": info.get("dataset", object_id.split("/")[0])})
        writer = writer_factory(meta)
    hz = float((metadata or {}).get("log_hz", 0.0) or 0.0)
    if writer is not None and hz > 0:
        every = max(1, int(round(env.config.physics_hz / hz)))
        ticks = [0]

        def log_motion(e: Any) -> None:
            ticks[0] += 1
            if ticks[0] % every == 0:
                snap = e.snapshot()
                writer.motion(e.step_index, snap["t"], snap)

        env.physics_hook = log_motion
    try:
        if writer is not None:
            visual = _visual_path(env)
            if visual is not None:
                writer.mesh(visual)
            snap = env.snapshot()
            writer.record(0, snap["t"], log_parts(env, obs), info, snap, pin_tips=pin_tip_centres(env, obs))
        total = 0.0
        steps = 0
        terminated = truncated = False
        while not (terminated or truncated):
            action = np.asarray(policy.act(obs), dtype=np.float32)
            prev = obs
            obs, reward, terminated, truncated, info = env.step(action)
            if on_step is not None:
                on_step(prev, action, float(reward), obs, bool(terminated), info)
            steps += 1
            total += float(reward)
            if writer is not None:
                snap = env.snapshot()
                writer.record(steps, snap["t"], log_parts(env, obs), info, snap, action=action,
                              reward=float(reward), terminated=bool(terminated),
                              truncated=bool(truncated), pin_tips=pin_tip_centres(env, obs))
        result = episode_result(info, episode=episode, seed=seed, steps=steps, episode_return=total)
        if writer is not None:
            writer.result(result, env.snapshot()["t"])
    finally:
        env.physics_hook = None
        if writer is not None:
            writer.close()
    return result


def _visual_path(env: Any) -> Path | None:
    from curate.manifest import resolve_path

    entry = getattr(env, "current_object", None) or {}
    if not entry.get("visual"):
        return None
    p = resolve_path(env.manifest_path, entry["visual"])
    return p if p.is_file() else None


def log_parts(env: Any, obs: np.ndarray) -> dict[str, np.ndarray]:
    """The observation's parts to log: every named part once (the per-pin column views of
    ``pins`` are left out, ``pins`` holds them)."""
    parts = env.split_observation(obs)
    return {k: v for k, v in parts.items() if not k.startswith("pin_")}


def pin_tip_centres(env: Any, obs: np.ndarray) -> np.ndarray | None:
    """(n_pins, 3) pin tip sphere centres in the world frame, for the Foxglove scene (None for
    the WSG50 gripper). The observation holds each tip's front point; the sphere's centre sits
    one tip radius behind it, on the pin axis (world y: finger +1 pushes towards -y)."""
    spec = getattr(env, "gripper_spec", None)
    if spec is None or spec.kind != "pin":
        return None
    parts = env.split_observation(obs)
    front = np.asarray(parts["pin_tip_world"], dtype=np.float64)
    sign = np.asarray(parts["pin_sign"], dtype=np.float64).reshape(-1, 1)
    return front + sign * np.array([0.0, float(spec.tip_radius_m), 0.0])


# --------------------------------------------------------------------------- workers
_WORKER: dict[str, Any] = {}


def _worker_init(manifest: str, split: str, config: Any, policy: str, log_dir: str | None, run_meta: dict[str, Any]) -> None:
    from curate.baselines import get_policy
    from curate.sim.env import PinPressionEnv

    _WORKER.clear()
    _WORKER["env"] = PinPressionEnv(manifest, split=split, config=config)
    _WORKER["policy"] = get_policy(policy)
    _WORKER["log_dir"] = Path(log_dir) if log_dir else None
    _WORKER["meta"] = run_meta


def _writer_factory(log_dir: Path) -> Callable[[dict[str, Any]], Any]:
    from curate.episodes.writer import EpisodeWriter

    def make(meta: dict[str, Any]) -> Any:
        name = f"{int(meta['episode']):05d}-{safe_name(meta['object_id'])}.mcap"
        return EpisodeWriter(log_dir / name, meta)

    return make


def _worker_run(task: tuple[int, str, int]) -> dict[str, Any]:
    episode, object_id, seed = task
    log_dir = _WORKER["log_dir"]
    factory = _writer_factory(log_dir) if log_dir is not None else None
    return run_episode(_WORKER["env"], _WORKER["policy"], object_id, seed, episode, factory, _WORKER["meta"])


def _worker_close() -> None:
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()


# --------------------------------------------------------------------------- evaluate
def with_policy_settings(config: Any, policy: Any) -> Any:
    """The EnvConfig a policy runs under: ``config`` (None: the defaults with the policy's
    gripper) with the policy's ``env_overrides`` (a trained policy's encoder and chi1 mode,
    ``wsg50-f2f``'s jaw force and finger frictions) filled into the fields left at their
    defaults, so that a sweep or an explicit flag still wins over them."""
    from curate.sim.env import EnvConfig

    overrides = dict(getattr(policy, "env_overrides", {}) or {})
    if config is None:
        return EnvConfig(gripper=policy.gripper, **overrides)
    default = EnvConfig()
    keep = {k: v for k, v in overrides.items() if getattr(config, k) == getattr(default, k)}
    return dataclasses.replace(config, **keep) if keep else config


def evaluate(
    manifest: str | Path,
    split: str,
    policy: str,
    *,
    config: Any = None,
    episodes: int | None = None,
    workers: int = 1,
    seed: int = 0,
    log_dir: str | Path | None = None,
    progress: bool = True,
    log_hz: float = 20.0,
    episodes_per_object: int | None = None,
    backend: Any = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Evaluate ``policy`` on ``split`` of ``manifest``.

    Args:
        manifest: manifest JSON path.
        split: one of :data:`SPLIT_HELP`.
        policy: a baseline name or checkpoint path (``curate.baselines.get_policy``).
        config: an ``EnvConfig``; None uses the defaults with the policy's gripper.
        episodes: number of episodes (None: one per object of the split).
        episodes_per_object: K episodes per object (``K * len(ids)`` in all, each object K
            times, each episode its own seed); exclusive with ``episodes``.
        workers: worker processes (1 runs in this process, unless on Ray).
        backend: a ``curate.backends.Backend`` for the workers (None: local processes).
        seed: run seed; episode seeds derive from it.
        log_dir: folder for the MCAP logs, or None for no logs.
        progress: show a tqdm bar on stderr.
        log_hz: rate of the ``/motion`` and ``/tf`` messages between control steps (the lift
            and hold), in sim Hz; 0 logs control steps only, the physics rate logs every step.

    Returns: (table, episode results sorted by episode index).
    """
    from tqdm import tqdm

    from curate.baselines import get_policy
    from curate.metrics import make_table
    from curate.sim.env import PinPressionEnv

    manifest = Path(manifest).resolve()
    if not manifest.is_file():
        raise CurateError(f"{manifest}: no such manifest")
    pol = get_policy(policy)
    # A trained policy names the object encoder it was trained with; the env must use it.
    config = with_policy_settings(config, pol)
    if config.gripper != pol.gripper:
        raise CurateError(f"policy {pol.name!r} drives the {pol.gripper!r} gripper, but the env "
                          f"config asks for {config.gripper!r}")
    # The parent builds one env to resolve the split (and, with one worker, to run it).
    env = PinPressionEnv(manifest, split=split, config=config)
    ids = sorted(env.object_ids)
    if not ids:
        env.close()
        raise CurateError(f"{manifest}: split {split!r} has no objects")
    if episodes is not None and episodes_per_object is not None:
        env.close()
        raise CurateError("give --episodes or --episodes-per-object, not both")
    if episodes_per_object is not None:
        if int(episodes_per_object) < 1:
            env.close()
            raise CurateError("--episodes-per-object must be at least 1")
        # Episode k still evaluates ids[k % len(ids)], so K rounds over the ids give each
        # object K episodes and keep the episode -> (object, seed) mapping of --episodes.
        n = int(episodes_per_object) * len(ids)
    else:
        n = len(ids) if episodes is None else int(episodes)
    if n < 1:
        env.close()
        raise CurateError("--episodes must be at least 1")
    tasks = [(k, ids[k % len(ids)], episode_seed(seed, k)) for k in range(n)]
    mdoc = _manifest_doc(manifest)
    run_meta = {
        "policy": pol.name if "/" not in policy else policy,
        "manifest": mdoc["name"],
        "manifest_path": str(manifest),
        "manifest_sha256": sha256_file(manifest),
        "split": split,
        "run_seed": int(seed),
        "code_version": code_version(),
        "env_config": env_config_dict(config),
        "log_rate": "control" if not log_hz else f"control + motion at {float(log_hz):g} Hz",
        "log_hz": float(log_hz),
    }
    log_path = Path(log_dir) if log_dir is not None else None
    if log_path is not None and log_path.is_dir():
        # A run folder holds one run: episodes of an earlier run with more episodes would
        # otherwise be mixed into this one's logs (and into `curate logs metrics` over it).
        for old in log_path.glob("[0-9][0-9][0-9][0-9][0-9]-*.mcap"):
            old.unlink()
    results: list[dict[str, Any]] = []
    bar = tqdm(total=n, desc=f"eval {run_meta['policy']} {split}", unit="ep", disable=not progress, leave=False)
    try:
        if workers <= 1 and not (backend and backend.is_ray):
            factory = _writer_factory(log_path) if log_path is not None else None
            for k, oid, s in tasks:
                results.append(run_episode(env, pol, oid, s, k, factory, run_meta))
                bar.update(1)
            env.close()
        else:
            from curate.backends import LOCAL, map_unordered

            env.close()
            init = (str(manifest), split, config, policy, str(log_path) if log_path else None, run_meta)
            for r in map_unordered(_worker_run, tasks, max(1, workers), _worker_init, init, backend or LOCAL):
                results.append(r)
                bar.update(1)
    finally:
        bar.close()
    results.sort(key=lambda r: r["episode"])
    table = make_table(results, policy=run_meta["policy"], manifest=mdoc["name"], split=split, seed=seed)
    return table, results


def _manifest_doc(path: Path) -> dict[str, Any]:
    from curate.manifest import load_manifest

    return load_manifest(path)


def sweep(
    name: str,
    values: Sequence[float] | None,
    base_config: Any,
    manifest: str | Path,
    split: str,
    policy: str,
    *,
    out_dir: Path,
    episodes: int | None = None,
    workers: int = 1,
    seed: int = 0,
    log: bool = True,
    progress: bool = True,
    episodes_per_object: int | None = None,
    backend: Any = None,
) -> dict[str, Any]:
    """Evaluate once per value of one EnvConfig field; write each table and a summary.

    Returns: ``{"sweep", "field", "values", "tables"}`` (also written to
    ``out_dir/sweep-<name>.json`` with a line plot beside it).
    """
    from curate.metrics import write_table

    if name not in SWEEPS:
        raise CurateError(f"unknown sweep {name!r}; choose from {', '.join(SWEEPS)}")
    field, defaults, _unit = SWEEPS[name]
    vals = list(values) if values else list(defaults)
    tables = []
    for v in vals:
        v = int(v) if field == "grid" else float(v)
        cfg = dataclasses.replace(base_config, **{field: v})
        sub = out_dir / safe_name(f"{field}={v}")
        table, _ = evaluate(manifest, split, policy, config=cfg, episodes=episodes, workers=workers,
                            seed=seed, log_dir=sub if log else None, progress=progress,
                            episodes_per_object=episodes_per_object, backend=backend)
        table = {**table, "sweep": {"field": field, "value": v}}
        write_table(table, sub / "table.json")
        tables.append(table)
    summary = {"sweep": name, "field": field, "values": vals, "tables": tables}
    write_sweep(summary, out_dir / f"sweep-{name}.json")
    return summary


def write_sweep(summary: dict[str, Any], path: Path) -> Path:
    """The sweep summary JSON and a PNG of S (%) with its 95% Wilson interval, and Q1, against
    the swept value. A summary of several policies (``"policies": {name: tables}``) draws one S
    line per policy in one plot (the paper's robustness figure)."""
    import matplotlib
    import orjson

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n")
    x = np.asarray(summary["values"], dtype=float)
    runs = summary.get("policies") or {summary["tables"][0]["policy"]: summary["tables"]}
    fig, ax = plt.subplots(figsize=(5.6, 3.6))
    # Dodge the policies sideways a little so overlapping intervals stay readable.
    dodge = 0.012 * (float(x.max() - x.min()) or 1.0)
    for i, (name, tables) in enumerate(runs.items()):
        xi = x + (i - (len(runs) - 1) / 2) * dodge if len(runs) > 1 else x
        s = np.array([t["overall"]["S"] for t in tables], dtype=float)
        ci = np.array([t["overall"].get("S_ci") or (v, v) for t, v in zip(tables, s)], dtype=float)
        ax.errorbar(xi, s, yerr=np.abs(np.stack([s - ci[:, 0], ci[:, 1] - s])), fmt="o-", capsize=3,
                    label=f"{Path(name).name if '/' in name else name} S (%)")
    ax.set_xlabel(SWEEPS[summary["sweep"]][2])
    ax.set_ylabel("S (%), 95% Wilson interval")
    ax.set_ylim(0, 100)
    if len(runs) == 1:
        ax2 = ax.twinx()
        (only,) = runs.values()
        ax2.plot(x, [t["overall"]["Q1"] or 0.0 for t in only], "s--", color="tab:purple", label="Q1")
        ax2.set_ylabel("Q1")
        ax.set_title(f"{only[0]['policy']}: {summary['sweep']} sweep", fontsize=10)
    else:
        ax.legend(fontsize=8, loc="best")
        ax.set_title(f"{summary['sweep']} sweep on {summary.get('split', '')}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=100, metadata={"Software": "curate"})
    plt.close(fig)
    return path


def sweep_policies(name: str, values: Sequence[float] | None, configs: dict[str, Any],
                   manifest: str | Path, split: str, *, out_dir: Path, **kw: Any) -> dict[str, Any]:
    """:func:`sweep` for several policies (``configs``: policy -> its EnvConfig) over the same
    values, objects and seeds; each policy's tables go to ``out_dir/<policy>/``, and
    ``out_dir/sweep-<name>.json`` (+ PNG) holds ``{"sweep", "field", "values", "split",
    "policies": {policy: tables}}``."""
    runs = {}
    for pol, cfg in configs.items():
        sub = sweep(name, values, cfg, manifest, split, pol, out_dir=out_dir / safe_name(pol), **kw)
        runs[sub["tables"][0]["policy"]] = sub["tables"]
        field, vals = sub["field"], sub["values"]
    summary = {"sweep": name, "field": field, "values": vals, "split": split, "policies": runs}
    write_sweep(summary, out_dir / f"sweep-{name}.json")
    return summary


# --------------------------------------------------------------------------- CLI
def _env_config_cls() -> type:
    from curate.sim.env import EnvConfig

    return EnvConfig


def configure_eval(p: argparse.ArgumentParser) -> None:
    from curate.cliutil import add_dataclass_args

    p.add_argument("--manifest", required=True, help="manifest JSON built by `curate build`")
    p.add_argument("--split", default="test", help=f"{SPLIT_HELP} (default: test)")
    p.add_argument("--policy", required=True, action="append",
                   help="a baseline (wsg50, wsg50-f2f, passive, random, passive-1step, ...), "
                   "scripted:<strategy>, or a policy folder; with --sweep it may be given more than "
                   "once to draw several policies in one plot")
    p.add_argument("--episodes", type=int, default=None, help="episodes to run (default: one per object)")
    p.add_argument("--episodes-per-object", type=int, default=None, metavar="K",
                   help="run K episodes per object, each with its own seed, and report per-object "
                   "success rates (the yaw differs between them only with --yaw-range-deg)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: 1; with --backend ray: the cluster's CPUs)")
    from curate.backends import add_backend_args

    add_backend_args(p)
    p.add_argument("--seed", type=int, default=0, help="run seed (default: 0)")
    p.add_argument("--log-dir", default=None, help="MCAP log folder (default: logs/<manifest>-<policy>-<split>-s<seed>)")
    p.add_argument("--no-log", dest="log", action="store_false", help="do not write MCAP logs")
    p.add_argument("--log-hz", type=float, default=20.0,
                   help="rate of the /motion and /tf messages between control steps, so the lift "
                   "plays in Foxglove (sim Hz; 0: control steps only; 240: every physics step; "
                   "default: 20)")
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
    from curate.baselines import get_policy
    from curate.cliutil import dataclass_from_args
    from curate.metrics import to_text, write_table

    cls = _env_config_cls()
    policies = list(dict.fromkeys(args.policy))
    if len(policies) > 1 and not args.sweep:
        raise CurateError("several --policy values need --sweep (one table per policy otherwise: "
                          "run `curate eval` once per policy, then `curate compare`)")
    # Each policy drives its own gripper unless --gripper says otherwise.
    configs = {pol: dataclass_from_args(cls, args, gripper=args.gripper or get_policy(pol).gripper)
               for pol in policies}
    from curate.backends import backend_from_args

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
                  backend=backend)
        if len(policies) == 1:
            summary = sweep(args.sweep, args.sweep_values, configs[policies[0]], args.manifest,
                            args.split, policies[0], **kw)
            runs = {policies[0]: summary["tables"]}
        else:
            summary = sweep_policies(args.sweep, args.sweep_values, configs, args.manifest,
                                     args.split, **kw)
            runs = summary["policies"]
        for pol, tables in runs.items():
            for t in tables:
                print(f"{pol}: {summary['field']} = {t['sweep']['value']}")
                print(to_text(t))
                print()
        print(f"wrote {out_dir / f'sweep-{args.sweep}.json'}")
        return 0
    table, _ = evaluate(args.manifest, args.split, policies[0], config=configs[policies[0]],
                        episodes=args.episodes, workers=workers, seed=args.seed,
                        log_dir=log_dir if args.log else None, progress=args.progress,
                        log_hz=args.log_hz, episodes_per_object=args.episodes_per_object,
                        backend=backend)
    out = Path(args.out) if args.out else log_dir / "table.json"
    paths = write_table(table, out)
    print(to_text(table))
    print("wrote " + ", ".join(map(str, paths)) + (f"; logs in {log_dir}" if args.log else ""))
    return 0
