"""``curate export mjcf MANIFEST --out DIR``: a manifest's objects and the grippers as MJCF."""

from __future__ import annotations

import argparse

FORMATS = ("mjcf",)


def configure_export(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    m = sub.add_parser("mjcf", help="MuJoCo MJCF: one file per object, objects.xml, the grippers",
                       description="Write one MJCF per object (mass, COM and full inertia from the "
                       "manifest, one mesh geom per verified hull), an objects.xml to include, and "
                       "the pin grippers (3x3, 4x4, 5x5) and the WSG50 (docs/sim2sim.md).")
    m.add_argument("manifest", metavar="MANIFEST", help="manifest JSON built by `curate build`")
    m.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    m.add_argument("--split", default="all", help="objects to export: all (default), a split name, or tag:NAME")
    m.add_argument("--condim", type=int, default=3, choices=(3, 4, 6),
                   help="contact dimensions of the object geoms (default 3, as the bench runs)")


def run_export(args: argparse.Namespace) -> int:
    from curate.export.mjcf import ContactSettings, export_manifest

    res = export_manifest(args.manifest, args.out, ContactSettings(condim=args.condim), split=args.split)
    print(f"wrote {len(res.objects)} objects, objects.xml and {len(res.grippers)} grippers to {res.out_dir}")
    return 0
