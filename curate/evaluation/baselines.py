"""Baseline policies of the paper: ``wsg50``, ``passive`` and ``random``, plus ``wsg50-f2f``
(the WSG50 as Fit2Form configures it), the first, one-step versions ``passive-1step`` and
``wsg50-1step``, and ``imprint`` / ``imprint-f2f``: the WSG50 with each object's imprint
fingers (docs/fingers.md) at the bench's 8 N and at Fit2Form's 1 N with its finger frictions.

A policy maps a flat observation to an action (see docs/observation.md). Baselines need no
training; they read the pin count from the observation's length, so they work for every grid.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from curate.errors import CurateError

TRAVEL_M = 0.055


@runtime_checkable
class Policy(Protocol):
    """What ``curate eval`` runs."""

    name: str
    """Name shown in the tables."""
    gripper: str
    """The env gripper it needs: ``"pin"`` or ``"wsg50"``."""

    def reset(self, seed: int | None) -> None:
        """Start a new episode (seeds any randomness)."""
        ...

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs: (obs_size,) float32 -> action (n_pins + 2,) float32."""
        ...


def _grid(obs: np.ndarray) -> int:
    """Pins per finger side of the gripper a flat observation comes from."""
    from curate.sim.env import grid_from_observation_size

    return grid_from_observation_size(int(np.asarray(obs).shape[-1]))


def _n_pins(obs: np.ndarray) -> int:
    return 2 * _grid(obs) ** 2


def _extensions(obs: np.ndarray, grid: int) -> np.ndarray:
    """Pin (or jaw slot) extensions of a flat observation, metres: ``(n_pins,)``."""
    from curate.sim.env import split_observation

    return np.asarray(split_observation(np.asarray(obs), grid)["pin_extension"], np.float64)


SETTLE_TOL_M = 0.001
"""A squeeze has settled when no pin or jaw moved more than this over one 0.25 s step."""
MAX_PRESS_STEPS = 8
"""Ground steps a settling squeeze presses at most before it lifts anyway."""


class SqueezeThenLift:
    """Close fully (pins or jaws to full travel), press, then lift with everything held (GtL).

    The drives are force limited, so "full travel" means: move until the object stops them,
    then press with the grasp force. With ``press_steps=None`` the squeeze presses until it
    has settled: the lift is asked for (chi1) at the first step whose observation shows no
    pin or jaw moved more than ``settle_tol_m`` since the previous one, so it starts after
    that step's further 0.25 s of pressing; ``max_press_steps`` caps the wait. With a number,
    chi1 is raised at that step, i.e. the gripper presses ``press_steps`` ground steps.
    ``press_steps=1`` is the first version of these baselines (``passive-1step``), whose lift
    began when the pins had barely arrived (docs/physics.md, "Baseline timing").

    ``env_overrides`` are env settings the baseline stands for (``wsg50-f2f``: Fit2Form's jaw
    force and finger frictions); ``curate eval`` applies them to fields left at their defaults.
    """

    def __init__(self, name: str, gripper: str, press_steps: int | None = None,
                 settle_tol_m: float = SETTLE_TOL_M, max_press_steps: int = MAX_PRESS_STEPS,
                 env_overrides: dict[str, Any] | None = None):
        if press_steps is not None and press_steps < 1:
            raise CurateError(f"{name}: press_steps must be at least 1, not {press_steps}")
        self.name = name
        self.gripper = gripper
        self.press_steps = press_steps
        self.settle_tol_m = float(settle_tol_m)
        self.max_press_steps = int(max_press_steps)
        self.env_overrides = dict(env_overrides or {})
        self._prev: np.ndarray | None = None
        self._step = 0

    def reset(self, seed: int | None) -> None:
        """Deterministic: nothing to seed; forget the last episode's extensions."""
        self._prev = None
        self._step = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        grid = _grid(obs)
        n = 2 * grid * grid
        k = self._step
        self._step += 1
        if self.press_steps is not None:
            lift = k + 1 >= self.press_steps
        else:
            ext = _extensions(obs, grid)
            # Step 0 sees the retracted pins, so the earliest test compares steps 1 and 2.
            settled = (self._prev is not None and k >= 2
                       and float(np.abs(ext - self._prev).max()) <= self.settle_tol_m)
            self._prev = ext
            lift = settled or k + 1 >= self.max_press_steps
        chi = 1.0 if lift else 0.0
        return np.concatenate([np.full(n, TRAVEL_M), [chi, chi]]).astype(np.float32)


F2F_OVERRIDES: dict[str, Any] = {
    "force_mode": "total", "force_n": 1.0, "pin_lateral_friction": 1.0,
    "pin_rolling_friction": 1.0, "pin_spinning_friction": 1.0,
}
"""Fit2Form's WSG50: ``max_grasp_force`` 1.0 N per jaw; lateral, rolling and spinning friction 1
on the fingers (docs/physics.md, "The WSG50 as Fit2Form runs it")."""

IMPRINT_OVERRIDES: dict[str, Any] = {"fingers": "imprint"}
"""The ``imprint`` rows: the WSG50 with each object's imprint fingers from the store in place of
its flat pads (``curate fingers imprint``, docs/fingers.md); ``imprint-f2f`` adds
:data:`F2F_OVERRIDES`."""


class RandomPolicy:
    """Uniformly random pin targets at every step of the whole episode, on the ground and in
    the air. chi1 is uniform in [0, 1] too, so the lift starts at a random step (grasp-while-
    lift where the mode allows, the pins still moving at random in the air); chi2 is never
    raised, so the episode runs all C steps."""

    name = "random"
    gripper = "pin"

    def __init__(self) -> None:
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        n = _n_pins(obs)
        pins = self._rng.uniform(0.0, TRAVEL_M, n)
        chi1 = self._rng.uniform(0.0, 1.0)
        return np.concatenate([pins, [chi1, 0.0]]).astype(np.float32)


class RandomThenLift:
    """Random pins, held, then grasp-then-lift at a set step (``random-gtl:N``).

    At the first step every pin gets a target uniform in [0, travel]; the targets stay the same
    for N ground steps, then chi1 and chi2 rise together, so the lift runs with the pins held
    where they pressed. This is the other reading of the paper's random baseline: random pin
    positions, not random motion (:class:`RandomPolicy` keeps moving the pins in the air and
    lifts at a random step). ``bench/calibrate.py`` compares the two."""

    gripper = "pin"

    def __init__(self, press_steps: int = 2):
        if press_steps < 1:
            raise CurateError(f"random-gtl: press_steps must be at least 1, not {press_steps}")
        self.press_steps = int(press_steps)
        self.name = f"random-gtl:{self.press_steps}"
        self._rng = np.random.default_rng(0)
        self._pins: np.ndarray | None = None
        self._step = 0

    def reset(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._pins = None
        self._step = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._pins is None:
            self._pins = self._rng.uniform(0.0, TRAVEL_M, _n_pins(obs))
        self._step += 1
        chi = 1.0 if self._step >= self.press_steps else 0.0
        return np.concatenate([self._pins, [chi, chi]]).astype(np.float32)


BASELINES = ("wsg50", "wsg50-f2f", "passive", "random", "passive-1step", "wsg50-1step", "imprint",
             "imprint-f2f")
"""Baseline names. ``passive-fixed:N`` / ``wsg50-fixed:N`` press N ground steps, then lift;
``random-gtl:N`` holds random pins N ground steps, then lifts."""


def get_baseline(name: str) -> Policy | None:
    """The baseline called ``name`` (:data:`BASELINES`, ``passive-fixed:N``, ...), or None.

    Names of every kind (scripted strategies, policy folders) resolve in
    :func:`curate.policies.get_policy`.
    """
    if name == "wsg50":
        return SqueezeThenLift("wsg50", "wsg50")
    if name == "wsg50-f2f":
        return SqueezeThenLift("wsg50-f2f", "wsg50", env_overrides=F2F_OVERRIDES)
    if name == "imprint":
        return SqueezeThenLift("imprint", "wsg50", env_overrides=IMPRINT_OVERRIDES)
    if name == "imprint-f2f":
        return SqueezeThenLift("imprint-f2f", "wsg50", env_overrides={**F2F_OVERRIDES, **IMPRINT_OVERRIDES})
    if name == "passive":
        return SqueezeThenLift("passive", "pin")
    if name == "random":
        return RandomPolicy()
    if name.startswith("random-gtl:"):
        try:
            k = int(name.split(":", 1)[1])
        except ValueError:
            raise CurateError(f"{name!r}: the number of press steps must be an integer") from None
        return RandomThenLift(k)
    if name in ("passive-1step", "wsg50-1step"):
        return SqueezeThenLift(name, "pin" if name.startswith("passive") else "wsg50", press_steps=1)
    for base in ("passive", "wsg50", "wsg50-f2f"):
        if name.startswith(f"{base}-fixed:"):
            try:
                k = int(name.split(":", 1)[1])
            except ValueError:
                raise CurateError(f"{name!r}: the number of press steps must be an integer") from None
            return SqueezeThenLift(name, "pin" if base == "passive" else "wsg50", press_steps=k,
                                   env_overrides=F2F_OVERRIDES if base == "wsg50-f2f" else None)
    return None
