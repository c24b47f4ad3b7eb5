"""Validation of a training run: the validation objects, the paired episodes against passive
(:func:`paired_counts`) and the model selection by wins minus losses that keeps
``policy.safetensors``. :class:`ValidationMixin` gives these to :class:`curate.rl.train.Trainer`.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from curate.seeding import derive_seed

log = logging.getLogger(__name__)


class ValidationMixin:
    """The validation part of :class:`curate.rl.train.Trainer`. It reads the trainer's ``cfg``,
    ``manifest``, ``train_ids``, ``val_ids``, ``ablation``, ``progress``, ``pool``, ``tb`` and
    ``out``, and calls back ``elapsed`` and ``postfix``."""

    # -- the validation objects --------------------------------------------------------------
    def _val_ids(self) -> list[str]:
        v = self.cfg.val_split
        if not v:
            return []
        objs = self.manifest.get("objects") or []
        if any(c in v for c in "+/") or v.startswith("tag:"):
            from curate.sim.env import select_objects

            # A split expression (unseen:pybullet+train/val), as curate expert and eval take.
            ids = [o["id"] for o in select_objects(self.manifest, v, str(self.manifest_path))]
        else:
            ids = sorted(o["id"] for o in objs
                         if (o.get("split") or "") == v or (o.get("split") or "").startswith(v + ":"))
        return [i for i in ids if i not in set(self.train_ids)]

    # -- validation ------------------------------------------------------------------------
    def validate(self, policy: str = "sac-mean") -> dict[str, Any]:
        """One episode per validation object and yaw, with the deterministic actor (or a
        baseline); returns ``{"S", "return", "n", "success"}``, ``success`` per episode in
        episode order (object, then yaw), which pairs two validations."""
        from curate.rl.rollout import Task

        if not self.val_ids:
            return {"S": 0.0, "return": 0.0, "n": 0, "success": []}
        k = 0
        for oid in self.val_ids:
            for yaw in self.cfg.val_yaws:
                self.pool.submit(Task(episode=-100000 - k, stage="val", object_id=oid,
                                      seed=val_seed(self.cfg.seed, oid, yaw),
                                      mode=self.ablation.mode or "gwl", policy=policy,
                                      version=self.progress.version, yaw=yaw))
                k += 1
        outs = sorted((self.pool.get() for _ in range(k)), key=lambda o: -o.task.episode)
        res = [o.result for o in outs]
        return {"S": 100.0 * float(np.mean([r["success"] for r in res])),
                "return": float(np.mean([r["return"] for r in res])), "n": k,
                "success": [bool(r["success"]) for r in res]}

    def validate_and_keep(self) -> None:
        """Validate; keep the actor as policy.safetensors when it is the best so far."""
        from curate.rl import checkpoint as ck

        if not self.val_ids:
            ck.save_policy(self)
            return
        v = self.validate()
        p = self.progress
        now = self.elapsed()
        wins, losses = paired_counts(v["success"], p.passive_val_success)
        entry = {"steps": sum(p.stage_steps.values()), "episodes": p.episodes, "updates": p.updates,
                 "elapsed_s": round(now, 1), "val_S": v["S"], "val_return": v["return"],
                 "val_n": v["n"], "wins": wins, "losses": losses,
                 "passive_val_S": p.passive_val, "train_S_recent": self.postfix()["S"]}
        p.history.append(entry)
        if self.tb is not None:
            self.tb.add_scalar("val/success", v["S"], entry["steps"])
            self.tb.add_scalar("val/return", v["return"], entry["steps"])
            self.tb.add_scalar("val/wins_minus_losses", wins - losses, entry["steps"])
        if p.passive_val_success is not None and wins > losses and p.first_beat_passive_s is None:
            p.first_beat_passive_s = now
        # Selection by the paired margin over passive on the same episodes, then S, then return.
        key = (wins - losses, v["S"], v["return"])
        best = (p.best_val_margin if p.best_val_margin is not None else -10**9, p.best_val, p.best_val_return)
        if key > best:
            p.best_val_margin, p.best_val, p.best_val_return = wins - losses, v["S"], v["return"]
            ck.save_policy(self)
        elif not (self.out / "policy.safetensors").is_file():
            ck.save_policy(self)
        log.info("validation: %s", entry)


def val_seed(seed: int, object_id: str, yaw: float) -> int:
    """The seed of the validation episode of ``object_id`` at ``yaw`` degrees in a run seeded
    ``seed`` (``bench/val_strategies.py`` replays the same episodes)."""
    return derive_seed(seed, "val", object_id, f"{yaw:g}")


def paired_counts(a: list[bool], b: list[bool] | None) -> tuple[int, int]:
    """Episodes where ``a`` held and ``b`` did not (wins), and the reverse (losses); (0, 0)
    without a ``b`` of the same episodes."""
    from curate.evaluation.compare import paired_block

    if not b or len(a) != len(b):
        return 0, 0
    blk = paired_block(({"success": x}, {"success": y}) for x, y in zip(a, b))
    return int(blk["wins"]), int(blk["losses"])
