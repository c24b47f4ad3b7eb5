"""Scripted pin strategies, used to warm-start the trainer (a documented deviation from the
paper, after IBS-Grasping's expert actions) and as reference points in the model card.

Each strategy reads the observation alone (stage and step one-hots, pin distances and
extensions), so it is a :class:`curate.evaluation.baselines.Policy` that any env and logger can run.

- ``rows``: which pin rows extend (0 is the bottom row; None = all).
- ``press_m``: None extends the chosen pins to full travel; a value sends each pin to its ray
  distance plus ``press_m`` (a pin whose ray misses ends at full travel).
- ``ground_steps``: ground adjustments before chi1 fires (the pins need about 0.22 s of a
  0.25 s step to cross the gap, so a second step lets them press before the lift).
- ``air_steps``: 0 lifts grasp-then-lift (chi1 and chi2 together); n > 0 lifts grasp-while-
  lift and keeps re-aiming the pins at ``press_m`` (or ``air_press_m``) past the surface for n
  air steps before chi2.
- ``finger_rows``: the rows of each finger when they differ (finger +1's, finger -1's; None
  for a finger = all its rows); None = both fingers use ``rows``.

:data:`STRATEGIES` holds today's 11 strategies; :data:`LIBRARY` adds the parametrised families
that the search expert (``curate expert``, docs/expert.md) tries per object: every non-empty
subset of the 4 rows, press depths, unequal fingers, 1-3 ground steps and grasp-while-lift
variants. Every name in either runs as ``--policy scripted:NAME``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from curate.sim.env import STAGES, grid_from_observation_size, split_observation


@dataclass(frozen=True)
class Strategy:
    """One scripted grasp; see the module docstring for the fields."""

    name: str
    rows: tuple[int, ...] | None = None
    press_m: float | None = None
    ground_steps: int = 1
    air_steps: int = 0
    air_press_m: float = 0.01
    finger_rows: tuple[tuple[int, ...] | None, tuple[int, ...] | None] | None = None


STRATEGIES: dict[str, Strategy] = {s.name: s for s in (
    Strategy("all-1", ground_steps=1),          # the one-step passive baseline (passive-1step)
    Strategy("all-2", ground_steps=2),
    Strategy("all-3", ground_steps=3),
    Strategy("bottom1-2", rows=(0,), ground_steps=2),
    Strategy("bottom2-2", rows=(0, 1), ground_steps=2),
    Strategy("bottom3-2", rows=(0, 1, 2), ground_steps=2),
    Strategy("press10-2", press_m=0.010, ground_steps=2),
    Strategy("press25-2", press_m=0.025, ground_steps=2),
    Strategy("all-2-air2", ground_steps=2, air_steps=2, air_press_m=0.01),
    Strategy("all-2-air4", ground_steps=2, air_steps=4, air_press_m=0.02),
    Strategy("bottom2-2-air2", rows=(0, 1), ground_steps=2, air_steps=2, air_press_m=0.01),
)}


def _row_name(rows: tuple[int, ...]) -> str:
    return "".join(str(r) for r in rows)


def _library() -> dict[str, Strategy]:
    """The parametrised families beyond :data:`STRATEGIES` (names are stable: they key the
    expert's table)."""
    from itertools import combinations

    out: list[Strategy] = []
    known = {(s.rows, s.press_m, s.ground_steps, s.air_steps) for s in STRATEGIES.values()}
    # every non-empty subset of the 4 rows at full travel, 2 ground steps (4 of the 15 are
    # today's all-2, bottom1-2, bottom2-2 and bottom3-2)
    for k in (1, 2, 3):
        for rows in combinations(range(4), k):
            if (rows, None, 2, 0) not in known:
                out.append(Strategy(f"rows-{_row_name(rows)}-2", rows=rows, ground_steps=2))
    # press depths past the ray distance (1 and 2.5 cm are today's press10-2, press25-2)
    out += [Strategy("press05-2", press_m=0.005, ground_steps=2),
            Strategy("press40-2", press_m=0.040, ground_steps=2)]
    # ground steps
    out += [Strategy("bottom1-1", rows=(0,), ground_steps=1), Strategy("bottom1-3", rows=(0,), ground_steps=3),
            Strategy("bottom2-3", rows=(0, 1), ground_steps=3), Strategy("press10-3", press_m=0.010, ground_steps=3),
            Strategy("press25-3", press_m=0.025, ground_steps=3)]
    # unequal fingers: a = finger +1, b = finger -1
    for a, b in (((0,), None), (None, (0,)), ((0, 1), None), (None, (0, 1)), ((0,), (0, 1)), ((0, 1), (0,))):
        name = f"a{_row_name(a) if a else 'full'}-b{_row_name(b) if b else 'full'}-2"
        out.append(Strategy(name, finger_rows=(a, b), ground_steps=2))
    # grasp-while-lift: chi1 fires during the press (after ground step 1 or 2) and the pins
    # re-aim past the surface for 1-4 air steps
    for base, kw in (("all", {}), ("bottom1", {"rows": (0,)}), ("bottom2", {"rows": (0, 1)}),
                     ("press10", {"press_m": 0.010}), ("press05", {"press_m": 0.005}),
                     ("bottom3", {"rows": (0, 1, 2)}), ("press25", {"press_m": 0.025})):
        for g, air in ((1, 1), (1, 2), (1, 4), (2, 1), (2, 3)):
            name = f"{base}-{g}-air{air}"
            if base in ("bottom3", "press25", "press05") and (g, air) != (2, 1):
                continue
            out.append(Strategy(name, ground_steps=g, air_steps=air, air_press_m=0.01, **kw))
    lib = {s.name: s for s in out}
    clash = set(lib) & set(STRATEGIES)
    assert not clash, clash
    return lib


LIBRARY: dict[str, Strategy] = {**STRATEGIES, **_library()}
"""Today's strategies and the parametrised families: every ``scripted:NAME``."""


class ScriptedPolicy:
    """A :class:`Strategy` as a policy (``name`` is ``scripted:<strategy>``)."""

    gripper = "pin"

    def __init__(self, strategy: Strategy | str):
        self.strategy = LIBRARY[strategy] if isinstance(strategy, str) else strategy
        self.name = f"scripted:{self.strategy.name}"
        self._air = 0

    def reset(self, seed: int | None) -> None:
        self._air = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        s = self.strategy
        obs = np.asarray(obs, dtype=np.float32)
        grid = grid_from_observation_size(obs.shape[-1])
        parts = split_observation(obs, grid)
        n = 2 * grid * grid
        travel = 0.055
        stage = STAGES[int(np.argmax(parts["stage"]))]
        step = int(np.argmax(parts["step"]))
        slot = np.arange(n) % (grid * grid)
        row = slot // grid
        if s.finger_rows is None:
            active = np.ones(n, bool) if s.rows is None else np.isin(row, s.rows)
        else:
            # slots of finger +1 come first (curate.sim.gripper.pin_layout)
            first = np.arange(n) < grid * grid
            ra, rb = s.finger_rows
            active = np.where(first, np.ones(n, bool) if ra is None else np.isin(row, ra),
                              np.ones(n, bool) if rb is None else np.isin(row, rb))
        press = s.press_m if stage == "ground" else (s.press_m if s.press_m is not None else s.air_press_m)
        if press is None:
            pins = np.where(active, travel, 0.0)
        else:
            reach = parts["pin_extension"] + parts["pin_distance"] + press
            pins = np.where(active, np.clip(reach, 0.0, travel), 0.0)
        chi1 = chi2 = 0.0
        if stage == "ground" and step + 1 >= s.ground_steps:
            chi1 = 1.0
            chi2 = 1.0 if s.air_steps == 0 else 0.0
        elif stage == "air":
            self._air += 1
            chi2 = 1.0 if self._air >= s.air_steps else 0.0
        return np.concatenate([pins, [chi1, chi2]]).astype(np.float32)


@dataclass(frozen=True)
class PinPattern:
    """A per-pin grasp: every pin either off (retracted) or sent to its ray distance plus its
    own press depth, for ``ground_steps`` ground steps, then grasp-then-lift.

    ``press_m`` has one value per pin slot (finger +1 first, row-major from the bottom row, as
    the observation orders them); a negative value keeps that pin off.
    """

    name: str
    press_m: tuple[float, ...]
    ground_steps: int = 2


def random_patterns(n: int, seed: int = 0, n_pins: int = 32, max_off: float = 0.5,
                    max_press_m: float = 0.035) -> list[PinPattern]:
    """``n`` seeded random :class:`PinPattern`: pattern j draws an off probability uniform in
    [0, ``max_off``], then each pin is off with it, else pressed uniform in [0, ``max_press_m``]
    past its ray distance; 2 or 3 ground steps. Pattern j depends only on (seed, j)."""
    from curate.seeding import derive_seed

    out = []
    for j in range(n):
        rng = np.random.default_rng(derive_seed(seed, "pin-pattern", str(j)))
        press, steps = draw_pattern(rng, n_pins, max_off, max_press_m)
        out.append(PinPattern(f"random-{seed}-{j:02d}", tuple(press.round(5).tolist()), steps))
    return out


def draw_pattern(rng: np.random.Generator, n_pins: int = 32, max_off: float = 0.5,
                 max_press_m: float = 0.035) -> tuple[np.ndarray, int]:
    """One random per-pin pattern: an off share uniform in [0, ``max_off``], each pin off with
    it (press -1), else pressed uniform in [0, ``max_press_m``]; 2 or 3 ground steps.

    Returns: press (n_pins,) float64 and the ground steps."""
    q = rng.uniform(0.0, max_off)
    off = rng.random(n_pins) < q
    press = rng.uniform(0.0, max_press_m, n_pins)
    return np.where(off, -1.0, press), int(rng.integers(2, 4))


class PatternPolicy:
    """A :class:`PinPattern` as a policy (``name`` is ``pattern:<pattern>``)."""

    gripper = "pin"

    def __init__(self, pattern: PinPattern):
        self.pattern = pattern
        self.name = f"pattern:{pattern.name}"

    def reset(self, seed: int | None) -> None:
        """Deterministic: nothing to seed."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        grid = grid_from_observation_size(obs.shape[-1])
        parts = split_observation(obs, grid)
        press = np.asarray(self.pattern.press_m, dtype=np.float64)
        if press.shape != (2 * grid * grid,):
            raise ValueError(f"{self.name}: {press.size} press values for {2 * grid * grid} pins")
        reach = parts["pin_extension"] + parts["pin_distance"] + np.maximum(press, 0.0)
        pins = np.where(press >= 0, np.clip(reach, 0.0, 0.055), 0.0)
        step = int(np.argmax(parts["step"]))
        chi = 1.0 if step + 1 >= self.pattern.ground_steps else 0.0
        return np.concatenate([pins, [chi, chi]]).astype(np.float32)
