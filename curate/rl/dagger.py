"""``curate train-student``: DAgger from a state teacher (a ``curate train`` folder) to the camera
student (curate.rl.student), on the manifest's train split only. docs/student.md.

One iteration ``i``:

1. roll out ``episodes_per_iteration`` episodes in one student-mode env with the mixture policy:
   at every step, with probability ``beta_i`` the teacher's action is executed, else the
   student's (iteration 0 runs the teacher alone: there is no student yet);
2. label every visited state with the teacher's deterministic action on ``info["state"]``;
3. write the labelled states as shards, ``episodes_per_shard`` episodes each, atomically;
4. train the student on every shard so far (a few epochs: MSE on the pins in units of the
   travel + ``chi_weight`` x BCE on the chi decisions), warm-started from the last iteration's
   weights with a fresh Adam, and save its weights.

Every random draw comes from a generator seeded with ``derive_seed(seed, ...)`` for that unit
of work (an episode, an iteration's fit, the initial weights), so a run killed at any moment
and rerun with ``--resume`` redoes only the unfinished shard or fit and ends with the same data
and weights as a run that was never killed (docs/student.md, "progress.json and resume").

Run folder (``--out``): ``config.json`` + ``policy.safetensors`` (the latest student: a policy
folder ``curate eval --policy`` runs), ``progress.json`` (finished shards and iterations, the
seeds, losses, episode results), ``iterations/student-NNN.safetensors`` (the weights after each
iteration) and ``data/shard-III-CCC.npz`` (the dataset; ``--data-dir`` puts it elsewhere).
"""

from __future__ import annotations

import dataclasses
import datetime
import io
import logging
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from curate.errors import CurateError
from curate.seeding import derive_seed

if TYPE_CHECKING:
    import torch

    from curate.rl.config import StudentConfig
    from curate.rl.student import StudentLayout, StudentNet, StudentPolicy

log = logging.getLogger(__name__)

SPLIT = "train"
"""DAgger rolls out on the train split only: the student never sees test or challenge objects."""
PROGRESS_FORMAT = "curate-dagger-progress-v1"
SHARD_KEYS = ("depth", "rgb", "pins", "stage", "step", "teacher_action", "executed_action",
              "from_teacher", "episode", "t", "iteration")
"""Arrays of a shard, one row per labelled state (docs/student.md, "Shards")."""
# Never compared between a run and its resume: what may change between the two.
_FREE_FIELDS = {"iterations", "resume", "progress", "data_dir"}


@dataclass
class DAggerConfig:
    """Settings of ``curate train-student`` (each field is a ``--flag``)."""

    teacher: str = ""
    """The state policy folder whose deterministic actions label every visited state (e.g.
    policies/pin4x4-sac); it also runs the episodes with probability beta."""
    manifest: str = ""
    """Built manifest; episodes draw objects from its train split only."""
    out: str = ""
    """Student folder, e.g. policies/pin4x4-sac-student."""
    iterations: int = 10
    """DAgger iterations (0 is the teacher alone). A resume with more iterations goes on."""
    episodes_per_iteration: int = 50
    """Episodes rolled out per iteration; object k of iteration i is the train split's
    (i * episodes_per_iteration + k) % n_objects-th (ids sorted)."""
    beta_schedule: str = "linear:1.0:0.0"
    """Probability beta_i that the teacher's action is executed at a step of iteration i:
    ``linear:A:B`` (A at iteration 0 to B at the last), ``exp:P`` (P^i, Ross et al. 2011), or
    a comma-separated list (``1,0.5,0.25,0``; the last value repeats). Iteration 0 always runs
    the teacher alone."""
    episodes_per_shard: int = 10
    """Episodes per dataset shard: a kill loses at most the shard being collected."""
    epochs: int = 10
    """Passes over all the data so far after each iteration's rollouts."""
    batch_size: int = 64
    """Labelled states per gradient step."""
    lr: float = 1e-3
    """Adam learning rate (a fresh Adam each iteration)."""
    chi_weight: float = 1.0
    """Weight of the chi BCE against the pin MSE (pins in units of the travel, [0, 1])."""
    grad_clip: float = 10.0
    """Gradient-norm clip."""
    from_scratch: bool = False
    """Retrain from the initial weights each iteration instead of from the last iteration's."""
    yaw_range_deg: float = 45.0
    """Rollout episodes draw the object's yaw in +-this (the teacher's training augmentation)."""
    seed: int = 0
    """Run seed: episode seeds, mixture draws, initial weights and batch order derive from it."""
    resume: bool = False
    """Go on from the folder's progress.json: finished shards and iterations are kept."""
    data_dir: str = ""
    """Folder of the dataset shards; '' is ``<out>/data`` (ignored by git)."""
    progress: bool = True
    """Progress bar on stderr."""


def beta_schedule(spec: str, iterations: int) -> list[float]:
    """beta_i for i = 0 .. iterations - 1 from ``linear:A:B``, ``exp:P`` or ``b0,b1,...``;
    beta_0 is 1 whatever the spec (the first iteration has no student to mix in)."""
    spec = spec.strip()
    n = int(iterations)
    try:
        if spec.startswith("linear:"):
            a, b = (float(x) for x in spec[7:].split(":"))
            betas = [a + (b - a) * i / max(1, n - 1) for i in range(n)]
        elif spec.startswith("exp:"):
            p = float(spec[4:])
            betas = [p ** i for i in range(n)]
        else:
            vals = [float(x) for x in spec.split(",") if x.strip()]
            if not vals:
                raise ValueError("empty list")
            betas = [vals[min(i, len(vals) - 1)] for i in range(n)]
    except ValueError as e:
        raise CurateError(f"--beta-schedule {spec!r}: use linear:A:B, exp:P or a list like 1,0.5,0 ({e})") from e
    if any(not 0.0 <= b <= 1.0 for b in betas):
        raise CurateError(f"--beta-schedule {spec!r} gives values outside [0, 1]: {betas}")
    if betas:
        betas[0] = 1.0
    return betas


# ------------------------------------------------------------------------------------------
class StudentBatch(NamedTuple):
    """A batch of labelled states: the student's inputs (env units) and its targets."""

    depth: torch.Tensor
    """(B, H, W, 1) float32 metres."""
    rgb: torch.Tensor | None
    """(B, H, W, 3) uint8, or None for a depth-only student."""
    pins: torch.Tensor
    """(B, n_pins) float32 metres."""
    stage: torch.Tensor
    """(B, 3) float32 one-hot."""
    step: torch.Tensor
    """(B, C) float32 one-hot."""
    pin_target: torch.Tensor
    """(B, n_pins) the teacher's pin targets / travel, in [0, 1]."""
    chi_target: torch.Tensor
    """(B, 2) 1.0 where the teacher's chi1 / chi2 fire (> chi_threshold), else 0.0."""


def make_batch(data: dict[str, np.ndarray], idx: np.ndarray, layout: StudentLayout, rgb: bool) -> StudentBatch:
    import torch

    n = layout.n_pins
    label = data["teacher_action"][idx]
    return StudentBatch(
        depth=torch.from_numpy(data["depth"][idx]),
        rgb=torch.from_numpy(data["rgb"][idx]) if rgb else None,
        pins=torch.from_numpy(data["pins"][idx]),
        stage=torch.from_numpy(data["stage"][idx]),
        step=torch.from_numpy(data["step"][idx]),
        pin_target=torch.from_numpy(np.clip(label[:, :n] / layout.travel_m, 0.0, 1.0).astype(np.float32)),
        chi_target=torch.from_numpy((label[:, n:n + 2] > layout.chi_threshold).astype(np.float32)),
    )


def action_loss(net: StudentNet, b: StudentBatch, chi_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """MSE of the pin targets in units of the travel + ``chi_weight`` x BCE of the chi decisions."""
    import torch
    import torch.nn.functional as F

    raw = net(b.depth, b.rgb, b.pins, b.stage, b.step)
    n = net.layout.n_pins
    pins = F.mse_loss(torch.sigmoid(raw[:, :n]), b.pin_target)
    chi = F.binary_cross_entropy_with_logits(raw[:, n:], b.chi_target)
    return pins + chi_weight * chi, {"pins_mse": float(pins.detach()), "chi_bce": float(chi.detach())}


def dataset_loss(net: StudentNet, data: dict[str, np.ndarray], cfg: DAggerConfig, chunk: int = 256) -> dict[str, float]:
    """The action loss over all of ``data`` (means over states, in eval mode, no gradient)."""
    import torch

    n = len(data["teacher_action"])
    sums = {"loss": 0.0, "pins_mse": 0.0, "chi_bce": 0.0}
    net.eval()
    with torch.no_grad():
        for s in range(0, n, chunk):
            idx = np.arange(s, min(n, s + chunk))
            loss, parts = action_loss(net, make_batch(data, idx, net.layout, net.arch.rgb), cfg.chi_weight)
            sums["loss"] += float(loss) * len(idx)
            for k, v in parts.items():
                sums[k] += v * len(idx)
    return {k: v / max(1, n) for k, v in sums.items()}


def fit(net: StudentNet, data: dict[str, np.ndarray], cfg: DAggerConfig, seed: int) -> dict[str, Any]:
    """``cfg.epochs`` passes of Adam over ``data`` in an order drawn from ``seed``. Returns the
    loss before and after and each epoch's mean training loss."""
    import torch

    gen = torch.Generator().manual_seed(int(seed) % (2**63))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    n = len(data["teacher_action"])
    before = dataset_loss(net, data, cfg)
    epoch_loss = []
    for _ in range(cfg.epochs):
        net.train()
        total = 0.0
        for idx in torch.randperm(n, generator=gen).split(cfg.batch_size):
            batch = make_batch(data, idx.numpy(), net.layout, net.arch.rgb)
            loss, _ = action_loss(net, batch, cfg.chi_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            total += float(loss.detach()) * len(idx)
        epoch_loss.append(total / n)
    after = dataset_loss(net, data, cfg)
    return {"loss_before": before, "loss_after": after, "epoch_loss": epoch_loss}


# ------------------------------------------------------------------------------------------
class MixturePolicy:
    """DAgger's rollout policy: the teacher's action with probability ``beta`` at each step,
    else the student's; every visited state is recorded with the teacher's label.

    ``curate.evaluation.episode.run_episode`` drives it: the teacher reads the flat state that
    the student env puts in ``info["state"]`` at reset (``begin_episode``) and after each step
    (``on_step``)."""

    gripper = "pin"
    observation = "student"
    name = "dagger-mixture"

    def __init__(self, teacher: Any, student: StudentPolicy | None, beta: float):
        self.teacher = teacher
        self.student = student
        self.beta = float(beta) if student is not None else 1.0
        self.episode = 0
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in SHARD_KEYS if k != "iteration"}
        self._rng = np.random.default_rng(0)
        self._state: np.ndarray | None = None
        self._t = 0

    def reset(self, seed: int | None) -> None:
        # run_episode passes a seed derived from the episode's: the coin flips are the episode's own.
        self._rng = np.random.default_rng(int(seed or 0))
        self.teacher.reset(seed)
        if self.student is not None:
            self.student.reset(seed)
        self._t = 0

    def begin_episode(self, info: dict[str, Any]) -> None:
        if "state" not in info:
            raise CurateError("DAgger needs the student env (observation='student'), whose info carries the state")
        if hasattr(self.teacher, "begin_episode"):
            self.teacher.begin_episode(info)
        self._state = info["state"]

    def on_step(self, obs: Any, action: np.ndarray, reward: float, next_obs: Any, terminated: bool,
                info: dict[str, Any]) -> None:
        self._state = info.get("state")

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        label = np.asarray(self.teacher.act(self._state), dtype=np.float32)
        # One draw per step whatever beta is, so the stream does not depend on the schedule.
        use_teacher = bool(self._rng.random() < self.beta) or self.student is None
        action = label if use_teacher else np.asarray(self.student.act(obs), dtype=np.float32)
        r = self.rows
        for k in ("depth", "rgb", "pins", "stage", "step"):
            r[k].append(np.array(obs[k], copy=True))
        r["teacher_action"].append(label)
        r["executed_action"].append(action.copy())
        r["from_teacher"].append(np.array(use_teacher))
        r["episode"].append(np.array(self.episode, dtype=np.int32))
        r["t"].append(np.array(self._t, dtype=np.int32))
        self._t += 1
        return action

    def arrays(self, iteration: int) -> dict[str, np.ndarray]:
        out = {k: np.stack(v) for k, v in self.rows.items()}
        out["iteration"] = np.full(len(out["t"]), iteration, dtype=np.int32)
        return out


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """An ``.npz`` of plain arrays (no objects, so it loads with allow_pickle=False), written
    atomically; returns its sha256."""
    import hashlib

    from curate.fileio import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def read_shard(path: Path, sha256: str | None = None) -> dict[str, np.ndarray]:
    from curate.fileio import sha256_file

    if not path.is_file():
        raise CurateError(f"{path}: dataset shard missing (progress.json lists it); the run cannot resume without it")
    if sha256 and sha256_file(path) != sha256:
        raise CurateError(f"{path}: dataset shard differs from the one progress.json recorded")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@dataclass
class DAggerProgress:
    """What ``progress.json`` holds: enough to resume, and the run's record."""

    format: str = PROGRESS_FORMAT
    shards: list[dict[str, Any]] = field(default_factory=list)
    """Finished shards in order: iteration, chunk, file, sha256, episodes, transitions, each
    episode's seed and result."""
    iterations: list[dict[str, Any]] = field(default_factory=list)
    """Finished iterations in order: beta, data size, fit seed, losses, the weights file and
    its sha256, the rollouts' success and teacher share."""
    seeds: dict[str, Any] = field(default_factory=dict)
    """The run seed and the initial weights' seed (every other seed is in its shard or
    iteration record). No generator state is carried: each unit of work seeds its own."""
    stretches: list[dict[str, Any]] = field(default_factory=list)
    """One record per start or resume: when, how much was already done, and its wall time so
    far (``wall_s``, updated at every write: the last value a killed stretch wrote stands)."""


class DAgger:
    """Runs DAgger for one :class:`DAggerConfig`.

    ``env_overrides``: EnvConfig fields of the student env (the camera and noise; curate.rl.cli
    passes the ``--camera-*`` and ``--pin-noise-m`` flags)."""

    def __init__(self, cfg: DAggerConfig, student_cfg: StudentConfig | None = None,
                 env_overrides: dict[str, Any] | None = None):
        from curate.manifest import load_manifest
        from curate.rl.config import StudentConfig
        from curate.rl.policy import load_policy
        from curate.rl.student import StudentLayout
        from curate.sim.env import EnvConfig, select_objects

        if not cfg.teacher or not cfg.manifest or not cfg.out:
            raise CurateError("curate train-student needs --teacher, --manifest and --out")
        if min(cfg.iterations, cfg.episodes_per_iteration, cfg.episodes_per_shard, cfg.batch_size) < 1:
            raise CurateError("--iterations, --episodes-per-iteration, --episodes-per-shard and --batch-size must be >= 1")
        if cfg.epochs < 0:
            raise CurateError("--epochs must be >= 0")
        self.cfg = cfg
        self.arch = student_cfg or StudentConfig()
        self.betas = beta_schedule(cfg.beta_schedule, cfg.iterations)
        self.teacher = load_policy(cfg.teacher, deterministic=True)
        if getattr(self.teacher, "observation", "state") != "state" or not hasattr(self.teacher, "layout"):
            raise CurateError(f"{cfg.teacher}: the teacher must be a state policy (a curate train folder)")
        self.manifest_path = Path(cfg.manifest).resolve()
        if not self.manifest_path.is_file():
            raise CurateError(f"{self.manifest_path}: no such manifest")
        self.manifest = load_manifest(self.manifest_path)
        env_kw = dict(self.teacher.env_overrides)
        env_kw.update(env_overrides or {})
        env_kw.update(observation="student", yaw_range_deg=cfg.yaw_range_deg, grid=self.teacher.layout.grid,
                      max_steps=self.teacher.layout.max_steps)
        self.env_config = EnvConfig(**env_kw)
        self.env_config.validate()
        self.layout = StudentLayout.from_env_config(self.env_config)
        self.train_ids = [o["id"] for o in select_objects(self.manifest, SPLIT, str(self.manifest_path))]
        self.out = Path(cfg.out)
        self.data_dir = Path(cfg.data_dir).expanduser() if cfg.data_dir else self.out / "data"
        self.progress = DAggerProgress(seeds={"seed": cfg.seed, "init": self.init_seed()})
        self.record: dict[str, Any] = {}
        """The student's config.json (set by :meth:`run`)."""
        self._shards: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self._stretch_t0: float | None = None

    # -- seeds ------------------------------------------------------------------------------
    def init_seed(self) -> int:
        return derive_seed(self.cfg.seed, "dagger", "init")

    def episode_seed(self, iteration: int, k: int) -> int:
        return derive_seed(self.cfg.seed, "dagger", "episode", str(iteration), str(k))

    def fit_seed(self, iteration: int) -> int:
        return derive_seed(self.cfg.seed, "dagger", "fit", str(iteration))

    # -- records ----------------------------------------------------------------------------
    def config_record(self) -> dict[str, Any]:
        from curate.evaluation.eval import code_version, env_config_dict
        from curate.fileio import sha256_file
        from curate.rl.student import env_overrides

        teacher = Path(self.cfg.teacher)
        return {
            "dagger": {k: v for k, v in dataclasses.asdict(self.cfg).items() if k not in ("resume", "progress")},
            "betas": self.betas,
            "env": env_config_dict(self.env_config),
            "env_overrides": env_overrides(self.env_config, self.teacher.env_overrides),
            "teacher": {"path": str(teacher), "name": self.teacher.name,
                        "policy_sha256": sha256_file(teacher / "policy.safetensors"),
                        "env_overrides": dict(self.teacher.env_overrides)},
            "manifest": {"name": self.manifest.get("name"), "path": str(self.manifest_path),
                         "sha256": sha256_file(self.manifest_path)},
            "split": SPLIT,
            "train_objects": self.train_ids,
            "code_version": code_version(),
        }

    def _check_same_run(self, old: dict[str, Any], new: dict[str, Any]) -> None:
        """A resume must continue the same run: same teacher weights, manifest, env, student
        architecture and DAgger settings (more iterations, a new data folder are allowed)."""
        diff = []
        for key in ("env", "env_overrides", "split", "train_objects", "student"):
            if old.get(key) != new.get(key):
                diff.append(key)
        if old.get("teacher", {}).get("policy_sha256") != new["teacher"]["policy_sha256"]:
            diff.append("teacher weights")
        if old.get("manifest", {}).get("sha256") != new["manifest"]["sha256"]:
            diff.append("manifest")
        for k, v in new["dagger"].items():
            if k not in _FREE_FIELDS and old.get("dagger", {}).get(k) != v:
                diff.append(f"--{k.replace('_', '-')}")
        if diff:
            raise CurateError(f"{self.out}: --resume with other settings than the run's ({', '.join(diff)}); "
                              "choose another --out for a new run")

    def write_progress(self) -> None:
        from curate.rl.checkpoint import write_json

        if self.progress.stretches and self._stretch_t0 is not None:
            self.progress.stretches[-1]["wall_s"] = round(time.perf_counter() - self._stretch_t0, 1)
        write_json(self.out / "progress.json", dataclasses.asdict(self.progress))

    def _load_progress(self) -> None:
        import json

        path = self.out / "progress.json"
        if not path.is_file():
            raise CurateError(f"{self.out}: nothing to resume (no progress.json)")
        d = json.loads(path.read_text())
        if d.get("format") != PROGRESS_FORMAT:
            raise CurateError(f"{path}: not a DAgger run's progress ({d.get('format')!r})")
        names = {f.name for f in dataclasses.fields(DAggerProgress)}
        self.progress = DAggerProgress(**{k: v for k, v in d.items() if k in names})

    # -- the run ----------------------------------------------------------------------------
    def run(self) -> DAggerProgress:
        """All iterations not yet finished; returns the progress record."""
        import json

        from curate.rl.checkpoint import write_json
        from curate.rl.student import config_record
        from curate.sim.env import PinPressionEnv

        self.out.mkdir(parents=True, exist_ok=True)
        record = config_record(self.layout, self.arch, self.config_record())
        if self.cfg.resume:
            self._load_progress()
            if (self.out / "config.json").is_file():
                self._check_same_run(json.loads((self.out / "config.json").read_text()), record)
            # Iterations already run keep the beta they ran with; the rest follow the schedule.
            for rec in self.progress.iterations:
                if rec["iteration"] < len(self.betas):
                    self.betas[rec["iteration"]] = rec["beta"]
            record["betas"] = self.betas
        elif (self.out / "progress.json").exists():
            raise CurateError(f"{self.out}: a run is already there; pass --resume to go on, or choose another --out")
        write_json(self.out / "config.json", record)
        self.record = record
        self._stretch_t0 = time.perf_counter()
        self.progress.stretches.append({
            "began": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "from": "resume" if self.cfg.resume else "start",
            "iterations_done": len(self.progress.iterations), "shards_done": len(self.progress.shards)})
        self.write_progress()
        student = self.student_after(len(self.progress.iterations) - 1)
        env = PinPressionEnv(self.manifest_path, split=SPLIT, config=self.env_config)
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            for it in range(len(self.progress.iterations), self.cfg.iterations):
                for chunk in range(self.n_chunks):
                    if not self.has_shard(it, chunk):
                        self.collect_shard(env, it, chunk, student)
                student = self.train_iteration(it, student)
        finally:
            signal.signal(signal.SIGTERM, old_term)
            env.close()
        return self.progress

    @property
    def n_chunks(self) -> int:
        e, s = self.cfg.episodes_per_iteration, self.cfg.episodes_per_shard
        return (e + s - 1) // s

    def has_shard(self, it: int, chunk: int) -> bool:
        return any(r["iteration"] == it and r["chunk"] == chunk for r in self.progress.shards)

    def student_after(self, it: int) -> StudentPolicy | None:
        """The student as iteration ``it`` left it (None before iteration 0 has finished)."""
        from curate.fileio import sha256_file
        from curate.rl.checkpoint import load_tensors
        from curate.rl.student import StudentPolicy, load_state, new_student

        if it < 0:
            return None
        rec = self.progress.iterations[it]
        path = self.out / rec["weights"]
        if not path.is_file() or sha256_file(path) != rec["sha256"]:
            raise CurateError(f"{path}: the weights of iteration {it} are missing or differ from progress.json")
        net = new_student(self.layout, self.arch, self.init_seed())
        load_state(net, load_tensors(path), path)
        return StudentPolicy(net, name=self.out.name)

    # -- rollouts ---------------------------------------------------------------------------
    def collect_shard(self, env: Any, it: int, chunk: int, student: StudentPolicy | None) -> None:
        """Roll out the chunk's episodes with the mixture, write them as one shard, record it."""
        from tqdm import tqdm

        from curate.evaluation.episode import run_episode

        cfg = self.cfg
        beta = self.betas[it]
        episodes = range(chunk * cfg.episodes_per_shard,
                         min(cfg.episodes_per_iteration, (chunk + 1) * cfg.episodes_per_shard))
        mix = MixturePolicy(self.teacher, student if it > 0 else None, beta)
        results = []
        t0 = time.perf_counter()
        for k in tqdm(episodes, desc=f"iteration {it} shard {chunk} (beta {beta:.2f})", unit="ep",
                      disable=not cfg.progress, leave=False):
            oid = self.train_ids[(it * cfg.episodes_per_iteration + k) % len(self.train_ids)]
            seed = self.episode_seed(it, k)
            mix.episode = k
            n0 = len(mix.rows["t"])
            res = run_episode(env, mix, oid, seed, k, on_step=mix.on_step)
            teacher_steps = int(sum(bool(x) for x in mix.rows["from_teacher"][n0:]))
            results.append({"episode": k, "object_id": oid, "seed": seed, "success": bool(res["success"]),
                            "steps": int(res["steps"]), "teacher_steps": teacher_steps, "mode": res.get("mode")})
        arrays = mix.arrays(it)
        name = f"shard-{it:03d}-{chunk:03d}.npz"
        sha = write_shard(self.data_dir / name, arrays)
        # The shard is on disk before progress.json names it: a kill in between redoes the
        # chunk, which gives the same arrays (its episodes' seeds and student are fixed).
        self._shards[(it, chunk)] = arrays
        self.progress.shards.append({"iteration": it, "chunk": chunk, "file": name, "sha256": sha,
                                     "episodes": list(episodes), "transitions": int(len(arrays["t"])),
                                     "beta": beta, "wall_s": round(time.perf_counter() - t0, 1),
                                     "results": results})
        self.write_progress()

    def dataset(self, upto: int) -> dict[str, np.ndarray]:
        """Every labelled state of iterations 0 .. ``upto``, in (iteration, chunk) order."""
        parts = []
        for r in sorted(self.progress.shards, key=lambda r: (r["iteration"], r["chunk"])):
            if r["iteration"] > upto:
                continue
            key = (r["iteration"], r["chunk"])
            if key not in self._shards:
                self._shards[key] = read_shard(self.data_dir / r["file"], r["sha256"])
            parts.append(self._shards[key])
        return {k: np.concatenate([p[k] for p in parts]) for k in SHARD_KEYS}

    # -- learning ---------------------------------------------------------------------------
    def train_iteration(self, it: int, student: StudentPolicy | None) -> StudentPolicy:
        """Fit the student on all data so far; save its weights; record the iteration."""
        from curate.fileio import sha256_file
        from curate.rl.checkpoint import save_tensors
        from curate.rl.student import StudentPolicy, new_student, save_student, student_state

        data = self.dataset(it)
        if student is None or self.cfg.from_scratch:
            net = new_student(self.layout, self.arch, self.init_seed())
        else:
            net = student.net
        seed = self.fit_seed(it)
        t0 = time.perf_counter()
        stats = fit(net, data, self.cfg, seed)
        fit_s = time.perf_counter() - t0
        net.eval()
        weights = Path("iterations") / f"student-{it:03d}.safetensors"
        save_tensors(student_state(net), self.out / weights)
        save_student(self.out, net, self.record)
        shards = [r for r in self.progress.shards if r["iteration"] == it]
        results = [x for r in shards for x in r["results"]]
        steps = sum(x["steps"] for x in results)
        rec = {"iteration": it, "beta": self.betas[it], "fit_seed": seed, "transitions": int(len(data["t"])),
               "new_transitions": int(sum(r["transitions"] for r in shards)),
               "episodes": len(results), "success": float(np.mean([x["success"] for x in results])),
               "teacher_share": sum(x["teacher_steps"] for x in results) / max(1, steps),
               "rollout_s": round(sum(r.get("wall_s", 0.0) for r in shards), 1), "fit_s": round(fit_s, 1),
               **stats, "weights": str(weights), "sha256": sha256_file(self.out / weights)}
        # Weights before the record: a kill in between refits from the same data and seed.
        self.progress.iterations.append(rec)
        self.write_progress()
        print(f"iteration {it}: beta {rec['beta']:.2f}, {rec['episodes']} episodes (S {100 * rec['success']:.0f}%, "
              f"teacher acted {100 * rec['teacher_share']:.0f}% of steps), {rec['transitions']} states; "
              f"loss {stats['loss_before']['loss']:.4f} -> {stats['loss_after']['loss']:.4f}; "
              f"rollouts {rec['rollout_s']:.0f} s, fit {rec['fit_s']:.0f} s", flush=True)
        return StudentPolicy(net, name=self.out.name)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt
