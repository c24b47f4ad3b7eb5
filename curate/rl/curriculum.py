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
        return self.cfg.warm_start == "scripted"

    # -- warm start ------------------------------------------------------------------------
    def warm_start(self) -> None:
        """Scripted demonstrations into the FIFO buffer, behaviour cloning on the chosen
        strategy of each object, critic-only updates, then a first validation
        (docs/training.md)."""
        outs = self.demonstrations()
        chosen = choose_demonstrations(outs, self.cfg.clone)
        for o in outs:
            self.add_episode(o, "1", self.self_buf, demo=True,
                             clone=o.task.policy in chosen.get(o.task.object_id, ()))
        summary = {oid: sorted(v) for oid, v in chosen.items()}
        with open(self.out / "warm_start.json", "w") as fh:
            json.dump({"episodes": len(outs), "success": float(np.mean([o.result["success"] for o in outs])),
                       "chosen": summary}, fh, indent=1)
        self.clone(outs, chosen)
        self.sampler.buffers = [self.self_buf, self.pre_buf]
        for _ in range(self.cfg.critic_warmup_updates):
            self.sac.update(self.sampler.sample(self.sac_cfg.batch_size), update_actor=False)
            self.progress.updates += 1
        self.progress.warm_started = True
        self.publish()
        self.validate_and_keep()

    def demonstrations(self) -> list[Any]:
        """One scripted episode per train object, strategy and demo yaw; cached on disk by
        everything that decides them, so ablation runs share one collection."""
        from tqdm import tqdm

        from curate.rl import demos
        from curate.rl.rollout import Task

        names = self.demo_strategy_names()
        tasks = []
        for oid in self.train_ids:
            for name in names:
                for yaw_i, yaw in enumerate(self.cfg.demo_yaws):
                    tasks.append(Task(episode=-1 - len(tasks), stage="demo", object_id=oid,
                                      seed=derive_seed(self.cfg.seed, "demo", oid, name, str(yaw_i)),
                                      mode="gwl", policy=f"scripted:{name}", yaw=float(yaw)))
        key = demos.cache_key(self, tasks)
        cached = demos.load(key, tasks)
        if cached is not None:
            return cached
        for t in tasks:
            self.pool.submit(t)
        outs = [self.pool.get() for _ in tqdm(range(len(tasks)), desc="warm start", unit="ep",
                                              disable=not self.cfg.progress)]
        outs.sort(key=lambda o: -o.task.episode)
        demos.save(key, outs)
        return outs

    def clone(self, outs: list[Any], chosen: dict[str, set[str]]) -> None:
        """Behaviour cloning of the actor's mean on the chosen demonstrations."""
        import torch

        from curate.rl.buffers import MixedSampler, ReplayBuffer

        picked = [o for o in outs if o.task.policy in chosen.get(o.task.object_id, ())]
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
