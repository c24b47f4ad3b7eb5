"""The curriculum of ``curate train`` (docs/training.md): which stages run, in which env mode,
on what budget, the tasks each stage draws, the ``pre`` stage's finish with the pre-collected
buffer, and the scripted warm start. :class:`CurriculumMixin` gives these to
:class:`curate.rl.train.Trainer`.

Stages, each resumable:

1. ``1``: grasp-then-lift only (env mode ``gtl``), into the self-exploration FIFO buffer.
2. ``pre``: from the stage-1 weights, an air-only policy (mode ``chi1_1``) trains on its own
   experience (a FIFO of its own); once it has run its budget, the converged air-only actor
   collects ``pre_buffer`` low-noise transitions (``pre_noise``) into the fixed pre-collected
   buffer, as the paper fills it, and the stage-1 weights are restored.
3. ``2``: mixed grasp-then-lift and grasp-while-lift (mode ``gwl``) from the stage-1 buffer
   plus the pre-collected one (``pre_share`` of each batch; by default in proportion to their
   capacities, the paper's 1 in 11).

Warm start (off by default; ``--warm-start scripted`` turns it on; a documented deviation from
the paper, after IBS-Grasping's expert actions): before stage 1, scripted strategies
(``curate.evaluation.scripted``) run on the train objects; all their transitions go into the FIFO
buffer flagged as demonstrations, and the actor is first cloned on the most reliable
strategy per object.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.rl.progress import STAGE_ORDER
from curate.seeding import derive_seed

log = logging.getLogger(__name__)

STAGE_MODE = {"1": "gtl", "pre": "chi1_1", "2": "gwl"}
"""Each stage's env mode, unless the ablation fixes one for the whole run."""


class CurriculumMixin:
    """The curriculum's part of :class:`curate.rl.train.Trainer`. It uses the trainer's
    ``cfg``, ``sac_cfg``, ``ablation``, ``progress``, ``pool``, ``train_ids``, ``table``, ``layout``,
    buffers, ``sampler``, ``sac``, ``task_rng``, ``tb`` and ``out``, and calls back
    ``add_episode``, ``publish`` and ``validate_and_keep``. It holds no state of its own: the
    trainer does, so the checkpoint code sees all of it in one place."""

    # -- stages ----------------------------------------------------------------------------
    def stages(self) -> list[str]:
        if self.cfg.stage != "all":
            return [self.cfg.stage]
        out = []
        if self.ablation.curriculum:
            out.append("1")
        if self.ablation.pre and self.ablation.mode is None:
            out.append("pre")
        out.append("2")
        return out

    def budgets(self) -> dict[str, int]:
        """Transitions per stage. With ``--stage all`` a finished stage keeps the steps it ran,
        so raising ``--steps`` on a finished run extends the last stage (2) only."""
        st = self.stages()
        if self.cfg.stage != "all":
            return {st[0]: self.cfg.steps}
        fr = dict(zip(STAGE_ORDER, self.cfg.stage_fractions))
        total = sum(fr[s] for s in st)
        out = {s: int(round(self.cfg.steps * fr[s] / total)) for s in st}
        p = self.progress
        for s in st[:-1]:
            if p.stage_done[s]:
                out[s] = p.stage_steps[s]
        out[st[-1]] = max(self.cfg.steps - sum(out[s] for s in st[:-1]), p.stage_steps[st[-1]])
        return out

    def mode_for(self, stage: str) -> str:
        return self.ablation.mode or STAGE_MODE[stage]

    def make_task(self, stage: str) -> Any:
        from curate.rl.rollout import Task

        p = self.progress
        k = p.episodes + self.pool.in_flight
        oid = self.train_ids[int(self.task_rng.integers(len(self.train_ids)))]
        log_it = bool(self.task_rng.random() < self.cfg.log_share)
        return Task(episode=k, stage=stage, object_id=oid, seed=derive_seed(self.cfg.seed, "train", str(k)),
                    mode=self.mode_for(stage), version=p.version, log=log_it)

    def rewards(self, out: Any, stage: str) -> np.ndarray:
        from curate.rl.ablations import GRASP_ONLY, step_rewards

        w = GRASP_ONLY if (self.ablation.reward_curriculum and stage == "1") else self.ablation.reward
        return np.array([step_rewards(i, i["done"], w) for i in out.infos], dtype=np.float32)

    # -- the pre-collected buffer ------------------------------------------------------------
    def finish_pre_stage(self) -> None:
        """The air-only actor has converged: keep it (``pre_actor.safetensors``, committed),
        fill the pre-collected buffer with its low-noise experience, and go back to the
        stage-1 networks, which stage 2 starts from."""
        from curate.rl import checkpoint as ck

        ck.save_actor(self, self.out / "pre_actor.safetensors")
        self.collect_pre()
        ck.load_snapshot(self, "stage1")
        self.publish()

    def collect_pre(self) -> None:
        """``pre_buffer`` transitions of the current (air-only) actor, mode ``chi1_1``, with its
        spread scaled by ``pre_noise``, into the fixed pre-collected buffer."""
        from tqdm import tqdm

        from curate.rl.rollout import Task

        self.publish()
        buf = self.pre_buf
        bar = tqdm(total=buf.capacity, initial=len(buf), desc="pre-collect", unit="step",
                   disable=not self.cfg.progress, dynamic_ncols=True)
        k = 0
        try:
            while len(buf) < buf.capacity:
                while self.pool.in_flight < max(2, 2 * self.cfg.workers):
                    self.pool.submit(Task(episode=-200000 - k, stage="pre-collect",
                                          object_id=self.train_ids[int(self.task_rng.integers(len(self.train_ids)))],
                                          seed=derive_seed(self.cfg.seed, "pre-collect", str(k)),
                                          mode=self.mode_for("pre"), version=self.progress.version,
                                          noise=self.cfg.pre_noise))
                    k += 1
                out = self.pool.get()
                bar.update(self.add_episode(out, "pre-collect", buf, demo=True))
            while self.pool.in_flight:
                self.pool.get()  # past the capacity: not stored
        finally:
            bar.close()
        self.progress.pre_collected = len(buf)

    def ensure_pre_buffer(self) -> None:
        """Before stage 2: a resume from the committed files alone has lost the pre-collected
        buffer; collect it again with the committed air-only actor, or say why not."""
        from curate.rl import checkpoint as ck

        p = self.progress
        if not (self.ablation.pre and self.ablation.mode is None) or len(self.pre_buf) > 0:
            return
        if not p.stage_done["pre"]:
            return
        path = self.out / "pre_actor.safetensors"
        if not path.is_file():
            raise CurateError(f"{self.out}: the pre-collected buffer is gone and so is the air-only actor "
                              f"({path.name}) that would collect it again; stage 2 would silently become the "
                              "'without pre' ablation. Run --stage pre again, or --ablation no_pre")
        log.warning("the pre-collected buffer was lost with the full checkpoint: collecting it again "
                    "with %s", path.name)
        keep = ck.actor_state(self)
        ck.load_actor(self, path)
        self.collect_pre()
        ck.restore_actor(self, keep)
        self.publish()

    def demo_strategy_names(self) -> list[str]:
        """The strategies the warm start demonstrates, in :data:`STRATEGIES` order."""
        from curate.evaluation.scripted import STRATEGIES

        asked = list(self.cfg.demo_strategies)
        unknown = [n for n in asked if n not in STRATEGIES]
        if unknown:
            raise CurateError(f"--demo-strategies: no scripted strategy {', '.join(unknown)} "
                              f"(there are {', '.join(STRATEGIES)})")
        return [n for n in STRATEGIES if not asked or n in asked]

    def warm_start_on(self) -> bool:
        if self.ablation.warm_start is not None:
            return self.ablation.warm_start
        return self.cfg.warm_start in ("scripted", "expert")

    # -- warm start ------------------------------------------------------------------------
    def warm_start(self) -> None:
        """Demonstrations into the FIFO buffer (or the fixed demonstration buffer with
        ``demo_share``), behaviour cloning on the chosen ones, critic-only updates, then a
        first validation (docs/training.md). The cloned actor is also kept as
        ``warm_start.safetensors``: the distilled generalist, before any SAC update."""
        from curate.rl import checkpoint as ck

        outs, picked = self.chosen_demonstrations()
        fill = self.demo_fill(outs)
        keep = {id(o) for o in picked}
        for o in outs:
            self.add_episode(o, "1", fill, demo=True, clone=id(o) in keep)
        with open(self.out / "warm_start.json", "w") as fh:
            json.dump({"source": self.cfg.warm_start, "episodes": len(outs),
                       "success": float(np.mean([o.result["success"] for o in outs])) if outs else 0.0,
                       "cloned_episodes": len(picked),
                       "chosen": demonstration_summary(picked)}, fh, indent=1)
        self.clone(picked)
        ck.save_actor(self, self.out / "warm_start.safetensors")
        self.sampler.buffers = [self.self_buf, self.pre_buf]
        self.sampler.shares = None
        self.with_demo_share()
        for _ in range(self.cfg.critic_warmup_updates):
            self.sac.update(self.sampler.sample(self.sac_cfg.batch_size), update_actor=False)
            self.progress.updates += 1
        self.progress.warm_started = True
        self.publish()
        self.validate_and_keep()

    def chosen_demonstrations(self) -> tuple[list[Any], list[Any]]:
        """The warm start's episodes and the ones the actor clones."""
        if self.cfg.warm_start == "expert":
            outs = self.expert_demonstrations()
            return outs, [o for o in outs if o.task.stage == "demo" and o.result["success"]]
        outs = self.demonstrations()
        chosen = choose_demonstrations(outs, self.cfg.clone)
        return outs, [o for o in outs if o.task.policy in chosen.get(o.task.object_id, ())]

    def demo_fill(self, outs: list[Any]) -> Any:
        """Where the demonstrations go: the FIFO buffer, or (``demo_share``) a buffer of their own."""
        from curate.rl.buffers import ReplayBuffer

        if self.cfg.demo_share <= 0:
            return self.self_buf
        self.demo_buf = ReplayBuffer(max(1, sum(len(o.action) for o in outs)), self.layout)
        return self.demo_buf

    def refill_demonstrations(self) -> None:
        """A resumed run with ``demo_share``: the demonstration buffer again, from the cache
        (the checkpoint does not hold it; the episodes are run again only if the cache is gone)."""
        outs, picked = self.chosen_demonstrations()
        fill = self.demo_fill(outs)
        keep = {id(o) for o in picked}
        for o in outs:
            self.store(o, "1", fill, id(o) in keep)

    def expert_demonstrations(self) -> list[Any]:
        """Each train (object, yaw) unit of ``--expert-table``: of its held candidates the most
        reliable over the table (:func:`reliability`), replayed on the unit's episode, and
        where passive lost that unit, passive too (stage ``demo-passive``, never cloned: it
        shows the critics what the rescue is worth). Cached like the scripted ones."""
        from curate.rl.expert.paired import table_units
        from curate.rl.rollout import Task

        folder = Path(self.cfg.expert_table)
        train = set(self.train_ids)
        units = {k: by for k, by in table_units(folder)[1].items() if k[0] in train}
        if not units:
            raise CurateError(f"{folder}: the expert table has no unit on the objects of --split {self.cfg.split}")
        tasks: list[Any] = []

        def task(r: dict[str, Any], stage: str) -> Any:
            return Task(episode=-1 - len(tasks), stage=stage, object_id=r["object"], seed=int(r["seed"]),
                        mode="gwl", policy=r["candidate"], yaw=float(r["yaw_deg"]),
                        press=None if r.get("press") is None else [float(v) for v in r["press"]],
                        ground_steps=int(r.get("ground_steps") or 0))

        rank = reliability([r for by in units.values() for r in by.values()])
        for key in sorted(units):
            by = units[key]
            held = [c for c, r in by.items() if r["success"]]
            if not held:
                continue
            # The globally most reliable of the held candidates, not the unit's best by Q1:
            # cloning many strategies blends them (docs/training.md), so the demonstrations
            # keep to as few strategies as the rescues need.
            best = by[max(held, key=lambda c: rank[c])]
            tasks.append(task(best, "demo"))
            if best["candidate"] != "passive" and "passive" in by and not by["passive"]["success"]:
                tasks.append(task(by["passive"], "demo-passive"))
        return self.run_demonstrations(tasks, "expert demonstrations")

    def demonstrations(self) -> list[Any]:
        """One scripted episode per train object, strategy and demo yaw; cached on disk by
        everything that decides them, so ablation runs share one collection."""
        from curate.rl.rollout import Task

        names = self.demo_strategy_names()
        tasks = []
        for oid in self.train_ids:
            for name in names:
                for yaw_i, yaw in enumerate(self.cfg.demo_yaws):
                    tasks.append(Task(episode=-1 - len(tasks), stage="demo", object_id=oid,
                                      seed=derive_seed(self.cfg.seed, "demo", oid, name, str(yaw_i)),
                                      mode="gwl", policy=f"scripted:{name}", yaw=float(yaw)))
        return self.run_demonstrations(tasks, "warm start")

    def run_demonstrations(self, tasks: list[Any], desc: str) -> list[Any]:
        """The episodes of ``tasks`` in task order: from the demonstration cache, else run on
        the rollout pool and cached."""
        from tqdm import tqdm

        from curate.rl import demos

        key = demos.cache_key(self, tasks)
        cached = demos.load(key, tasks)
        if cached is not None:
            return cached
        for t in tasks:
            self.pool.submit(t)
        outs = [self.pool.get() for _ in tqdm(range(len(tasks)), desc=desc, unit="ep",
                                              disable=not self.cfg.progress)]
        outs.sort(key=lambda o: -o.task.episode)
        demos.save(key, outs)
        return outs

    def clone(self, picked: list[Any]) -> None:
        """Behaviour cloning of the actor's mean on the ``picked`` demonstrations."""
        import torch

        from curate.rl.buffers import MixedSampler, ReplayBuffer

        n = sum(len(o.action) for o in picked)
        if not n:
            return
        clone = ReplayBuffer(n, self.layout)
        rew0 = np.zeros(2, np.float32)
        for o in picked:
            for t in range(len(o.action)):
                clone.add(o.obs[t], o.action[t], rew0, o.next_obs[t], 0.0, self.table.row(o.task.object_id), True)
        cs = MixedSampler([clone], self.table, self.layout, derive_seed(self.cfg.seed, "clone"))
        high = torch.as_tensor(self.layout.action_high())
        for i in range(self.cfg.bc_updates):
            b = cs.sample(self.sac_cfg.batch_size)
            # Demonstrated actions sit on the range's edges; aim a little inside, where tanh
            # has gradient (a pin at 97.5% of travel presses the same surface).
            b = b._replace(action=b.action.clamp(min=high * 0.025, max=high * 0.975))
            loss = self.sac.clone_update(b)
            if self.tb is not None and i % 20 == 0:
                self.tb.add_scalar("loss/clone", loss, i)


def reliability(rows: list[dict[str, Any]]) -> dict[str, tuple[float, float]]:
    """Per candidate of expert-table ``rows``: (share of its units held, mean Q1)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["candidate"], []).append(r)
    return {c: (float(np.mean([r["success"] for r in rs])), float(np.mean([r["Q1"] for r in rs])))
            for c, rs in by.items()}


def demonstration_summary(picked: list[Any]) -> dict[str, list[str]]:
    """Per object, the policies of its cloned demonstrations (warm_start.json's ``chosen``)."""
    out: dict[str, set[str]] = {}
    for o in picked:
        out.setdefault(o.task.object_id, set()).add(o.task.policy)
    return {oid: sorted(v) for oid, v in sorted(out.items())}


def choose_demonstrations(outs: list[Any], how: str = "global") -> dict[str, set[str]]:
    """Which demonstrations the actor clones, per object.

    ``global``: the one strategy most reliable over all train objects (success rate, then mean
    return), on every object where it held. ``per-object``: each object's own most reliable
    strategy. Cloning several strategies blends them (a pin half way between "extend" and
    "retract" reaches nothing; a chi half way between "lift" and "wait" is a coin toss), so
    ``global`` is the default; objects the chosen strategy did not hold get no demonstration.
    """
    by: dict[str, dict[str, list[dict[str, Any]]]] = {}
    overall: dict[str, list[dict[str, Any]]] = {}
    for o in outs:
        by.setdefault(o.task.object_id, {}).setdefault(o.task.policy, []).append(o.result)
        overall.setdefault(o.task.policy, []).append(o.result)
    rank = {name: (float(np.mean([r["success"] for r in rs])), float(np.mean([r["return"] for r in rs])))
            for name, rs in overall.items()}
    if how not in ("global", "per-object"):
        raise CurateError(f"clone must be 'global' or 'per-object', not {how!r}")
    best_global = max(rank, key=lambda n: rank[n]) if rank else None
    chosen: dict[str, set[str]] = {}
    for oid, strategies in by.items():
        rate = {name: float(np.mean([r["success"] for r in rs])) for name, rs in strategies.items()}
        if how == "global":
            if best_global in rate and rate[best_global] > 0:
                chosen[oid] = {best_global}
            continue
        best = max(rate.values())
        if best > 0:
            top = [name for name, r in rate.items() if r == best]
            chosen[oid] = {max(top, key=lambda name: rank[name])}
    return chosen
