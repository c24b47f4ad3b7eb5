"""The SAC hyper-parameters as a plain dataclass, apart from the update itself, so that the
``curate train`` parser can be built without importing torch."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SACConfig:
    """Hyper-parameters of the update (the paper's lineage: She et al. 2022)."""

    gamma: float = 0.99
    """Discount."""
    tau: float = 0.005
    """Polyak factor of the target critics."""
    lr: float = 3e-4
    """Adam learning rate of actor, critics and alpha."""
    hidden: int = 256
    """Width of the actor and critic heads (the paper's lineage uses 512; 256 halves the
    update cost on a CPU, docs/training.md)."""
    batch_size: int = 64
    """Transitions per update."""
    alpha_init: float = 0.05
    """Initial entropy weight (tuned automatically afterwards)."""
    target_entropy: float | None = None
    """Entropy target; None is -A (the action size)."""
    reward_scale: float = 1e-3
    """Rewards are multiplied by this before learning (the env's are in the thousands)."""
    bc_weight: float = 1.0
    """Weight of the behaviour-cloning term on demonstration transitions (0: pure SAC)."""
    grad_clip: float = 10.0
    """Gradient-norm clip of every network."""
