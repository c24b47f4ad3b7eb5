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
    {**STAMP, "part": STR, "shape": arr(INT), "data": arr(NUM)},
    title="curate.ObservationPart",
)
ACTION = obj(
    {**STAMP, "action": arr(NUM, 34), "pin_targets_m": arr(NUM), "chi1": NUM, "chi2": NUM},
    title="curate.Action",
)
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
    required=["step", "t", "stage", "object_id"],
    title="curate.StepInfo",
)
MOTION = obj(
    {
        **STAMP,
        "object_position": arr(NUM, 3),
        "object_quaternion": arr(NUM, 4),
        "gripper_position": arr(NUM, 3),
        "gripper_quaternion": arr(NUM, 4),
        "pin_extensions_m": arr(NUM),
    },
    title="curate.Motion",
)
"""Poses between control steps (``--log-hz``): what the lift and hold look like. ``step`` is
the control step in progress."""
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

# topic -> (schema name, schema). Observation parts get one topic each: /observation/<part>.
CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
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
OBSERVATION_SCHEMA = ("curate.ObservationPart", OBS_PART)

METADATA_NAME = "curate.episode"
"""Name of the per-episode metadata record (string -> string map)."""
