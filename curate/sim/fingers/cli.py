"""``curate fingers imprint MANIFEST --split S [--yaw-deg Y] [--clearance-mm C] [--workers N]``:
task-specific imprint fingers for the WSG50, per object (docs/fingers.md)."""

from __future__ import annotations

import argparse
import sys
import time


def configure_fingers(p: argparse.ArgumentParser) -> None:
    from curate.cliutil import add_dataclass_args
    from curate.sim.fingers.imprint import FingerConfig

    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    m = sub.add_parser(
        "imprint", help="imprint fingers per object: the object, grown by a clearance, cut out of the WSG50's jaw blocks",
        description="For every object of a split: the WSG50's 30 x 73 x 23 mm jaw blocks close on the object "
        "at its bench start pose, the object grown by the clearance (and swept along the closing axis) is cut "
        "out of them with manifold3d, each finger is decomposed with CoACD, and the pair (two fingers and a "
        "URDF) is stored in the manifest's store. A pair already stored is read back, not recomputed. "
        "`curate eval --policy imprint` then runs them (docs/fingers.md).")
    m.add_argument("manifest", metavar="MANIFEST", help="manifest JSON built by `curate build`")
    m.add_argument("--split", required=True, help="train, test, tag:NAME, all, or any split name in the manifest")
    add_dataclass_args(m, FingerConfig)
    m.add_argument("--workers", type=int, default=1, help="worker processes (default: 1)")


def run_fingers(args: argparse.Namespace) -> int:
    from curate.cliutil import dataclass_from_args
    from curate.sim.fingers.build import imprint_split
    from curate.sim.fingers.imprint import FingerConfig

    cfg = dataclass_from_args(FingerConfig, args)
    start = time.perf_counter()

    def show(r) -> None:  # noqa: ANN001 - a PairResult
        if r.status == "ok":
            jaws = r.doc["entry"]["jaws"]
            err = max(j["collision_stats"].get("max_error_mm", 0.0) for j in jaws)
            hulls = "+".join(str(len(j["collision"])) for j in jaws)
            how = "from the store" if r.cached else f"built in {r.doc.get('seconds', 0.0):.1f} s"
            print(f"ok        {r.object_id}: {how}, hulls {hulls}, CoACD error <= {err:.2f} mm")
        else:
            print(f"rejected  {r.object_id}: {r.reason}")

    results = imprint_split(args.manifest, args.split, cfg, workers=args.workers, on_result=show)
    ok = [r for r in results if r.status == "ok"]
    rejected = [r for r in results if r.status != "ok"]
    cached = sum(r.cached for r in ok)
    print(f"{len(ok)} pairs built ({cached} from the store), {len(rejected)} rejected, {cfg.label()}, "
          f"in {time.perf_counter() - start:.1f} s")
    if rejected:
        for r in rejected:
            print(f"  rejected {r.object_id}: {r.reason}", file=sys.stderr)
    return 0
