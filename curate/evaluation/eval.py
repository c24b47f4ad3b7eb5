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

import dataclasses
import logging
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.evaluation.episode import run_episode, safe_name, writer_factory
from curate.fileio import sha256_file
from curate.seeding import derive_seed

log = logging.getLogger(__name__)

SPLIT_HELP = "train, test, tag:chal-h, tag:chal-t, all, or any split name in the manifest"

# name -> (EnvConfig field, default values, unit for the plot)
SWEEPS: dict[str, tuple[str, tuple[float, ...], str]] = {
    "yaw": ("yaw_range_deg", (0.0, 10.0, 20.0, 30.0, 40.0, 50.0), "object yaw range (± deg)"),
    "yaw-offset": ("yaw_offset_deg", (0.0, -5.0, 5.0, -15.0, 15.0, -45.0, 45.0), "object yaw offset (deg)"),
    "friction": ("object_lateral_friction", (0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0), "object lateral friction"),
    "force": ("force_n", (0.1, 0.25, 0.5, 1.0, 2.0), "grasp force (N)"),
    "grid": ("grid", (3, 4, 5), "pins per finger side"),
}

# Flags of `curate eval` itself: EnvConfig fields with these names are not turned into flags.
_OWN_FLAGS = {"manifest", "split", "policy", "episodes", "episodes_per_object", "workers", "seed",
              "log_dir", "out", "sweep", "sweep_values", "log", "progress", "backend", "address", "log_camera"}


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




def run_name(policy: str, split: str, seed: int, manifest: str | None = None) -> str:
    """The default run folder name: ``[<manifest>-]<policy>-<split>-s<seed>``."""
    pol = Path(policy).stem if "/" in policy else policy
    return safe_name(f"{manifest + '-' if manifest else ''}{pol}-{split}-s{seed}")


def episode_seed(seed: int, episode: int) -> int:
    return derive_seed(seed, "episode", str(episode))


RECORDED_WHEN_SET = frozenset({"fingers", "imprint_yaw_deg", "imprint_clearance_mm", "yaw_offset_deg"})
"""EnvConfig fields added after the published tables: a table records them only when they
differ from their default, so a baseline re-run gives the same eval.json bytes as before they
existed (issue #31). Readers fill an absent field with its default."""


def env_config_dict(config: Any) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    defaults = {f.name: f.default for f in dataclasses.fields(config)}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()
            if not (k in RECORDED_WHEN_SET and v == defaults.get(k))}


# --------------------------------------------------------------------------- workers
_WORKER: dict[str, Any] = {}


def _worker_init(manifest: str, split: str, config: Any, policy: Any, log_dir: str | None, run_meta: dict[str, Any]) -> None:
    from curate.sim.env import PinPressionEnv

    _WORKER.clear()
    _WORKER["env"] = PinPressionEnv(manifest, split=split, config=config)
    # Each worker has its own copy of the policy (unpickled; a policy folder reloads itself).
    _WORKER["policy"] = policy
    _WORKER["log_dir"] = Path(log_dir) if log_dir else None
    _WORKER["meta"] = run_meta


def _worker_run(task: tuple[int, str, int]) -> dict[str, Any]:
    episode, object_id, seed = task
    log_dir = _WORKER["log_dir"]
    factory = writer_factory(log_dir) if log_dir is not None else None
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
    policy: Any,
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
    log_camera: bool = False,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Evaluate ``policy`` on ``split`` of ``manifest``.

    Args:
        manifest: manifest JSON path.
        split: one of :data:`SPLIT_HELP`.
        policy: a policy object (``curate.evaluation.baselines.Policy``); names resolve with
            ``curate.policies.get_policy``. It is pickled to each worker.
        config: an ``EnvConfig``; None uses the defaults with the policy's gripper.
        episodes: number of episodes (None: one per object of the split).
        episodes_per_object: K episodes per object (``K * len(ids)`` in all, each object K
            times, each episode its own seed); exclusive with ``episodes``.
        workers: worker processes (1 runs in this process, unless on Ray).
        backend: a ``curate.build.backends.Backend`` for the workers (None: local processes).
        seed: run seed; episode seeds derive from it.
        log_dir: folder for the MCAP logs, or None for no logs.
        progress: show a tqdm bar on stderr.
        log_hz: rate of the ``/motion`` and ``/tf`` messages between control steps (the lift
            and hold), in sim Hz; 0 logs control steps only, the physics rate logs every step.
        log_camera: log the in-hand camera's images in a state env too (a student env always
            logs them): ``env.camera_images()`` at every control step, for the log alone.

    Returns: (table, episode results sorted by episode index).
    """
    from tqdm import tqdm

    from curate.evaluation.metrics import make_table
    from curate.sim.env import PinPressionEnv

    if isinstance(policy, (str, Path)):
        raise CurateError(f"evaluate takes a policy object, not the name {str(policy)!r}: resolve it "
                          "with curate.policies.get_policy")
    manifest = Path(manifest).resolve()
    if not manifest.is_file():
        raise CurateError(f"{manifest}: no such manifest")
    pol = policy
    # A trained policy names the object encoder it was trained with; the env must use it.
    config = with_policy_settings(config, pol)
    if config.gripper != pol.gripper:
        raise CurateError(f"policy {pol.name!r} drives the {pol.gripper!r} gripper, but the env "
                          f"config asks for {config.gripper!r}")
    # Every policy so far reads the flat state; a policy that reads the camera says so.
    wants = getattr(pol, "observation", "state")
    if config.observation != wants:
        raise CurateError(f"policy {pol.name!r} reads the {wants!r} observation, but the env config "
                          f"asks for {config.observation!r}")
    # The parent builds one env to resolve the split (and, with one worker, to run it).
    env = PinPressionEnv(manifest, split=split, config=config)
    if getattr(config, "fingers", ""):
        # Imprint fingers are per object: name every object without them before any episode.
        try:
            env.require_fingers()
        except CurateError:
            env.close()
            raise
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
    mdoc = env.manifest  # loaded once, by the env that resolved the split
    run_meta = {
        "policy": getattr(pol, "label", None) or pol.name,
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
    if log_camera:
        # Only when asked, so that the metadata of every other log stays as it was.
        run_meta["log_camera"] = True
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
            factory = writer_factory(log_path) if log_path is not None else None
            for k, oid, s in tasks:
                results.append(run_episode(env, pol, oid, s, k, factory, run_meta))
                bar.update(1)
            env.close()
        else:
            from curate.build.backends import LOCAL, map_unordered

            env.close()
            init = (str(manifest), split, config, pol, str(log_path) if log_path else None, run_meta)
            for r in map_unordered(_worker_run, tasks, max(1, workers), _worker_init, init, backend or LOCAL):
                results.append(r)
                bar.update(1)
    finally:
        bar.close()
    results.sort(key=lambda r: r["episode"])
    table = make_table(results, policy=run_meta["policy"], manifest=mdoc["name"], split=split, seed=seed)
    return table, results


def sweep(
    name: str,
    values: Sequence[float] | None,
    base_config: Any,
    manifest: str | Path,
    split: str,
    policy: Any,
    *,
    out_dir: Path,
    episodes: int | None = None,
    workers: int = 1,
    seed: int = 0,
    log: bool = True,
    progress: bool = True,
    episodes_per_object: int | None = None,
    backend: Any = None,
    log_hz: float = 20.0,
    log_camera: bool = False,
) -> dict[str, Any]:
    """Evaluate once per value of one EnvConfig field; write each table and a summary.
    ``log_hz`` and ``log_camera`` are :func:`evaluate`'s, for every value's logs.

    Returns: ``{"sweep", "field", "values", "tables"}`` (also written to
    ``out_dir/sweep-<name>.json`` with a line plot beside it).
    """
    from curate.evaluation.metrics import write_table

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
                            episodes_per_object=episodes_per_object, backend=backend,
                            log_hz=log_hz, log_camera=log_camera)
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


def sweep_policies(name: str, values: Sequence[float] | None, configs: dict[str, tuple[Any, Any]],
                   manifest: str | Path, split: str, *, out_dir: Path, **kw: Any) -> dict[str, Any]:
    """:func:`sweep` for several policies (``configs``: policy name -> (policy, its EnvConfig)) over the same
    values, objects and seeds; each policy's tables go to ``out_dir/<policy>/``, and
    ``out_dir/sweep-<name>.json`` (+ PNG) holds ``{"sweep", "field", "values", "split",
    "policies": {policy: tables}}``."""
    runs = {}
    for spec, (pol, cfg) in configs.items():
        sub = sweep(name, values, cfg, manifest, split, pol, out_dir=out_dir / safe_name(spec), **kw)
        runs[sub["tables"][0]["policy"]] = sub["tables"]
        field, vals = sub["field"], sub["values"]
    summary = {"sweep": name, "field": field, "values": vals, "split": split, "policies": runs}
    write_sweep(summary, out_dir / f"sweep-{name}.json")
    return summary
