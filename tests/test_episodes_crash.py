"""Episode logs survive a crash: a cut anywhere keeps every completed control step, a killed
`curate eval` leaves logs that `curate logs recover` restores, and real episodes stay small."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
import pytest
import trimesh
from conftest import run_cli
from simkit import primitive_manifest

from curate.episodes.reader import expand_logs, read_episode
from curate.episodes.recover import recover
from curate.episodes.writer import EpisodeWriter

CURATE = [str(Path(sys.executable).with_name("curate"))]
"""The installed command, as a user runs it."""
STEP_TOPICS = {"/pins", "/contacts", "/object/pose", "/gripper/pose", "/info", "/tf", "/observation/pins"}
"""Topics every control step writes."""


def _snapshot(k: int, rng: np.random.Generator) -> dict:
    return {
        "object_pose": {"position": rng.random(3) * 0.01, "quaternion": [0.0, 0.0, 0.0, 1.0]},
        "gripper_pose": {"position": [0.0, 0.0, 0.04 + 0.01 * k], "quaternion": [0.0, 0.0, 0.0, 1.0]},
        "pin_extensions": rng.random(32) * 0.05, "pin_targets": rng.random(32) * 0.05,
        "contacts": [{"pin": i, "position": rng.random(3), "normal": [0, -1, 0], "force": 0.5, "distance": 0.0} for i in range(3)],
    }


@dataclass
class Stepped:
    path: Path
    mesh_end: int
    ends: list[tuple[int, int]]
    """(step, file offset after its chunk)."""
    parts: list[dict[str, np.ndarray]]
    """The observation parts written at each step."""
    snapshots: list[dict]
    """The snapshot written at each step."""
    motions: list[dict]
    """The snapshot of each /motion tick, in order."""
    actions: list[np.ndarray]
    """(34,) float32, steps 1-11."""


def _pins(rng: np.random.Generator) -> np.ndarray:
    """(32, 47) float32 like the env's ``pins`` part: columns 0 (the tip's grid x), 14 (the sign)
    and 15-46 (the one-hot) fixed by the gripper, the other 13 new every step."""
    const = np.concatenate([np.repeat([1.0, -1.0], 16)[:, None], np.eye(32)], axis=1)
    x = np.tile(np.linspace(-0.03, 0.03, 4), 8)[:, None]
    return np.concatenate([x, rng.random((32, 13)), const], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def stepped_log(tmp_path_factory):
    """An 11-step episode of real size: a 20,480-face mesh, 5 /motion messages per step, the
    ``pins`` part shaped like the env's."""
    root = tmp_path_factory.mktemp("cut")
    mesh = root / "sphere.obj"
    trimesh.creation.icosphere(subdivisions=5, radius=0.03).export(mesh)
    rng = np.random.default_rng(3)
    feature = rng.random(512).astype(np.float32)
    path = root / "ep.mcap"
    written, snaps, motions, actions = [], [], [], []
    with EpisodeWriter(path, {"episode": 0, "object_id": "x/sphere", "dataset": "x"}) as w:
        w.mesh(mesh)
        mesh_end = path.stat().st_size
        for k in range(12):
            for j in range(5 if k else 0):
                motions.append(_snapshot(k, rng))
                w.motion(k, 0.25 * k - 0.05 * (5 - j), motions[-1])
            parts = {"object_feature": feature, "pins": _pins(rng), "step": np.eye(12, dtype=np.float32)[k]}
            action = rng.random(34).astype(np.float32) if k else None
            snaps.append(_snapshot(k, rng))
            w.record(k, 0.25 * k, parts, {"stage": "ground", "object_id": "x/sphere", "dataset": "x"}, snaps[-1],
                     action=action, reward=-1.0 if k else None, terminated=k == 11,
                     pin_tips=rng.random((32, 3)) * 0.05)
            written.append(parts)
            if action is not None:
                actions.append(action)
        ends = list(w.step_ends)
    return Stepped(path, mesh_end, ends, written, snaps, motions, actions)


def _steps(path: Path) -> dict[int, set[str]]:
    """Control step -> topics it has messages on."""
    ep = read_episode(path)
    out: dict[int, set[str]] = {}
    for topic, msgs in ep.topics.items():
        for m in msgs:
            if "step" in m:
                out.setdefault(m["step"], set()).add(topic)
    for m in ep.messages("/tf"):
        t = m["transforms"][0]["timestamp"]
        ns = t["sec"] * 10**9 + t["nsec"]
        if ns % 250_000_000 == 0:  # a control step's transforms (the /motion ones fall between)
            out.setdefault(ns // 250_000_000, set()).add("/tf")
    return out


def test_every_step_has_its_own_chunk(stepped_log):
    from mcap.reader import make_reader

    path, mesh_end, ends = stepped_log.path, stepped_log.mesh_end, stepped_log.ends
    assert [k for k, _ in ends] == list(range(12))
    with open(path, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    # The mesh's chunk, then one chunk per control step (each under the 64 KiB bound).
    assert len(chunks) == 13
    assert chunks[0].message_start_time == chunks[0].message_end_time == 0
    assert chunks[0].chunk_start_offset + chunks[0].chunk_length <= mesh_end
    for k, c in enumerate(chunks[1:]):
        assert c.message_end_time == 250_000_000 * k


def test_a_cut_anywhere_keeps_every_completed_step(tmp_path, stepped_log):
    """Cut the file at 60 offsets spread over it and around every step boundary; each cut,
    recovered, holds every step whose chunk ended before the cut, each one whole."""
    path, mesh_end, ends = stepped_log.path, stepped_log.mesh_end, stepped_log.ends
    data = path.read_bytes()
    cuts = set(np.linspace(mesh_end, len(data) - 1, 60).astype(int).tolist())
    for _k, off in ends:
        cuts |= {off - 1, off, off + 1}
    cuts = sorted(c for c in cuts if mesh_end <= c < len(data))
    for cut in cuts:
        src = tmp_path / "cut.mcap"
        src.write_bytes(data[:cut])
        out = tmp_path / "fixed.mcap"
        rep = recover(src, out)
        steps = _steps(out)
        done = [k for k, off in ends if off <= cut]
        assert set(done) <= set(steps), f"cut at {cut}: lost a completed step"
        ep = read_episode(out)
        for k in steps:
            want = STEP_TOPICS | ({"/action", "/reward"} if k else {"/observation/object_feature"})
            assert want <= steps[k], f"cut at {cut}: step {k} is partial: {sorted(want - steps[k])}"
            # The columns written at k rebuild the whole part on what the cut kept before k.
            got = ep.observation(k)
            assert all(np.array_equal(got[n], a) for n, a in stepped_log.parts[k].items()), f"cut at {cut}: step {k}"
        # The mesh comes first, in its own chunk, so every cut after it keeps it.
        assert rep.messages > 0 and read_episode(out, ["/scene"]).messages("/scene")[0]["entities"][0]["id"] == "object"


def test_a_killed_eval_leaves_logs_that_recover(tmp_path):
    """SIGKILL a real `curate eval` subprocess mid-run: every log it left is either complete
    or recovers to its completed steps, each step whole."""
    manifest = primitive_manifest(tmp_path / "objects")
    logs = tmp_path / "logs"
    env = {**os.environ, "CURATE_CACHE_DIR": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    cut_seen = False
    for attempt in range(3):
        if logs.exists():
            for f in logs.glob("*.mcap"):
                f.unlink()
        proc = subprocess.Popen(
            [*CURATE, "eval", "--manifest", str(manifest), "--split", "all", "--policy", "random",
             "--episodes", "40", "--seed", str(attempt), "--log-dir", str(logs), "--no-progress"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.time() + 120
        # Kill once the third log has some steps in it: two finished episodes, one in progress.
        while time.time() < deadline and proc.poll() is None:
            files = sorted(logs.glob("*.mcap")) if logs.exists() else []
            if len(files) >= 3 and files[-1].stat().st_size > 40_000:
                break
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
        files = sorted(logs.glob("*.mcap"))
        assert len(files) >= 3
        for f in files:
            out = tmp_path / "fixed" / f.name
            rc = run_cli(["logs", "recover", str(f), "--out", str(out)])   # in this process
            assert rc.returncode == 0, rc.stderr
            ep = read_episode(out)
            if "complete" in rc.stdout and "truncated" not in rc.stdout:
                assert ep.result()["steps"] == len(ep.actions)  # a finished episode, whole
                continue
            cut_seen = True
            steps = _steps(out)
            assert steps and min(steps) == 0
            assert sorted(steps) == list(range(len(steps)))
            for k in steps:
                assert STEP_TOPICS - {"/tf"} <= steps[k]
        if cut_seen:
            break
    assert cut_seen, "the kill never landed inside an episode in 3 tries"


def _real_manifest() -> Path:
    root = Path(__file__).resolve().parents[1]
    m = root / "manifests" / "paper_shared.manifest.json"
    if not m.is_file():
        pytest.skip(f"{m} not built")
    objs = {o["id"]: o for o in json.loads(m.read_text())["objects"]}
    for oid in REAL + REAL_LONG:
        if oid not in objs or not Path(objs[oid]["urdf"]).is_file():
            pytest.skip(f"{oid} of {m} is not in the store here")
    return m


REAL = ("ycb/024_bowl", "ycb/011_banana", "kit/BakingSoda")
"""A 16k-face YCB bowl (the largest log before), a thin YCB banana and an 800-face KIT box."""
REAL_LONG = ("ycb/061_foam_brick", "ycb/077_rubiks_cube", "ycb/035_power_drill")
"""The objects of the largest 11-step logs measured (docs/episodes.md, "Size")."""


def test_real_episode_logs_are_small(tmp_path):
    """Passive episodes on real YCB and KIT objects at the default 20 Hz: at most 80 KB each
    (they were 92-481 KiB when the mesh was written twice)."""
    from curate.evaluation.episode import run_episode, writer_factory
    from curate.policies import get_policy
    from curate.sim.env import PinPressionEnv

    env = PinPressionEnv(_real_manifest(), split="all")
    try:
        for i, oid in enumerate(REAL):
            run_episode(env, get_policy("passive"), oid, seed=i, episode=i, writer_factory=writer_factory(tmp_path),
                        metadata={"log_hz": 20.0, "policy": "passive"})
    finally:
        env.close()
    sizes = {f.name: f.stat().st_size for f in expand_logs([tmp_path])}
    assert len(sizes) == 3
    assert max(sizes.values()) <= 80_000, sizes


def test_real_11_step_logs_are_small(tmp_path):
    """Random-policy episodes run all 11 control steps, the most an episode has: at the
    default 20 Hz on real YCB and KIT objects at most 80 KB each (92-105 KB before each value
    was written once), and they read back whole."""
    from curate.evaluation.episode import run_episode, writer_factory
    from curate.policies import get_policy
    from curate.sim.env import PinPressionEnv

    env = PinPressionEnv(_real_manifest(), split="all")
    try:
        for i, oid in enumerate(REAL + REAL_LONG):
            res = run_episode(env, get_policy("random"), oid, seed=i, episode=i, writer_factory=writer_factory(tmp_path),
                              metadata={"log_hz": 20.0, "policy": "random"})
            assert res["steps"] == 11
    finally:
        env.close()
    logs = expand_logs([tmp_path])
    sizes = {f.name: f.stat().st_size for f in logs}
    assert len(sizes) == 6
    assert max(sizes.values()) <= 80_000, sizes
    for f in logs:
        ep = read_episode(f)
        assert len(ep.actions) == 11 and len(ep.messages("/object/pose")) == 12
        assert ep.observation(11)["pins"].shape == (32, 47)


# ------------------------------------------------------------ each value written once, given back
def test_pins_are_written_by_changed_columns(stepped_log):
    """After step 0 a ``pins`` message holds only the 13 columns that changed, column by column;
    the short parts share /observation/vectors; the reader gives every part back bit for bit."""
    from mcap.reader import make_reader

    with open(stepped_log.path, "rb") as fh:
        raw = {}
        for _s, channel, message in make_reader(fh).iter_messages():
            raw.setdefault(channel.topic, []).append(orjson.loads(message.data) if channel.message_encoding == "json" else None)
    pins = raw["/observation/pins"]
    assert "columns" not in pins[0] and len(pins[0]["data"]) == 32 * 47
    for k, m in enumerate(pins[1:], 1):
        assert m["columns"] == list(range(1, 14)) and m["shape"] == [32, 47]
        want = stepped_log.parts[k]["pins"][:, 1:14].T.reshape(-1)  # column by column
        assert np.array_equal(np.asarray(m["data"], dtype=np.float32), want)
    assert [sorted(m["parts"]) for m in raw["/observation/vectors"]] == [["step"]] * 12
    assert not {"/observation/step", "/object/pose", "/gripper/pose"} & set(raw)
    ep = read_episode(stepped_log.path)
    for k, parts in enumerate(stepped_log.parts):
        got = ep.observation(k)
        assert set(got) == set(parts)
        for name, a in parts.items():
            assert got[name].dtype == np.float32 and got[name].shape == a.shape
            assert np.array_equal(got[name].view(np.uint32), a.view(np.uint32)), (k, name)
        # ... and the per-part messages as a log written whole has them: row-major, no columns.
        m = ep.messages("/observation/pins")[k]
        assert set(m) == {"step", "t", "part", "shape", "data"}
        assert m["data"] == orjson.loads(orjson.dumps(parts["pins"].reshape(-1), option=orjson.OPT_SERIALIZE_NUMPY))


def test_left_out_fields_come_back(stepped_log):
    """Poses (on /tf only), the action's views and the object id (in the metadata only) are
    given back by the reader with the values written: float64 poses and float32 actions exact."""
    ep = read_episode(stepped_log.path)
    for k, snap in enumerate(stepped_log.snapshots):
        for frame in ("object", "gripper"):
            pose = ep.messages(f"/{frame}/pose")[k]
            assert pose["step"] == k and pose["t"] == 0.25 * k
            assert pose["position"] == np.asarray(snap[f"{frame}_pose"]["position"], dtype=np.float64).tolist()
            assert pose["quaternion"] == np.asarray(snap[f"{frame}_pose"]["quaternion"], dtype=np.float64).tolist()
        info = ep.messages("/info")[k]
        assert (info["object_id"], info["dataset"]) == ("x/sphere", "x")
    motion = ep.messages("/motion")
    assert len(motion) == len(stepped_log.motions) == 55
    for m, snap in zip(motion, stepped_log.motions):
        assert m["object_position"] == np.asarray(snap["object_pose"]["position"], dtype=np.float64).tolist()
        assert m["gripper_position"] == [float(x) for x in snap["gripper_pose"]["position"]]
        assert m["object_quaternion"] == [float(x) for x in snap["object_pose"]["quaternion"]]
        assert np.array_equal(np.asarray(m["pin_extensions_m"], dtype=np.float32), snap["pin_extensions"].astype(np.float32))
    for m, a in zip(ep.messages("/action"), stepped_log.actions, strict=True):
        assert np.array_equal(np.asarray(m["action"], dtype=np.float32), a)
        assert m["pin_targets_m"] == m["action"][:-2]
        assert (m["chi1"], m["chi2"]) == (float(a[-2]), float(a[-1]))
    # Asking for a topic reads what it is rebuilt from, and gives only that topic.
    only = read_episode(stepped_log.path, ["/object/pose", "/motion", "/observation/step"])
    assert set(only.topics) == {"/object/pose", "/motion", "/observation/step"}
    assert only.topics["/object/pose"] == ep.messages("/object/pose") and only.topics["/motion"] == motion
    assert only.topics["/observation/step"] == ep.messages("/observation/step")


def _write_whole(src: Path, dst: Path) -> None:
    """``src`` rewritten as logs were before each value was written once: the messages the
    reader gives back (poses in /motion, /object/pose, /gripper/pose, the action's views, the
    object id in /info, every observation part on its own topic, whole), /tf and /scene as
    they are."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from curate.episodes import schemas

    ep = read_episode(src)
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        w = Writer(out)
        w.start()
        channels: dict[str, int] = {}

        def channel(topic: str, schema: tuple[str, str, bytes], encoding: str) -> int:
            if topic not in channels:
                sid = w.register_schema(name=schema[0], encoding=schema[1], data=schema[2])
                channels[topic] = w.register_channel(topic=topic, message_encoding=encoding, schema_id=sid)
            return channels[topic]

        msgs = []
        for s, c, m in reader.iter_messages(topics=["/tf", "/scene"]):
            msgs.append((m.log_time, channel(c.topic, (s.name, s.encoding, s.data), "protobuf"), m.data))
        for topic, items in ep.topics.items():
            if topic in ("/tf", "/scene"):
                continue
            name, schema = (schemas.OBSERVATION_SCHEMA if topic.startswith(schemas.OBSERVATION_PREFIX)
                            else schemas.CHANNELS[topic])
            cid = channel(topic, (name, "jsonschema", orjson.dumps(schema)), "json")
            msgs += [(round(m["t"] * 1e9), cid, orjson.dumps(m)) for m in items]
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        for t, cid, data in sorted(msgs, key=lambda x: x[0]):
            w.add_message(cid, log_time=t, data=data, publish_time=t)
        w.finish()


def test_logs_written_whole_read_the_same(tmp_path, stepped_log):
    """A log in the layout before (each field in its own message, poses as JSON too) reads as
    the compact one: same topics, same messages, same observations, nothing given twice."""
    old = tmp_path / "whole.mcap"
    _write_whole(stepped_log.path, old)
    a, b = read_episode(old), read_episode(stepped_log.path)
    assert old.stat().st_size > stepped_log.path.stat().st_size
    assert set(a.topics) == set(b.topics)
    for topic in a.topics:
        assert a.messages(topic) == b.messages(topic), topic
    for k in range(12):
        oa, ob = a.observation(k), b.observation(k)
        assert all(np.array_equal(oa[n], ob[n]) for n in ob)


def test_a_tick_at_a_control_step_is_left_out_only_when_it_repeats_it(tmp_path):
    """At 20 Hz the last /motion tick of a step falls on the step's own time: with the same
    state it is left out (the step's messages hold it); with another state it stays."""
    rng = np.random.default_rng(0)
    snap = _snapshot(1, rng)
    other = {**snap, "pin_extensions": snap["pin_extensions"] + 1e-6}
    counts = []
    for tick in (snap, other):
        path = tmp_path / f"{len(counts)}.mcap"
        with EpisodeWriter(path, {"episode": 0, "object_id": "x/box"}) as w:
            w.record(0, 0.0, {"pins": _pins(rng)}, {"stage": "ground"}, snap)
            w.motion(0, 0.1, snap)
            w.motion(0, 0.25, tick)
            w.record(1, 0.25, {"pins": _pins(rng)}, {"stage": "ground"}, snap, action=np.zeros(34, np.float32), reward=0.0)
        ep = read_episode(path)
        counts.append([m["t"] for m in ep.messages("/motion")])
        assert len(ep.messages("/tf")) == 2 + len(counts[-1])
    assert counts == [[0.1], [0.1, 0.25]]
