"""MCAP episode logs: round trip with the plain reader, the Foxglove channels through the
matching protobuf decoder, recovery of a cut file, replay, analysis."""

from __future__ import annotations

import numpy as np
import orjson
import pytest
import trimesh
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from simkit import primitive_manifest

from curate.episodes import schemas
from curate.episodes.analyze import analyze, rotation_angle_deg
from curate.episodes.cli import run_logs
from curate.episodes.foxglove_msgs import display_mesh
from curate.episodes.reader import (
    LogError,
    expand_logs,
    iter_messages,
    read_display_mesh,
    read_episode,
    read_metadata,
)
from curate.episodes.recover import recover
from curate.episodes.writer import CHUNK_SIZE, EpisodeWriter


def snapshot(k: int) -> dict:
    return {
        "t": 0.25 * k,
        "object_pose": {"position": [0.001 * k, 0.0, 0.03 + 0.01 * k], "quaternion": [0.0, 0.0, np.sin(0.01 * k), np.cos(0.01 * k)]},
        "gripper_pose": {"position": [0.0, 0.0, 0.04 + 0.01 * k], "quaternion": [0.0, 0.0, 0.0, 1.0]},
        "pin_extensions": np.linspace(0, 0.001 * k, 32),
        "pin_targets": np.full(32, 0.001 * k),
        "contacts": [{"pin": i, "position": [0.0, 0.02, 0.03], "normal": [0.0, -1.0, 0.0], "force": 0.5, "distance": 0.0} for i in range(4)],
        "stage": "ground",
    }


def write_synthetic(path, mesh_path, steps=60, terminal=True):
    rng = np.random.default_rng(0)
    meta = {"episode": 4, "seed": 11, "policy": "passive", "object_id": "prim/box", "dataset": "prim",
            "manifest": "m", "split": "test", "run_seed": 0, "env_config": {"grid": 4}}
    feature = rng.random(512).astype(np.float32)  # constant within an episode, as in the env
    with EpisodeWriter(path, meta) as w:
        w.mesh(mesh_path)
        for k in range(steps + 1):
            parts = {"object_feature": feature, "pins": rng.random((32, 47)).astype(np.float32), "stage": np.eye(3, dtype=np.float32)[0]}
            info = {"object_id": "prim/box", "dataset": "prim", "stage": "ground", "success": k == steps,
                    "Q1": 0.25, "T_grasp": 1.5, "T_lift": 2.0, "mode": "GwL", "r_grasp": 0.0, "r_effici": -10.0}
            w.record(k, 0.25 * k, parts, info, snapshot(k), action=None if k == 0 else np.full(34, 0.01),
                     reward=None if k == 0 else -10.0, terminated=terminal and k == steps,
                     pin_tips=rng.random((32, 3)))
    return path


@pytest.fixture(scope="module")
def box_obj(tmp_path_factory):
    p = tmp_path_factory.mktemp("mesh") / "box.obj"
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(p)
    return p


@pytest.fixture(scope="module")
def synthetic_log(tmp_path_factory, box_obj):
    return write_synthetic(tmp_path_factory.mktemp("logs") / "ep.mcap", box_obj)


FOXGLOVE = {"/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate"}


def test_plain_reader_reads_every_channel(synthetic_log):
    with open(synthetic_log, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            if channel.topic in FOXGLOVE:
                assert (schema.name, schema.encoding, channel.message_encoding) == (FOXGLOVE[channel.topic], "protobuf", "protobuf")
            else:
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                assert isinstance(orjson.loads(message.data), dict)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert {"/tf", "/scene", "/action", "/reward", "/pins", "/contacts", "/info", "/observation/vectors",
                "/observation/pins", "/observation/object_feature"} <= set(counts)
        # Poses are written once, on /tf; curate's reader gives /object/pose and /gripper/pose.
        assert not {"/object/pose", "/gripper/pose", "/observation/stage"} & set(counts)
        assert counts["/action"] == 60 and counts["/info"] == 61 and counts["/scene"] == 62
        # The object feature is the same every step: written once, carried forward by readers.
        assert counts["/observation/object_feature"] == 1 and counts["/observation/pins"] == 61
        # zstd chunks: the mesh's own, then one per control step.
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        assert max(c.uncompressed_size for c in summary.chunk_indexes) < CHUNK_SIZE + 32 * 1024
        assert len(summary.chunk_indexes) == 1 + 61
        assert [m.name for m in reader.iter_metadata()] == [schemas.METADATA_NAME]
        assert list(reader.iter_attachments()) == []  # the mesh is written once, on /scene
    assert read_metadata(synthetic_log)["env_config"] == {"grid": 4}
    ep = read_episode(synthetic_log)
    assert len(ep.messages("/object/pose")) == len(ep.messages("/gripper/pose")) == 61
    assert ep.messages("/object/pose")[3]["position"] == [0.003, 0.0, 0.06]
    assert len(ep.messages("/observation/stage")) == 1  # the same every step: written once


def test_same_episode_same_bytes(tmp_path, synthetic_log, box_obj):
    again = write_synthetic(tmp_path / "again.mcap", box_obj)
    assert again.read_bytes() == synthetic_log.read_bytes()


def test_json_messages_follow_their_schemas(synthetic_log):
    jsonschema = pytest.importorskip("jsonschema")
    n = 0
    with open(synthetic_log, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.message_encoding == "json":
                jsonschema.validate(orjson.loads(message.data), orjson.loads(schema.data))
                n += 1
    # Every step: /observation/pins, /action, /reward, /pins, /contacts, /info (poses are on /tf).
    assert n >= 60 * 6


def test_foxglove_channels_decode_with_the_protobuf_decoder(synthetic_log, box_obj):
    """/tf and /scene decoded by mcap_protobuf's DecoderFactory from the schemas in the file."""
    with open(synthetic_log, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        decoded = [(c.topic, msg) for _s, c, _m, msg in reader.iter_decoded_messages(topics=["/tf", "/scene"])]
    tfs = [m for t, m in decoded if t == "/tf"]
    scenes = [m for t, m in decoded if t == "/scene"]
    assert len(tfs) == 61 and len(scenes) == 62
    tf = tfs[3]
    assert type(tf).DESCRIPTOR.full_name == "foxglove.FrameTransforms"
    assert {(t.parent_frame_id, t.child_frame_id) for t in tf.transforms} == {("world", "object"), ("world", "gripper")}
    obj = {t.child_frame_id: t for t in tf.transforms}["object"]
    assert obj.translation.z == pytest.approx(0.03 + 0.01 * 3) and obj.timestamp.ToNanoseconds() == 750_000_000
    mesh = scenes[0].entities[0]
    assert mesh.id == "object" and mesh.frame_id == "object" and mesh.frame_locked
    tri = mesh.triangles[0]
    box = trimesh.load(box_obj, force="mesh")
    assert len(tri.indices) == 12 * 3 and len(tri.points) == 8
    pts = np.array([[p.x, p.y, p.z] for p in tri.points])
    assert np.allclose(np.sort(pts, axis=0), np.sort(box.vertices, axis=0), atol=1e-4)
    meta = {kv.key: kv.value for kv in mesh.metadata}
    assert meta["source"] == "box.obj" and meta["faces"] == "12" and meta["face_budget"] == "2000"
    pins = scenes[1].entities[0]
    assert pins.id == "pins" and pins.frame_id == "gripper" and len(pins.spheres) == 32
    assert pins.spheres[0].size.x == pytest.approx(0.014)
    # curate's own reader gives the same content as dicts.
    ep = read_episode(synthetic_log, ["/tf", "/scene"])
    t3 = ep.messages("/tf")[3]["transforms"]
    assert {t["child_frame_id"] for t in t3} == {"object", "gripper"}
    assert t3[0]["timestamp"] == {"sec": 0, "nsec": 750_000_000}
    v, f, meta2 = read_display_mesh(synthetic_log)
    assert v.shape == (8, 3) and f.shape == (12, 3) and meta2 == meta


def test_display_mesh_is_decimated_to_the_budget(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.03)  # 20,480 faces
    path = tmp_path / "sphere.obj"
    sphere.export(path)
    v, f, n_src = display_mesh(path, 2000)
    assert n_src == 20480 and 1800 <= len(f) <= 2000
    assert np.allclose(v.min(0), -0.03, atol=1e-3) and np.allclose(v.max(0), 0.03, atol=1e-3)
    r = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(r - 0.03) < 1e-3)  # still the sphere, not a blob
    assert np.all(v * 2**14 == np.round(v * 2**14))  # on the 2^-14 m grid


def test_observation_parts_are_carried_forward(synthetic_log):
    ep = read_episode(synthetic_log)
    rng = np.random.default_rng(0)
    feature = rng.random(512)
    for k in range(5):
        want = {"object_feature": feature, "pins": rng.random((32, 47)), "stage": np.eye(3)[0]}
        rng.random((32, 3))  # the pin tips drawn after each step's parts
        got = ep.observation(k)
        assert set(got) == set(want)
        for name, a in want.items():
            assert got[name].shape == a.shape
            assert np.array_equal(got[name], a.astype(np.float32))


def test_episode_result_and_rotation(synthetic_log):
    ep = read_episode(synthetic_log)
    r = ep.result()
    assert r["success"] and r["steps"] == 60 and r["return"] == pytest.approx(-600.0)
    assert r["episode"] == 4 and r["seed"] == 11 and r["mode"] == "GwL"
    a = analyze([synthetic_log])
    row = a["episodes"][0]
    assert row["rotation_deg"] == pytest.approx(rotation_angle_deg([0, 0, 0, 1], [0, 0, np.sin(0.6), np.cos(0.6)]))
    assert row["rotation_deg"] == pytest.approx(np.degrees(1.2))
    assert row["shift_cm"] == pytest.approx(6.0)
    assert a["per_dataset"]["prim"]["successful"]["n"] == 1


def test_unfinished_episode_is_not_scored(tmp_path, box_obj):
    p = write_synthetic(tmp_path / "open.mcap", box_obj, steps=3, terminal=False)
    with pytest.raises(LogError, match="no terminal step"):
        read_episode(p).result()


def test_recover_truncated_file(tmp_path, synthetic_log):
    data = synthetic_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(LogError, match="recover"):
        list(iter_messages(cut))
    fixed = tmp_path / "fixed.mcap"
    rep = recover(cut, fixed)
    assert not rep.complete and rep.error
    assert rep.metadata == 1
    full = [(t, ts, m) for t, _, ts, m in iter_messages(synthetic_log)]
    got = [(t, ts, m) for t, _, ts, m in iter_messages(fixed)]
    assert 0.3 * len(full) < len(got) < len(full)
    # Every recovered message is one of the original ones, unchanged.
    keyed = {(t, ts, orjson.dumps(m)) for t, ts, m in full}
    assert all((t, ts, orjson.dumps(m)) in keyed for t, ts, m in got)
    assert read_metadata(fixed)["object_id"] == "prim/box"
    # A complete file loses nothing.
    again = tmp_path / "again.mcap"
    rep2 = recover(synthetic_log, again)
    assert rep2.complete and rep2.messages == len(full)


def test_recover_rejects_non_mcap(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(Exception, match="not an MCAP"):
        recover(bad, tmp_path / "y.mcap")


# ---------------------------------------------------------------- logs of real episodes
@pytest.fixture(scope="module")
def real_logs(tmp_path_factory):
    from curate.evaluation.eval import evaluate
    from curate.policies import get_policy

    root = tmp_path_factory.mktemp("real")
    manifest = primitive_manifest(root / "objects")
    table, results = evaluate(manifest, "all", get_policy("random"), episodes=2, seed=5,
                              log_dir=root / "logs", progress=False)
    return manifest, table, results, root / "logs"


def test_real_log_round_trip_and_replay(real_logs):
    from curate.episodes.replay import replay

    manifest, table, results, logs = real_logs
    paths = expand_logs([logs])
    assert len(paths) == 2
    for p, res in zip(paths, results):
        ep = read_episode(p)
        assert ep.result() == res
        assert ep.metadata["manifest_path"] == str(manifest.resolve())
        assert len(ep.metadata["manifest_sha256"]) == 64
        assert ep.metadata["policy"] == "random" and ep.metadata["code_version"]
        assert len(ep.actions) == res["steps"]
        r = replay(p)
        assert r.matches, r
        assert r.max_position_error_m < 1e-9


def test_recover_a_cut_real_log(tmp_path, real_logs):
    src = expand_logs([real_logs[3]])[0]
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    fixed = tmp_path / "fixed.mcap"
    assert run_logs(_ns(logs_command="recover", logs=[str(cut)], out=str(fixed))) == 0
    with open(fixed, "rb") as fh:
        n = sum(1 for _ in make_reader(fh).iter_messages())
    assert n > 0
    assert read_metadata(fixed)["object_id"] == read_metadata(src)["object_id"]


def test_logs_cli_info_analyze(tmp_path, real_logs, capsys):
    logs = real_logs[3]
    assert run_logs(_ns(logs_command="info", logs=[str(logs)])) == 0
    out = capsys.readouterr().out
    assert "/tf" in out and "foxglove.SceneUpdate" in out and "foxglove.FrameTransforms" in out
    plots = tmp_path / "plots"
    assert run_logs(_ns(logs_command="analyze", logs=[str(logs)], out=str(tmp_path / "a.json"), plots=str(plots))) == 0
    a = orjson.loads((tmp_path / "a.json").read_bytes())
    assert a["overall"]["all"]["n"] == 2 and "simkit" in a["per_dataset"]
    assert len(list(plots.glob("*.png"))) == 2


def test_logs_info_prints_each_result(tmp_path, real_logs, box_obj, synthetic_log, capsys):
    from curate.episodes.cli import format_result

    _, _, results, logs = real_logs
    assert run_logs(_ns(logs_command="info", logs=[str(logs)])) == 0
    out = capsys.readouterr().out
    # The /episode/result record of each log, in the order of the logs (the episodes' order).
    lines = [ln.strip() for ln in out.splitlines() if ln.strip().startswith("result:")]
    assert lines == [f"result: {format_result(r)}" for r in results]
    assert format_result({"success": True, "mode": "GwL", "Q1": 0.25, "T_grasp": 1.5, "T_lift": 2.0,
                          "steps": 60, "return": -600.0}) == (
        "success (GwL), Q1 0.250, T 3.50 s (grasp 1.50 + lift 2.00), 60 steps, return -600.0")
    # A log without the record: recomputed from its last step, and said so; cut off: none.
    open_log = write_synthetic(tmp_path / "open.mcap", box_obj, steps=3, terminal=False)
    assert run_logs(_ns(logs_command="info", logs=[str(synthetic_log), str(open_log)])) == 0
    out = capsys.readouterr().out
    assert "result: success (GwL), Q1 0.250, T 3.50 s (grasp 1.50 + lift 2.00), 60 steps, return -600.0 " \
           "(from the last step)" in out
    assert "result: none (the episode has no terminal step: cut off?)" in out


def test_logs_info_on_a_cut_log_gives_the_fix_not_the_reader_error(tmp_path, synthetic_log, caplog):
    import logging

    data = synthetic_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with caplog.at_level(logging.DEBUG, logger="curate.episodes"), \
            pytest.raises(LogError) as e:
        run_logs(_ns(logs_command="info", logs=[str(cut)]))
    msg = str(e.value)
    assert msg == (f"{cut}: not a complete MCAP (cut off, as by a crash); "
                   f"run `curate logs recover {cut} --out FIXED.mcap`")
    # The reader's own error is in the debug log, for `curate -v`.
    assert any("mcap reader" in r.getMessage() for r in caplog.records)


def _ns(**kw):
    import argparse

    return argparse.Namespace(**kw)


def test_replay_detects_a_different_object(tmp_path, real_logs, capsys):
    from simkit import write_manifest, write_object

    # Same ids, but a wider box: the logged actions no longer give the logged trajectory.
    box = write_object(tmp_path, "box", "box", (0.05, 0.05, 0.055))
    cyl = write_object(tmp_path, "cylinder", "cylinder", (0.026, 0.055), seed=1)
    other = write_manifest(tmp_path, [box, cyl])
    logs = str(real_logs[3])
    rc = run_logs(_ns(logs_command="replay", logs=[logs], manifest=str(other),
                      position_tol_mm=0.1, rotation_tol_deg=0.1))
    assert rc == 1
    assert "DIFFERS" in capsys.readouterr().out


def test_lift_is_logged_between_control_steps(tmp_path):
    """A passive episode has one control step, then the lift and hold inside it: the /motion
    and /tf messages at --log-hz must show the object rising with the gripper, in time order."""
    from curate.evaluation.eval import evaluate
    from curate.policies import get_policy

    manifest = primitive_manifest(tmp_path / "objects")
    _, results = evaluate(manifest, "all", get_policy("passive"), episodes=1, seed=0, log_dir=tmp_path / "logs",
                          progress=False, log_hz=20.0)
    (path,) = expand_logs([tmp_path / "logs"])
    ep = read_episode(path)
    motion = ep.messages("/motion")
    ts = [m["t"] for m in motion]
    assert len(motion) >= 40 and ts == sorted(ts)  # >= 2 s of lift and hold at 20 Hz
    rise = motion[-1]["gripper_position"][2] - motion[0]["gripper_position"][2]
    assert rise == pytest.approx(0.30, abs=0.01)
    if results[0]["success"]:
        assert motion[-1]["object_position"][2] - motion[0]["object_position"][2] > 0.25
    tfs = [m for _, _, _, m in iter_messages(path, ["/tf"])]
    assert len(tfs) >= len(motion)
    from curate.episodes.replay import replay

    r = replay(path)
    assert r.matches and r.poses_compared == len(motion) + len(ep.messages("/object/pose"))
