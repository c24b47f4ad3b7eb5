"""Read episode MCAP files with the plain ``mcap`` reader.

Nothing here imports the evaluator or the simulator: a log is read on its own, and the table
is recomputed from it with :mod:`curate.evaluation.metrics`. Curate channels are JSON; the Foxglove
channels (``/tf``, ``/scene``) are protobuf, decoded with ``mcap_protobuf``'s decoder into
dicts of the same shape.

The writer writes each value once (docs/episodes.md, "Size"); :func:`read_episode` puts back
what it left out (poses from ``/tf``, the action's views, the object id from the metadata, the
short observation parts as topics of their own) and :meth:`Episode.observation` reassembles
parts written column by column, so readers get the messages of older logs, value for value.
:func:`iter_messages` gives the messages as stored. :attr:`Episode.camera` gives the in-hand
camera's images of a log that has them as arrays.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from curate.episodes import schemas
from curate.episodes.results import episode_result
from curate.errors import CurateError

log = logging.getLogger(__name__)


class LogError(CurateError):
    """An episode log is missing, truncated or not a curate episode."""


def _open_reader(path: Path, fh: Any) -> Any:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        reader = make_reader(fh)
        reader.get_summary()  # a file cut off by a crash has no footer and fails here
    except (McapError, EOFError, ValueError, OSError) as e:
        # The reader's own words (a bogus record length, a missing footer) stay in the debug log.
        log.debug("%s: mcap reader: %s: %s", path, type(e).__name__, e)
        raise LogError(f"{path}: cannot read as an indexed MCAP (cut off or damaged); if the run crashed, "
                       f"try `curate logs recover {path} --out FIXED.mcap`") from None
    return reader


def iter_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, dict[str, Any]]]:
    """(topic, schema name, log time ns, decoded JSON message) in log-time order."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    with open(path, "rb") as fh:
        reader = _open_reader(path, fh)
        for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None):
            yield channel.topic, schema.name if schema else "", message.log_time, decode_message(schema, channel, message.data)


def decode_message(schema: Any, channel: Any, data: bytes) -> dict[str, Any]:
    """One message as a dict: JSON as is, protobuf (the Foxglove channels) field by field."""
    if channel.message_encoding == "protobuf":
        from curate.episodes.foxglove_msgs import decode

        if schema is None:
            raise LogError(f"channel {channel.topic!r}: protobuf messages without a schema")
        return decode(schema.name, schema.data, data)
    return orjson.loads(data)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The episode's metadata record, with JSON-encoded values decoded."""
    return _decode_metadata(_metadata_record(Path(path)))


def _metadata_record(path: Path) -> dict[str, str]:
    return _metadata_and_topics(path)[0]


def _metadata_and_topics(path: Path) -> tuple[dict[str, str], dict[str, dict[str, str]]]:
    """The raw ``curate.episode`` metadata record and the file's channels (topic -> channel
    metadata), from one open of its summary."""
    with open(path, "rb") as fh:
        reader = _open_reader(path, fh)
        summary = reader.get_summary()
        topics = {c.topic: dict(c.metadata) for c in summary.channels.values()} if summary is not None else {}
        for m in reader.iter_metadata():
            if m.name == schemas.METADATA_NAME:
                return dict(m.metadata), topics
    raise LogError(f"{path}: no {schemas.METADATA_NAME!r} metadata record: not a curate episode log")


def _decode_metadata(record: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in record.items():
        try:
            out[k] = orjson.loads(v)
        except orjson.JSONDecodeError:
            out[k] = v
    return out


def read_display_mesh(path: str | Path) -> tuple[Any, Any, dict[str, str]] | None:
    """The object's display mesh from ``/scene``: vertices (n, 3), faces (m, 3) and the
    entity's metadata (source file, its sha256, face counts), or None if the log has none."""
    import numpy as np

    for _topic, _schema, _t, msg in iter_messages(path, ["/scene"]):
        for e in msg["entities"]:
            if e["id"] == "object" and e["triangles"]:
                tri = e["triangles"][0]
                v = np.array([[p["x"], p["y"], p["z"]] for p in tri["points"]], dtype=np.float64)
                f = np.asarray(tri["indices"], dtype=np.int64).reshape(-1, 3)
                return v, f, {kv["key"]: kv["value"] for kv in e["metadata"]}
    return None


def apply_part(value: Any, message: dict[str, Any], where: str = "observation part") -> Any:
    """An observation part after one ``/observation/<part>`` message, as a float32 array of the
    message's ``shape``.

    A message without ``columns`` holds the whole part (``data`` row-major) and replaces
    ``value``. One with ``columns`` (a 2-D part, shape (rows, cols)) holds only those columns,
    one after another (``len(columns) * rows`` values); the others keep their values from
    ``value``, the part as it was before (None if nothing was read yet: a LogError).
    """
    import numpy as np

    return _part_value(value, message, np.float32, where)


def _part_value(value: Any, message: dict[str, Any], dtype: Any, where: str) -> Any:
    """:func:`apply_part` with the values as ``dtype``."""
    import numpy as np

    shape = tuple(message["shape"])
    data = np.asarray(message["data"], dtype=dtype)
    cols = message.get("columns")
    if cols is None:
        return data.reshape(shape)
    if value is None or value.shape != shape:
        raise LogError(f"{where}: columns {cols} of a part not written whole before")
    out = value.copy()
    out[:, cols] = data.reshape(len(cols), shape[0]).T
    return out


@dataclass
class CameraImages:
    """The in-hand camera at one control step of a log (``/camera/depth``, ``/camera/rgb``)."""

    step: int
    t: float
    """Sim time, seconds."""
    depth: Any
    """(H, W) float32 z-depth, metres, 0 = invalid (0.1 mm steps), or None if not read."""
    rgb: Any
    """(H, W, 3) uint8, or None if not read."""


@dataclass
class Episode:
    """One episode log, decoded. Per-topic message lists are in step order."""

    path: Path
    metadata: dict[str, Any]
    topics: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    channels: dict[str, dict[str, str]] = field(default_factory=dict)
    """Every channel of the file (read or not): topic -> its channel metadata."""

    def messages(self, topic: str) -> list[dict[str, Any]]:
        return self.topics.get(topic, [])

    @property
    def final_info(self) -> dict[str, Any] | None:
        infos = self.messages("/info")
        return infos[-1] if infos else None

    def observation(self, step: int) -> dict[str, Any]:
        """The observation parts after ``step``, each as an array of its logged shape. A part
        is logged only when it changes, so each one is its last message at or before ``step``.

        Raises:
            LogError: a part has no message up to ``step`` (or the log holds no observations).
        """
        out: dict[str, Any] = {}
        for topic, msgs in self.topics.items():
            if not topic.startswith(schemas.OBSERVATION_PREFIX) or topic == schemas.OBSERVATION_VECTORS:
                continue
            value = None
            part = ""
            for m in msgs:
                if m["step"] > step:
                    break
                value = apply_part(value, m, f"{self.path}: {topic} at step {m['step']}")
                part = m["part"]
            if value is None:
                raise LogError(f"{self.path}: no {topic} message up to step {step}")
            out[part] = value
        if not out:
            raise LogError(f"{self.path}: no observation messages read")
        return out

    @property
    def has_camera(self) -> bool:
        """Whether the log carries the in-hand camera (read or not)."""
        from curate.episodes.foxglove_msgs import CAMERA_DEPTH, CAMERA_RGB

        return bool({CAMERA_DEPTH, CAMERA_RGB} & self.channels.keys())

    @property
    def camera(self) -> list[CameraImages]:
        """The in-hand camera's images, one entry per control step in step order (empty for a
        log without the camera, or when ``read_episode`` left its topics out). The step is the
        ``/info`` message's at the same sim time when ``/info`` was read, else the image's index
        (the writer logs one at reset and one after every step)."""
        from curate.episodes.foxglove_msgs import (
            CAMERA_DEPTH,
            CAMERA_RGB,
            DEPTH_UNIT_M,
            image_array,
        )

        unit = float(self.channels.get(CAMERA_DEPTH, {}).get("depth_unit_m", DEPTH_UNIT_M))
        by_time: dict[int, dict[str, Any]] = {}
        for topic, key in ((CAMERA_DEPTH, "depth"), (CAMERA_RGB, "rgb")):
            for m in self.messages(topic):
                ns = int(m["timestamp"]["sec"]) * 1_000_000_000 + int(m["timestamp"]["nsec"])
                by_time.setdefault(ns, {})[key] = image_array(m, unit)
        steps = {_ns(m["t"]): int(m["step"]) for m in self.messages("/info")}
        return [CameraImages(step=steps.get(ns, i), t=ns / 1e9, depth=v.get("depth"), rgb=v.get("rgb"))
                for i, (ns, v) in enumerate(sorted(by_time.items()))]

    @property
    def actions(self) -> list[list[float]]:
        return [m["action"] for m in self.messages("/action")]

    def result(self) -> dict[str, Any]:
        """The episode's result recomputed from its step messages (not the stored summary)."""
        info = self.final_info
        if info is None or not (info.get("terminated") or info.get("truncated")):
            raise LogError(f"{self.path}: the episode has no terminal step (cut off?)")
        rewards = self.messages("/reward")
        ret = rewards[-1]["return"] if rewards else 0.0
        meta = self.metadata
        return episode_result(info, episode=int(meta.get("episode", 0)), seed=meta.get("seed"),
                              steps=int(info["step"]), episode_return=float(ret))


def read_episode(path: str | Path, topics: Iterable[str] | None = None) -> Episode:
    """Decode a whole episode log (or only ``topics``).

    Fields the writer leaves out because they are in the file already are filled in, so every
    message has the fields of its schema whichever version wrote the log:

    - ``/motion``: the object and gripper poses (``object_position``, ``object_quaternion``,
      ``gripper_position``, ``gripper_quaternion``, world frame, float64 exact) from the
      ``/tf`` message the writer logs right after each one, at the same log time (``/tf`` is
      read for that even when ``topics`` leaves it out);
    - ``/action``: ``pin_targets_m`` (``action[:-2]``), ``chi1`` and ``chi2`` (the last two, as
      the float64 value of the float32);
    - ``/info``: ``object_id`` and ``dataset`` from the metadata record;
    - ``/object/pose`` and ``/gripper/pose`` (``step``, ``t``, ``position``, ``quaternion``) of
      every control step, from the ``/tf`` message the writer logs right after its ``/info``
      message, at the same log time (both are read for that), when the log has no such
      channels of its own.

    The short observation parts, which share one ``/observation/vectors`` message a step, come
    out as before, one ``/observation/<part>`` list each (``step``, ``t``, ``part``, ``shape``,
    ``data``); ``/observation/vectors`` itself is kept only when ``topics`` names it.
    """
    path = Path(path)
    record, channel_topics = _metadata_and_topics(path)
    ep = Episode(path=path, metadata=_decode_metadata(record), channels=channel_topics)
    constant = {k: record[k] for k in schemas.INFO_FROM_METADATA if k in record}
    want = None if topics is None else set(topics)
    poses = not ({"/object/pose", "/gripper/pose"} & channel_topics.keys()) and (
        want is None or bool({"/object/pose", "/gripper/pose"} & want))
    read = None if want is None else set(want)
    if read is not None:
        if "/motion" in read:
            read.add("/tf")
        if poses:
            read |= {"/tf", "/info"}
        if any(x.startswith(schemas.OBSERVATION_PREFIX) for x in read):
            read.add(schemas.OBSERVATION_VECTORS)
    pending: dict[int, list[dict[str, Any]]] = {}
    steps: dict[int, dict[str, Any]] = {}  # log time -> stamp of the /info whose /tf is next
    parts: dict[str, Any] = {}  # observation topic -> its part so far, as the JSON's doubles
    for topic, _schema, t, msg in iter_messages(path, sorted(read) if read is not None else None):
        if topic.startswith(schemas.OBSERVATION_PREFIX) and "part" in msg:
            msg = _whole_part(parts, topic, msg, path)
        elif topic == schemas.OBSERVATION_VECTORS:
            for name, data in msg["parts"].items():
                part = schemas.OBSERVATION_PREFIX + name
                if want is None or part in want:
                    ep.topics.setdefault(part, []).append(
                        {"step": msg["step"], "t": msg["t"], "part": name, "shape": [len(data)], "data": data})
            if want is None or topic not in want:
                continue
        elif topic == "/motion" and "object_position" not in msg:
            pending.setdefault(t, []).append(msg)
        elif topic == "/tf" and pending.get(t):
            _fill_motion_pose(pending[t].pop(0), msg)
        elif topic == "/tf" and t in steps:
            stamp = steps.pop(t)
            for frame, (p, q) in _tf_poses(msg).items():
                if want is None or f"/{frame}/pose" in want:
                    ep.topics.setdefault(f"/{frame}/pose", []).append({**stamp, "position": p, "quaternion": q})
        elif topic == "/action" and "pin_targets_m" not in msg:
            _fill_action(msg)
        elif topic == "/info":
            for k, v in constant.items():
                msg.setdefault(k, v)
            if poses:
                steps[t] = {"step": msg["step"], "t": msg["t"]}
        if want is None or topic in want:
            ep.topics.setdefault(topic, []).append(msg)
    return ep


def _ns(t: float) -> int:
    # As the writer turns sim seconds into log times.
    return max(0, int(round(float(t) * 1e9)))


def _whole_part(parts: dict[str, Any], topic: str, msg: dict[str, Any], path: Path) -> dict[str, Any]:
    """The message with the whole part in ``data`` (row-major), as an older log has it: the
    columns of a ``columns`` message go into the part as last read. Kept as the doubles the
    JSON text gives (not float32), so the values are those of a log written whole."""
    import numpy as np

    value = _part_value(parts.get(topic), msg, np.float64, f"{path}: {topic} at step {msg['step']}")
    parts[topic] = value
    if msg.get("columns") is None:
        return msg
    return {k: v for k, v in msg.items() if k not in ("columns", "data")} | {"data": value.reshape(-1).tolist()}


def _fill_action(msg: dict[str, Any]) -> None:
    import numpy as np

    a = msg["action"]
    msg["pin_targets_m"] = a[:-2]
    # As the writer wrote them before: the float64 value of each float32.
    msg["chi1"], msg["chi2"] = (float(x) for x in np.asarray(a[-2:], dtype=np.float32))


def _tf_poses(tf: dict[str, Any]) -> dict[str, tuple[list[float], list[float]]]:
    """Child frame (``object``, ``gripper``) -> (position (3,), quaternion (4,) xyzw) of a
    decoded ``/tf`` message."""
    out = {}
    for x in tf.get("transforms", []):
        if x["child_frame_id"] in ("object", "gripper"):
            p, q = x["translation"], x["rotation"]
            out[x["child_frame_id"]] = ([p["x"], p["y"], p["z"]], [q["x"], q["y"], q["z"], q["w"]])
    return out


def _fill_motion_pose(motion: dict[str, Any], tf: dict[str, Any]) -> None:
    for frame, (p, q) in _tf_poses(tf).items():
        motion[f"{frame}_position"] = p
        motion[f"{frame}_quaternion"] = q


def expand_logs(paths: Iterable[str | Path]) -> list[Path]:
    """Log files from paths that are files or folders (searched recursively), sorted."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.rglob("*.mcap")))
        elif p.is_file():
            out.append(p)
        else:
            raise LogError(f"{p}: no such log file or folder")
    if not out:
        raise LogError("no .mcap files found in " + ", ".join(map(str, paths)))
    return sorted(set(out))


def results_from_logs(paths: Iterable[str | Path]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Episode results of every log, and the run description (policy, manifest, split, seed)
    shared by them (a value that differs between logs becomes ``"mixed"``)."""
    results = []
    run: dict[str, Any] = {}
    topics = ["/info", "/reward"]
    for p in expand_logs(paths):
        ep = read_episode(p, topics)
        results.append(ep.result())
        for k in ("policy", "manifest", "split", "run_seed"):
            v = ep.metadata.get(k)
            run[k] = v if k not in run or run[k] == v else "mixed"
    return results, run
