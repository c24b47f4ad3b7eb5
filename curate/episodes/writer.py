"""Write one episode to an MCAP file.

The file is written by the Foxglove SDK's MCAP writer (``foxglove.open_mcap``), one SDK
context per episode. Every channel is schemaful: the curate channels carry JSON (orjson) with a
JSON schema (``schemas.py``); ``/tf`` and ``/scene`` carry the SDK's own protobuf messages and
schemas (``foxglove_msgs.py``). The plain ``mcap`` reader reads everything, Foxglove shows it.

Crash safety: chunks are zstd-compressed and closed (and the file flushed to the OS) at the end
of every control step, so a process killed mid-episode loses at most the step in progress;
``curate logs recover`` rewrites such a file. A message of :data:`LARGE_MESSAGE` bytes or more
(the object's display mesh) gets a chunk of its own, so it never holds back the steps after it.
Chunks also close at ``chunk_size`` (64 KiB), a bound for long steps such as the lift.

Size (docs/episodes.md, "Size"): the object mesh is written once, as a display mesh of at most
``DISPLAY_FACES`` triangles (the full visual stays in the store and the manifest); observation
parts and actions, float32 in the env, are written as float32 (lossless). An observation part
is written only when it differs from its last written value (the object feature, for one, once
per episode), a 2-D part (``pins``) only its columns that changed, and the short parts share
one ``/observation/vectors`` message. Each value is written once: poses only on ``/tf``
(float64, so a replay compares them exactly), the action only as its 34 values, the object id
only in the metadata; :func:`curate.episodes.reader.read_episode` gives every field back.

The in-hand camera (a student env, or ``curate eval --log-camera``): :meth:`EpisodeWriter.record`
with a :class:`CameraFrame` adds ``/camera/calibration``, ``/camera/depth`` (``16UC1``, 0.1 mm)
and ``/camera/rgb`` (``rgb8``) at the step's log time, and the ``gripper`` -> ``camera`` mount
to the step's ``/tf``. Without one nothing of it is written: those logs are as before.

Log times are sim times (nanoseconds since reset), never wall-clock, so the same episode gives
the same bytes.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from curate.episodes import foxglove_msgs as fx
from curate.episodes import schemas

CHUNK_SIZE = 64 * 1024
LARGE_MESSAGE = 16 * 1024
"""Messages of this many bytes or more get a chunk of their own."""
ZSTD_LEVEL = 18
"""Chunk compression level (zstd). Measured on 11-step random episodes of 19 real objects
(``bench/episode_size.py``; largest file, and writer time per episode on the loaded 2-core dev
machine): level 6 85.9 KB in 17 ms, 9 84.7 KB in 18 ms, 16 81.0 KB in 32 ms, 17 80.3 KB in
35 ms, 18 79.2 KB in 41 ms, 19 79.0 KB in 83 ms. The SDK streams each chunk into zstd without
its size, so zstd takes its parameters for large inputs: up to 15 they gain little on a 4-40 KB
chunk; 16-18 switch to the optimal parsers. An episode takes about 450 ms (random) to 1.1 s
(passive) without logging."""
PIN_TIP_RADIUS_M = fx.PIN_TIP_RADIUS_M
DISPLAY_FACES = fx.DISPLAY_FACES
_OPTS = orjson.OPT_SERIALIZE_NUMPY


def _ns(t: float) -> int:
    return max(0, int(round(float(t) * 1e9)))


def _floats(x: Any) -> list[float]:
    return np.asarray(x, dtype=np.float64).reshape(-1).tolist()


def _f32(x: Any) -> np.ndarray:
    """A flat float32 array: orjson writes each value as its shortest float32 text."""
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1))


def _flat(a: np.ndarray) -> np.ndarray | list[float]:
    # float32 data stays float32 (lossless and about half the text); anything else float64.
    if a.dtype == np.float32:
        return np.ascontiguousarray(a.reshape(-1))
    return a.astype(np.float64).reshape(-1).tolist()


def _changed_columns(last: np.ndarray | None, a: np.ndarray) -> list[int] | None:
    """Indices of the columns of a 2-D part ``a`` (rows, cols), contiguous, that differ from
    ``last`` bit for bit, or None when the whole part is to be written (no earlier value,
    another shape or dtype, not 2-D, or every column changed)."""
    if last is None or a.ndim != 2 or last.shape != a.shape or last.dtype != a.dtype:
        return None
    rows, n = a.shape
    same = np.all(last.view(np.uint8).reshape(rows, n, -1) == a.view(np.uint8).reshape(rows, n, -1), axis=(0, 2))
    cols = np.flatnonzero(~same).tolist()
    return None if len(cols) == a.shape[1] else cols


def _pose(p: Mapping[str, Any]) -> tuple[list[float], list[float]]:
    return _floats(p["position"]), _floats(p["quaternion"])


@dataclass(frozen=True)
class CameraFrame:
    """What the in-hand camera saw at a control step, for :meth:`EpisodeWriter.record`."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth: np.ndarray
    """(H, W) or (H, W, 1) float32 z-depth, metres; 0 = invalid."""
    k: np.ndarray
    """(3, 3) camera matrix of the undistorted image (fx, fy, cx, cy)."""
    mount: tuple[Any, Any] | None = None
    """The camera in the gripper (palm) frame: position (3,) and quaternion (4,) xyzw of its
    computer-vision axes; None leaves it out of ``/tf``."""


class EpisodeWriter:
    """Streams one episode into ``path``.

    Usage::

        with EpisodeWriter(path, metadata) as w:
            w.mesh(visual_path)                      # the display mesh, once, on /scene
            w.record(0, t, obs_parts, info, snapshot)  # after reset
            for each step k:
                w.record(k, t, obs_parts, info, snapshot, action=a, reward=r, ...)
            w.result(result_dict, t)

    ``step_ends`` lists (step, file offset) after each control step's chunk was flushed: a file
    cut at or after that offset still holds the whole step.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any],
        *,
        chunk_size: int = CHUNK_SIZE,
        scene: bool = True,
        display_faces: int = DISPLAY_FACES,
        compression_level: int = ZSTD_LEVEL,
    ):
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A context of its own: the file gets this episode's channels and nothing else
        # logged in the process (another writer, a live server).
        self._ctx = foxglove.Context()
        opts = MCAPWriteOptions(chunk_size=int(chunk_size), compression_level=int(compression_level),
                                compression_threads=0, profile="")
        self._mcap = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._ctx, writer_options=opts)
        self._channels: dict[str, Any] = {}
        self._last_part: dict[str, np.ndarray] = {}
        self._scene = scene
        self._display_faces = int(display_faces)
        self._return = 0.0
        self._motion: tuple[Any, ...] | None = None
        self._jaw_travel: float | None = None
        self._closed = False
        self.step_ends: list[tuple[int, int]] = []
        meta = {str(k): v if isinstance(v, str) else orjson.dumps(v, option=_OPTS).decode() for k, v in metadata.items()}
        self._constant = {k: meta[k] for k in schemas.INFO_FROM_METADATA if k in meta}
        self._mcap.write_metadata(schemas.METADATA_NAME, meta)

    # -- channels ----------------------------------------------------------------------
    def _channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        import foxglove

        if topic in fx.FOXGLOVE_TYPES:
            ch = fx.typed_channel(topic, self._ctx)
        else:
            name, schema = schemas.CHANNELS.get(topic) or schemas.OBSERVATION_SCHEMA
            ch = foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="jsonschema", data=orjson.dumps(schema)),
                                  message_encoding="json", context=self._ctx)
        self._channels[topic] = ch
        return ch

    def flush(self) -> None:
        """Close the chunk in progress and write everything to the file."""
        self._mcap.flush()

    def write_raw(self, topic: str, t: float, data: bytes) -> None:
        """One JSON-encoded message on a curate ``topic`` at sim time ``t`` seconds; a large
        one gets a chunk of its own."""
        large = len(data) >= LARGE_MESSAGE
        if large:
            self.flush()
        self._channel(topic).log(data, log_time=_ns(t))
        if large:
            self.flush()

    def write(self, topic: str, t: float, message: Mapping[str, Any]) -> None:
        """One JSON message on a curate ``topic`` at sim time ``t`` seconds."""
        self.write_raw(topic, t, orjson.dumps(message, option=_OPTS))

    def write_foxglove(self, topic: str, t: float, message: Any) -> None:
        """One ``foxglove.messages`` message on a Foxglove-typed ``topic``."""
        self._channel(topic).log(message, log_time=_ns(t))

    def end_step(self, step: int) -> None:
        """Close the chunk in progress and write it to the file: the step survives a crash of
        this process from here on (no fsync: a power cut is not covered)."""
        self.flush()
        self.step_ends.append((int(step), self.path.stat().st_size))

    # -- episode content ---------------------------------------------------------------
    def mesh(self, visual: str | Path, frame_id: str = "object", entity_id: str = "object",
             color: tuple[float, float, float, float] | None = None) -> None:
        """Publish the object's display mesh once on ``/scene``, in a chunk of its own: a
        triangle list locked to the object's frame, at most ``display_faces`` triangles. The
        entity's metadata names the source file, its sha256 and both face counts. An imprint
        finger is published the same way as entity ``finger_<j>`` locked to frame ``jaw_<j>``
        (:meth:`jaw_frames`)."""
        if not self._scene:
            return
        visual = Path(visual)
        verts, faces, n_src = fx.display_mesh(visual, self._display_faces)
        meta = {
            "source": visual.name,
            "source_sha256": hashlib.sha256(visual.read_bytes()).hexdigest(),
            "source_faces": str(n_src),
            "faces": str(len(faces)),
            "face_budget": str(self._display_faces),
        }
        self.flush()
        self.write_foxglove("/scene", 0.0, fx.mesh_update(0, verts, faces, frame_id, meta, entity_id, color))
        self.flush()

    def jaw_frames(self, travel_m: float) -> None:
        """From here on every ``/tf`` also carries the WSG50's jaw frames ``jaw_0`` (at +y) and
        ``jaw_1`` under ``gripper``, from the jaws' extensions (the first and the middle slot of
        ``pin_extensions``): the frames the imprint fingers' meshes are locked to. Logs that do
        not call it are as before."""
        self._jaw_travel = float(travel_m)

    def _observation(self, t: float, stamp: dict[str, Any], obs_parts: Mapping[str, Any]) -> None:
        vectors: dict[str, Any] = {}
        whole: list[tuple[str, np.ndarray, np.ndarray | None]] = []
        for name, part in obs_parts.items():
            a = np.asarray(part)
            # Contiguous, so that the byte views below compare values bit for bit.
            a = np.ascontiguousarray(a if a.dtype == np.float32 else a.astype(np.float64))
            last = self._last_part.get(name)
            if last is not None and last.shape == a.shape and last.dtype == a.dtype and np.array_equal(
                    last.view(np.uint8), a.view(np.uint8)):
                continue  # unchanged since it was last written: readers carry it forward
            self._last_part[name] = a.copy()
            if a.ndim == 1 and a.size <= schemas.VECTOR_PART_MAX:
                vectors[name] = _flat(a)
            else:
                whole.append((name, a, last))
        if vectors:
            # The short parts share one message: a message of its own costs each about 60 bytes
            # of index and record header, more than its 3-11 values.
            self.write(schemas.OBSERVATION_VECTORS, t, {**stamp, "parts": vectors})
        for name, a, last in whole:
            msg = {**stamp, "part": name, "shape": list(a.shape)}
            cols = _changed_columns(last, a)
            if cols is not None:
                # Only the columns that changed (of ``pins``, the sign and one-hot columns never
                # do), column by column: a column's values are alike (the tips of one grid row
                # share a height), which compresses about 12 % smaller than row by row.
                msg["columns"] = cols
                msg["data"] = _flat(np.ascontiguousarray(a[:, cols].T))
            else:
                msg["data"] = _flat(a)
            self.write(f"{schemas.OBSERVATION_PREFIX}{name}", t, msg)

    def record(
        self,
        step: int,
        t: float,
        obs_parts: Mapping[str, Any],
        info: Mapping[str, Any],
        snapshot: Mapping[str, Any],
        *,
        action: Any = None,
        reward: float | None = None,
        terminated: bool = False,
        truncated: bool = False,
        pin_tips: Any = None,
        camera: CameraFrame | None = None,
    ) -> None:
        """Everything of one control step (step 0: the state after reset), then the step's
        chunk is closed.

        Args:
            step: env step index.
            t: sim time, seconds.
            obs_parts: the observation split into named parts (``split_observation``).
            info: the env's info dict for this step.
            snapshot: ``env.snapshot()`` (poses, pin extensions and targets, contacts).
            action: (34,) the action that led here (None at reset).
            reward: the scalar reward of this step (None at reset).
            pin_tips: (n_pins, 3) pin tip centres in the world frame, for the Foxglove scene.
            camera: the in-hand camera's images at this step (None: a log without the camera).
        """
        stamp = {"step": int(step), "t": float(t)}
        op, oq = _pose(snapshot["object_pose"])
        gp, gq = _pose(snapshot["gripper_pose"])
        extensions = _f32(snapshot.get("pin_extensions", []))
        self._write_motion(same_as=(float(t), op, oq, gp, gq, extensions.tobytes()))
        self._observation(t, stamp, obs_parts)
        if action is not None:
            a = np.asarray(action)
            a = a.reshape(-1) if a.dtype == np.float32 else a.astype(np.float64).reshape(-1)
            # Only the 34 values: pin_targets_m (action[:-2]), chi1 and chi2 (the last two) are
            # views of them, which the reader gives back.
            self.write("/action", t, {**stamp, "action": _flat(a)})
        if reward is not None:
            self._return += float(reward)
            self.write("/reward", t, {
                **stamp,
                "reward": float(reward),
                "r_grasp": float(info.get("r_grasp", 0.0)),
                "r_effici": float(info.get("r_effici", 0.0)),
                "return": self._return,
            })
        self.write("/pins", t, {**stamp, "extensions_m": extensions, "targets_m": _f32(snapshot.get("pin_targets", []))})
        self.write("/contacts", t, {**stamp, "contacts": [_contact(c) for c in snapshot.get("contacts", [])]})
        self.write("/info", t, _info(stamp, info, snapshot, terminated, truncated, self._constant))
        # The step's poses, once: right after /info, at its log time. The reader gives them
        # as /object/pose and /gripper/pose messages too (logs before wrote those as JSON).
        self._tf(t, op, oq, gp, gq, camera.mount if camera is not None else None, extensions)
        if self._scene and pin_tips is not None:
            self._pins(t, np.asarray(pin_tips, dtype=np.float64).reshape(-1, 3), gp, gq)
        if camera is not None:
            self._camera(t, camera)
        self.end_step(step)

    def motion(self, step: int, t: float, snapshot: Mapping[str, Any]) -> None:
        """The state between control steps, so Foxglove plays the lift: the pin extensions on
        ``/motion``, the object and gripper poses on ``/tf`` at the same log time, written
        right after it. The poses are written once, on ``/tf`` (as JSON text too they were a
        third of ``/motion``); :func:`curate.episodes.reader.read_episode` puts them back into
        the ``/motion`` messages. Both belong to the step in progress, and its chunk.

        A tick is held back until the next one or the next :meth:`record`: one at the time of
        the control step that follows, with the same poses and extensions (at 20 Hz the last
        tick of every 0.25 s step), is left out, since the step's own messages hold that state.

        Args:
            step: the control step in progress.
            t: sim time, seconds.
            snapshot: a dict with ``object_pose``, ``gripper_pose`` and ``pin_extensions`` as
                ``env.snapshot()`` gives them.
        """
        self._write_motion()
        op, oq = _pose(snapshot["object_pose"])
        gp, gq = _pose(snapshot["gripper_pose"])
        self._motion = (int(step), float(t), op, oq, gp, gq, _f32(snapshot.get("pin_extensions", [])))

    def _write_motion(self, same_as: tuple[Any, ...] | None = None) -> None:
        """Write the held-back ``/motion`` tick, unless it is ``same_as`` (t, object pose,
        gripper pose, extension bytes) of the control step about to be recorded."""
        m, self._motion = self._motion, None
        if m is None:
            return
        step, t, op, oq, gp, gq, ext = m
        if same_as is not None and same_as == (t, op, oq, gp, gq, ext.tobytes()):
            return
        self.write("/motion", t, {"step": step, "t": t, "pin_extensions_m": ext})
        self._tf(t, op, oq, gp, gq, extensions=ext)

    def _tf(self, t: float, op: list[float], oq: list[float], gp: list[float], gq: list[float],
            mount: tuple[Any, Any] | None = None, extensions: Any = None) -> None:
        frames = {"object": (op, oq), "gripper": (gp, gq)}
        parents = {fx.CAMERA_FRAME: "gripper"}
        if mount is not None:
            # Under the gripper, not the world: the camera rides with the palm through the lift
            # with no transform of its own at the /motion ticks.
            frames[fx.CAMERA_FRAME] = (_floats(mount[0]), _floats(mount[1]))
        if self._jaw_travel is not None and extensions is not None and len(extensions) >= 2:
            ext = np.asarray(extensions, dtype=np.float64)
            for j, (s, e) in enumerate(((1.0, ext[0]), (-1.0, ext[len(ext) // 2]))):
                frames[f"jaw_{j}"] = ([0.0, s * (self._jaw_travel - float(e)), 0.0], [0.0, 0.0, 0.0, 1.0])
                parents[f"jaw_{j}"] = "gripper"
        self.write_foxglove("/tf", t, fx.frame_transforms(_ns(t), frames, parents))

    def _camera(self, t: float, c: CameraFrame) -> None:
        # Every step, not once: a client that joins `curate logs serve` mid-episode, or a
        # Foxglove seek, finds the calibration beside the images (2.1 KB of an 11-step log, its schema included).
        ns = _ns(t)
        h, w = np.asarray(c.depth).shape[:2]
        self.write_foxglove(fx.CAMERA_CALIBRATION, t, fx.camera_calibration(ns, c.k, w, h))
        self.write_foxglove(fx.CAMERA_DEPTH, t, fx.depth_image(ns, c.depth))
        self.write_foxglove(fx.CAMERA_RGB, t, fx.rgb_image(ns, c.rgb))

    def _pins(self, t: float, tips: np.ndarray, gp: list[float], gq: list[float]) -> None:
        from scipy.spatial.transform import Rotation

        tips = (tips - np.asarray(gp)) @ Rotation.from_quat(gq).as_matrix()
        self.write_foxglove("/scene", t, fx.pins_update(_ns(t), tips))

    def result(self, result: Mapping[str, Any], t: float) -> None:
        """The episode's result record (``curate.episodes.results.episode_result``), flushed at once."""
        self._write_motion()
        self.write("/episode/result", t, dict(result))
        self.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._write_motion()
        self._closed = True
        self._mcap.close()
        for ch in self._channels.values():
            ch.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_INFO_KEYS = ("stage", "object_id", "dataset", "mode", "lifted", "success", "Q1", "T_grasp", "T_lift",
              "penetration_m", "pin_movement_m", "r_grasp", "r_effici")


def _info(stamp: dict[str, Any], info: Mapping[str, Any], snapshot: Mapping[str, Any], terminated: bool, truncated: bool,
          constant: Mapping[str, str]) -> dict[str, Any]:
    msg = {**stamp, "terminated": bool(terminated), "truncated": bool(truncated)}
    for k in _INFO_KEYS:
        if k in info:
            v = info[k]
            msg[k] = v if isinstance(v, (str, bool)) or v is None else float(v)
    msg.setdefault("stage", str(snapshot.get("stage", "")))
    msg.setdefault("object_id", "")
    for k, v in constant.items():
        if msg.get(k) == v:
            del msg[k]
    return msg


def _contact(c: Mapping[str, Any]) -> dict[str, Any]:
    # float32: 30 nm at the 0.3 m lift height, far below contact resolution.
    return {
        "pin": int(c.get("pin", -1)),
        "position": _f32(c["position"]),
        "normal": _f32(c["normal"]),
        "force": np.float32(c.get("force", 0.0)),
        "distance": np.float32(c.get("distance", 0.0)),
    }
