"""The camera student and its DAgger trainer (curate.rl.student, curate.rl.dagger; docs/student.md).

The teacher is the shipped policies/pin4x4-sac (geometric object feature, so it runs on the
synthetic primitives); images are 32 x 20 and the network tiny, so every test is a handful of
episodes."""

from __future__ import annotations

import json
import pickle
import time
from pathlib import Path

import numpy as np
import pytest
import simkit
import torch
from conftest import KILL_STARTS, Killable

from curate.errors import CurateError
from curate.rl.config import StudentConfig
from curate.rl.dagger import SHARD_KEYS, DAgger, DAggerConfig, beta_schedule

REPO = Path(__file__).resolve().parent.parent
TEACHER = REPO / "policies" / "pin4x4-sac"
CAMERA = {"camera_width": 32, "camera_height": 20}
ARCH = {"channels": [8, 16], "hidden": 32}
# The same run as a DAggerConfig and as flags: the killed-and-resumed run must give
# the bytes of the uninterrupted in-process run.
RUN = {"episodes_per_iteration": 2, "episodes_per_shard": 1, "epochs": 8, "batch_size": 8}
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("simkit_student")
    mp = simkit.cache_env(root / "cache")
    yield simkit.primitive_manifest(root / "objects")
    mp.__exit__(None, None, None)


@pytest.fixture(scope="module")
def one_iteration(manifest, tmp_path_factory):
    """Iteration 0 (the teacher alone) of a tiny run, in-process: 2 episodes, 2 shards."""
    out = tmp_path_factory.mktemp("student") / "run"
    cfg = DAggerConfig(teacher=str(TEACHER), manifest=str(manifest), out=str(out), iterations=1,
                       progress=False, **RUN)
    dagger = DAgger(cfg, StudentConfig(**ARCH), CAMERA)
    return dagger, dagger.run(), out


def _shard(out: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(out / "data" / name, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _obs(shard: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: shard[k][i] for k in ("depth", "rgb", "pins", "stage", "step")}


def test_beta_schedules():
    assert beta_schedule("linear:1.0:0.0", 3) == [1.0, 0.5, 0.0]
    assert beta_schedule("exp:0.5", 4) == [1.0, 0.5, 0.25, 0.125]
    assert beta_schedule("0.8,0.3", 4) == [1.0, 0.3, 0.3, 0.3]      # iteration 0: the teacher
    for bad in ("linear:1", "exp:x", "", "1,2"):
        with pytest.raises(CurateError):
            beta_schedule(bad, 3)


def test_one_iteration_labels_with_the_teacher_and_lowers_the_loss(one_iteration, manifest):
    from curate.rl.policy import load_policy
    from curate.sim.env import PinPressionEnv

    dagger, progress, out = one_iteration
    (it,) = progress.iterations
    assert it["beta"] == 1.0 and it["teacher_share"] == 1.0 and it["episodes"] == 2
    assert it["loss_after"]["loss"] < it["loss_before"]["loss"]
    assert [(s["iteration"], s["chunk"], s["episodes"]) for s in progress.shards] == [(0, 0, [0]), (0, 1, [1])]
    # Train split only (the primitives' cylinder); the box is the test object.
    assert {r["object_id"] for s in progress.shards for r in s["results"]} == {"simkit/cylinder"}
    sh = _shard(out, "shard-000-000.npz")
    assert set(sh) == set(SHARD_KEYS) and sh["depth"].shape == (len(sh["t"]), 20, 32, 1)
    assert sh["rgb"].dtype == np.uint8 and list(sh["t"]) == list(range(len(sh["t"])))
    assert sum(s["transitions"] for s in progress.shards) == it["transitions"]
    assert np.array_equal(sh["teacher_action"], sh["executed_action"]) and sh["from_teacher"].all()
    # The label of the first state is the deterministic teacher on the reset's info["state"].
    env = PinPressionEnv(manifest, split="train", config=dagger.env_config)
    obs, info = env.reset(seed=progress.shards[0]["results"][0]["seed"], options={"object": "simkit/cylinder"})
    env.close()
    assert np.array_equal(obs["depth"], sh["depth"][0])
    teacher = load_policy(TEACHER)
    teacher.reset(0)
    assert np.array_equal(teacher.act(info["state"]), sh["teacher_action"][0])


def test_student_checkpoint_round_trips_to_an_identical_action(one_iteration, tmp_path):
    from curate.rl.student import load_student, save_student

    dagger, progress, out = one_iteration
    obs = _obs(_shard(out, "shard-000-001.npz"), 3)
    pol = load_student(out)
    a = pol.act(obs)
    assert a.shape == (34,) and a.dtype == np.float32
    assert (a[:32] >= 0).all() and (a[:32] <= 0.055).all() and ((a[32:] >= 0) & (a[32:] <= 1)).all()
    assert np.array_equal(a, load_student(out).act(obs))
    assert np.array_equal(a, dagger.student_after(0).act(obs))                 # the iteration's own weights
    save_student(tmp_path / "copy", pol.net, json.loads((out / "config.json").read_text()))
    assert np.array_equal(a, load_student(tmp_path / "copy").act(obs))
    assert np.array_equal(a, pickle.loads(pickle.dumps(pol)).act(obs))         # reloads from its folder
    with pytest.raises(CurateError, match="shape"):
        pol.act({**obs, "depth": np.zeros((56, 96, 1), np.float32)})


def test_registry_loads_a_student_and_eval_runs_it_in_student_mode(one_iteration, manifest, tmp_path):
    from curate.evaluation.eval import evaluate
    from curate.policies import get_policy
    from curate.rl import load_policy
    from curate.rl.student import StudentPolicy

    _, _, out = one_iteration
    assert isinstance(load_policy(out), StudentPolicy)
    pol = get_policy(str(out))
    assert isinstance(pol, StudentPolicy) and pol.observation == "student" and pol.label == str(out)
    assert pol.env_overrides["observation"] == "student" and pol.env_overrides["camera_width"] == 32
    table, results = evaluate(manifest, "test", pol, episodes=1, workers=1, progress=False,
                              log_dir=tmp_path / "logs")
    assert table["overall"]["n"] == 1 and results[0]["object_id"] == "simkit/box"
    assert len(list((tmp_path / "logs").glob("*.mcap"))) == 1           # logs the state from info


@pytest.mark.parametrize("start", KILL_STARTS)
def test_resume_after_sigkill(one_iteration, manifest, tmp_path, capsys, start):
    from curate.rl.checkpoint import load_tensors

    _, _, ref = one_iteration
    out = tmp_path / "killed"
    args = ["train-student", "--teacher", str(TEACHER),
            "--manifest", str(manifest), "--out", str(out), "--iterations", "2",
            "--episodes-per-iteration", "2", "--episodes-per-shard", "1", "--epochs", "8", "--batch-size", "8",
            "--beta-schedule", "linear:1.0:0.0", "--channels", "8", "16", "--hidden", "32",
            "--camera-width", "32", "--camera-height", "20", "--no-progress"]
    run = Killable(start, args, tmp_path)
    progress = out / "progress.json"
    deadline = time.time() + 300
    while time.time() < deadline:
        try:
            if json.loads(progress.read_text())["shards"]:
                break
        except (OSError, json.JSONDecodeError, KeyError):
            pass
        if not run.alive():
            pytest.fail(run.failure("train-student exited early"))
        time.sleep(0.1)
    run.kill()
    killed = json.loads(progress.read_text())
    assert killed["shards"] and len(killed["iterations"]) < 2
    # Without --resume the folder is refused, never overwritten (in-process: same answer as the
    # CLI, without another interpreter start-up).
    from curate.cli import main

    capsys.readouterr()
    assert main(args) == 2 and "--resume" in capsys.readouterr().err
    assert json.loads(progress.read_text()) == killed
    r = run.resume()
    assert r.returncode == 0, r.stderr[-2000:]
    done = json.loads(progress.read_text())
    keys = [(s["iteration"], s["chunk"]) for s in done["shards"]]
    assert keys == [(0, 0), (0, 1), (1, 0), (1, 1)]                       # each shard once, in order
    assert done["shards"][: len(killed["shards"])] == killed["shards"]    # finished ones kept as they were
    assert [s["episodes"] for s in done["shards"]] == [[0], [1], [0], [1]]
    assert sorted(p.name for p in (out / "data").glob("shard-*.npz")) == [f"shard-{i:03d}-{c:03d}.npz" for i, c in keys]
    rows = sum(len(_shard(out, s["file"])["t"]) for s in done["shards"])
    assert [it["iteration"] for it in done["iterations"]] == [0, 1]
    assert done["iterations"][1]["transitions"] == rows == sum(s["transitions"] for s in done["shards"])
    assert [(s["from"], s["shards_done"]) for s in done["stretches"]] == [("start", 0), ("resume", len(killed["shards"]))]
    # The resumed run's iteration 0 is byte for byte the uninterrupted run's: data and weights.
    for name in ("shard-000-000.npz", "shard-000-001.npz"):
        a, b = _shard(out, name), _shard(ref, name)
        assert all(np.array_equal(a[k], b[k]) for k in SHARD_KEYS)
    w, w_ref = (load_tensors(p / "iterations" / "student-000.safetensors") for p in (out, ref))
    assert all(torch.equal(w[k], w_ref[k]) for k in w_ref)


def test_report_pairs_the_student_with_its_teacher_and_with_the_noise_on(one_iteration, manifest, tmp_path):
    import shutil

    from curate.rl.report import policy_report

    _, _, out = one_iteration
    student = tmp_path / "tiny-student"
    shutil.copytree(out, student, ignore=shutil.ignore_patterns("data"))
    noise = {"camera_depth_noise": 0.08, "camera_depth_dropout": 0.3, "pin_noise_m": 0.002}
    doc = policy_report(student, manifest, splits=["test"], baselines=[str(TEACHER), "passive"],
                        episodes_per_object=1, workers=1, log_policy=False, progress=False, noise=noise)
    block = doc["splits"]["test"]
    assert list(block["rows"]) == ["tiny-student", "pin4x4-sac", "passive"]
    assert set(block["paired_vs"]) == {"pin4x4-sac", "passive"}
    nb = block["noise"]
    assert nb["settings"] == dict(sorted(noise.items())) and nb["row"]["n"] == 1
    # Paired episode by episode: every pairing covers the episode.
    assert set(nb["paired_vs"]) == {"tiny-student", "pin4x4-sac", "passive"}
    for c in nb["paired_vs"].values():
        assert c["wins"] + c["losses"] + c["ties"] == 1
    noisy = json.loads((student / "eval" / "test-tiny-student-noise.json").read_text())
    clean = json.loads((student / "eval" / "test-tiny-student.json").read_text())
    assert [e["seed"] for e in noisy["episodes"]] == [e["seed"] for e in clean["episodes"]]
    md = (student / "eval.md").read_text()
    assert "With the sensor noise on" in md and "tiny-student (noise off)" in md
    with pytest.raises(CurateError, match="not sensor-noise fields"):
        policy_report(student, manifest, splits=["test"], baselines=["passive"], workers=1, log_policy=False,
                      progress=False, noise={"camera_width": 64})
