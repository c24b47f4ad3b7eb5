"""``curate export onnx``: the camera student as ONNX (curate.export.onnx; docs/student.md, ONNX).

The students are untrained and tiny (32 x 20 images, as tests/test_student.py's), saved with
``save_student`` as ``curate train-student`` saves them; the ONNX graph runs under
``onnx.reference.ReferenceEvaluator`` (pure Python, no onnxruntime)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from curate.errors import CurateError
from curate.rl.config import StudentConfig

REPO = Path(__file__).resolve().parent.parent
CAMERA = {"camera_width": 32, "camera_height": 20}
ARCH = {"channels": [8, 16], "hidden": 32}
TOL = 1e-5
torch.set_num_threads(1)


def _student_folder(folder: Path, rgb: bool = False, seed: int = 0) -> Path:
    """A student folder as ``curate train-student`` writes it (config.json + policy.safetensors),
    with freshly initialised weights."""
    from curate.rl.student import StudentLayout, env_overrides, new_student, save_student
    from curate.sim.env import EnvConfig

    env = EnvConfig(observation="student", **CAMERA)
    net = new_student(StudentLayout.from_env_config(env), StudentConfig(**ARCH, rgb=rgb), seed)
    save_student(folder, net, {"env_overrides": env_overrides(env)})
    return folder


def _compare(model_path: Path, net, batch: int, seed: int) -> float:
    """Largest |ONNX - torch| over raw and action on ``batch`` random observations."""
    from onnx.reference import ReferenceEvaluator

    from curate.export.onnx import example_inputs, torch_outputs

    feeds = {k: v.numpy() for k, v in example_inputs(net, batch, seed).items()}
    got = ReferenceEvaluator(str(model_path)).run(None, feeds)
    want = torch_outputs(net, feeds)
    assert [g.shape for g in got] == [w.shape for w in want] == [(batch, 34)] * 2
    return float(max(np.max(np.abs(g - w)) for g, w in zip(got, want)))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A depth-only student folder exported through the command line."""
    from curate.cli import main

    root = tmp_path_factory.mktemp("onnx")
    folder = _student_folder(root / "tiny-student")
    out = root / "out" / "student.onnx"
    assert main(["export", "onnx", str(folder), "--out", str(out)]) == 0
    return folder, out


# onnx is imported by the tests that use it, not at collection: the xdist worker that runs
# no test of this file never loads it.
def test_exported_graph_matches_the_torch_student(exported, capsys):
    import onnx
    from onnx.reference import ReferenceEvaluator

    from curate.export.onnx import METADATA_KEY, sidecar_path
    from curate.rl.student import load_student

    folder, out = exported
    model = onnx.load(str(out))
    onnx.checker.check_model(model, full_check=True)
    dims = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
            for v in list(model.graph.input) + list(model.graph.output)}
    assert dims == {"depth": ["batch", 20, 32, 1], "pins": ["batch", 32], "stage": ["batch", 3],
                    "step": ["batch", 11], "raw": ["batch", 34], "action": ["batch", 34]}
    assert [v.name for v in model.graph.input] == ["depth", "pins", "stage", "step"]    # no rgb input
    assert all(v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for v in model.graph.input)

    pol = load_student(folder)
    diffs = [_compare(out, pol.net, batch, seed) for batch, seed in ((1, 1), (5, 2), (16, 3))]
    print(f"max |onnx - torch| per batch (1, 5, 16): {diffs}")
    assert max(diffs) < TOL

    # The `action` output is what StudentPolicy.act sends to the env (an observation as the env
    # gives it, unbatched, rgb included though this student does not read it).
    from curate.export.onnx import example_inputs

    obs = {k: v[0].numpy() for k, v in example_inputs(pol.net, 1, 4).items()}
    obs["rgb"] = np.zeros((20, 32, 3), np.uint8)
    _, action = ReferenceEvaluator(str(out)).run(None, {k: obs[k][None] for k in ("depth", "pins", "stage", "step")})
    assert np.abs(action[0] - pol.act(obs)).max() < TOL

    side = json.loads(sidecar_path(out).read_text())
    assert side["format"] == "curate-student-onnx-v1" and side["exporter"]["dynamo"] is True
    assert side["source"] == str(folder) and side["onnx_file"] == "student.onnx"
    assert side["check_max_abs_diff"] < 1e-4
    assert [i["name"] for i in side["inputs"]] == ["depth", "pins", "stage", "step"]
    assert side["inputs"][0]["unit"] == "m" and "/ 0.5" in side["inputs"][0]["in_graph"]
    assert side["camera"]["camera_width"] == 32 and side["camera"]["camera_max_depth_m"] == 0.5
    assert side["action"] == {"pins": [0, 32], "chi1": 32, "chi2": 33, "pin_unit": "m", "travel_m": 0.055,
                              "chi_threshold": 0.5, "fires": "action[chi] > 0.5"}
    from curate.fileio import sha256_file

    assert side["weights_sha256"] == sha256_file(folder / "policy.safetensors")
    assert side["onnx_sha256"] == sha256_file(out)
    meta = json.loads({p.key: p.value for p in model.metadata_props}[METADATA_KEY])
    assert meta == {k: v for k, v in side.items() if k not in ("onnx_file", "onnx_sha256", "check_max_abs_diff")}


def test_an_rgb_student_takes_the_colour_image_as_uint8(tmp_path):
    import onnx

    from curate.export.onnx import export_onnx
    from curate.rl.student import load_student

    pol = load_student(_student_folder(tmp_path / "rgb-student", rgb=True, seed=1))
    res = export_onnx(pol, tmp_path / "rgb.onnx")
    model = onnx.load(str(res.path))
    onnx.checker.check_model(model, full_check=True)
    types = {v.name: v.type.tensor_type.elem_type for v in model.graph.input}
    assert list(types) == ["depth", "rgb", "pins", "stage", "step"]
    assert types["rgb"] == onnx.TensorProto.UINT8 and types["depth"] == onnx.TensorProto.FLOAT
    diff = _compare(res.path, pol.net, 6, 5)
    print(f"rgb student: max |onnx - torch| {diff}")
    assert diff < TOL and res.max_abs_diff < TOL
    assert res.layout["inputs"][1]["in_graph"] == "rgb / 255"


def test_a_folder_that_is_not_a_student_is_refused_by_name(tmp_path, capsys):
    from curate.cli import main
    from curate.export.onnx import export_onnx

    missing = tmp_path / "no-such-student"
    with pytest.raises(CurateError, match=str(missing)):
        export_onnx(missing, tmp_path / "x.onnx")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CurateError, match=f"{empty}: not a student folder"):
        export_onnx(empty, tmp_path / "x.onnx")
    sac = REPO / "policies" / "pin4x4-sac"                 # a policy folder, but not a student
    assert main(["export", "onnx", str(sac), "--out", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err
    assert "curate export: error:" in err and str(sac) in err and "not a student" in err
    assert not (tmp_path / "x.onnx").exists() and not (tmp_path / "x.onnx.json").exists()


COMMITTED_STUDENTS = sorted(p.name for p in (REPO / "policies").glob("*-student") if (p / "policy.safetensors").is_file())


def _recorded_observations(student, manifest: Path, steps: int = 4) -> list[dict[str, np.ndarray]]:
    """Student observations as the env gives them, recorded along one real episode of the
    student on each object (what a robot's loop would feed the graph)."""
    import dataclasses

    from curate.sim.env import EnvConfig, PinPressionEnv

    cfg = EnvConfig(**{k: v for k, v in student.env_overrides.items()
                       if k in {f.name for f in dataclasses.fields(EnvConfig)}})
    env = PinPressionEnv(manifest, split="all", config=cfg)
    out = []
    try:
        for oid in env.object_ids:
            obs, _ = env.reset(seed=5, options={"object": oid})
            student.reset(0)
            for _ in range(steps):
                out.append({k: np.array(v) for k, v in obs.items()})
                obs, _, done, _, _ = env.step(student.act(obs))
                if done:
                    break
    finally:
        env.close()
    return out


@pytest.mark.parametrize("name", COMMITTED_STUDENTS)
def test_committed_students_run_in_onnxruntime(name, tmp_path, monkeypatch):
    """Each committed student, exported as a user would, gives torch's actions in onnxruntime
    on recorded observations, within 1e-5."""
    import onnxruntime as ort
    import simkit

    from curate.export.onnx import export_onnx
    from curate.rl.student import load_student

    folder = REPO / "policies" / name
    out = tmp_path / f"{name}.onnx"
    export_onnx(folder, out)
    student = load_student(folder)
    monkeypatch.setenv("CURATE_CACHE_DIR", str(tmp_path / "cache"))
    recorded = _recorded_observations(student, simkit.primitive_manifest(tmp_path / "objects"))
    assert len(recorded) >= 4
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    assert names == [n for n in ("depth", "rgb", "pins", "stage", "step") if n in names]
    worst = 0.0
    for obs in recorded:
        _, action = session.run(None, {k: obs[k][None] for k in names})
        worst = max(worst, float(np.abs(action[0] - student.act(obs)).max()))
    assert worst < TOL, f"{name}: onnxruntime differs from torch by {worst:.2e}"
