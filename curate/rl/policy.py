"""Acting with a trained actor: the policy ``curate eval --policy policies/NAME`` runs.

``load_policy(path)`` reads ``config.json`` and ``policy.safetensors`` of a policy folder
(never pickle) and returns a :class:`SACPolicy`. Deterministic by default: the action is the
squashed mean, on CPU, so the same observation always gives the same action. Gym users::

    import gymnasium, curate
    from curate.rl import load_policy
    pi = load_policy("policies/pin4x4-sac")
    env = gymnasium.make("curate/PinPression-v0", manifest=..., split="test", **pi.env_overrides)
    obs, info = env.reset(seed=0)
    pi.reset(0); pi.begin_episode(info)
    obs, r, term, trunc, info = env.step(pi.act(obs))
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from curate.errors import CurateError
from curate.rl.networks import Actor, ObsLayout


class SACPolicy:
    """An actor as a :class:`curate.evaluation.baselines.Policy` (``act(obs) -> action``)."""

    gripper = "pin"

    def __init__(self, actor: Actor, name: str = "sac", deterministic: bool = True,
                 encoder: torch.nn.Module | None = None, env_overrides: dict[str, Any] | None = None,
                 encoder_points: int = 512, noise: float = 1.0):
        self.actor = actor.eval()
        self.layout: ObsLayout = actor.layout
        self.name = name
        self.deterministic = deterministic
        self.encoder = encoder.eval() if encoder is not None else None
        self.encoder_points = encoder_points
        """Points the end-to-end encoder sees (curate.rl.encoders.prepare_points)."""
        self.noise = float(noise)
        """Scale of the actor's spread when sampling (1: its own; the pre-collected buffer's
        collection uses less)."""
        self.env_overrides = dict(env_overrides or {})
        """EnvConfig fields the policy runs with that are not physics: the encoder, and the
        mode of a chi1 ablation."""
        self.label: str | None = None
        """The name tables and logs carry when it differs from ``name`` (a folder given as a
        path with a ``/``)."""
        self.source: str | None = None
        """The folder it was loaded from (None: an actor in memory)."""
        self._gen = torch.Generator().manual_seed(0)
        self._feature: torch.Tensor | None = None

    def __reduce__(self) -> tuple[Any, ...]:
        # A policy loaded from a folder travels to eval workers as its path: each worker
        # reloads the same weights instead of receiving the tensors through shared memory.
        if self.source is None:
            return super().__reduce__()
        state = {"name": self.name, "label": self.label, "noise": self.noise}
        return (load_policy, (self.source, self.deterministic), state)

    def reset(self, seed: int | None) -> None:
        self._gen = torch.Generator().manual_seed(int(seed or 0) % (2**63))
        self._feature = None

    def begin_episode(self, info: dict[str, Any]) -> None:
        """End-to-end policies encode the episode's point cloud once, here."""
        if self.encoder is not None and info.get("pointcloud") is not None:
            from curate.rl.encoders import prepare_points

            x = prepare_points(info["pointcloud"], info["normals"], self.encoder_points, use_normals=False)
            pts = torch.as_tensor(x)[None]
            with torch.no_grad():
                self._feature = self.encoder(pts)[0]

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs (obs_size,) float32 -> action (n_pins + 2,) float32 in env units."""
        x = torch.as_tensor(np.asarray(obs, np.float32)).reshape(1, -1)
        if x.shape[1] != self.layout.size:
            raise CurateError(f"policy {self.name} expects observations of {self.layout.size} values, got {x.shape[1]}")
        if self._feature is not None:
            fs = self.layout.feature_slice
            x = x.clone()
            x[0, fs] = self._feature
        if self.deterministic:
            u = torch.tanh(self.actor(x)[0])
        elif self.noise != 1.0:
            mu, log_std = self.actor(x)
            eps = torch.randn(mu.shape, generator=self._gen, dtype=mu.dtype)
            u = torch.tanh(mu + self.noise * log_std.exp() * eps)
        else:
            u = self.actor.sample(x, generator=self._gen)[0]
        a = self.layout.from_unit(u)
        return a[0].numpy().astype(np.float32)


def actor_from_config(cfg: dict[str, Any]) -> Actor:
    """An untrained actor with the architecture recorded in a policy's config.json."""
    from curate.rl.ablations import get_ablation

    lay = ObsLayout(**cfg["layout"])
    mask = lay.input_mask(get_ablation(cfg["train"]["ablation"]).drop)
    return Actor(lay, int(cfg["sac"]["hidden"]), mask)


def load_policy(path: str | Path, deterministic: bool = True) -> Any:
    """The trained policy in folder ``path`` (``config.json`` + ``policy.safetensors``): a
    :class:`SACPolicy`, or a camera student (``curate.rl.student.StudentPolicy``, always
    deterministic) when config.json says ``"kind": "student"``.

    A ``path`` written with a ``/`` becomes the policy's ``label``, the name its tables carry."""
    from curate.rl.checkpoint import load_tensors, loaded_from, policy_files
    from curate.rl.student import is_student_folder, load_student

    p = Path(path)
    if is_student_folder(p):
        return load_student(path)
    cfg_path, w_path = policy_files(p)
    try:
        cfg = json.loads(cfg_path.read_text())
        actor = actor_from_config(cfg)
    except (json.JSONDecodeError, KeyError, OSError) as e:
        raise CurateError(f"{cfg_path}: cannot read the policy's config ({e})") from e
    state = load_tensors(w_path)
    actor_state = {k[len("actor."):]: v for k, v in state.items() if k.startswith("actor.")}
    try:
        actor.load_state_dict(actor_state)
    except RuntimeError as e:
        raise CurateError(f"{w_path}: weights do not match config.json ({e})") from e
    encoder = None
    points = 512
    enc_state = {k[len("encoder."):]: v for k, v in state.items() if k.startswith("encoder.")}
    if enc_state:
        from curate.rl.encoders import DGCNN

        encoder = DGCNN(**cfg["end_to_end"]["encoder"])
        encoder.load_state_dict(enc_state)
        points = int(cfg["end_to_end"]["points"])
    # Not physics: the object encoder it was trained with, and the env mode an ablation row
    # restricts the policy to (chi1 = 0 or 1).
    overrides: dict[str, Any] = {}
    if cfg.get("env", {}).get("encoder"):
        overrides["encoder"] = cfg["env"]["encoder"]
    if (cfg.get("ablation") or {}).get("mode"):
        overrides["mode"] = cfg["ablation"]["mode"]
    pol = SACPolicy(actor, name=p.name, deterministic=deterministic, encoder=encoder, env_overrides=overrides,
                    encoder_points=points)
    return loaded_from(pol, path)
