"""Episode logs survive a crash: a cut anywhere keeps every completed control step, a killed
`curate eval` leaves logs that `curate logs recover` restores, and real episodes stay small."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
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


@pytest.fixture(scope="module")
def stepped_log(tmp_path_factory):
    """An 11-step episode of real size: a 20,480-face mesh, 5 /motion messages per step."""
    root = tmp_path_factory.mktemp("cut")
    mesh = root / "sphere.obj"
    trimesh.creation.icosphere(subdivisions=5, radius=0.03).export(mesh)
    rng = np.random.default_rng(3)
    feature = rng.random(512).astype(np.float32)
    path = root / "ep.mcap"
    with EpisodeWriter(path, {"episode": 0, "object_id": "x/sphere"}) as w:
        w.mesh(mesh)
        mesh_end = path.stat().st_size
        for k in range(12):
            for j in range(5 if k else 0):
                w.motion(k, 0.25 * k - 0.05 * (5 - j), _snapshot(k, rng))
            parts = {"object_feature": feature, "pins": rng.random((32, 47)).astype(np.float32)}
            w.record(k, 0.25 * k, parts, {"stage": "ground", "object_id": "x/sphere"}, _snapshot(k, rng),
                     action=rng.random(34).astype(np.float32) if k else None, reward=-1.0 if k else None,
                     terminated=k == 11, pin_tips=rng.random((32, 3)) * 0.05)
        ends = list(w.step_ends)
    return path, mesh_end, ends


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

    path, mesh_end, ends = stepped_log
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
    path, mesh_end, ends = stepped_log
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
        for k in steps:
            want = STEP_TOPICS | ({"/action", "/reward"} if k else {"/observation/object_feature"})
            assert want <= steps[k], f"cut at {cut}: step {k} is partial: {sorted(want - steps[k])}"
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
            rc = subprocess.run([*CURATE, "logs", "recover", str(f), "--out", str(out)],
                                env=env, capture_output=True, text=True)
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
    for oid in REAL:
        if oid not in objs or not Path(objs[oid]["urdf"]).is_file():
            pytest.skip(f"{oid} of {m} is not in the store here")
    return m


REAL = ("ycb/024_bowl", "ycb/011_banana", "kit/BakingSoda")
"""A 16k-face YCB bowl (the largest log before), a thin YCB banana and an 800-face KIT box."""


def test_real_episode_logs_are_small(tmp_path):
    """Passive episodes on real YCB and KIT objects at the default 20 Hz: at most 80 KB each
    (they were 92-481 KiB when the mesh was written twice)."""
    from curate.baselines import get_policy
    from curate.eval import _writer_factory, run_episode
    from curate.sim.env import PinPressionEnv

    env = PinPressionEnv(_real_manifest(), split="all")
    try:
        for i, oid in enumerate(REAL):
            run_episode(env, get_policy("passive"), oid, seed=i, episode=i, writer_factory=_writer_factory(tmp_path),
                        metadata={"log_hz": 20.0, "policy": "passive"})
    finally:
        env.close()
    sizes = {f.name: f.stat().st_size for f in expand_logs([tmp_path])}
    assert len(sizes) == 3
    assert max(sizes.values()) <= 80_000, sizes
