"""Rollout workers: separate processes that run the env and send transitions to the learner.

The learner (main process) puts :class:`Task` s on one queue; each worker takes the next,
runs one episode and answers with an :class:`EpisodeOut`. Weights travel as a safetensors
file the learner rewrites atomically (``publish_weights``); a worker reloads it when a task
asks for a newer version than it holds, so a weight update costs one file read per worker.

Seeds: each episode's env and policy seeds are in its task (the learner derives them from
the run seed, the stage and the episode number), and each worker's own seed is recorded; so
an episode's outcome depends only on its task and the weights version it ran with.

``workers=0`` runs the same code in the learner's process (tests, debugging). With a Ray
backend (``curate train --backend ray``) each worker is a Ray actor holding a :class:`Runner`;
the weights file, the manifest and the log folder are then read and written by path, so on a
cluster they sit on storage every node mounts at the same path (docs/cluster.md).
"""

from __future__ import annotations

import dataclasses
import os
import queue
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.rl.networks import ObsLayout


@dataclass
class WorkerSpec:
    """What every worker needs to build its env and actor."""

    manifest: str
    split: str
    env: dict[str, Any]
    """EnvConfig fields (as a dict)."""
    layout: dict[str, Any]
    hidden: int
    drop: tuple[str, ...]
    weights_path: str
    log_dir: str
    """MCAP folder for the sampled training episodes ('' = none)."""
    encoder: dict[str, Any] | None = None
    """DGCNN arguments in the end-to-end mode (the weights file then holds ``encoder.*``)."""
    encoder_points: int = 512
    """Points the end-to-end encoder sees."""


@dataclass
class Task:
    """One episode to run."""

    episode: int
    stage: str
    object_id: str
    seed: int
    mode: str
    """Env mode: gtl | gwl | chi1_0 | chi1_1."""
    policy: str = "sac"
    """``sac`` (the stochastic actor), ``sac-mean``, ``scripted:<strategy>``, a pin baseline
    by name (``passive``), an expert candidate (a policy folder, or ``pattern:NAME`` with
    ``press``)."""
    version: int = 0
    """Weights version the episode needs at least (sac only)."""
    log: bool = False
    """Write this episode to MCAP."""
    yaw: float | None = None
    """Object yaw in degrees (None: the env's seeded draw in its yaw range)."""
    noise: float = 1.0
    """``sac`` only: the actor's spread is scaled by this (the pre-collected buffer's
    low-noise collection)."""
    press: list[float] | None = None
    """``pattern:NAME`` only: the searched per-pin pattern's 32 press values past each pin's ray
    distance (negative: that pin stays off), as the expert table stores them."""
    ground_steps: int = 0
    """``pattern:NAME`` only: the pattern's ground steps."""


@dataclass
class EpisodeOut:
    """A finished episode: its compact transitions and its result record."""

    task: Task
    obs: np.ndarray
    """(T, compact) float32."""
    next_obs: np.ndarray
    action: np.ndarray
    """(T, A) float32."""
    infos: list[dict[str, Any]] = field(default_factory=list)
    """Per step: the info values the reward needs, plus done."""
    result: dict[str, Any] = field(default_factory=dict)
    version: int = 0
    worker: int = 0


_INFO_KEYS = ("success", "Q1", "T_grasp", "T_lift", "pin_movement_m", "r_grasp", "r_effici", "mode")


class Runner:
    """One worker's env and actor (also used in-process with ``workers=0``)."""

    def __init__(self, spec: WorkerSpec, worker: int, worker_seed: int):
        import torch

        from curate.rl.networks import Actor
        from curate.sim.env import EnvConfig, PinPressionEnv

        torch.set_num_threads(1)
        self.spec = spec
        self.worker = worker
        self.worker_seed = worker_seed
        self.layout = ObsLayout(**spec.layout)
        self.env = PinPressionEnv(spec.manifest, split=spec.split, config=EnvConfig(**spec.env))
        self.actor = Actor(self.layout, spec.hidden, self.layout.input_mask(spec.drop))
        self.encoder = None
        if spec.encoder is not None:
            from curate.rl.encoders import DGCNN

            self.encoder = DGCNN(**spec.encoder)
        self.version = -1
        self._folders: dict[str, Any] = {}
        """Policy folders that tasks named, loaded once."""

    def _load(self, need: int) -> None:
        from curate.rl.checkpoint import load_tensors

        if self.version >= need:
            return
        state = load_tensors(Path(self.spec.weights_path))
        version = int(state.pop("version").item())
        self.actor.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("actor.")})
        if self.encoder is not None:
            self.encoder.load_state_dict({k[8:]: v for k, v in state.items() if k.startswith("encoder.")})
        self.version = version

    def run(self, task: Task) -> EpisodeOut:
        from curate.evaluation.episode import run_episode, writer_factory
        from curate.evaluation.scripted import ScriptedPolicy
        from curate.rl.policy import SACPolicy

        self.env.config = dataclasses.replace(self.env.config, mode=task.mode)
        if task.policy in ("sac", "sac-mean"):
            self._load(task.version)
            policy: Any = SACPolicy(self.actor, deterministic=task.policy == "sac-mean", encoder=self.encoder,
                                    encoder_points=self.spec.encoder_points, noise=task.noise)
        elif task.policy.startswith("scripted:"):
            policy = ScriptedPolicy(task.policy.split(":", 1)[1])
        else:
            policy = self._named_policy(task)
        obs_l, next_l, act_l, infos = [], [], [], []

        def on_step(obs, action, reward, next_obs, terminated, info):
            obs_l.append(self.layout.compact(obs))
            next_l.append(self.layout.compact(next_obs))
            # The action the env applied (mode overrides included), not the raw one: a
            # gtl or chi1_1 transition replayed in stage 2 must mean what gwl would do with it.
            act_l.append(np.asarray(info.get("applied_action", action), np.float32))
            infos.append({**{k: info.get(k) for k in _INFO_KEYS}, "done": bool(terminated)})

        factory = None
        meta = None
        if task.log and self.spec.log_dir:
            factory = writer_factory(Path(self.spec.log_dir))
            meta = {"policy": task.policy if task.policy != "sac" else f"sac@{self.version}",
                    "stage": task.stage, "mode": task.mode, "split": self.spec.split,
                    "manifest_path": str(self.spec.manifest), "env_config": self.spec.env,
                    "log_hz": 20.0, "worker": self.worker, "worker_seed": self.worker_seed}
        result = run_episode(self.env, policy, task.object_id, task.seed, task.episode, factory, meta,
                             on_step=on_step, yaw_deg=task.yaw)
        return EpisodeOut(task, np.stack(obs_l), np.stack(next_l), np.stack(act_l), infos, result,
                          self.version if task.policy.startswith("sac") else -1, self.worker)

    def _named_policy(self, task: Task) -> Any:
        """A pin baseline by name (validation measures "passive" on the same episodes), or an
        expert candidate: a searched pattern from its press values, or a policy folder (loaded
        once per worker) by :func:`curate.rl.expert.candidates.make_policy`."""
        from curate.rl.expert.candidates import make_policy, pattern_policy

        if task.policy.startswith("pattern:"):
            if task.press is None:
                raise CurateError(f"rollout task {task.policy!r} carries no press values")
            return pattern_policy(np.asarray(task.press, np.float64), task.ground_steps, task.policy[8:])
        if not Path(task.policy).is_dir():
            return make_policy(task.policy)
        if task.policy not in self._folders:
            self._folders[task.policy] = make_policy(task.policy)
        return self._folders[task.policy]

    def close(self) -> None:
        self.env.close()


def _worker_main(spec: WorkerSpec, worker: int, worker_seed: int, tasks: Any, results: Any,
                 owner: Any) -> None:
    from curate.build.tasks import serve

    serve(owner)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    runner = Runner(spec, worker, worker_seed)
    try:
        while True:
            task = tasks.get()
            if task is None:
                break
            try:
                results.put(runner.run(task))
            except Exception as e:  # one bad episode must not kill the run: report it
                results.put(("error", task, f"{type(e).__name__}: {e}"))
    finally:
        runner.close()


class RolloutPool:
    """``n`` worker processes (spawned) or Ray actors, or the learner's own process when ``n``
    is 0."""

    def __init__(self, spec: WorkerSpec, n: int, worker_seeds: list[int], backend: Any = None):
        self.spec = spec
        self.n = n
        self.in_flight = 0
        self._ray: Any = None
        if n == 0:
            self._local = Runner(spec, 0, worker_seeds[0])
            self._done: list[EpisodeOut] = []
            return
        if backend is not None and backend.is_ray:
            from curate.build.backends import ray_actors

            self._ray = ray_actors(Runner, [(spec, i, worker_seeds[i]) for i in range(n)], backend)
            return
        from curate.build.tasks import owner, worker_context

        ctx = worker_context()
        self.tasks = ctx.Queue()
        self.results = ctx.Queue()
        me = owner()
        self.procs = [ctx.Process(target=_worker_main, args=(spec, i, worker_seeds[i], self.tasks, self.results, me),
                                  daemon=True) for i in range(n)]
        for p in self.procs:
            p.start()

    def submit(self, task: Task) -> None:
        self.in_flight += 1
        if self.n == 0:
            self._done.append(self._local.run(task))
        elif self._ray is not None:
            self._ray.submit(task)
        else:
            self.tasks.put(task)

    def get(self, timeout: float = 600.0) -> EpisodeOut:
        """The next finished episode (raises RuntimeError if a worker reported an error)."""
        if self.n == 0:
            out: Any = self._done.pop(0)
        elif self._ray is not None:
            out = self._ray_get(task_timeout=timeout)
        else:
            try:
                out = self.results.get(timeout=timeout)
            except queue.Empty:
                dead = [i for i, p in enumerate(self.procs) if not p.is_alive()]
                raise RuntimeError(f"no episode from the rollout workers in {timeout:.0f} s (dead workers: {dead})") from None
        self.in_flight -= 1
        if isinstance(out, tuple) and out and out[0] == "error":
            raise RuntimeError(f"rollout worker failed on {out[1]}: {out[2]}")
        return out

    def _ray_get(self, task_timeout: float) -> Any:
        from curate.build.ray_backend import ActorError

        try:
            return self._ray.get(timeout=task_timeout)
        except TimeoutError:
            raise RuntimeError(f"no episode from the Ray rollout actors in {task_timeout:.0f} s") from None
        except ActorError as e:  # reported as the process workers report it
            return ("error", e.item, str(e))

    def close(self) -> None:
        if self.n == 0:
            self._local.close()
            return
        if self._ray is not None:
            self._ray.close()
            return
        for _ in self.procs:
            self.tasks.put(None)
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()


def publish_weights(path: Path, version: int, actor: Any, encoder: Any = None) -> None:
    """Write the actor (and encoder) for the workers, atomically (tmp + rename)."""
    import torch

    from curate.rl.checkpoint import save_tensors

    state = {f"actor.{k}": v for k, v in actor.state_dict().items()}
    if encoder is not None:
        state.update({f"encoder.{k}": v for k, v in encoder.state_dict().items()})
    state["version"] = torch.tensor([version], dtype=torch.int64)
    save_tensors(state, path)
