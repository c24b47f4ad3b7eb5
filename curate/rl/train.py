"""``curate train``'s core: :class:`TrainConfig` and the :class:`Trainer` that builds the
networks, buffers and rollout pool, runs each stage's loop, learns, checkpoints and evaluates.

The curriculum's stages (their modes and budgets, the pre-collected buffer, the warm start) are
in :mod:`curate.rl.curriculum`, the validation against passive in :mod:`curate.rl.validation`,
the command line in :mod:`curate.rl.cli`.

The run folder (``--out``) holds ``config.json``, ``policy.safetensors`` (the best actor by
validation), ``resume.safetensors`` + ``progress.json`` (enough to go on from committed files
alone), ``checkpoint/`` (full state: targets, optimisers, buffers; not committed), ``tb/``
(TensorBoard), ``episodes.jsonl`` (every training episode), ``mcap/`` (a sampled share of
training episodes), ``curve.png`` and the final ``eval.json`` / ``eval.md``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.rl.curriculum import CurriculumMixin
from curate.rl.progress import STAGE_ORDER, Progress
from curate.rl.validation import ValidationMixin
from curate.seeding import derive_seed

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Settings of ``curate train`` (each field is a ``--flag``)."""

    manifest: str = ""
    """Built manifest to train on (its train split only)."""
    out: str = ""
    """Run folder, e.g. policies/pin4x4-sac."""
    stage: str = "all"
    """Stage to run: 1, pre, 2 or all (the curriculum in order)."""
    steps: int = 6000
    """Env transitions: over the whole curriculum with --stage all (split by stage_fractions),
    else for the one stage."""
    stage_fractions: list[float] = field(default_factory=lambda: [0.45, 0.15, 0.40])
    """Shares of --steps for stages 1, pre, 2."""
    workers: int = 2
    """Rollout worker processes (0: run episodes in the learner's process)."""
    backend: str = "local"
    """Where the rollout workers (and the final eval) run: local processes, or ray (Ray
    actors; docs/cluster.md)."""
    address: str = ""
    """Ray cluster address with --backend ray (auto, ray://HOST:10001; '' starts a local
    Ray instance with --workers CPUs)."""
    seed: int = 0
    """Run seed: worker, episode, object and sampler seeds derive from it."""
    resume: bool = False
    """Go on from the run folder's checkpoint (or from its committed weights alone)."""
    ablation: str = "none"
    """Row of the ablation table (curate.rl.ablations.ABLATIONS)."""
    encoder: str = "geometric"
    """Object feature: geometric, or a trained encoder folder (curate train-encoder)."""
    end_to_end: bool = False
    """Train a DGCNN inside SAC on the objects' point clouds (meant for GPU machines)."""
    e2e_points: int = 512
    """Points per cloud in the end-to-end mode."""
    e2e_k: int = 20
    """DGCNN neighbours in the end-to-end mode."""
    split: str = "train"
    """Split the episodes draw objects from."""
    val_split: str = "unseen"
    """Validation objects: a split name, a prefix (``unseen`` takes every ``unseen:*``) or a
    split expression (``unseen:pybullet+train/val``); never trained on. '' disables validation."""
    val_every: int = 5000
    """Env transitions between validations (and best-policy saves)."""
    val_yaws: list[float] = field(default_factory=lambda: [-45.0, -15.0, 15.0, 45.0])
    """Yaws (degrees) of the validation episodes, one episode per object and yaw: the 19
    ``unseen:pybullet`` objects of paper_embedded x 4 yaws are 76 episodes. Passive runs on
    the same episodes once, and the best policy is the one with most paired wins minus
    losses against it."""
    train_yaw_range_deg: float = 45.0
    """Training episodes draw the object's yaw in +-this (augmentation; eval keeps the env's)."""
    warm_start: str = "none"
    """``none``: the paper's recipe; ``scripted``: demonstrations of curate.evaluation.scripted fill
    the buffer and the actor is cloned on one strategy first (a deviation, docs/training.md);
    ``expert``: each train (object, yaw) unit of ``--expert-table`` is replayed with the most
    reliable of its held candidates, and the actor is cloned on them (docs/expert.md, "SAC
    from the expert")."""
    expert_table: str = ""
    """With ``--warm-start expert``: the folder of a ``curate expert`` table on this manifest.
    Its units whose object is in ``--split`` are demonstrated; the others are ignored."""
    demo_share: float = 0.0
    """Share of every SAC batch drawn from a fixed buffer of the demonstrations (RLPD: 0.5);
    0 puts them in the self-exploration FIFO, where newer experience pushes them out."""
    demo_yaws: list[float] = field(default_factory=lambda: [0.0, 40.0])
    """Yaws of the scripted demonstrations (one episode per object, strategy and yaw)."""
    demo_strategies: list[str] = field(default_factory=list)
    """Scripted strategies of the demonstrations (curate.evaluation.scripted.STRATEGIES);
    empty: all of them. Fewer strategies cost fewer episodes: on 446 objects each strategy and
    yaw is 446 more."""
    bc_updates: int = 1500
    """Behaviour-cloning steps of the actor on the chosen demonstrations before SAC."""
    clone: str = "global"
    """Demonstrations to clone: ``global`` (the most reliable strategy on every train object)
    or ``per-object`` (each object's own best; blends strategies)."""
    critic_warmup_updates: int = 600
    """Critic-only SAC updates on the demonstration buffer before the first rollout."""
    self_buffer: int = 50000
    """Capacity of the self-exploration FIFO buffer."""
    pre_buffer: int = 5000
    """Capacity of the fixed pre-collected buffer (the paper: 5,000)."""
    pre_noise: float = 0.3
    """Spread of the converged air-only actor while it fills the pre-collected buffer, as a
    share of its own sigma (0: its mean action; 1: its training noise)."""
    pre_share: float = -1.0
    """Share of each stage-2 batch drawn from the pre-collected buffer; negative: in
    proportion to the two capacities (the paper: 5,000 / 55,000, 1 in 11)."""
    utd: float = 1.0
    """SAC updates per collected transition, a real ratio: each episode adds utd x T to a
    running credit and the learner makes the whole updates it holds (0.5 over 1-step
    episodes is one update every other episode)."""
    learning_starts: int = 256
    """Transitions in the buffers before updates begin."""
    log_share: float = 0.02
    """Share of training episodes written to MCAP (run folder mcap/)."""
    checkpoint_s: float = 180.0
    """Seconds between full checkpoints."""
    checkpoint_dir: str = ""
    """Folder of the full checkpoint (buffers, optimisers); '' is ``<out>/checkpoint`` (ignored
    by git). A run longer than one sitting points it outside the repository, at the cache
    folder (e.g. ~/.cache/curate/runs/NAME), which a fresh clone on the same machine finds
    again; --resume reads it from there."""
    final_eval: bool = True
    """Evaluate the best policy on the test split at the end."""
    tensorboard: bool = True
    """Write TensorBoard scalars to tb/."""
    progress: bool = True
    """Progress bar on stderr."""


class Trainer(CurriculumMixin, ValidationMixin):
    """Runs the curriculum for one :class:`TrainConfig`."""

    def __init__(self, cfg: TrainConfig, sac_cfg: Any = None, env_overrides: dict[str, Any] | None = None):
        from curate.manifest import load_manifest
        from curate.rl.ablations import get_ablation
        from curate.rl.buffers import MixedSampler, ObjectTable, ReplayBuffer
        from curate.rl.networks import ObsLayout
        from curate.rl.sac import SAC, SACConfig
        from curate.sim.env import EnvConfig, select_objects

        self._created = time.monotonic()
        """When this Trainer began to set up: a stretch's wall time counts from here, so the
        feature table, the checkpoint load and the workers' start-up are in it."""
        if not cfg.manifest or not cfg.out:
            raise CurateError("curate train needs --manifest and --out")
        if cfg.stage not in ("all", *STAGE_ORDER):
            raise CurateError(f"--stage must be one of all, 1, pre, 2, not {cfg.stage!r}")
        self.cfg = cfg
        self.backend()  # a bad --backend fails here, before any work
        self.demo_strategy_names()  # and so does a strategy name that does not exist
        if cfg.warm_start not in ("none", "scripted", "expert"):
            raise CurateError(f"--warm-start must be none, scripted or expert, not {cfg.warm_start!r}")
        if cfg.warm_start == "expert" and not (Path(cfg.expert_table) / "expert.json").is_file():
            raise CurateError(f"--warm-start expert needs --expert-table, the folder of a curate expert table "
                              f"(no expert.json in {cfg.expert_table!r})")
        if not 0.0 <= cfg.demo_share < 1.0:
            raise CurateError(f"--demo-share must be in [0, 1), not {cfg.demo_share}")
        self.ablation = get_ablation(cfg.ablation)
        self.out = Path(cfg.out)
        self.ckpt_dir = Path(cfg.checkpoint_dir).expanduser() if cfg.checkpoint_dir else self.out / "checkpoint"
        self.manifest_path = Path(cfg.manifest).resolve()
        if not self.manifest_path.is_file():
            raise CurateError(f"{self.manifest_path}: no such manifest")
        self.manifest = load_manifest(self.manifest_path)
        env_kw = dict(env_overrides or {})
        env_kw.update(encoder=cfg.encoder, yaw_range_deg=cfg.train_yaw_range_deg)
        self.env_config = EnvConfig(**env_kw)
        self.env_config.validate()
        self.layout = ObsLayout(grid=self.env_config.grid, max_steps=self.env_config.max_steps)
        self.train_ids = [o["id"] for o in select_objects(self.manifest, cfg.split, str(self.manifest_path))]
        self.val_ids = self._val_ids()
        self.sac_cfg = sac_cfg or SACConfig()
        self.table = ObjectTable()
        self._fill_table()
        encoder, points = self._end_to_end()
        self.sac = SAC(self.layout, self.sac_cfg, self.layout.input_mask(self.ablation.drop), encoder, points)
        self.self_buf = ReplayBuffer(cfg.self_buffer, self.layout)
        self.pre_buf = ReplayBuffer(cfg.pre_buffer, self.layout)
        self.pre_fifo = ReplayBuffer(cfg.self_buffer, self.layout)
        """The air-only stage's own experience (it learns from it; the pre-collected buffer
        holds what its converged actor then collects)."""
        self.demo_buf: Any = None
        """With ``demo_share`` > 0: the demonstrations, kept apart for the whole run (filled by
        the warm start, and again from the demonstration cache on a resume)."""
        self.sampler = MixedSampler([self.self_buf, self.pre_buf], self.table, self.layout,
                                    derive_seed(cfg.seed, "sampler"))
        self.task_rng = np.random.default_rng(derive_seed(cfg.seed, "tasks"))
        self.progress = Progress()
        self.recent: deque[dict[str, Any]] = deque(maxlen=50)
        self._t0 = time.monotonic()
        self._last_ckpt = time.monotonic()
        self._stretch_start: tuple[int, int, int] | None = None
        """Transitions, updates and episodes when this stretch began (begin_stretch)."""
        self.tb: Any = None
        self.pool: Any = None

    # -- setup ---------------------------------------------------------------------------
    def _entries(self) -> dict[str, dict[str, Any]]:
        return {o["id"]: o for o in self.manifest.get("objects") or []}

    def _fill_table(self) -> None:
        """Every train object's cached feature, computed once with the env's encoder."""
        from curate.manifest import resolve_path
        from curate.sim.encoder import get_encoder, object_feature

        enc = get_encoder(self.env_config.encoder)
        entries = self._entries()
        cache = Path(self.env_config.feature_cache) if self.env_config.feature_cache else None
        for oid in self.train_ids:
            pc = resolve_path(self.manifest_path, entries[oid]["pointcloud"])
            self.table.add(oid, object_feature(enc, pc, cache))

    def _end_to_end(self) -> tuple[Any, Any]:
        if not self.cfg.end_to_end:
            return None, None
        import torch

        from curate.manifest import resolve_path
        from curate.rl.encoders import DGCNN, prepare_points
        from curate.sim.encoder import load_pointcloud

        entries = self._entries()
        clouds = []
        for oid in self.table.ids:
            pts, nrm = load_pointcloud(resolve_path(self.manifest_path, entries[oid]["pointcloud"]))
            # The same fixed view of each cloud the policy computes at reset (seeded by the cloud).
            clouds.append(prepare_points(pts, nrm, self.cfg.e2e_points, use_normals=False))
        return DGCNN(**self.e2e_args()), torch.as_tensor(np.stack(clouds))

    def e2e_args(self) -> dict[str, Any]:
        # Group norm: batch statistics of a replay batch (a few objects, repeated) are not
        # the statistics of one cloud at acting time.
        return {"k": self.cfg.e2e_k, "norm": "group"}

    # -- config record ---------------------------------------------------------------------
    def config_record(self) -> dict[str, Any]:
        from curate.evaluation.eval import code_version
        from curate.fileio import sha256_file

        rec = {
            "format": "curate-policy-v1",
            "train": dataclasses.asdict(self.cfg),
            "sac": dataclasses.asdict(self.sac_cfg),
            "env": dataclasses.asdict(self.env_config),
            "layout": dataclasses.asdict(self.layout),
            "ablation": dataclasses.asdict(self.ablation),
            "manifest": {"name": self.manifest.get("name"), "path": str(self.manifest_path),
                         "sha256": sha256_file(self.manifest_path)},
            "train_objects": self.train_ids,
            "val_objects": self.val_ids,
            "worker_seeds": self.worker_seeds(),
            "code_version": code_version(),
        }
        if self.cfg.end_to_end:
            rec["end_to_end"] = {"encoder": self.e2e_args(), "points": self.cfg.e2e_points}
        return rec

    def backend(self) -> Any:
        from curate.build.backends import Backend

        return Backend(self.cfg.backend, self.cfg.address or None)

    def worker_seeds(self) -> list[int]:
        return [derive_seed(self.cfg.seed, "worker", str(i)) for i in range(max(1, self.cfg.workers))]

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from curate.rl import checkpoint as ck
        from curate.rl.rollout import RolloutPool, WorkerSpec, publish_weights

        self.out.mkdir(parents=True, exist_ok=True)
        how = "start"
        if self.cfg.resume:
            how = ck.load(self)
        elif (self.out / "progress.json").exists():
            raise CurateError(f"{self.out}: a run is already there; pass --resume to go on, or choose another --out")
        self.begin_stretch(how)
        ck.write_json(self.out / "config.json", self.config_record())
        if self.cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(self.out / "tb"))
        weights = self.out / "rollout.safetensors"
        publish_weights(weights, self.progress.version, self.sac.actor, self.sac.encoder)
        env_dict = dataclasses.asdict(self.env_config)
        spec = WorkerSpec(str(self.manifest_path), "all", env_dict, dataclasses.asdict(self.layout),
                          self.sac_cfg.hidden, self.ablation.drop, str(weights),
                          str(self.out / "mcap") if self.cfg.log_share > 0 else "",
                          self.e2e_args() if self.cfg.end_to_end else None, self.cfg.e2e_points)
        self.pool = RolloutPool(spec, self.cfg.workers, self.worker_seeds(), self.backend())
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            if self.progress.passive_val_success is None and self.val_ids:
                v = self.validate(policy="passive")
                self.progress.passive_val = v["S"]
                self.progress.passive_val_success = v["success"]
            budgets = self.budgets()
            for stage in self.stages():
                # A finished stage reopens when a resume asks for more steps than it ran.
                if self.progress.stage_done[stage] and self.progress.stage_steps[stage] >= budgets[stage]:
                    continue
                self.run_stage(stage, budgets[stage])
            self.validate_and_keep()
            ck.save(self)
        except KeyboardInterrupt:
            log.warning("interrupted: writing a checkpoint")
            ck.save(self)
            raise
        finally:
            signal.signal(signal.SIGTERM, old_term)
            self.pool.close()
            if self.tb is not None:
                self.tb.close()
        ck.plot_curve(self)
        report = {"progress": dataclasses.asdict(self.progress)}
        if self.cfg.final_eval:
            report["eval"] = self.final_eval()
        return report

    # -- a stage's loop --------------------------------------------------------------------
    def run_stage(self, stage: str, budget: int) -> None:
        from tqdm import tqdm

        from curate.rl import checkpoint as ck

        p = self.progress
        # The warm start precedes whichever stage comes first (stage 1, or pre / 2 when an
        # ablation leaves stage 1 out), so curriculum ablations keep it.
        if self.warm_start_on() and not p.warm_started:
            self.warm_start()
        elif p.warm_started and self.cfg.demo_share > 0 and self.demo_buf is None:
            self.refill_demonstrations()
        if stage == "pre" and p.stage_steps["pre"] == 0:
            ck.save_snapshot(self, "stage1")
        if stage == "2":
            self.ensure_pre_buffer()
        fill = self.pre_fifo if stage == "pre" else self.self_buf
        self.sampler.buffers = [self.pre_fifo] if stage == "pre" else [self.self_buf, self.pre_buf]
        self.sampler.shares = None
        if stage == "2" and self.cfg.pre_share >= 0:
            self.sampler.shares = [1.0 - self.cfg.pre_share, self.cfg.pre_share]
        self.with_demo_share()
        bar = tqdm(total=budget, initial=min(p.stage_steps[stage], budget), desc=f"stage {stage}",
                   unit="step", disable=not self.cfg.progress, dynamic_ncols=True)
        next_val = (p.stage_steps[stage] // self.cfg.val_every + 1) * self.cfg.val_every
        try:
            while p.stage_steps[stage] < budget:
                while self.pool.in_flight < max(2, 2 * self.cfg.workers):
                    self.pool.submit(self.make_task(stage))
                out = self.pool.get()
                n = self.add_episode(out, stage, fill)
                bar.update(n)
                self.learn(n)
                if p.stage_steps[stage] >= next_val:
                    next_val += self.cfg.val_every
                    self.drain(stage, fill)
                    self.validate_and_keep()
                if time.monotonic() - self._last_ckpt > self.cfg.checkpoint_s:
                    self.drain(stage, fill)
                    ck.save(self)
                    # Without this every episode after the first interval saved a full
                    # checkpoint (hundreds of MB of buffers): measured 1.2 s per transition.
                    self._last_ckpt = time.monotonic()
                bar.set_postfix(self.postfix(), refresh=False)
            self.drain(stage, fill)
        finally:
            bar.close()
        if stage == "pre":
            self.finish_pre_stage()
        p.stage_done[stage] = True
        ck.save(self)

    def with_demo_share(self) -> None:
        """Give the demonstration buffer ``demo_share`` of every batch, the sampler's other
        buffers the rest in their proportions (RLPD's symmetric sampling at 0.5)."""
        if self.demo_buf is None or self.cfg.demo_share <= 0:
            return
        bufs = [b for b in self.sampler.buffers if b is not self.demo_buf]
        base = self.sampler.shares or [float(b.capacity) for b in bufs]
        total = sum(base) or 1.0
        d = self.cfg.demo_share
        self.sampler.buffers = [*bufs, self.demo_buf]
        self.sampler.shares = [(1.0 - d) * x / total for x in base] + [d]

    # -- episodes and updates --------------------------------------------------------------
    def drain(self, stage: str, fill: Any) -> None:
        """Wait for the episodes in flight and store them (before a validation or a
        checkpoint); their transitions earn their updates like any others."""
        while self.pool.in_flight:
            out = self.pool.get()
            self.learn(self.add_episode(out, stage, fill))

    def add_episode(self, out: Any, stage: str, fill: Any, demo: bool = False, clone: bool = False) -> int:
        """Store an episode's transitions; log its result. Returns its length.

        ``demo``: a scripted warm-start episode (not counted as training experience);
        ``clone``: its actions are behaviour-cloning targets (the buffer's demo flag)."""
        self.store(out, stage, fill, clone)
        p = self.progress
        n = len(out.action)
        if not demo:
            p.stage_steps[stage] += n
            p.episodes += 1
            self.recent.append(out.result)
        rec = {"stage": stage, "demo": demo, "policy": out.task.policy, "version": out.version,
               "worker": out.worker, **out.result}
        with open(self.out / "episodes.jsonl", "a") as fh:
            fh.write(json.dumps(rec) + "\n")
        if self.tb is not None and not demo:
            step = sum(p.stage_steps.values())
            self.tb.add_scalar("episode/success", float(out.result["success"]), step)
            self.tb.add_scalar("episode/return", float(out.result["return"]), step)
            self.tb.add_scalar("episode/gwl", float(out.result["mode"] == "GwL"), step)
        return n

    def store(self, out: Any, stage: str, fill: Any, clone: bool = False) -> None:
        """An episode's transitions, with the stage's rewards, into the buffer ``fill``."""
        row = self.table.row(out.task.object_id)
        rew = self.rewards(out, stage)
        for t in range(len(out.action)):
            fill.add(out.obs[t], out.action[t], rew[t], out.next_obs[t], float(out.infos[t]["done"]), row, clone)

    def learn(self, new_transitions: int) -> None:
        if len(self.self_buf) + len(self.pre_buf) < self.cfg.learning_starts:
            return
        p = self.progress
        p.update_credit += self.cfg.utd * new_transitions
        n = int(p.update_credit)
        p.update_credit -= n
        if n == 0:
            return
        stats: dict[str, float] = {}
        for _ in range(n):
            stats = self.sac.update(self.sampler.sample(self.sac_cfg.batch_size))
            p.updates += 1
        self.publish()
        if self.tb is not None:
            for k, v in stats.items():
                self.tb.add_scalar(k, v, p.updates)

    def publish(self) -> None:
        """A new weights version for the rollout workers."""
        from curate.rl.rollout import publish_weights

        self.progress.version += 1
        publish_weights(self.out / "rollout.safetensors", self.progress.version, self.sac.actor, self.sac.encoder)

    def postfix(self) -> dict[str, str]:
        r = list(self.recent)
        s = 100.0 * np.mean([x["success"] for x in r]) if r else 0.0
        ret = np.mean([x["return"] for x in r]) if r else 0.0
        gwl = 100.0 * np.mean([x["mode"] == "GwL" for x in r]) if r else 0.0
        p = self.progress
        steps = sum(p.stage_steps.values())
        return {"S": f"{s:.0f}%", "ret": f"{ret:.0f}", "GwL": f"{gwl:.0f}%", "alpha": f"{self.sac.alpha:.3g}",
                "upd": f"{p.updates}", "utd": f"{p.updates / max(1, steps):.2f}",
                "val": f"{p.best_val:.0f}%"}

    # -- time and stretches ----------------------------------------------------------------
    def elapsed(self) -> float:
        return self.progress.elapsed_s + (time.monotonic() - self._t0)

    def begin_stretch(self, how: str) -> None:
        """Open this stretch's record: how it began and, for a resume from the committed files
        alone, what that lost."""
        import datetime

        p = self.progress
        lost = []
        if how == "committed":
            lost = ["the self-exploration buffer (refilled by rollouts)",
                    "the pre-collected buffer (collected again before stage 2)",
                    "Adam's moments and the target critics' lag (targets restart from the critics)"]
        self._stretch_start = (sum(p.stage_steps.values()), p.updates, p.episodes)
        p.stretches.append({"began": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                            "from": how, "lost": lost, "transitions": 0, "updates": 0, "episodes": 0,
                            "wall_s": 0.0, "start_transitions": self._stretch_start[0]})

    def update_stretch(self) -> None:
        """Bring the open stretch's counts up to now (each checkpoint calls it)."""
        p = self.progress
        if not p.stretches or self._stretch_start is None:
            return
        t0, u0, e0 = self._stretch_start
        p.stretches[-1].update(transitions=sum(p.stage_steps.values()) - t0, updates=p.updates - u0,
                               episodes=p.episodes - e0,
                               wall_s=round(time.monotonic() - self._created, 1))

    def final_eval(self) -> dict[str, Any]:
        from curate.evaluation.eval import evaluate
        from curate.evaluation.metrics import to_text, write_table
        from curate.rl.policy import load_policy

        table, _ = evaluate(self.manifest_path, "test", load_policy(str(self.out)), workers=max(1, self.cfg.workers),
                            seed=self.cfg.seed, log_dir=None, progress=self.cfg.progress,
                            backend=self.backend())
        write_table(table, self.out / "eval-test.json")
        print(to_text(table))
        return table


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt
