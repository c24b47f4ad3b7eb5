"""One episode of a policy in the env, logged or not: what ``curate eval`` and the trainer's
rollout workers both run.

:func:`run_episode` resets the env and the policy, steps until the episode ends and returns its
result record (``curate.episodes.results.episode_result``); :func:`writer_factory` names and
opens the MCAP writer of each episode.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from curate.seeding import derive_seed


def safe_name(s: str) -> str:
    """A file-name-safe version of ``s`` ("tag:chal-h" -> "tag-chal-h")."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "-", s).strip("-") or "x"


def run_episode(
    env: Any,
    policy: Any,
    object_id: str,
    seed: int,
    episode: int,
    writer_factory: Callable[[dict[str, Any]], Any] | None = None,
    metadata: dict[str, Any] | None = None,
    on_step: Callable[[np.ndarray, np.ndarray, float, np.ndarray, bool, dict[str, Any]], None] | None = None,
    yaw_deg: float | None = None,
) -> dict[str, Any]:
    """Run one episode and return its result (``curate.episodes.results.episode_result``).

    A policy with a ``begin_episode(info)`` method gets the reset's ``info`` (object id,
    point cloud) before its first action. ``on_step(obs, action, reward, next_obs,
    terminated, info)`` is called after every step (the RL trainer collects transitions so).
    ``yaw_deg`` fixes the object's yaw (else the env's seeded draw).

    The log carries the in-hand camera (``/camera/depth``, ``/camera/rgb``,
    ``/camera/calibration``) when the observation is the student Dict (its own images), or when
    ``metadata["log_camera"]`` is true (``curate eval --log-camera``: a state env renders them
    with ``env.camera_images()`` for the log alone; the episode is the same, only slower).

    Args:
        env: a ``PinPressionEnv``.
        policy: a ``curate.evaluation.baselines.Policy``.
        object_id: manifest id of the object to grasp.
        seed: the env reset seed (the policy is reset with a seed derived from it).
        episode: the episode index (recorded in the result).
        writer_factory: called with the episode's metadata, returns an ``EpisodeWriter``;
            None logs nothing.
        metadata: run-level metadata merged into the episode's metadata record.
    """
    from curate.episodes.results import episode_result

    obs, info = env.reset(seed=int(seed), options={"object": object_id, "yaw_deg": yaw_deg})
    policy.reset(derive_seed(seed, "policy"))
    if hasattr(policy, "begin_episode"):
        policy.begin_episode(info)
    writer = None
    if writer_factory is not None:
        meta = dict(metadata or {})
        meta.update({"episode": int(episode), "seed": int(seed), "object_id": object_id,
                     "dataset": info.get("dataset", object_id.split("/")[0])})
        writer = writer_factory(meta)
    camera = writer is not None and (_camera_obs(obs) or bool((metadata or {}).get("log_camera")))
    hz = float((metadata or {}).get("log_hz", 0.0) or 0.0)
    if writer is not None and hz > 0:
        every = max(1, int(round(env.config.physics_hz / hz)))
        ticks = [0]

        def log_motion(e: Any) -> None:
            ticks[0] += 1
            if ticks[0] % every == 0:
                snap = e.snapshot()
                writer.motion(e.step_index, snap["t"], snap)

        env.physics_hook = log_motion
    try:
        if writer is not None:
            visual = _visual_path(env)
            if visual is not None:
                writer.mesh(visual)
            _finger_meshes(env, writer)
            snap = env.snapshot()
            state = logged_state(obs, info)
            writer.record(0, snap["t"], log_parts(env, state), info, snap, pin_tips=pin_tip_centres(env, state),
                          camera=camera_frame(env, obs) if camera else None)
        total = 0.0
        steps = 0
        terminated = truncated = False
        while not (terminated or truncated):
            action = np.asarray(policy.act(obs), dtype=np.float32)
            prev = obs
            obs, reward, terminated, truncated, info = env.step(action)
            if on_step is not None:
                on_step(prev, action, float(reward), obs, bool(terminated), info)
            steps += 1
            total += float(reward)
            if writer is not None:
                snap = env.snapshot()
                state = logged_state(obs, info)
                writer.record(steps, snap["t"], log_parts(env, state), info, snap, action=action,
                              reward=float(reward), terminated=bool(terminated),
                              truncated=bool(truncated), pin_tips=pin_tip_centres(env, state),
                              camera=camera_frame(env, obs) if camera else None)
        result = episode_result(info, episode=episode, seed=seed, steps=steps, episode_return=total)
        if writer is not None:
            writer.result(result, env.snapshot()["t"])
    finally:
        env.physics_hook = None
        if writer is not None:
            writer.close()
    return result


def _finger_meshes(env: Any, writer: Any) -> None:
    """An imprint episode's fingers in the log's scene: each jaw's finger mesh locked to its
    ``jaw_<j>`` frame, which every ``/tf`` then carries (nothing for the flat jaws)."""
    from curate.episodes.foxglove_msgs import FINGER_COLOR

    spec = getattr(env, "episode_spec", None)
    if spec is None or not getattr(spec, "finger_meshes", ()):
        return
    writer.jaw_frames(spec.travel_m)
    for j, (visual, _hulls) in enumerate(spec.finger_meshes):
        writer.mesh(visual, frame_id=f"jaw_{j}", entity_id=f"finger_{j}", color=FINGER_COLOR)


def _visual_path(env: Any) -> Path | None:
    from curate.manifest import resolve_path

    entry = getattr(env, "current_object", None) or {}
    if not entry.get("visual"):
        return None
    p = resolve_path(env.manifest_path, entry["visual"])
    return p if p.is_file() else None


def logged_state(obs: Any, info: dict[str, Any]) -> np.ndarray:
    """The flat state observation the log records: ``obs`` itself, or for a student env (a Dict
    observation) the state it puts in ``info["state"]``."""
    return info["state"] if isinstance(obs, dict) else obs


def _camera_obs(obs: Any) -> bool:
    return isinstance(obs, dict) and "depth" in obs and "rgb" in obs


def camera_frame(env: Any, obs: Any) -> Any:
    """The in-hand camera now, for the log (``curate.episodes.writer.CameraFrame``): the
    observation's own images in a student env (the very arrays the policy got), else a fresh
    ``env.camera_images()``; the intrinsics and the episode's mount pose in the palm frame."""
    from scipy.spatial.transform import Rotation

    from curate.episodes.writer import CameraFrame

    if _camera_obs(obs):
        rgb, depth = obs["rgb"], obs["depth"]
    else:
        rgb, depth = env.camera_images()
    # Read after the images: the first capture of an episode draws the mount error.
    cam = env.camera
    mount = (np.asarray(cam.pos_palm, dtype=np.float64), Rotation.from_matrix(cam.rot_palm).as_quat())
    return CameraFrame(rgb=rgb, depth=depth, k=cam.intrinsics.matrix(), mount=mount)


def log_parts(env: Any, obs: np.ndarray) -> dict[str, np.ndarray]:
    """The observation's parts to log: every named part once (the per-pin column views of
    ``pins`` are left out, ``pins`` holds them)."""
    parts = env.split_observation(obs)
    return {k: v for k, v in parts.items() if not k.startswith("pin_")}


def pin_tip_centres(env: Any, obs: np.ndarray) -> np.ndarray | None:
    """(n_pins, 3) pin tip sphere centres in the world frame, for the Foxglove scene (None for
    the WSG50 gripper). The observation holds each tip's front point; the sphere's centre sits
    one tip radius behind it, on the pin axis (world y: finger +1 pushes towards -y)."""
    spec = getattr(env, "gripper_spec", None)
    if spec is None or spec.kind != "pin":
        return None
    parts = env.split_observation(obs)
    front = np.asarray(parts["pin_tip_world"], dtype=np.float64)
    sign = np.asarray(parts["pin_sign"], dtype=np.float64).reshape(-1, 1)
    return front + sign * np.array([0.0, float(spec.tip_radius_m), 0.0])


def writer_factory(log_dir: Path) -> Callable[[dict[str, Any]], Any]:
    """Episode writers into ``log_dir``: ``<episode:05d>-<object>.mcap`` each."""
    from curate.episodes.writer import EpisodeWriter

    def make(meta: dict[str, Any]) -> Any:
        name = f"{int(meta['episode']):05d}-{safe_name(meta['object_id'])}.mcap"
        return EpisodeWriter(log_dir / name, meta)

    return make
