"""``curate export mjcf MANIFEST --out DIR``: a manifest's objects and the grippers as MJCF.
``curate export onnx STUDENT --out FILE``: a camera student as ONNX, with its input layout."""

from __future__ import annotations

import argparse

FORMATS = ("mjcf", "onnx")


def configure_export(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    m = sub.add_parser("mjcf", help="MuJoCo MJCF: one file per object, objects.xml, scene.xml, the grippers",
                       description="Write one MJCF per object (mass, COM and full inertia from the "
                       "manifest, one mesh geom per verified hull), an objects.xml to include, a "
                       "scene.xml that stands up (floor, lights, the pin gripper, every object at "
                       "rest, the bench's MuJoCo settings), and the pin grippers (3x3, 4x4, 5x5) "
                       "and the WSG50 (docs/sim2sim.md).")
    m.add_argument("manifest", metavar="MANIFEST", help="manifest JSON built by `curate build`")
    m.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    m.add_argument("--split", default="all", help="objects to export: all (default), a split name, or tag:NAME")
    m.add_argument("--condim", type=int, default=3, choices=(3, 4, 6),
                   help="contact dimensions of the object geoms (default 3, as the bench runs)")
    o = sub.add_parser("onnx", help="a camera student (curate train-student) as ONNX, with its input layout",
                       description="Write the student's network and action mapping as one ONNX graph "
                       "(inputs depth[, rgb], pins, stage, step; outputs raw, action; a dynamic batch "
                       "axis) and FILE.json beside it with the input layout, units and camera "
                       "(docs/student.md, ONNX). bash setup.sh installs onnx, onnxscript and onnxruntime.")
    o.add_argument("policy", metavar="STUDENT", help="a student folder, e.g. policies/NAME-student")
    o.add_argument("--out", required=True, metavar="FILE", help="the .onnx file to write (FILE.json goes beside it)")
    o.add_argument("--check", action=argparse.BooleanOptionalAction, default=True,
                   help="run random observations through the ONNX graph (onnx.reference) and the torch "
                   "network and fail on a difference over 1e-4 (default: on)")


def run_export(args: argparse.Namespace) -> int:
    if args.format == "onnx":
        return run_export_onnx(args)
    from curate.export.mjcf import ContactSettings, export_manifest

    res = export_manifest(args.manifest, args.out, ContactSettings(condim=args.condim), split=args.split)
    print(f"wrote {len(res.objects)} objects, objects.xml and {len(res.grippers)} grippers to {res.out_dir}")
    print(f"wrote {res.out_dir / res.scene}: a floor, lights, the pin gripper and every object at rest")
    if res.fingers:
        print(f"wrote {len(res.fingers)} imprint finger scenes (<object>-fingers.xml: the WSG50 with the object's pair)")
    return 0


def run_export_onnx(args: argparse.Namespace) -> int:
    from curate.export.onnx import export_onnx

    res = export_onnx(args.policy, args.out, check=args.check)
    checked = "" if res.max_abs_diff is None else f" (max |onnx - torch| {res.max_abs_diff:.2g})"
    print(f"wrote {res.path}{checked} and its input layout {res.sidecar}")
    return 0
