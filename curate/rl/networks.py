"""The paper's networks: an object branch, a PointNet over the pins, a gripper MLP, and the
heads of SAC (a squashed-Gaussian actor and twin vector critics).

The flat observation ``s = [o, g, f]`` (docs/observation.md) is cut by :class:`ObsLayout`:

- ``o`` (519): object position, quaternion (world) and the 512-d object feature ``o_f``;
- ``g`` (14 + 3 + C): gripper pose (world and object frame), stage one-hot, step one-hot;
- ``f`` (n_pins, 15 + n_pins): the per-pin interaction vectors.

Each branch has its own encoder and the three codes are concatenated (``Trunk``). The actor
and each critic own a trunk, as in SAC implementations that do not share encoders, so the
actor loss never moves the critics' features.

Actions: the env takes pins in metres ``[0, travel]`` and chi1, chi2 in ``[0, 1]``. The
networks work in ``[-1, 1]`` (``to_unit`` / ``from_unit``); the actor squashes with tanh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from curate.sim.encoder import FEATURE_DIM
from curate.sim.features import BASE_SIZE

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclass(frozen=True)
class ObsLayout:
    """Where each part sits in the flat observation, for a grid and C."""

    grid: int = 4
    max_steps: int = 11
    travel_m: float = 0.055

    @property
    def n_pins(self) -> int:
        return 2 * self.grid * self.grid

    @property
    def pin_size(self) -> int:
        return BASE_SIZE + self.n_pins

    @property
    def o_size(self) -> int:
        return 3 + 4 + FEATURE_DIM

    @property
    def g_size(self) -> int:
        return 14 + 3 + self.max_steps

    @property
    def size(self) -> int:
        return self.o_size + self.g_size + self.n_pins * self.pin_size

    @property
    def action_size(self) -> int:
        return self.n_pins + 2

    @property
    def feature_slice(self) -> slice:
        return slice(7, 7 + FEATURE_DIM)

    def compact_size(self) -> int:
        """Values kept per stored observation: all but the object feature and the pin one-hots,
        which the buffer rebuilds (the feature by object reference, the one-hot from the slot)."""
        return 7 + self.g_size + self.n_pins * BASE_SIZE

    def compact(self, obs: np.ndarray) -> np.ndarray:
        """(..., size) -> (..., compact_size): drop the object feature and the pin one-hots."""
        obs = np.asarray(obs, dtype=np.float32)
        lead = obs.shape[:-1]
        pins = obs[..., self.o_size + self.g_size:].reshape(lead + (self.n_pins, self.pin_size))
        return np.concatenate([obs[..., :7], obs[..., self.o_size:self.o_size + self.g_size],
                               pins[..., :BASE_SIZE].reshape(lead + (-1,))], axis=-1)

    def expand(self, compact: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """(B, compact_size), (B, 512) -> (B, size): the observation the env produced."""
        b = compact.shape[0]
        g_end = 7 + self.g_size
        pins = compact[:, g_end:].reshape(b, self.n_pins, BASE_SIZE)
        eye = torch.eye(self.n_pins, dtype=compact.dtype, device=compact.device).expand(b, -1, -1)
        pins = torch.cat([pins, eye], dim=2).reshape(b, -1)
        return torch.cat([compact[:, :7], feature, compact[:, 7:g_end], pins], dim=1)

    def split(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, size) -> o (B, 519), g (B, g_size), f (B, n_pins, pin_size)."""
        o = obs[:, :self.o_size]
        g = obs[:, self.o_size:self.o_size + self.g_size]
        f = obs[:, self.o_size + self.g_size:].reshape(obs.shape[0], self.n_pins, self.pin_size)
        return o, g, f

    # -- input masks for the ablations -----------------------------------------------------
    def input_mask(self, drop: tuple[str, ...] = ()) -> np.ndarray:
        """(size,) of 0/1: which observation values the networks see.

        ``drop`` names: ``o``, ``g``, ``f`` (whole parts), ``world`` (every world-frame
        position and orientation: object pose, gripper pose, pin tips and hits in the world),
        ``onehot`` (the pin index one-hots), ``pin_positions`` (pin tips and hit points).
        A dropped value is zeroed, so the architecture (and the parameter count) is unchanged.
        """
        m = np.ones(self.size, dtype=np.float32)
        o0, g0, f0 = 0, self.o_size, self.o_size + self.g_size
        pins = m[f0:].reshape(self.n_pins, self.pin_size)
        for name in drop:
            if name == "o":
                m[o0:g0] = 0
            elif name == "g":
                m[g0:f0] = 0
            elif name == "f":
                m[f0:] = 0
            elif name == "world":
                m[0:7] = 0
                m[g0:g0 + 7] = 0
                pins[:, 0:3] = 0
                pins[:, 6:9] = 0
            elif name == "onehot":
                pins[:, BASE_SIZE:] = 0
            elif name == "pin_positions":
                pins[:, 0:12] = 0
            else:
                raise ValueError(f"unknown input to drop: {name!r}")
        return m

    def input_scale(self) -> np.ndarray:
        """(size,) fixed scale that brings lengths in metres to about unit range (x20: the
        5.5 cm box becomes 1.1); the object feature goes through a LayerNorm instead."""
        s = np.ones(self.size, dtype=np.float32)
        s[0:3] = 20.0
        g0 = self.o_size
        s[g0:g0 + 3] = 20.0
        s[g0 + 7:g0 + 10] = 20.0
        pins = s[self.o_size + self.g_size:].reshape(self.n_pins, self.pin_size)
        pins[:, 0:14] = 20.0
        return s

    # -- actions ---------------------------------------------------------------------------
    def action_high(self) -> np.ndarray:
        return np.concatenate([np.full(self.n_pins, self.travel_m), [1.0, 1.0]]).astype(np.float32)

    def to_unit(self, action: torch.Tensor) -> torch.Tensor:
        """Env action -> [-1, 1]."""
        high = torch.as_tensor(self.action_high(), device=action.device)
        return (2.0 * action / high - 1.0).clamp(-1.0, 1.0)

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        """[-1, 1] -> env action."""
        high = torch.as_tensor(self.action_high(), device=u.device)
        return (u + 1.0) * 0.5 * high


def mlp(sizes: list[int], out_act: bool = True, layer_norm: bool = False) -> nn.Sequential:
    """Linear layers of ``sizes`` with ReLUs between them (and after the last with ``out_act``);
    ``layer_norm`` puts a LayerNorm before each hidden ReLU, as RLPD's critics have."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if out_act or i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(b))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PinPointNet(nn.Module):
    """PointNet over the per-pin vectors: a shared MLP on each pin, then max and mean pooling.

    (B, n_pins, pin_size) -> (B, 2 * width).
    """

    def __init__(self, pin_size: int, width: int = 128):
        super().__init__()
        self.shared = mlp([pin_size, width // 2, width])
        self.out_dim = 2 * width

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h = self.shared(f)
        return torch.cat([h.max(dim=1).values, h.mean(dim=1)], dim=1)


class Trunk(nn.Module):
    """o -> MLP (o_f), f -> PointNet, g -> MLP; concatenated. (B, size) -> (B, out_dim).

    ``mask`` and ``scale`` are fixed buffers: ablations zero inputs, lengths are scaled to
    about unit range. In the end-to-end mode the caller puts the encoder's live output in the
    observation's feature slot, so gradients reach the encoder through ``o``.
    """

    def __init__(self, layout: ObsLayout, mask: np.ndarray | None = None, width: int = 128):
        super().__init__()
        self.layout = layout
        self.register_buffer("mask", torch.tensor(mask if mask is not None else np.ones(layout.size, np.float32)))
        self.register_buffer("scale", torch.tensor(layout.input_scale()))
        self.feat_norm = nn.LayerNorm(FEATURE_DIM)
        self.o_net = mlp([layout.o_size, 2 * width, width])
        self.g_net = mlp([layout.g_size, width // 2, width // 2])
        self.f_net = PinPointNet(layout.pin_size, width)
        self.out_dim = width + width // 2 + self.f_net.out_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs * self.scale * self.mask
        o, g, f = self.layout.split(x)
        fs = self.layout.feature_slice
        feat = self.feat_norm(o[:, fs]) * self.mask[fs]
        o = torch.cat([o[:, :fs.start], feat], dim=1)
        return torch.cat([self.o_net(o), self.g_net(g), self.f_net(f)], dim=1)


class Actor(nn.Module):
    """Squashed Gaussian policy: (B, size) -> a unit-space action in (-1, 1)^A."""

    def __init__(self, layout: ObsLayout, hidden: int = 512, mask: np.ndarray | None = None,
                 chi_init_p: tuple[float, float] | None = None):
        super().__init__()
        self.layout = layout
        self.trunk = Trunk(layout, mask)
        self.body = mlp([self.trunk.out_dim, hidden, hidden])
        self.mu = nn.Linear(hidden, layout.action_size)
        self.log_std = nn.Linear(hidden, layout.action_size)
        if chi_init_p is not None:
            self.init_chi(*chi_init_p)

    def init_chi(self, p1: float, p2: float, log_std: float = 0.0) -> None:
        """Start chi1 and chi2 firing with probability ``p1`` and ``p2`` per step.

        A chi fires when its unit action tanh(mu + sigma eps) is above 0 (the env's 0.5), so
        with sigma = exp(log_std) it fires with probability Phi(mu / sigma). Their rows of the
        mean and spread heads start with weights near zero and these biases, so the rate holds
        for every observation until learning moves it."""
        from statistics import NormalDist

        n = self.layout.n_pins
        with torch.no_grad():
            for k, prob in ((n, p1), (n + 1, p2)):
                if not 0.0 < prob < 1.0:
                    raise ValueError(f"chi firing probability must be in (0, 1), not {prob}")
                self.mu.weight[k].mul_(0.01)
                self.log_std.weight[k].mul_(0.01)
                self.mu.bias[k] = float(np.exp(log_std)) * NormalDist().inv_cdf(prob)
                self.log_std.bias[k] = log_std

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(self.trunk(obs))
        log_std = self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return self.mu(h), log_std

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised sample: (unit action (B, A), log-prob (B,), mean unit action (B, A))."""
        mu, log_std = self(obs)
        std = log_std.exp()
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        pre = mu + std * eps
        u = torch.tanh(pre)
        # Gaussian log-density, then the tanh change of variables (numerically stable form).
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(1)
        logp = logp - (2 * (np.log(2.0) - pre - nn.functional.softplus(-2 * pre))).sum(1)
        return u, logp, torch.tanh(mu)


class VectorCritic(nn.Module):
    """Q(s, a) as the vector (Q_g, Q_e): grasp and efficiency returns. (B, size), (B, A) -> (B, 2).

    ``layer_norm``: LayerNorm in the head's hidden layers (RLPD, Ball et al. 2023: it keeps the
    critic from extrapolating wildly on actions far from the demonstrations')."""

    def __init__(self, layout: ObsLayout, hidden: int = 512, mask: np.ndarray | None = None,
                 layer_norm: bool = False):
        super().__init__()
        self.trunk = Trunk(layout, mask)
        self.body = mlp([self.trunk.out_dim + layout.action_size, hidden, hidden, 2], out_act=False,
                        layer_norm=layer_norm)

    def forward(self, obs: torch.Tensor, unit_action: torch.Tensor) -> torch.Tensor:
        return self.body(torch.cat([self.trunk(obs), unit_action], dim=1))
