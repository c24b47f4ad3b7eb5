"""``curate expert`` (curate.rl.expert.table) and ``curate expert-validate``
(curate.rl.expert.paired): a policy on the episodes of an expert table, paired with the
table's passive episode and its per-episode oracle on each.

    curate expert-validate --policy P --table DIR [--out FILE] [--workers N]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from curate.rl.expert.table import configure_expert
from curate.rl.expert.table import run_expert_cli as run_expert

__all__ = ["configure_expert", "configure_expert_validate", "run_expert", "run_expert_validate"]


def configure_expert_validate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, help="a policy name or folder, as curate eval --policy takes")
    p.add_argument("--table", required=True, help="the folder of a curate expert table (its episodes are run)")
    p.add_argument("--out", default="", help="write the report here as JSON")
    p.add_argument("--workers", type=int, default=2, help="simulator processes")


def run_expert_validate(args: argparse.Namespace) -> int:
    from curate.policies import get_policy
    from curate.rl.checkpoint import write_json
    from curate.rl.expert.paired import summary_line, validate_policy

    v = validate_policy(args.policy, Path(args.table), max(1, args.workers), get_policy)
    if args.out:
        write_json(Path(args.out), v)
    print(summary_line(v))
    return 0
