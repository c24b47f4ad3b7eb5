"""Trainer benchmark: prints, from one run, the figures the trainer issue asks for.

    .venv/bin/python bench/train.py --manifest manifests/paper_shared.manifest.json \
        [--episodes 24] [--batch-size 64] [--policy-dir policies/pin4x4-sac] [--train-steps 0]

- env transitions per second with 1 and 2 rollout worker processes (the stochastic actor,
  the same tasks in both runs) and the speedup; with ``--exact-too``, also 2 workers in the
  exact mode (``early_exit=False``) on the same tasks, and the early exit's ratio;
- SAC updates per second at the chosen batch size (learner process, one thread);
- replay-buffer bytes per transition (and what a copied point cloud would have cost);
- the wall time until the policy first beat passive on the held-out validation objects:
  from a short training run made here with ``--train-steps N``, else read from the record of
  the run in ``--policy-dir`` (its progress.json), and said so.

Times are wall-clock on a shared machine: compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from curate.rl.buffers import MixedSampler, ObjectTable, ReplayBuffer, bytes_per_transition  # noqa: E402
from curate.rl.networks import ObsLayout  # noqa: E402
from curate.rl.rollout import RolloutPool, Task, WorkerSpec, publish_weights  # noqa: E402
from curate.rl.sac import SAC, SACConfig  # noqa: E402
from curate.seeding import derive_seed  # noqa: E402
from curate.sim.env import EnvConfig, select_objects  # noqa: E402


def transitions_per_second(manifest: Path, ids: list[str], workers: int, episodes: int, folder: Path,
                           early_exit: bool = True) -> float:
    lay = ObsLayout()
    torch.manual_seed(0)
    sac = SAC(lay, SACConfig())
    weights = folder / "bench.safetensors"
    publish_weights(weights, 0, sac.actor)
    spec = WorkerSpec(str(manifest), "all", dataclasses.asdict(EnvConfig(yaw_range_deg=45.0, early_exit=early_exit)),
                      dataclasses.asdict(lay), sac.config.hidden, (), str(weights), "")
    pool = RolloutPool(spec, workers, [derive_seed(0, "worker", str(i)) for i in range(max(1, workers))])
    tasks = [Task(episode=k, stage="2", object_id=ids[k % len(ids)], seed=derive_seed(0, "bench", str(k)), mode="gwl")
             for k in range(episodes)]
    # One warm-up episode per worker: process start and imports are not throughput.
    for t in tasks[:max(1, workers)]:
        pool.submit(t)
    for _ in range(max(1, workers)):
        pool.get()
    t0 = time.perf_counter()
    for t in tasks:
        pool.submit(t)
    n = sum(len(pool.get().action) for _ in tasks)
    dt = time.perf_counter() - t0
    pool.close()
    return n / dt


def updates_per_second(batch_size: int, n: int = 30) -> float:
    torch.set_num_threads(1)
    lay = ObsLayout()
    sac = SAC(lay, SACConfig(batch_size=batch_size))
    table = ObjectTable()
    rng = np.random.default_rng(0)
    table.add("x", rng.random(512))
    buf = ReplayBuffer(2000, lay)
    for i in range(2000):
        o = lay.compact(rng.random(lay.size).astype(np.float32))
        buf.add(o, rng.random(34) * 0.05, rng.standard_normal(2), o, float(i % 4 == 0), 0)
    s = MixedSampler([buf], table, lay, 0)
    sac.update(s.sample(batch_size))
    t0 = time.perf_counter()
    for _ in range(n):
        sac.update(s.sample(batch_size))
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--manifest", default=str(ROOT / "manifests" / "paper_shared.manifest.json"))
    ap.add_argument("--episodes", type=int, default=24, help="episodes per worker-count run")
    ap.add_argument("--batch-size", type=int, default=SACConfig().batch_size)
    ap.add_argument("--policy-dir", default=None, help="a trained run whose progress.json gives the time to beat passive")
    ap.add_argument("--train-steps", type=int, default=0, help="run a short training here to time it instead")
    ap.add_argument("--exact-too", action="store_true", help="also time 2 workers with early_exit=False")
    a = ap.parse_args()
    from curate.manifest import load_manifest

    manifest = Path(a.manifest).resolve()
    ids = [o["id"] for o in select_objects(load_manifest(manifest), "train", str(manifest))]
    with tempfile.TemporaryDirectory() as tmp:
        r1 = transitions_per_second(manifest, ids, 1, a.episodes, Path(tmp))
        r2 = transitions_per_second(manifest, ids, 2, a.episodes, Path(tmp))
        rx = transitions_per_second(manifest, ids, 2, a.episodes, Path(tmp), early_exit=False) if a.exact_too else None
    print(f"env transitions/s: 1 worker {r1:.2f}, 2 workers {r2:.2f}  (speedup {r2 / r1:.2f}x)")
    if rx is not None:
        print(f"env transitions/s, 2 workers, exact mode (no early exit): {rx:.2f}  (early exit {r2 / rx:.2f}x)")
    ups = updates_per_second(a.batch_size)
    print(f"SAC updates/s at batch {a.batch_size}: {ups:.1f}  ({1000 / ups:.0f} ms per update, one thread)")
    lay = ObsLayout()
    b = bytes_per_transition(lay)
    cloud = 2 * 1024 * 3 * 4
    print(f"buffer bytes per transition: {b}  (a copied 1024-point cloud with normals would add {cloud})")
    if a.train_steps > 0:
        from curate.rl.train import TrainConfig, Trainer

        with tempfile.TemporaryDirectory() as tmp:
            tr = Trainer(TrainConfig(manifest=str(manifest), out=str(Path(tmp) / "run"), steps=a.train_steps,
                                     val_every=max(50, a.train_steps // 6), final_eval=False, progress=False))
            tr.run()
            t = tr.progress.first_beat_passive_s
        print(f"time to beat passive on validation (this run, {a.train_steps} steps): "
              + (f"{t:.0f} s" if t is not None else "not reached"))
    elif a.policy_dir:
        p = json.loads((Path(a.policy_dir) / "progress.json").read_text())
        t = p.get("first_beat_passive_s")
        print(f"time to beat passive on validation (recorded by {a.policy_dir}, passive {p.get('passive_val')}%): "
              + (f"{t:.0f} s" if t is not None else "not reached"))


if __name__ == "__main__":
    main()
