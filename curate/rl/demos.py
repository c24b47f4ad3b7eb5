"""Disk cache of the scripted warm-start episodes.

A warm start runs every scripted strategy on every train object (a few hundred episodes), and
the result depends only on the manifest, the env settings, the strategies and the episode
seeds and yaws, not on the networks. Ablation runs therefore share one collection: the
episodes are stored once under ``$CURATE_CACHE_DIR/demos/<key>.npz`` (or
``~/.cache/curate/demos``) as plain arrays plus JSON, read back with ``allow_pickle=False``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from curate.fileio import atomic_write_bytes


def _root() -> Path:
    env = os.environ.get("CURATE_CACHE_DIR")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "curate") / "demos"


def cache_key(trainer: Any, tasks: list[Any]) -> str:
    """sha256 over the manifest hash, env config, strategies, tasks, the weights of any policy
    folder a task names, and the code version."""
    from curate import __version__
    from curate.evaluation.scripted import STRATEGIES
    from curate.fileio import sha256_file

    env = dataclasses.asdict(trainer.env_config)
    # Not part of what an episode does: every demo task fixes its yaw, the scripted strategies
    # never read the object feature, and the buffer stores observations without it.
    for k in ("yaw_range_deg", "encoder", "feature_cache"):
        env.pop(k, None)
    # An expert candidate that is a policy folder acts by its weights, not its name.
    folders = sorted({t.policy for t in tasks if Path(t.policy).is_dir()})
    doc = {
        "manifest": sha256_file(trainer.manifest_path),
        "env": env,
        "strategies": {k: dataclasses.asdict(v) for k, v in STRATEGIES.items()},
        "tasks": [dataclasses.asdict(t) for t in tasks],
        "version": __version__,
    }
    if folders:
        doc["policies"] = {f: sha256_file(Path(f) / "policy.safetensors") for f in folders}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:24]


def save(key: str, outs: list[Any]) -> Path:
    """Write the episodes (``rollout.EpisodeOut``) atomically; returns the file."""
    root = _root()
    root.mkdir(parents=True, exist_ok=True)
    lens = np.array([len(o.action) for o in outs], np.int64)
    meta = [{"task": dataclasses.asdict(o.task), "infos": o.infos, "result": o.result,
             "version": o.version, "worker": o.worker} for o in outs]
    path = root / f"{key}.npz"
    buf = io.BytesIO()
    np.savez(buf, obs=np.concatenate([o.obs for o in outs]), next_obs=np.concatenate([o.next_obs for o in outs]),
             action=np.concatenate([o.action for o in outs]), lengths=lens,
             meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    atomic_write_bytes(path, buf.getvalue())
    return path


def load(key: str, tasks: list[Any]) -> list[Any] | None:
    """The cached episodes for ``key``, or None (absent, unreadable, or not these tasks)."""
    from curate.rl.rollout import EpisodeOut, Task

    path = _root() / f"{key}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            obs, nxt, act, lens = z["obs"], z["next_obs"], z["action"], z["lengths"]
            meta = json.loads(z["meta"].tobytes().decode())
    except (OSError, ValueError, KeyError):
        return None
    if len(meta) != len(tasks):
        return None
    outs = []
    cut = np.concatenate([[0], np.cumsum(lens)])
    for i, m in enumerate(meta):
        a, b = cut[i], cut[i + 1]
        outs.append(EpisodeOut(Task(**m["task"]), obs[a:b], nxt[a:b], act[a:b], m["infos"], m["result"],
                               m["version"], m["worker"]))
    return outs
