"""The README's test command on fresh clones of two commits, timed back to back in one run.

    python bench/test_command.py --before d878710 [--after HEAD] [--rounds 1]

Each round clones both commits (after first, then before) next to this checkout, so that the
tests find ``../shared``, and times ``bash setup.sh --dev`` and ``.venv/bin/python -m pytest
-q`` in each. It prints both totals and their ratio. The machine's speed drifts by a quarter
within an hour, so only a ratio measured in one run means anything; a lone total does not.
The clones are removed afterwards unless ``--keep`` is given.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


@dataclass
class Timing:
    """One fresh clone's run of the test command."""

    commit: str
    """The commit checked out."""
    setup_s: float
    """Wall seconds of ``bash setup.sh --dev``."""
    pytest_s: float
    """Wall seconds of ``pytest -q``."""
    setup_rc: int
    """Exit status of the set-up."""
    pytest_rc: int
    """Exit status of pytest."""
    summary: str
    """pytest's last line (passed, failed, skipped)."""

    @property
    def total_s(self) -> float:
        return self.setup_s + self.pytest_s


def _timed(cmd: list[str], cwd: Path, log: Path) -> tuple[int, float]:
    t0 = time.monotonic()
    with log.open("w") as fh:
        rc = subprocess.run(cmd, cwd=cwd, stdout=fh, stderr=subprocess.STDOUT).returncode
    return rc, time.monotonic() - t0


def run_once(commit: str, where: Path, keep: bool) -> Timing:
    """Clone this repository's ``commit`` into ``where`` and time the README's test command."""
    if where.exists():
        shutil.rmtree(where)
    subprocess.run(["git", "clone", "-q", str(REPO), str(where)], check=True)
    subprocess.run(["git", "checkout", "-q", commit], cwd=where, check=True)
    logs = where.parent / f"{where.name}-logs"
    logs.mkdir(exist_ok=True)
    try:
        src, setup_s = _timed(["bash", "setup.sh", "--dev"], where, logs / "setup.log")
        prc, pytest_s = (_timed([str(where / ".venv/bin/python"), "-m", "pytest", "-q"], where, logs / "pytest.log")
                         if src == 0 else (-1, 0.0))
        lines = (logs / "pytest.log").read_text().splitlines() if prc != -1 else ["(not run)"]
        return Timing(commit, setup_s, pytest_s, src, prc, lines[-1] if lines else "")
    finally:
        if not keep:
            shutil.rmtree(where, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="the commit to compare against")
    ap.add_argument("--after", default="HEAD", help="the commit measured (default HEAD)")
    ap.add_argument("--rounds", type=int, default=1, help="pairs to run (default 1)")
    ap.add_argument("--keep", action="store_true", help="keep the clones and their logs")
    args = ap.parse_args()
    rev = {c: subprocess.run(["git", "rev-parse", "--short", c], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout.strip() for c in (args.before, args.after)}
    rows: list[Timing] = []
    for k in range(args.rounds):
        for role in ("after", "before"):
            commit = rev[getattr(args, role)]
            t = run_once(commit, REPO.parent / f"bench-test-command-{role}-{k}", args.keep)
            rows.append(t)
            print(f"round {k} {role:6s} {commit}: setup {t.setup_s:6.1f} s (rc {t.setup_rc}) + pytest "
                  f"{t.pytest_s:6.1f} s (rc {t.pytest_rc}) = {t.total_s:6.1f} s | {t.summary}", flush=True)
    for k in range(args.rounds):
        after, before = rows[2 * k], rows[2 * k + 1]
        print(f"round {k}: after / before = {after.total_s:.1f} / {before.total_s:.1f} s = "
              f"{after.total_s / before.total_s:.3f} (pytest {after.pytest_s / max(before.pytest_s, 1e-9):.3f}, "
              f"setup {after.setup_s / max(before.setup_s, 1e-9):.3f})")


if __name__ == "__main__":
    main()
