"""``curate export onnx``: the camera student (curate.rl.student) as an ONNX model for a robot.

The graph is ``StudentNet.forward`` followed by ``StudentNet.to_action``, exported with
``torch.onnx.export(..., dynamo=True)`` (the torch.export-based exporter; it needs the ``onnx``
and ``onnxscript`` packages, core dependencies of curate). It takes the student observation's
arrays as the env gives them, batched (the normalisation is inside the graph), and gives two
outputs: ``raw`` (the network's logits) and ``action`` (the env action). Beside ``FILE.onnx``
goes ``FILE.onnx.json``, the input layout a robot needs (names, shapes, dtypes, units, the camera
it was trained with, how the outputs map onto the action); the same JSON is in the model's
``metadata_props`` under ``curate.student``. docs/student.md ("ONNX") describes both.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from curate.errors import CurateError

FORMAT = "curate-student-onnx-v1"
"""The ``format`` field of the sidecar JSON."""
METADATA_KEY = "curate.student"
"""The model's ``metadata_props`` key holding the same JSON as the sidecar."""
OUTPUTS = ("raw", "action")
"""The graph's outputs, in order."""
BATCH = "batch"
"""The name of the dynamic first axis of every input and output."""
CHECK_BATCH = 4
"""Random observations :func:`export_onnx` runs through both torch and the ONNX graph."""
CHECK_TOL = 1e-4
"""Largest difference the export check accepts between the two, in raw logit units."""


@dataclass
class OnnxExport:
    """What :func:`export_onnx` wrote."""

    path: Path
    """The ``.onnx`` file."""
    sidecar: Path
    """The JSON beside it (``path`` + ``.json``)."""
    layout: dict[str, Any]
    """The sidecar's contents."""
    max_abs_diff: float | None
    """Largest |ONNX - torch| over both outputs on :data:`CHECK_BATCH` random observations
    (onnx.reference.ReferenceEvaluator); None when the check was skipped."""


def sidecar_path(path: str | Path) -> Path:
    """``student.onnx`` -> ``student.onnx.json``."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def _resolve(student: Any) -> tuple[Any, dict[str, Any] | None, str | None, Path | None]:
    """(net, env_overrides or None, source folder or None, weights file or None) of a student
    folder, a StudentPolicy or a StudentNet."""
    from curate.rl.student import StudentNet, StudentPolicy, load_student

    if isinstance(student, StudentNet):
        return student, None, None, None
    if isinstance(student, StudentPolicy):
        src = Path(student.source) / "policy.safetensors" if student.source else None
        return student.net, dict(student.env_overrides), student.source, src
    if isinstance(student, (str, Path)):
        p = Path(student)
        if not p.is_dir():
            raise CurateError(f"{p}: not a student folder ({'a file' if p.exists() else 'no such folder'})")
        pol = load_student(p)
        return pol.net, dict(pol.env_overrides), str(p), p / "policy.safetensors"
    raise CurateError(f"export_onnx takes a student folder, a StudentPolicy or a StudentNet, not {type(student).__name__}")


def _wrapper(net: Any) -> Any:
    """The module exported: ``forward`` over exactly the inputs the student reads (no ``None``
    argument, so each is a named graph input), returning (raw, action)."""
    from torch import nn

    class WithRGB(nn.Module):
        def __init__(self, net: Any):
            super().__init__()
            self.net = net

        def forward(self, depth, rgb, pins, stage, step):
            raw = self.net(depth, rgb, pins, stage, step)
            return raw, self.net.to_action(raw)

    class DepthOnly(nn.Module):
        def __init__(self, net: Any):
            super().__init__()
            self.net = net

        def forward(self, depth, pins, stage, step):
            raw = self.net(depth, None, pins, stage, step)
            return raw, self.net.to_action(raw)

    return (WithRGB if net.arch.rgb else DepthOnly)(net).eval()


def input_names(net: Any) -> list[str]:
    """The graph's inputs, in order: ``depth``, ``rgb`` (only for an ``rgb`` student), ``pins``,
    ``stage``, ``step``."""
    from curate.rl.student import INPUTS

    return [k for k in INPUTS if k != "rgb" or net.arch.rgb]


def example_inputs(net: Any, batch: int, seed: int = 0) -> dict[str, Any]:
    """Random observations in the env's ranges and dtypes: depth in [0, max_depth_m] with some
    zeros (invalid), rgb uint8, pins in [0, travel_m], one-hot stage and step."""
    import torch

    lay = net.layout
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(batch, lay.height, lay.width, 1, generator=g) * lay.max_depth_m
    depth[torch.rand(depth.shape, generator=g) < 0.1] = 0.0
    out = {
        "depth": depth,
        "rgb": torch.randint(0, 256, (batch, lay.height, lay.width, 3), generator=g, dtype=torch.uint8),
        "pins": torch.rand(batch, lay.n_pins, generator=g) * lay.travel_m,
        "stage": torch.eye(lay.n_stages)[torch.randint(0, lay.n_stages, (batch,), generator=g)],
        "step": torch.eye(lay.max_steps)[torch.randint(0, lay.max_steps, (batch,), generator=g)],
    }
    return {k: out[k] for k in input_names(net)}


def torch_outputs(net: Any, inputs: dict[str, Any]) -> tuple[Any, Any]:
    """(raw, action) of the torch network on ``inputs`` (numpy arrays or tensors), as numpy."""
    import numpy as np
    import torch

    x = {k: torch.as_tensor(np.asarray(v)) for k, v in inputs.items()}
    with torch.no_grad():
        raw = net(x["depth"], x.get("rgb"), x["pins"], x["stage"], x["step"])
        return raw.numpy(), net.to_action(raw).numpy()


def layout_record(net: Any, env_overrides: dict[str, Any] | None, source: str | None) -> dict[str, Any]:
    """The sidecar: the graph's inputs and outputs with shapes, dtypes and units, and the
    training settings they come from."""
    from curate.rl.config import CAMERA_FIELDS
    from curate.sim.env import STAGES

    lay, arch = net.layout, net.arch
    n, h, w = lay.n_pins, lay.height, lay.width
    inputs = [{
        "name": "depth", "shape": [BATCH, h, w, 1], "dtype": "float32", "unit": "m",
        "meaning": "z-depth of the in-hand camera (distance along the optical axis), 0 = invalid "
                   "(out of range or dropped); row 0 at the top, image right the palm's +y, image "
                   "down the palm's +x",
        "in_graph": f"depth / {lay.max_depth_m} and a (depth > 0) validity channel",
    }]
    if arch.rgb:
        inputs.append({"name": "rgb", "shape": [BATCH, h, w, 3], "dtype": "uint8", "unit": "0-255",
                       "meaning": "the in-hand camera's colour image, same viewpoint as depth",
                       "in_graph": "rgb / 255"})
    inputs += [
        {"name": "pins", "shape": [BATCH, n], "dtype": "float32", "unit": "m",
         "meaning": f"pin extensions in slot order, clipped to [0, {lay.travel_m}] (the graph does not clip)",
         "in_graph": f"pins / {lay.travel_m}"},
        {"name": "stage", "shape": [BATCH, lay.n_stages], "dtype": "float32", "unit": "one-hot",
         "meaning": "stage one-hot, in the order " + ", ".join(STAGES[: lay.n_stages]), "in_graph": "none"},
        {"name": "step", "shape": [BATCH, lay.max_steps], "dtype": "float32", "unit": "one-hot",
         "meaning": f"one-hot of min(t, {lay.max_steps - 1}), t the control steps taken in the episode",
         "in_graph": "none"},
    ]
    thr = lay.chi_threshold
    outputs = [
        {"name": "raw", "shape": [BATCH, n + 2], "dtype": "float32",
         "meaning": f"StudentNet.forward: {n} pin logits, then the chi1 and chi2 logits"},
        {"name": "action", "shape": [BATCH, n + 2], "dtype": "float32",
         "meaning": "StudentNet.to_action(raw), the env action: "
                    f"[0:{n}] pin targets sigmoid(raw) * {lay.travel_m} m in slot order; "
                    f"[{n}] chi1 (start the lift) and [{n + 1}] chi2 (stop), each p = sigmoid(raw) "
                    f"mapped so that p = 0.5 lands on chi_threshold {thr}: 2 p {thr} for p <= 0.5, "
                    f"{thr} + (p - 0.5) 2 (1 - {thr}) above. The env fires a chi when its value is "
                    f"above {thr}, i.e. when its raw logit is above 0"},
    ]
    rec: dict[str, Any] = {
        "format": FORMAT,
        "inputs": inputs,
        "outputs": outputs,
        "action": {"pins": [0, n], "chi1": n, "chi2": n + 1, "pin_unit": "m", "travel_m": lay.travel_m,
                   "chi_threshold": thr, "fires": f"action[chi] > {thr}"},
        "layout": dataclasses.asdict(lay),
        "architecture": dataclasses.asdict(arch),
        "source": source,
        "camera": None,
        "env_overrides": env_overrides,
    }
    mode = (env_overrides or {}).get("mode")
    if mode:
        rec["action"]["mode"] = mode
        rec["action"]["mode_note"] = ("the env applies chi1 by this mode (EnvConfig.mode): chi1_0 "
                                      "forces chi1 to 0, chi1_1 forces it to 1 at step 0, gtl runs "
                                      "the lift to the top at once with the pins held")
    if env_overrides is not None:
        from curate.sim.camera import Intrinsics

        cam = {k: env_overrides[k] for k in CAMERA_FIELDS if k in env_overrides}
        if {"camera_width", "camera_height", "camera_vfov_deg"} <= cam.keys():
            k = Intrinsics.from_fov(cam["camera_width"], cam["camera_height"], cam["camera_vfov_deg"])
            cam["intrinsics"] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
                                 "distortion": "none (undistort and resize a real frame to these)"}
        rec["camera"] = cam
    return rec


def _export_program(module: Any, args: tuple[Any, ...], names: list[str]) -> Any:
    """torch.onnx.export with the dynamo exporter, one dynamic batch axis, the exporter's known
    chatter (torchvision not installed, axis renaming, a torch-internal deprecation) silenced."""
    import torch

    batch = torch.export.Dim(BATCH)
    reg = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = reg.level
    reg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*axis name.*will not be used")
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            return torch.onnx.export(module, args, dynamo=True, input_names=names,
                                     output_names=list(OUTPUTS),
                                     dynamic_shapes={k: {0: batch} for k in names}, verbose=False)
    except ImportError as e:
        raise CurateError(f"ONNX export needs the onnx and onnxscript packages, which bash setup.sh installs (pip install -e . in a venv of your own) ({e})") from e
    finally:
        reg.setLevel(level)


def check_model(model: Any, net: Any, batch: int = CHECK_BATCH, seed: int = 0) -> float:
    """Run ``batch`` random observations through the ONNX model (a file or a ModelProto; with
    onnx.reference, pure Python) and the torch network; the largest |difference| over both
    outputs."""
    import numpy as np
    from onnx.reference import ReferenceEvaluator

    inputs = {k: v.numpy() for k, v in example_inputs(net, batch, seed).items()}
    got = ReferenceEvaluator(str(model) if isinstance(model, str | Path) else model).run(None, inputs)
    want = torch_outputs(net, inputs)
    return float(max(np.max(np.abs(g - w)) for g, w in zip(got, want)))


def export_onnx(student: Any, path: str | Path, check: bool = True) -> OnnxExport:
    """Export ``student`` (a student folder, a ``StudentPolicy`` or a ``StudentNet``) to the
    ONNX file ``path``, with the layout JSON beside it (:func:`sidecar_path`). With ``check``,
    :data:`CHECK_BATCH` random observations are run through both and a difference over
    :data:`CHECK_TOL` is an error, and nothing is written."""
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch.onnx's dynamo exporter imports it)
    except ImportError as e:
        raise CurateError(f"ONNX export needs the onnx and onnxscript packages, which bash setup.sh installs (pip install -e . in a venv of your own) ({e})") from e
    import torch

    from curate.fileio import atomic_write_bytes, sha256_file

    net, overrides, source, weights = _resolve(student)
    out = Path(path)
    if out.is_dir():
        raise CurateError(f"{out}: is a folder; --out names the .onnx file")
    out.parent.mkdir(parents=True, exist_ok=True)
    names = input_names(net)
    rec = layout_record(net, overrides, source)
    rec["weights_sha256"] = sha256_file(weights) if weights is not None and weights.is_file() else None
    training = net.training
    try:
        with torch.no_grad():
            args = tuple(example_inputs(net.eval(), 2).values())
            prog = _export_program(_wrapper(net), args, names)
    finally:
        net.train(training)
    model = prog.model_proto
    rec["exporter"] = {"torch": torch.__version__, "onnx": onnx.__version__, "dynamo": True,
                       "opset": next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), None)}
    docs = {d["name"]: f"{d['shape']} {d['dtype']}, {d['unit']}: {d['meaning']}" for d in rec["inputs"]}
    docs.update({d["name"]: d["meaning"] for d in rec["outputs"]})
    for v in list(model.graph.input) + list(model.graph.output):
        v.doc_string = docs.get(v.name, "")
    model.doc_string = "curate camera student (docs/student.md, ONNX); layout in metadata_props " + METADATA_KEY
    del model.metadata_props[:]
    model.metadata_props.add(key=METADATA_KEY, value=json.dumps(rec, sort_keys=True))
    onnx.checker.check_model(model, full_check=True)
    diff = None
    if check:
        diff = check_model(model, net)
        if not diff <= CHECK_TOL:
            raise CurateError(f"{out}: not written: the ONNX graph differs from the torch network by "
                              f"{diff:.3g} (> {CHECK_TOL})")
    atomic_write_bytes(out, model.SerializeToString())
    side = dict(rec, onnx_file=out.name, onnx_sha256=sha256_file(out), check_max_abs_diff=diff)
    side_path = sidecar_path(out)
    atomic_write_bytes(side_path, (json.dumps(side, indent=2, sort_keys=True) + "\n").encode())
    return OnnxExport(path=out, sidecar=side_path, layout=side, max_abs_diff=diff)
