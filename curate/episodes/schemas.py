"""JSON schemas of the curate channels of an episode log.

Each curate channel of an episode MCAP has one schema here, registered with encoding
``jsonschema``; messages are JSON (``orjson``). The Foxglove-typed channels (``/tf``,
``/scene``) use the Foxglove SDK's own protobuf messages and schemas instead
(``foxglove_msgs.py``). A new curate channel is one entry in :data:`CHANNELS` plus the writer
call that fills it.
"""

from __future__ import annotations

from typing import Any

NUM = {"type": "number"}
INT = {"type": "integer"}
STR = {"type": "string"}
BOOL = {"type": "boolean"}


def arr(items: dict[str, Any] = NUM, n: int | None = None) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "array", "items": items}
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    return s


def obj(props: dict[str, Any], required: list[str] | None = None, title: str | None = None) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "object", "properties": props}
    s["required"] = list(props) if required is None else required
    if title:
        s["title"] = title
    return s


# --- curate schemas ----------------------------------------------------------------------
STAMP = {"step": INT, "t": NUM}
"""Every curate message carries the env step (0 = reset) and the sim time in seconds."""

OBS_PART = obj(
    {**STAMP, "part": STR, "shape": arr(INT), "data": arr(NUM), "columns": arr(INT)},
    required=["step", "t", "part", "shape", "data"],
    title="curate.ObservationPart",
)
"""Without ``columns``: the whole part, ``data`` row-major. With ``columns`` (a 2-D part,
only the columns that changed): ``data`` holds those columns one after another, each
``shape[0]`` values; the other columns are as last written."""
OBS_VECTORS = obj(
    {**STAMP, "parts": {"type": "object", "additionalProperties": arr(NUM)}},
    title="curate.ObservationVectors",
)
"""The short 1-D observation parts (at most :data:`VECTOR_PART_MAX` values: the object's and
the gripper's positions and quaternions, ``stage``, ``step``) that changed at a step, in one
message: part name -> its values (float32). A part missing from ``parts`` is as last written."""
VECTOR_PART_MAX = 64
ACTION = obj(
    {**STAMP, "action": arr(NUM, 34), "pin_targets_m": arr(NUM), "chi1": NUM, "chi2": NUM},
    required=["step", "t", "action"],
    title="curate.Action",
)
"""The 34 action values. ``pin_targets_m`` (``action[:-2]``), ``chi1`` and ``chi2`` (the last two)
are views of them: logs written before they were left out carry them, and the reader fills
them in for the others."""
REWARD = obj(
    {**STAMP, "reward": NUM, "r_grasp": NUM, "r_effici": NUM, "return": NUM},
    title="curate.Reward",
)
PINS = obj(
    {**STAMP, "extensions_m": arr(NUM), "targets_m": arr(NUM)},
    title="curate.PinState",
)
CONTACT = obj(
    {"pin": INT, "position": arr(NUM, 3), "normal": arr(NUM, 3), "force": NUM, "distance": NUM},
    title="curate.Contact",
)
CONTACTS = obj({**STAMP, "contacts": arr(CONTACT)}, title="curate.Contacts")
POSE_MSG = obj(
    {**STAMP, "position": arr(NUM, 3), "quaternion": arr(NUM, 4)},
    title="curate.Pose",
)
INFO = obj(
    {
        **STAMP,
        "stage": STR,
        "object_id": STR,
        "dataset": STR,
        "mode": {"type": ["string", "null"]},
        "lifted": BOOL,
        "success": BOOL,
        "Q1": NUM,
        "T_grasp": NUM,
        "T_lift": NUM,
        "penetration_m": NUM,
        "pin_movement_m": NUM,
        "r_grasp": NUM,
        "r_effici": NUM,
        "terminated": BOOL,
        "truncated": BOOL,
    },
    required=["step", "t", "stage"],
    title="curate.StepInfo",
)
"""``object_id`` and ``dataset`` are left out when they equal the metadata record's (the
reader fills them in)."""
INFO_FROM_METADATA = ("object_id", "dataset")
"""``/info`` fields left out of the message when they equal the metadata record's value (the
same every step); :func:`curate.episodes.reader.read_episode` fills them in."""
MOTION = obj(
    {
        **STAMP,
        "object_position": arr(NUM, 3),
        "object_quaternion": arr(NUM, 4),
        "gripper_position": arr(NUM, 3),
        "gripper_quaternion": arr(NUM, 4),
        "pin_extensions_m": arr(NUM),
    },
    required=["step", "t", "pin_extensions_m"],
    title="curate.Motion",
)
"""The state between control steps (``--log-hz``): what the lift and hold look like. ``step``
is the control step in progress. The poses are on ``/tf`` at the same log time (the reader
fills them in); logs written before that carry them here too."""
RESULT = obj(
    {
        "episode": INT,
        "object_id": STR,
        "dataset": STR,
        "seed": {"type": ["integer", "null"]},
        "success": BOOL,
        "Q1": NUM,
        "T_grasp": NUM,
        "T_lift": NUM,
        "mode": {"type": ["string", "null"]},
        "steps": INT,
        "return": NUM,
        "penetration_m": NUM,
    },
    title="curate.EpisodeResult",
)

# topic -> (schema name, schema). The short observation parts share /observation/vectors; every
# other part gets a topic of its own, /observation/<part>.
CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/observation/vectors": ("curate.ObservationVectors", OBS_VECTORS),
    "/action": ("curate.Action", ACTION),
    "/reward": ("curate.Reward", REWARD),
    "/pins": ("curate.PinState", PINS),
    "/contacts": ("curate.Contacts", CONTACTS),
    "/object/pose": ("curate.Pose", POSE_MSG),
    "/gripper/pose": ("curate.Pose", POSE_MSG),
    "/info": ("curate.StepInfo", INFO),
    "/episode/result": ("curate.EpisodeResult", RESULT),
    "/motion": ("curate.Motion", MOTION),
}
"""The curate channels. ``/tf`` and ``/scene`` are Foxglove-typed: their protobuf schemas come
from the Foxglove SDK (``curate.episodes.foxglove_msgs``), not from here."""
OBSERVATION_PREFIX = "/observation/"
OBSERVATION_VECTORS = "/observation/vectors"
"""The channel of the short observation parts; every other part has ``/observation/<part>``."""
OBSERVATION_SCHEMA = ("curate.ObservationPart", OBS_PART)

METADATA_NAME = "curate.episode"
"""Name of the per-episode metadata record (string -> string map)."""
