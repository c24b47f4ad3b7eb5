"""Checkpoints of a training run, written so that a kill at any moment leaves a resumable run.

Two levels (docs/training.md):

- **Full** (``checkpoint/``, or ``--checkpoint-dir``; not committed): every network with its target, the optimisers,
  alpha, both buffers, the object table, the sampler and task RNG states and the progress.
  A checkpoint is written into a fresh ``ckpt-<n>`` folder and then published by atomically
  replacing ``checkpoint/LATEST``; a kill mid-write leaves the previous one in force.
- **Committed** (``resume.safetensors`` + ``progress.json`` beside ``policy.safetensors``):
  the latest actor, critics and alpha. A resume from these alone (another machine) rebuilds
  the targets from the critics, starts fresh optimisers and refills the buffers from
  rollouts; it loses the buffers' content, Adam's moments and the targets' lag.

Nothing is loaded with pickle: weights are safetensors, buffers ``np.load(allow_pickle=False)``,
the rest JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from curate.errors import CurateError
from curate.fileio import atomic_write_bytes
from curate.rl.progress import Progress


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True, default=_jsonable) + "\n").encode())


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple | set):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def save_tensors(state: dict[str, torch.Tensor], path: Path) -> None:
    """Write tensors as safetensors, atomically (curate.fileio.atomic_write_bytes)."""
    from safetensors.torch import save

    atomic_write_bytes(path, save({k: v.detach().contiguous().cpu() for k, v in state.items()}))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Tensors of a safetensors file, or CurateError naming it (never pickle)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CurateError(f"{path}: unreadable weights ({e})") from e


def policy_files(path: Path, what: str = "policy") -> tuple[Path, Path]:
    """``config.json`` and ``policy.safetensors`` of the folder ``path``; CurateError naming
    the missing one ("not a <what> folder")."""
    cfg_path, w_path = path / "config.json", path / "policy.safetensors"
    for f in (cfg_path, w_path):
        if not f.is_file():
            raise CurateError(f"{path}: not a {what} folder ({f.name} missing)")
    return cfg_path, w_path


def loaded_from(policy: Any, path: str | Path) -> Any:
    """Record where a policy was loaded from: ``source`` (workers reload it from there) and,
    for a path written with a ``/``, its ``label`` (the name its tables carry)."""
    policy.source = str(path)
    policy.label = str(path) if "/" in str(path) else None
    return policy


def _optimizer_tensors(opt: torch.optim.Optimizer, prefix: str) -> dict[str, torch.Tensor]:
    """Adam's per-parameter state as flat tensors: ``<prefix>.<param index>.<key>``."""
    out = {}
    for pid, st in sorted(opt.state_dict()["state"].items()):
        for k, v in st.items():
            out[f"{prefix}.{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], prefix: str) -> None:
    sd = opt.state_dict()
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if key.startswith(prefix + "."):
            pid, k = key[len(prefix) + 1:].split(".", 1)
            state.setdefault(int(pid), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


# ------------------------------------------------------------------------------------------
def save_policy(tr: Any) -> None:
    """The actor (and end-to-end encoder) as the shipped ``policy.safetensors``."""
    state = {f"actor.{k}": v for k, v in tr.sac.actor.state_dict().items()}
    if tr.sac.encoder is not None:
        state.update({f"encoder.{k}": v for k, v in tr.sac.encoder.state_dict().items()})
    save_tensors(state, tr.out / "policy.safetensors")


def _committed_state(tr: Any) -> dict[str, torch.Tensor]:
    s = tr.sac
    state = {f"actor.{k}": v for k, v in s.actor.state_dict().items()}
    state.update({f"q1.{k}": v for k, v in s.q1.state_dict().items()})
    state.update({f"q2.{k}": v for k, v in s.q2.state_dict().items()})
    state["log_alpha"] = s.log_alpha.detach().reshape(1)
    if s.encoder is not None:
        state.update({f"encoder.{k}": v for k, v in s.encoder.state_dict().items()})
    return state


def _progress_dict(tr: Any) -> dict[str, Any]:
    import time

    p = tr.progress
    tr.update_stretch()
    p.elapsed_s = tr.elapsed()
    tr._t0 = time.monotonic()
    p.sampler_rng = tr.sampler.rng.bit_generator.state
    p.task_rng = tr.task_rng.bit_generator.state
    return dataclasses.asdict(p)


CURVE_EVERY_S = 60.0
"""Seconds between redraws of curve.png at checkpoints."""


def save(tr: Any) -> None:
    """A full checkpoint plus the committed files; atomic at every level."""
    import time

    ck = tr.ckpt_dir
    ck.mkdir(parents=True, exist_ok=True)
    prog = _progress_dict(tr)
    n = int(time.time() * 1000)
    tmp = ck / f"tmp-{os.getpid()}-{n}"
    tmp.mkdir()
    s = tr.sac
    state = {f"sac.{k}": v for k, v in s.state_dict().items()}
    for name, opt in s.optimizers().items():
        state.update(_optimizer_tensors(opt, f"opt.{name}"))
    save_tensors(state, tmp / "state.safetensors")
    arrays = {f"self.{k}": v for k, v in tr.self_buf.state_dict().items()}
    arrays.update({f"pre.{k}": v for k, v in tr.pre_buf.state_dict().items()})
    arrays.update({f"prefifo.{k}": v for k, v in tr.pre_fifo.state_dict().items()})
    arrays.update(tr.table.state_dict())
    with open(tmp / "buffers.npz", "wb") as fh:
        np.savez(fh, **arrays)
    write_json(tmp / "progress.json", prog)
    final = ck / f"ckpt-{n}"
    os.replace(tmp, final)
    atomic_write_bytes(ck / "LATEST", (final.name + "\n").encode())
    for old in ck.iterdir():
        if old.name not in (final.name, "LATEST") and (old.name.startswith("ckpt-") or old.name.startswith("tmp-")):
            shutil.rmtree(old, ignore_errors=True)
    save_tensors(_committed_state(tr), tr.out / "resume.safetensors")
    write_json(tr.out / "progress.json", prog)
    # Drawing the curve costs about 0.3 s (and the matplotlib import on first use), so a run
    # that checkpoints often redraws it once a minute; the run's end always draws it.
    if time.monotonic() - getattr(tr, "_curve_drawn", -CURVE_EVERY_S) >= CURVE_EVERY_S:
        plot_curve(tr)


def _apply_progress(tr: Any, d: dict[str, Any]) -> None:
    fields = {f.name for f in dataclasses.fields(Progress)}
    tr.progress = Progress(**{k: v for k, v in d.items() if k in fields})
    if tr.progress.sampler_rng:
        tr.sampler.rng.bit_generator.state = tr.progress.sampler_rng
    if tr.progress.task_rng:
        tr.task_rng.bit_generator.state = tr.progress.task_rng


def load(tr: Any) -> str:
    """Resume ``tr`` from its run folder: the full checkpoint if there is one, else the
    committed files. Returns which ("full" or "committed")."""
    ck = tr.ckpt_dir
    latest = ck / "LATEST"
    if latest.is_file():
        folder = ck / latest.read_text().strip()
        state = load_tensors(folder / "state.safetensors")
        sac_state = {k[4:]: v for k, v in state.items() if k.startswith("sac.")}
        tr.sac.load_state_dict(sac_state)
        for name, opt in tr.sac.optimizers().items():
            _load_optimizer(opt, state, f"opt.{name}")
        with np.load(folder / "buffers.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        tr.self_buf.load_state_dict({k[5:]: v for k, v in arrays.items() if k.startswith("self.")})
        tr.pre_buf.load_state_dict({k[4:]: v for k, v in arrays.items() if k.startswith("pre.")})
        if any(k.startswith("prefifo.") for k in arrays):
            tr.pre_fifo.load_state_dict({k[8:]: v for k, v in arrays.items() if k.startswith("prefifo.")})
        tr.table.load_state_dict(arrays)
        _apply_progress(tr, json.loads((folder / "progress.json").read_text()))
        return "full"
    committed = tr.out / "resume.safetensors"
    if not committed.is_file() or not (tr.out / "progress.json").is_file():
        raise CurateError(f"{tr.out}: nothing to resume (no {tr.ckpt_dir}/LATEST and no resume.safetensors + progress.json)")
    state = load_tensors(committed)
    s = tr.sac
    for name, net in (("actor", s.actor), ("q1", s.q1), ("q2", s.q2), ("encoder", s.encoder)):
        if net is not None:
            net.load_state_dict({k[len(name) + 1:]: v for k, v in state.items() if k.startswith(name + ".")})
    s.q1_target.load_state_dict(s.q1.state_dict())
    s.q2_target.load_state_dict(s.q2.state_dict())
    with torch.no_grad():
        s.log_alpha.copy_(state["log_alpha"].reshape(()))
    _apply_progress(tr, json.loads((tr.out / "progress.json").read_text()))
    # The buffers are gone: a finished warm start or stage still counts as done and the FIFO
    # refills from rollouts (the demonstrations are not replayed); the pre-collected buffer
    # is collected again before stage 2 (Trainer.ensure_pre_buffer). The model card lists
    # what each resume lost from progress.stretches.
    return "committed"


def save_snapshot(tr: Any, name: str) -> None:
    """The networks at a stage boundary, ``<name>.safetensors`` (stage 2 starts from the
    stage-1 weights). Committed with the run: a resume on another machine needs it."""
    save_tensors({k: v for k, v in tr.sac.state_dict().items()}, tr.out / f"{name}.safetensors")


def load_snapshot(tr: Any, name: str) -> None:
    path = tr.out / f"{name}.safetensors"
    if not path.is_file() and (tr.out / f"snapshot-{name}.safetensors").is_file():
        path = tr.out / f"snapshot-{name}.safetensors"  # runs from before the snapshot was committed
    if not path.is_file():
        raise CurateError(f"{tr.out}: the {name} networks ({name}.safetensors) are gone; the next stage "
                          "cannot start from them")
    tr.sac.load_state_dict(load_tensors(path))


def actor_state(tr: Any) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in tr.sac.actor.state_dict().items()}


def restore_actor(tr: Any, state: dict[str, torch.Tensor]) -> None:
    tr.sac.actor.load_state_dict(state)


def save_actor(tr: Any, path: Path) -> None:
    """The actor alone (the air-only actor of the pre stage), as safetensors."""
    save_tensors({f"actor.{k}": v for k, v in tr.sac.actor.state_dict().items()}, path)


def load_actor(tr: Any, path: Path) -> None:
    state = load_tensors(path)
    tr.sac.actor.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("actor.")})


def plot_curve(tr: Any) -> None:
    """curve.png: training success (moving mean over 50 episodes) and validation S."""
    import time

    import matplotlib

    tr._curve_drawn = time.monotonic()

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = tr.out / "episodes.jsonl"
    if not path.is_file():
        return
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if not r.get("demo") and r.get("stage") in ("1", "pre", "2")]
    fig, ax = plt.subplots(figsize=(6, 3.4))
    if rows:
        s = np.array([float(r["success"]) for r in rows])
        k = min(50, len(s))
        mov = np.convolve(s, np.ones(k) / k, mode="valid") * 100
        ax.plot(np.arange(k - 1, len(s)), mov, lw=1, label="train S (last 50 episodes)")
        starts = {}
        for i, r in enumerate(rows):
            starts.setdefault(r["stage"], i)
        for j, (st, i) in enumerate(starts.items()):
            ax.axvline(i, color="grey", lw=0.5)
            # Stepped down, so labels of short stages do not print over each other.
            ax.text(i, 100 - 6 * j, f" stage {st}", fontsize=7, va="top")
    h = tr.progress.history
    if h:
        ax.plot([x["episodes"] for x in h], [x["val_S"] for x in h], "o-", ms=3, label="validation S")
        if tr.progress.passive_val is not None:
            ax.axhline(tr.progress.passive_val, color="tab:red", ls="--", lw=1, label="passive (validation)")
    ax.set_xlabel("training episode")
    ax.set_ylabel("S (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(tr.out / "curve.png", dpi=100, metadata={"Software": "curate"})
    plt.close(fig)
