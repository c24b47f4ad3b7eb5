"""``curate expert`` (curate.rl.expert.table)."""

from __future__ import annotations

from curate.rl.expert.table import configure_expert
from curate.rl.expert.table import run_expert_cli as run_expert

__all__ = ["configure_expert", "run_expert"]
