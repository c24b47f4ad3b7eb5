"""``curate expert``: run candidates on every (object, yaw) of a split into a Parquet table.

    curate expert --manifest M --split train --yaws K --out DIR [--candidates ...] [--workers N] [--resume]

Unit ``(object, j)`` for j < K has the yaw ``derive_seed(seed, "expert-yaw", object, j)``
draws uniformly in +-``yaw_range_deg`` (j = 0 is 0 deg, the design yaw) and one episode seed,
the same for every candidate, so every candidate sees the same episode. Episodes run with the
early exit, in ``gwl`` mode, on ``--workers`` processes.

Resumable: every finished episode is appended to ``DIR/journal.jsonl`` at once, and every
``shard_rows`` rows move into a new ``DIR/shards/part-NNNNN.parquet``, so a kill loses only the
episodes in flight (a search task's episodes are in flight until its last one). ``--resume``
skips every (object, yaw, candidate) already recorded. Each stretch (start to stop) is recorded
in ``DIR/expert.json`` with its episodes and wall time.

Columns (one row per episode): object, dataset, yaw_index, yaw_deg, seed, candidate, family,
success, Q1, T (grasp + lift time, s), T_grasp, T_lift, steps, mode (GtL / GwL), early_exit,
press (the 32 press values of a per-pin pattern, else null), ground_steps, wall_s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from curate.errors import CurateError
from curate.seeding import derive_seed

KEY = ("object", "yaw_index", "candidate")
EPISODE_SETTINGS = ("manifest", "split", "yaws", "yaw_range_deg", "seed")
"""The settings that decide which episodes a table's rows are: a resume must keep them."""


@dataclass
class ExpertConfig:
    """Settings of ``curate expert`` (each field is a flag)."""

    manifest: str = ""
    """A built manifest."""
    split: str = "train"
    """The split whose objects are searched (train, test, tag:chal-t, unseen:pybullet, ...)."""
    yaws: int = 1
    """(object, yaw) units per object; unit 0 is at 0 deg, the others at seeded yaws."""
    yaw_range_deg: float = 45.0
    """Yaws of units 1.. are uniform in +- this."""
    seed: int = 0
    """Seeds the yaws, the episode seeds and the pattern search."""
    candidates: list[str] = field(default_factory=lambda: ["library"])
    """Candidate specs: library, scripted, passive, scripted:NAME, a policy folder, search:N
    (curate.rl.expert.candidates)."""
    keep: int = 0
    """Successive halving: 0 runs every candidate at every yaw; k > 0 runs every candidate at
    unit 0 only, and at the other yaws each object's best k candidates at unit 0."""
    workers: int = 2
    """Simulator processes."""
    out: str = ""
    """The table's folder."""
    resume: bool = False
    """Go on with the table in --out, skipping what it holds."""
    shard_rows: int = 256
    """Rows per Parquet shard."""
    limit: int = 0
    """Search only the first N objects of the split (id order); 0 = all."""


def unit_yaw(seed: int, object_id: str, j: int, yaw_range_deg: float) -> float:
    """The yaw of unit (object, j), degrees."""
    import numpy as np

    if j == 0:
        return 0.0
    rng = np.random.default_rng(derive_seed(seed, "expert-yaw", object_id, str(j)))
    return round(float(rng.uniform(-yaw_range_deg, yaw_range_deg)), 4)


def unit_seed(seed: int, object_id: str, j: int) -> int:
    return derive_seed(seed, "expert-episode", object_id, str(j))


# --------------------------------------------------------------------------- workers
_W: dict[str, Any] = {}


def expert_env(manifest: str, split: str, policy: Any = None) -> Any:
    """The env every expert episode runs in (the table's, the chooser's first observations and
    validation, the stability check's reruns): today's default physics, pin gripper, ``gwl``.
    With ``policy``, what that policy needs to see is filled in as ``curate eval`` does (a
    camera student's observation, a trained policy's encoder)."""
    from curate.sim.env import EnvConfig, PinPressionEnv

    config = EnvConfig(gripper="pin", mode="gwl")
    if policy is not None:
        from curate.evaluation.eval import with_policy_settings

        config = with_policy_settings(config, policy)
    return PinPressionEnv(manifest, split=split, config=config)


def _init(manifest: str, split: str, names: list[str]) -> None:
    from curate.rl.expert.candidates import make_policy

    _W["env"] = expert_env(manifest, split)
    _W["pols"] = {n: make_policy(n) for n in names}


def _episode(policy: Any, oid: str, yaw: float, seed: int) -> dict[str, Any]:
    from curate.evaluation.episode import run_episode

    last: dict[str, Any] = {}

    def keep(_o: Any, _a: Any, _r: float, _n: Any, _t: bool, info: dict[str, Any]) -> None:
        last["early_exit"] = bool(info.get("early_exit", False))

    t0 = time.perf_counter()
    r = run_episode(_W["env"], policy, oid, seed, 0, None, None, on_step=keep, yaw_deg=yaw)
    r["early_exit"] = last.get("early_exit", False)
    r["wall_s"] = round(time.perf_counter() - t0, 3)
    return r


def _row(r: dict[str, Any], unit: tuple[str, int, float, int], candidate: str,
         press: Any = None, ground_steps: int | None = None) -> dict[str, Any]:
    from curate.rl.expert.candidates import family

    oid, j, yaw, seed = unit
    return {"object": oid, "dataset": r["dataset"], "yaw_index": j, "yaw_deg": yaw, "seed": seed,
            "candidate": candidate, "family": family(candidate), "success": r["success"],
            "Q1": r["Q1"], "T": r["T_grasp"] + r["T_lift"], "T_grasp": r["T_grasp"], "T_lift": r["T_lift"],
            "steps": r["steps"], "mode": r["mode"] or "", "early_exit": r["early_exit"],
            "press": None if press is None else [float(v) for v in press],
            "ground_steps": ground_steps, "wall_s": r["wall_s"]}


def _work(task: tuple[str, tuple[str, int, float, int], Any]) -> list[dict[str, Any]]:
    """One task: a named candidate on one unit, or the pattern search on one unit."""
    import numpy as np

    from curate.rl.expert.candidates import pattern_policy, search_patterns

    kind, unit, arg = task
    oid, j, yaw, seed = unit
    if kind == "run":
        return [_row(_episode(_W["pols"][arg], oid, yaw, seed), unit, arg)]
    rows: list[dict[str, Any]] = []

    def evaluate(press: np.ndarray, steps: int) -> tuple[bool, float]:
        name = f"pattern:search-{len(rows):03d}"
        r = _episode(pattern_policy(press, steps, name[8:]), oid, yaw, seed)
        rows.append(_row(r, unit, name, press, steps))
        return r["success"], 10.0 * r["success"] + r["Q1"]

    rng = np.random.default_rng(derive_seed(seed, "expert-search"))
    for _ in search_patterns(rng, arg, evaluate):
        pass
    return rows


# --------------------------------------------------------------------------- storage
class Table:
    """The table's folder: Parquet shards plus the journal of rows not yet in a shard."""

    def __init__(self, folder: Path, shard_rows: int):
        self.folder = folder
        self.shards = folder / "shards"
        self.journal = folder / "journal.jsonl"
        self.shard_rows = max(1, int(shard_rows))
        self._pending: list[dict[str, Any]] = []

    def load(self) -> list[dict[str, Any]]:
        """Every recorded row, once per (object, yaw_index, candidate)."""
        import pyarrow.parquet as pq

        rows: list[dict[str, Any]] = []
        for p in sorted(self.shards.glob("part-*.parquet")) if self.shards.is_dir() else []:
            rows += pq.read_table(p).to_pylist()
        if self.journal.is_file():
            for line in self.journal.read_text().splitlines():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    break  # a line cut off by a kill: the rows before it are whole
        seen: dict[tuple, dict[str, Any]] = {}
        for r in rows:
            seen.setdefault(tuple(r[k] for k in KEY), r)
        self._pending = []
        return list(seen.values())

    def add(self, rows: list[dict[str, Any]]) -> None:
        """Record finished episodes: the journal first (one flushed line each), a shard when
        enough have gathered."""
        with open(self.journal, "a") as fh:
            for r in rows:
                fh.write(json.dumps(r, sort_keys=True) + "\n")
            fh.flush()
        self._pending += rows
        if len(self._pending) >= self.shard_rows:
            self.flush()

    def flush(self) -> None:
        """Move the journal's rows into a new shard (written whole, then renamed), then empty
        the journal. A kill between the two leaves rows in both; ``load`` keeps one."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.journal.is_file():
            return
        rows = []
        for line in self.journal.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
        if rows:
            self.shards.mkdir(parents=True, exist_ok=True)
            n = len(list(self.shards.glob("part-*.parquet")))
            path = self.shards / f"part-{n:05d}.parquet"
            tmp = path.with_suffix(".tmp")
            pq.write_table(pa.Table.from_pylist(rows, schema=SCHEMA()), tmp, compression="zstd")
            os.replace(tmp, path)
        self.journal.write_text("")
        self._pending = []


def SCHEMA() -> Any:  # noqa: N802 (a constant, built lazily so pyarrow loads only when used)
    import pyarrow as pa

    return pa.schema([
        ("object", pa.string()), ("dataset", pa.string()), ("yaw_index", pa.int32()),
        ("yaw_deg", pa.float64()), ("seed", pa.int64()), ("candidate", pa.string()),
        ("family", pa.string()), ("success", pa.bool_()), ("Q1", pa.float64()), ("T", pa.float64()),
        ("T_grasp", pa.float64()), ("T_lift", pa.float64()), ("steps", pa.int32()), ("mode", pa.string()),
        ("early_exit", pa.bool_()), ("press", pa.list_(pa.float32())), ("ground_steps", pa.int32()),
        ("wall_s", pa.float64()),
    ])


# --------------------------------------------------------------------------- planning
def plan(cfg: ExpertConfig, ids: list[str], names: list[str], done: dict[tuple, dict[str, Any]],
         phase: str) -> list[tuple[str, tuple[str, int, float, int], Any]]:
    """The tasks of one phase that the table does not hold yet.

    ``first``: every candidate at unit 0 (every unit without halving); ``rest``: with halving,
    each object's best ``keep`` at units 1..; ``search``: the pattern search on every unit that
    no candidate held."""
    from curate.rl.expert.candidates import best_first, expand

    by_unit: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for (oid, j, _c), r in done.items():
        by_unit.setdefault((oid, j), []).append(r)
    spec = expand(cfg.candidates)[1] if phase == "search" else None
    tasks: list[tuple[str, tuple[str, int, float, int], Any]] = []
    for oid in ids:
        if phase == "search" or (phase == "first" and cfg.keep == 0):
            js: range | list[int] = range(cfg.yaws)
        else:
            js = [0] if phase == "first" else range(1, cfg.yaws)
        for j in js:
            unit = (oid, j, unit_yaw(cfg.seed, oid, j, cfg.yaw_range_deg), unit_seed(cfg.seed, oid, j))
            rows = by_unit.get((oid, j), [])
            if phase == "search":
                if spec is not None and not any(r["success"] for r in rows) \
                        and (oid, j, "pattern:search-000") not in done:
                    tasks.append(("search", unit, spec))
                continue
            todo = names
            if phase == "rest":
                at0 = [r for r in by_unit.get((oid, 0), []) if not r["candidate"].startswith("pattern:")]
                todo = best_first(at0)[: cfg.keep]
            tasks += [("run", unit, n) for n in todo if (oid, j, n) not in done]
    return tasks


# --------------------------------------------------------------------------- the command
def run_expert(cfg: ExpertConfig, progress: bool = True) -> dict[str, Any]:
    """Fill the table in ``cfg.out``; returns the summary (also ``summary.md`` and its figure)."""
    from tqdm import tqdm

    from curate.build.backends import LOCAL, map_unordered
    from curate.rl.expert.candidates import expand
    from curate.rl.expert.summary import write_summary
    from curate.sim.env import PinPressionEnv

    if not cfg.manifest or not cfg.out:
        raise CurateError("curate expert needs --manifest and --out")
    if cfg.yaws < 1 or cfg.workers < 1:
        raise CurateError("--yaws and --workers must be at least 1")
    out = Path(cfg.out)
    meta_path = out / "expert.json"
    if meta_path.is_file() and not cfg.resume:
        raise CurateError(f"{out}: holds an expert table already; pass --resume to go on with it, "
                          "or choose another --out")
    names, _ = expand(cfg.candidates)
    env = PinPressionEnv(cfg.manifest, split=cfg.split)
    ids = sorted(env.object_ids)
    env.close()
    if cfg.limit:
        ids = ids[: cfg.limit]
    out.mkdir(parents=True, exist_ok=True)
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"stretches": []}
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("resume", "workers", "out")}
    # What defines an episode must match; the candidates, the halving and --limit may change
    # from one stretch to the next (a row is one candidate on one episode, whichever stretch
    # ran it), and each stretch records its own.
    old = meta.get("settings") or {}
    differ = {k for k in EPISODE_SETTINGS if k in old and old[k] != settings[k]}
    if differ:
        raise CurateError(f"{out}: its table was made with other settings "
                          f"({', '.join(f'{k}={old[k]!r}' for k in sorted(differ))}); use another --out")
    if not old:
        meta["settings"] = settings
    table = Table(out, cfg.shard_rows)
    done = {tuple(r[k] for k in KEY): r for r in table.load()}
    table.flush()
    t0, n0 = time.time(), len(done)
    restore = _stop_on_signals()
    try:
        for phase in ("first", "rest", "search"):
            tasks = plan(cfg, ids, names, done, phase)
            bar = tqdm(total=len(tasks), desc=f"expert {phase}", unit="task", disable=not progress, leave=False)
            for rows in map_unordered(_work, tasks, cfg.workers, _init, (cfg.manifest, cfg.split, names), LOCAL):
                table.add(rows)
                for r in rows:
                    done[tuple(r[k] for k in KEY)] = r
                bar.update(1)
            bar.close()
    finally:
        restore()
        table.flush()
        meta["stretches"].append({"started": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t0)),
                                  "wall_s": round(time.time() - t0, 1), "episodes": len(done) - n0,
                                  "workers": cfg.workers, "candidates": list(cfg.candidates),
                                  "keep": cfg.keep, "limit": cfg.limit})
        meta_path.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
        # A stopped stretch (Ctrl-C, SIGTERM as KeyboardInterrupt) still leaves its summary.
        summary = write_summary(out, list(done.values()), meta, ids, cfg)
    return summary


def _stop_on_signals() -> Any:
    """Make SIGTERM, and SIGINT where the shell left it ignored (a background job), stop the
    stretch as Ctrl-C does: the table is flushed and the stretch and summary written. Returns
    the function that puts the old handlers back."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def stop(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGTERM, stop)
    if old[signal.SIGINT] == signal.SIG_IGN:
        signal.signal(signal.SIGINT, stop)

    def restore() -> None:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return restore


def configure_expert(p: argparse.ArgumentParser) -> None:
    """The flags: one per :class:`ExpertConfig` field, with its docstring as the help."""
    from curate.cliutil import add_dataclass_args

    add_dataclass_args(p, ExpertConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_expert_cli(args: argparse.Namespace) -> int:
    from curate.cliutil import dataclass_from_args

    cfg = dataclass_from_args(ExpertConfig, args)
    run_expert(cfg, progress=not args.no_progress)
    print((Path(cfg.out) / "summary.md").read_text())
    return 0
