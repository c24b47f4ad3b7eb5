"""Read episode MCAP files with the plain ``mcap`` reader.

Nothing here imports the evaluator or the simulator: a log is read on its own, and the table
is recomputed from it with :mod:`curate.metrics`. Curate channels are JSON; the Foxglove
channels (``/tf``, ``/scene``) are protobuf, decoded with ``mcap_protobuf``'s decoder into
dicts of the same shape.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from curate.episodes import schemas
from curate.errors import CurateError
from curate.metrics import episode_result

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
        raise LogError(f"{path}: cannot read as an indexed MCAP ({e}); if the run crashed, "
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
    path = Path(path)
    with open(path, "rb") as fh:
        reader = _open_reader(path, fh)
        for m in reader.iter_metadata():
            if m.name == schemas.METADATA_NAME:
                out: dict[str, Any] = {}
                for k, v in m.metadata.items():
                    try:
                        out[k] = orjson.loads(v)
                    except orjson.JSONDecodeError:
                        out[k] = v
                return out
    raise LogError(f"{path}: no {schemas.METADATA_NAME!r} metadata record: not a curate episode log")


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


@dataclass
class Episode:
    """One episode log, decoded. Per-topic message lists are in step order."""

    path: Path
    metadata: dict[str, Any]
    topics: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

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
        import numpy as np

        out: dict[str, Any] = {}
        for topic, msgs in self.topics.items():
            if not topic.startswith(schemas.OBSERVATION_PREFIX):
                continue
            last = None
            for m in msgs:
                if m["step"] > step:
                    break
                last = m
            if last is None:
                raise LogError(f"{self.path}: no {topic} message up to step {step}")
            out[last["part"]] = np.asarray(last["data"], dtype=np.float32).reshape(last["shape"])
        if not out:
            raise LogError(f"{self.path}: no observation messages read")
        return out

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
    """Decode a whole episode log (or only ``topics``)."""
    path = Path(path)
    ep = Episode(path=path, metadata=read_metadata(path))
    for topic, _schema, _t, msg in iter_messages(path, topics):
        ep.topics.setdefault(topic, []).append(msg)
    return ep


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
