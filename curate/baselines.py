"""Baseline policies of the paper: ``wsg50``, ``passive`` and ``random``.

A policy maps a flat observation to an action (see docs/observation.md). Baselines need no
training; they read the pin count from the observation's length, so they work for every grid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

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


def _n_pins(obs: np.ndarray) -> int:
    from curate.sim.env import grid_from_observation_size

    return 2 * grid_from_observation_size(int(np.asarray(obs).shape[-1])) ** 2


class SqueezeThenLift:
    """Close fully (pins or jaws to full travel), then lift at the end of that step.

    The drives are force limited, so "full travel" means: move until the object stops them,
    then press with the grasp force. chi1 and chi2 both fire, so the episode is one ground
    adjustment followed by a grasp-then-lift (GtL).
    """

    def __init__(self, name: str, gripper: str):
        self.name = name
        self.gripper = gripper

    def reset(self, seed: int | None) -> None:
        """Deterministic: nothing to seed."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        n = _n_pins(obs)
        return np.concatenate([np.full(n, TRAVEL_M), [1.0, 1.0]]).astype(np.float32)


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


BASELINES = ("wsg50", "passive", "random")


def get_policy(name_or_path: str) -> Policy:
    """A baseline by name (``wsg50``, ``passive``, ``random``), a scripted pin strategy
    (``scripted:<name>``, curate.rl.scripted), or a trained policy folder (curate.rl.policy)."""
    if name_or_path == "wsg50":
        return SqueezeThenLift("wsg50", "wsg50")
    if name_or_path == "passive":
        return SqueezeThenLift("passive", "pin")
    if name_or_path == "random":
        return RandomPolicy()
    if name_or_path.startswith("scripted:"):
        from curate.rl.scripted import STRATEGIES, ScriptedPolicy

        if name_or_path[9:] not in STRATEGIES:
            raise CurateError(f"unknown scripted strategy {name_or_path[9:]!r}; choose from {', '.join(STRATEGIES)}")
        return ScriptedPolicy(name_or_path[9:])
    p = Path(name_or_path)
    if p.is_dir():
        from curate.rl.policy import load_policy

        return load_policy(p)
    if p.exists():
        raise CurateError(f"{p}: a trained policy is a folder (config.json + policy.safetensors), not a file")
    raise CurateError(f"unknown policy {name_or_path!r}: use one of {', '.join(BASELINES)}, "
                      "scripted:<strategy>, or a policy folder")
