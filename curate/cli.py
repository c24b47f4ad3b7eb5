"""The ``curate`` command.

Each subcommand lives in the module that does its work: the module defines
``configure_<name>(parser)`` to add its arguments and ``run_<name>(args) -> int`` to run it
(dashes in the name become underscores: ``train-encoder`` -> ``configure_train_encoder``).
Those modules keep heavy imports (torch, pybullet, open3d) inside functions, so ``curate --help``
stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from curate import __version__
from curate.errors import CurateError

# name -> (module, one-line help). Order is the order of ``curate --help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "build": ("curate.build.recipe", "build a manifest from a recipe (default: manifests/default.toml)"),
    "verify": ("curate.manifest", "re-hash every file of a manifest and load every URDF"),
    "info": ("curate.manifest", "summarise a manifest: counts, rejections, descriptor ranges"),
    "sources": ("curate.sources.cli", "list the dataset ingestors with their licences and units"),
    "scan": ("curate.sources.cli", "show what a source would ingest, without building"),
    "gallery": ("curate.sets.gallery", "write a static HTML gallery of a manifest"),
    "diff": ("curate.sets.diff", "compare two manifests; exit 1 when they differ"),
    "fingers": ("curate.sim.fingers.cli", "task-specific fingers: imprint MANIFEST --split S builds each object's imprint pair for the WSG50 (docs/fingers.md)"),
    "eval": ("curate.evaluation.cli", "run a policy over a manifest split and print the paper's table"),
    "export": ("curate.export.cli", "export for other tools: mjcf MANIFEST --out DIR (MuJoCo), onnx STUDENT --out FILE (the camera student)"),
    "compare": ("curate.evaluation.compare", "pair two eval tables episode by episode: wins, McNemar p, S difference"),
    "train": ("curate.rl.cli", "train a pin-pression policy with SAC on a manifest's train split (the paper's curriculum)"),
    "train-student": ("curate.rl.cli", "distil a trained policy into the camera student with DAgger (depth image + pins)"),
    "expert": ("curate.rl.expert.cli", "run candidate grasps on every (object, yaw) of a split into a Parquet table (docs/expert.md)"),
    "train-chooser": ("curate.rl.expert.chooser", "fit the chooser (P(hold) per candidate from the first observation) on expert tables, and validate it (docs/expert.md)"),
    "expert-validate": ("curate.rl.expert.cli", "run a policy on an expert table's episodes, paired with its passive and its oracle (docs/expert.md)"),
    "logs": ("curate.episodes.cli", "inspect, score, replay, analyse and recover MCAP episode logs"),
    "train-encoder": ("curate.rl.encoders.cli", "train the DGCNN object encoder once on a manifest's train split"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="curate",
        description="Simulation-ready grasping object sets and a pin-pression gripper bench.",
    )
    parser.add_argument("--version", action="version", version=f"curate {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (modname, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            # A command whose module is not installed is left out; a broken import inside an
            # existing module is a bug and propagates.
            if e.name != modname:
                raise
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        attr = name.replace("-", "_")
        getattr(mod, f"configure_{attr}")(p)
        p.set_defaults(_run=getattr(mod, f"run_{attr}"))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except CurateError as e:
        print(f"curate {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"curate {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
