"""The expert's candidate space: names -> policies, and the per-pin pattern search.

A candidate list on the command line is a list of specs:

- ``library``: passive and every ``scripted:NAME`` of ``curate.evaluation.scripted.LIBRARY``;
- ``scripted``: passive and today's 11 strategies only;
- ``passive``, ``scripted:NAME``, or a policy folder (``policies/pin4x4-embedded-demos``, the
  #16 actor) as one candidate each;
- ``search:N``: N per-pin patterns per (object, yaw), run only where no other candidate held:
  N // 2 seeded random patterns, then cross-entropy rounds of N // 8 around the best so far
  (:func:`search_patterns`). Each is stored as its 32 press values.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from curate.errors import CurateError

N_PINS = 32
MAX_PRESS_M = 0.035
"""The search's press range past the ray distance: 0 to 3.5 cm."""


@dataclass(frozen=True)
class SearchSpec:
    """``search:N``: the per-pin search's budget per (object, yaw)."""

    episodes: int
    """Patterns tried per (object, yaw) at most."""

    @property
    def random(self) -> int:
        return max(1, self.episodes // 2)

    @property
    def batch(self) -> int:
        return max(1, self.episodes // 8)


def expand(specs: list[str]) -> tuple[list[str], SearchSpec | None]:
    """Candidate names (in run order, unique) and the search spec, if any."""
    from curate.evaluation.scripted import LIBRARY, STRATEGIES

    names: list[str] = []
    search: SearchSpec | None = None
    for spec in specs:
        if spec == "library":
            names += ["passive", *(f"scripted:{n}" for n in LIBRARY)]
        elif spec == "scripted":
            names += ["passive", *(f"scripted:{n}" for n in STRATEGIES)]
        elif spec.startswith("search:"):
            try:
                search = SearchSpec(int(spec.split(":", 1)[1]))
            except ValueError:
                raise CurateError(f"{spec!r}: the search budget must be an integer (search:64)") from None
            if search.episodes < 1:
                raise CurateError(f"{spec!r}: the search budget must be at least 1")
        else:
            names.append(spec)
    out = list(dict.fromkeys(names))
    for n in out:
        make_policy(n)  # fail on a bad name before any episode runs
    return out, search


def make_policy(name: str) -> Any:
    """The policy of one named candidate."""
    from pathlib import Path

    from curate.evaluation.baselines import get_baseline
    from curate.evaluation.scripted import LIBRARY, ScriptedPolicy

    base = get_baseline(name)
    if base is not None:
        if base.gripper != "pin":
            raise CurateError(f"candidate {name!r}: the expert searches pin grasps; {name} is a {base.gripper} baseline")
        return base
    if name.startswith("scripted:"):
        if name[9:] not in LIBRARY:
            raise CurateError(f"unknown scripted strategy {name[9:]!r} (docs/expert.md lists them)")
        return ScriptedPolicy(name[9:])
    if Path(name).is_dir():
        from curate.rl.policy import load_policy

        return load_policy(name)
    raise CurateError(f"unknown candidate {name!r}: library, scripted, passive, scripted:NAME, search:N "
                      "or a policy folder")


def family(name: str) -> str:
    """The family a candidate belongs to, for the summary's winner counts."""
    if name == "passive" or name.startswith("pattern:"):
        return "passive" if name == "passive" else "search"
    if name.startswith("scripted:"):
        s = name[9:]
        if "-air" in s:
            return "grasp-while-lift"
        if s.startswith("rows-") or s.startswith("bottom"):
            return "rows"
        if s.startswith("press"):
            return "press"
        if s.startswith("a") and "-b" in s:
            return "unequal"
        return "all"
    return "policy"


def best_first(rows: list[dict[str, Any]]) -> list[str]:
    """Candidates of one unit's rows, best first: held, then higher Q1, then shorter T."""
    return [r["candidate"] for r in sorted(rows, key=lambda r: (not r["success"], -r["Q1"], r["T"], r["candidate"]))]


def pattern_policy(press: np.ndarray, steps: int, name: str) -> Any:
    from curate.evaluation.scripted import PatternPolicy, PinPattern

    return PatternPolicy(PinPattern(name, tuple(float(v) for v in press), int(steps)))


def search_patterns(rng: np.random.Generator, spec: SearchSpec,
                    evaluate: Callable[[np.ndarray, int], tuple[bool, float]]) -> Iterator[tuple[np.ndarray, int, bool, float]]:
    """Random sampling, then the cross-entropy method, over per-pin patterns.

    ``evaluate(press, ground_steps) -> (success, score)`` runs one episode. A pattern is 32
    press values (negative: that pin stays off). The first ``spec.random`` patterns draw an
    off share uniform in [0, 0.5], then each pin off with it, else a press uniform in
    [0, 3.5 cm]. Then rounds of ``spec.batch`` sample around the elite (the best quarter so
    far by score): each pin off with the elite's off frequency (kept in [0.05, 0.95]), its
    press from a Gaussian on the elite's mean and spread (at least 2 mm), ground steps from the
    elite's. The search stops at the first success. Yields (press, ground_steps, success, score)
    per episode."""
    from curate.evaluation.scripted import draw_pattern

    tried: list[tuple[float, np.ndarray, int]] = []
    for i in range(spec.episodes):
        if i < spec.random or len(tried) < 4:
            press, steps = draw_pattern(rng, N_PINS, 0.5, MAX_PRESS_M)
        else:
            elite = sorted(tried, key=lambda t: -t[0])[: max(2, len(tried) // 4)]
            ps = np.stack([e[1] for e in elite])
            off = np.clip((ps < 0).mean(axis=0), 0.05, 0.95)
            on = np.where(ps >= 0, ps, np.nan)
            with warnings.catch_warnings():
                # a pin that is off in every elite pattern has no press to average
                warnings.simplefilter("ignore", RuntimeWarning)
                mu = np.nan_to_num(np.nanmean(on, axis=0), nan=MAX_PRESS_M / 2)
                sd = np.maximum(np.nan_to_num(np.nanstd(on, axis=0), nan=0.01), 0.002)
            press = np.where(rng.random(N_PINS) < off, -1.0, np.clip(rng.normal(mu, sd), 0.0, MAX_PRESS_M))
            steps = int(rng.choice([e[2] for e in elite]))
        press = press.round(5)
        ok, score = evaluate(press, steps)
        tried.append((score, press, steps))
        yield press, steps, ok, score
        if ok:
            return
