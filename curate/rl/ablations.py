"""The rows of the paper's ablation table, as trainer settings (``curate train --ablation NAME``).

An ablation changes what the networks see (zeroed inputs, same architecture), how the reward
is weighted (recomputed in the trainer from the env's ``info``; the env is never changed),
which env mode the episodes run in, or which curriculum stages run. The physics stays as
docs/physics.md documents it in every row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from curate.errors import CurateError


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (1 = the env's reward, docs/observation.md)."""

    G: float = 1.0
    """2000 * G, G = +1 success / -1 failure."""
    Q1: float = 1.0
    """1000 * Q1 at the lift."""
    time: float = 1.0
    """-250 T_grasp - 50 T_lift (r_time)."""
    length: float = 1.0
    """-1 per centimetre of pin movement (r_len)."""
    step: float = 1.0
    """-10 per step (r_step)."""


@dataclass(frozen=True)
class Ablation:
    """One row of the ablation table."""

    name: str
    doc: str
    drop: tuple[str, ...] = ()
    """Observation inputs zeroed (``ObsLayout.input_mask`` names)."""
    mode: str | None = None
    """Env mode for every stage (None: the curriculum's own modes)."""
    reward: RewardWeights = field(default_factory=RewardWeights)
    curriculum: bool = True
    """Run stage 1 (grasp-then-lift only) before stage 2."""
    pre: bool = True
    """Run the air-only ``pre`` stage that fills the pre-collected buffer."""
    reward_curriculum: bool = False
    """Stage 1 learns from the grasp terms alone (G and Q1); later stages get the full reward."""
    warm_start: bool | None = None
    """The scripted warm start (a deviation from the paper): None as ``--warm-start`` says,
    True on, False off."""


ABLATIONS: dict[str, Ablation] = {a.name: a for a in (
    Ablation("none", "the full method"),
    Ablation("chi1_0", "chi1 = 0: the lift only at the end (no grasp-while-lift)", mode="chi1_0", pre=False),
    Ablation("chi1_1", "chi1 = 1: lift at once, adjust in the air only", mode="chi1_1", curriculum=False, pre=False),
    Ablation("no_G", "without the success term G", reward=RewardWeights(G=0.0)),
    Ablation("no_Q1", "without the grasp quality term Q1", reward=RewardWeights(Q1=0.0)),
    Ablation("no_r_time", "without the time terms", reward=RewardWeights(time=0.0)),
    Ablation("no_r_len", "without the pin-movement term", reward=RewardWeights(length=0.0)),
    Ablation("no_r_step", "without the per-step term", reward=RewardWeights(step=0.0)),
    Ablation("no_o", "without the object part o", drop=("o",)),
    Ablation("no_g", "without the gripper part g", drop=("g",)),
    Ablation("no_f", "without the per-pin interaction part f", drop=("f",)),
    Ablation("f_only", "the per-pin part f only", drop=("o", "g")),
    Ablation("no_world", "without world-frame positions and orientations", drop=("world",)),
    Ablation("no_onehot", "without the pin index one-hots", drop=("onehot",)),
    Ablation("no_pin_positions", "without the pin tip and hit positions", drop=("pin_positions",)),
    Ablation("no_curriculum", "without stage 1: mixed GtL/GwL from the start", curriculum=False),
    Ablation("no_pre", "without the pre-collected air buffer", pre=False),
    Ablation("no_curriculum_no_pre", "without stage 1 and without pre", curriculum=False, pre=False),
    Ablation("reward_curriculum", "stage 1 on the grasp terms alone, then the full reward", reward_curriculum=True),
    Ablation("paper_recipe", "the paper's recipe as written: no scripted warm start, no behaviour cloning",
             warm_start=False),
    Ablation("warm_start", "with the scripted warm start and behaviour cloning (the deviation)", warm_start=True),
)}


def get_ablation(name: str) -> Ablation:
    if name not in ABLATIONS:
        raise CurateError(f"unknown ablation {name!r}; choose from {', '.join(ABLATIONS)}")
    return ABLATIONS[name]


def step_rewards(info: dict[str, Any], terminal: bool, w: RewardWeights) -> tuple[float, float]:
    """(r_grasp, r_effici) of one env step, from its ``info``, under the weights ``w``.

    With all weights 1 this is exactly the env's reward split (tests check it).
    """
    r_g = 0.0
    if terminal:
        g = 1.0 if info.get("success") else -1.0
        r_g = (w.G * 2000.0 * g + w.Q1 * 1000.0 * float(info.get("Q1", 0.0))
               - w.time * (250.0 * float(info.get("T_grasp", 0.0)) + 50.0 * float(info.get("T_lift", 0.0))))
    r_e = -w.length * 100.0 * float(info.get("pin_movement_m", 0.0)) - w.step * 10.0
    return r_g, r_e


GRASP_ONLY = RewardWeights(time=0.0, length=0.0, step=0.0)
"""The reward curriculum's first stage."""
