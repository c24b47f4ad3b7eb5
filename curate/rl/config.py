"""The SAC hyper-parameters and the camera student's architecture as plain dataclasses, apart
from the networks themselves, so that the ``curate train`` and ``curate train-student`` parsers
can be built without importing torch."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SACConfig:
    """Hyper-parameters of the update (the paper's lineage: She et al. 2022)."""

    gamma: float = 0.99
    """Discount."""
    tau: float = 0.005
    """Polyak factor of the target critics."""
    lr: float = 3e-4
    """Adam learning rate of the actor and the critics."""
    hidden: int = 256
    """Width of the actor and critic heads (the paper's lineage uses 512; 256 halves the
    update cost on a CPU, docs/training.md)."""
    batch_size: int = 64
    """Transitions per update."""
    alpha_init: float = 0.005
    """Initial entropy weight (tuned automatically afterwards). Set against the reward: a
    fresh actor has about 22.6 nats of entropy per step, so alpha * H starts at 0.11 per step,
    under 3% of the 4.0 that success is worth over failure after ``reward_scale``
    (docs/training.md, "Entropy against reward")."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log(alpha), apart from the networks' ``lr``."""
    alpha_max: float = 0.0058
    """Ceiling of alpha: with the entropy target at -A = -34 nats, alpha * |H| stays under
    0.197 per step, under 5% of the success gap, even where the auto-tuning would raise alpha."""
    target_entropy: float | None = None
    """Entropy target; None is -A (the action size)."""
    reward_scale: float = 1e-3
    """Rewards are multiplied by this before learning (the env's are in the thousands: success
    against failure is 4,000 before it, 4.0 after)."""
    chi1_init_p: float = 0.15
    """Probability that a freshly initialised actor raises chi1 (lift) at a step: its mean and
    spread start at a value that fires this often whatever the observation."""
    chi2_init_p: float = 0.05
    """The same for chi2 (stop). With 0.15 and 0.05 a fresh gtl episode lasts about 5 steps
    and most gwl episodes lift before C (an untuned head fires either chi 74% of steps)."""
    bc_weight: float = 1.0
    """Weight of the behaviour-cloning term on demonstration transitions (0: pure SAC)."""
    bc_q_filter: bool = False
    """Apply the behaviour-cloning term only where the critics rate the demonstrated action
    above the actor's own mean action, min_k Q^k(s, a_demo) > min_k Q^k(s, pi(s)) (the Q-filter
    of Nair et al. 2018), so the actor may leave a demonstration wherever it has found better."""
    grad_clip: float = 10.0
    """Gradient-norm clip of every network."""
    critic_layernorm: bool = False
    """LayerNorm in the critics' hidden layers (RLPD's recipe for learning beside prior data;
    off: the paper's critics). The actor is unchanged, so policy folders load either way."""


CAMERA_FIELDS = ("camera_width", "camera_height", "camera_vfov_deg", "camera_standoff_m",
                 "camera_min_depth_m", "camera_max_depth_m", "camera_depth_noise",
                 "camera_depth_dropout", "camera_depth_unit_m", "camera_jitter_m",
                 "camera_jitter_deg", "pin_noise_m")
"""EnvConfig fields of the student observation: the camera's geometry (which fixes the
student's input shape) and the sensor noise it is trained under; ``curate train-student``
takes them as flags and the student records them in its env_overrides."""

NOISE_FIELDS = ("camera_depth_noise", "camera_depth_dropout", "camera_depth_unit_m", "camera_jitter_m",
                "camera_jitter_deg", "pin_noise_m")
"""The CAMERA_FIELDS that model the sensors' errors rather than the camera's geometry: setting
them changes what a student sees, never its input shape."""

SIM2REAL_NOISE = {"camera_depth_noise": 0.08, "camera_depth_dropout": 0.02, "camera_depth_unit_m": 0.0001,
                  "camera_jitter_m": 0.002, "camera_jitter_deg": 1.0, "pin_noise_m": 0.0005}
"""The suggested sim-to-real values of NOISE_FIELDS, with their sources in docs/observation.md
("Noise for sim-to-real"): the D405's depth noise, unit and an assumed dropout, a mount
error, and an assumed pin-reading noise. ``python -m curate.rl.report --noise`` evaluates
with them."""


@dataclass
class StudentConfig:
    """Architecture of the camera student (curate.rl.student.StudentNet); docs/student.md."""

    channels: list[int] = field(default_factory=lambda: [16, 32, 32])
    """Output channels of the image convolutions, one stride-2 convolution each (5x5 first,
    3x3 after): 96 x 56 becomes 12 x 7 with three."""
    hidden: int = 128
    """Width of the image code, of the pin/stage/step MLP and of the fused head."""
    rgb: bool = False
    """Feed the colour image beside the depth (3 more input channels); off by default, since
    TinyRenderer's flat colours carry little the depth does not."""
