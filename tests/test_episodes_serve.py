"""`curate logs serve`: a real WebSocket client receives the scene and the transforms."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from curate.episodes.reader import read_episode
from curate.episodes.writer import EpisodeWriter

websockets = pytest.importorskip("websockets")

SUBPROTOCOL = "foxglove.sdk.v1"
"""The Foxglove WebSocket protocol as the SDK's server names it."""


def _write_log(path: Path, mesh: Path, steps: int = 4) -> Path:
    rng = np.random.default_rng(1)
    with EpisodeWriter(path, {"episode": 0, "object_id": "x/box"}) as w:
        w.mesh(mesh)
        for k in range(steps + 1):
            snap = {"object_pose": {"position": [0.0, 0.0, 0.01 * k], "quaternion": [0, 0, 0, 1]},
                    "gripper_pose": {"position": [0.0, 0.0, 0.05 + 0.01 * k], "quaternion": [0, 0, 0, 1]},
                    "pin_extensions": np.zeros(32), "pin_targets": np.zeros(32), "contacts": []}
            w.record(k, 0.1 + 0.25 * k, {"stage": np.eye(3, dtype=np.float32)[0]}, {"stage": "ground", "object_id": "x/box"},
                     snap, action=np.zeros(34, np.float32) if k else None, reward=0.0 if k else None,
                     terminated=k == steps, pin_tips=rng.random((32, 3)) * 0.05)
    return path


async def _client(port: int, topics: set[str]) -> tuple[dict, dict[str, list[bytes]]]:
    """Connect, subscribe to ``topics`` once advertised, collect their messages until the
    server closes. Returns the advertised channels by topic and the payloads by topic."""
    channels: dict[str, dict] = {}
    got: dict[str, list[bytes]] = {}
    subs: dict[int, str] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        while True:
            try:
                frame = await asyncio.wait_for(ws.recv(), 30)
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    for c in msg["channels"]:
                        channels[c["topic"]] = c
                    if not subs and topics <= set(channels):
                        want = [{"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(sorted(topics))]
                        subs = {s["id"]: t for s, t in zip(want, sorted(topics))}
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": want}))
            elif frame[0] == 1:  # message data: subscription id (u32), log time (u64), payload
                sid, _t = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(subs[sid], []).append(bytes(frame[13:]))
    return channels, got


def _decoder(channel: dict):
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    schema = Schema(id=1, name=channel["schemaName"], encoding="protobuf", data=base64.b64decode(channel["schema"]))
    return DecoderFactory().decoder_for("protobuf", schema)


def test_serve_sends_the_scene_and_the_transforms(tmp_path):
    mesh = tmp_path / "box.obj"
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(mesh)
    log = _write_log(tmp_path / "ep.mcap", mesh)
    exe = str(Path(sys.executable).with_name("curate"))
    proc = subprocess.Popen([exe, "logs", "serve", str(log), "--port", "0", "--speed", "10", "--once"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        assert m, line + proc.stderr.read()
        channels, got = asyncio.run(asyncio.wait_for(_client(int(m.group(1)), {"/scene", "/tf", "/info"}), 60))
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/info"]["encoding"] == "json" and channels["/info"]["schemaEncoding"] == "jsonschema"
    ep = read_episode(log)
    # Every transform of the log, in order, decoded from the wire with the advertised schema.
    tf = [_decoder(channels["/tf"])(b) for b in got["/tf"]]
    assert len(tf) == len(ep.messages("/tf")) == 5
    for msg, logged in zip(tf, ep.messages("/tf")):
        by = {t.child_frame_id: t for t in msg.transforms}
        want = {t["child_frame_id"]: t for t in logged["transforms"]}
        assert set(by) == {"object", "gripper"}
        for k, t in by.items():
            assert t.translation.z == pytest.approx(want[k]["translation"]["z"])
            assert t.timestamp.ToNanoseconds() == want[k]["timestamp"]["sec"] * 10**9 + want[k]["timestamp"]["nsec"]
    # The scene: the object mesh first, then the pins at every step.
    scene = [_decoder(channels["/scene"])(b) for b in got["/scene"]]
    obj = scene[0].entities[0]
    assert obj.id == "object" and obj.frame_locked and len(obj.triangles[0].indices) == 36
    assert sum(1 for s in scene for e in s.entities if e.id == "pins" and len(e.spheres) == 32) == 5
    assert [json.loads(b)["step"] for b in got["/info"]] == [0, 1, 2, 3, 4]


def test_a_later_log_is_shifted_inside_its_foxglove_messages(tmp_path):
    from curate.episodes.foxglove_msgs import _message_class
    from curate.episodes.serve import GAP_NS, load_log, shift_foxglove

    mesh = tmp_path / "box.obj"
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(mesh)
    lg = load_log(_write_log(tmp_path / "a.mcap", mesh, steps=2))
    _enc, name, _se, data = lg.channels["/tf"]
    topic, t, raw = next(x for x in lg.messages if x[0] == "/tf")
    shifted = _message_class(name, data)(shift_foxglove(topic, name, data, raw, GAP_NS))
    assert shifted.transforms[0].timestamp.ToNanoseconds() == t + GAP_NS
