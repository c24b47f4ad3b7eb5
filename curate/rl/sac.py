"""Soft actor-critic with a vector critic, readable top to bottom (after CleanRL's sac_continuous).

The critic predicts two returns, Q = (Q_g, Q_e): the grasp reward and the efficiency reward
of docs/observation.md. With twin critics Q1, Q2 and their Polyak-averaged targets:

    a' ~ pi(.|s'),  j = argmin_k (Q_g^k' + Q_e^k')(s', a')            (per sample)
    y_g = r_g + gamma (1 - d) (Q_g^j'(s', a') - alpha log pi(a'|s'))
    y_e = r_e + gamma (1 - d)  Q_e^j'(s', a')
    L_Q = sum_k [ (Q_g^k(s, a) - y_g)^2 + (Q_e^k(s, a) - y_e)^2 ]      (mean over the batch)
    L_pi = alpha log pi(a|s) - min_k (Q_g^k + Q_e^k)(s, a),   a ~ pi(.|s)
    L_alpha = -log_alpha (log pi(a|s) + target_entropy),   alpha <= alpha_max

The twin with the smaller total is taken whole, so the two components stay one consistent
estimate; the entropy bonus rides on the grasp component once (it is one scalar per step).

Optional terms, each off by default and named in the config:
- ``bc_weight``: behaviour cloning of demonstration actions (the scripted warm start): the
  actor's mean is pulled towards stored actions of transitions flagged as demonstrations;
  with ``bc_q_filter`` only where min_k Q^k(s, a_demo) > min_k Q^k(s, pi(s)).
- ``critic_layernorm``: LayerNorm in the critics (RLPD's recipe beside prior data).
- an ``encoder`` (end-to-end mode): the object feature in each observation is replaced by
  ``encoder(points)`` of the transition's object, and the critic loss trains the encoder.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from curate.rl.buffers import Batch
from curate.rl.config import SACConfig
from curate.rl.networks import Actor, ObsLayout, VectorCritic

SUCCESS_GAP = 4000.0
"""Grasp reward of a success minus that of a failure, before scaling (2,000 each way;
docs/observation.md)."""


def vector_targets(
    reward: torch.Tensor,
    done: torch.Tensor,
    q1_next: torch.Tensor,
    q2_next: torch.Tensor,
    logp_next: torch.Tensor,
    alpha: float,
    gamma: float,
) -> torch.Tensor:
    """(B, 2) targets (y_g, y_e) from the rewards (B, 2), done (B,), the twin target critics'
    (B, 2) values at (s', a') and log pi(a'|s') (B,)."""
    pick_first = (q1_next.sum(1) <= q2_next.sum(1)).unsqueeze(1)
    q_next = torch.where(pick_first, q1_next, q2_next)
    soft = torch.stack([q_next[:, 0] - alpha * logp_next, q_next[:, 1]], dim=1)
    return reward + gamma * (1.0 - done).unsqueeze(1) * soft


class SAC(nn.Module):
    """Actor, twin vector critics, their targets and the entropy weight, with one ``update``."""

    def __init__(self, layout: ObsLayout, config: SACConfig, mask: np.ndarray | None = None,
                 encoder: nn.Module | None = None, points: torch.Tensor | None = None):
        super().__init__()
        self.layout = layout
        self.config = config
        self.actor = Actor(layout, config.hidden, mask, (config.chi1_init_p, config.chi2_init_p))
        self.q1 = VectorCritic(layout, config.hidden, mask, config.critic_layernorm)
        self.q2 = VectorCritic(layout, config.hidden, mask, config.critic_layernorm)
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(float(np.log(config.alpha_init))))
        self.target_entropy = float(config.target_entropy if config.target_entropy is not None
                                    else -layout.action_size)
        self.encoder = encoder
        """End-to-end mode: a point-cloud encoder trained by the critic loss (None: frozen
        features from the buffer's object table)."""
        self.points = points
        """(objects, N, 3) point clouds of the object table's rows, for the encoder."""
        critic_params = list(self.q1.parameters()) + list(self.q2.parameters())
        if encoder is not None:
            critic_params += list(encoder.parameters())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.lr)
        self.critic_opt = torch.optim.Adam(critic_params, lr=config.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr)
        self._log_alpha_max = float(np.log(config.alpha_max))

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def _with_features(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The batch's observations, with live encoder features in the end-to-end mode."""
        if self.encoder is None:
            return batch.obs, batch.next_obs
        fs = self.layout.feature_slice
        feat = self.encoder(self.points[batch.object_index])
        obs = torch.cat([batch.obs[:, :fs.start], feat, batch.obs[:, fs.stop:]], dim=1)
        nxt = torch.cat([batch.next_obs[:, :fs.start], feat, batch.next_obs[:, fs.stop:]], dim=1)
        return obs, nxt

    def update(self, batch: Batch, update_actor: bool = True) -> dict[str, float]:
        """One gradient step on the critics, then (``update_actor``) the actor and alpha.

        ``batch.demo`` marks demonstration transitions for the behaviour-cloning term.
        Returns the losses and diagnostics as floats.
        """
        cfg = self.config
        lay = self.layout
        reward = batch.reward * cfg.reward_scale
        obs, next_obs = self._with_features(batch)
        action_u = lay.to_unit(batch.action)

        # -- critics ---------------------------------------------------------------------
        with torch.no_grad():
            nxt = next_obs.detach()
            a_next, logp_next, _ = self.actor.sample(nxt)
            y = vector_targets(reward, batch.done, self.q1_target(nxt, a_next),
                               self.q2_target(nxt, a_next), logp_next, self.alpha, cfg.gamma)
        q1, q2 = self.q1(obs, action_u), self.q2(obs, action_u)
        td_g = (q1[:, 0] - y[:, 0]).pow(2).mean() + (q2[:, 0] - y[:, 0]).pow(2).mean()
        td_e = (q1[:, 1] - y[:, 1]).pow(2).mean() + (q2[:, 1] - y[:, 1]).pow(2).mean()
        critic_loss = td_g + td_e
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        nn.utils.clip_grad_norm_([p for g in self.critic_opt.param_groups for p in g["params"]], cfg.grad_clip)
        self.critic_opt.step()
        out = {"loss/critic": float(critic_loss.detach()), "loss/td_grasp": float(td_g.detach()),
               "loss/td_effici": float(td_e.detach()), "q/grasp": float(q1[:, 0].detach().mean()),
               "q/effici": float(q1[:, 1].detach().mean())}

        # -- actor and alpha -------------------------------------------------------------
        if update_actor:
            obs_a = obs.detach()
            a, logp, mean_u = self.actor.sample(obs_a)
            q = torch.minimum(self.q1(obs_a, a).sum(1), self.q2(obs_a, a).sum(1))
            actor_loss = (self.alpha * logp - q).mean()
            demo = batch.demo
            if cfg.bc_weight > 0 and bool(demo.any()):
                n_demo = int(demo.sum())
                if cfg.bc_q_filter:
                    demo = demo & self.q_filter(obs_a, action_u, mean_u.detach())
                    out["bc/kept_share"] = float(demo.sum()) / n_demo
            if cfg.bc_weight > 0 and bool(demo.any()):
                bc = (mean_u[demo] - action_u[demo]).pow(2).sum(1).mean()
                actor_loss = actor_loss + cfg.bc_weight * bc
                out["loss/bc"] = float(bc.detach())
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
            self.actor_opt.step()
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            with torch.no_grad():
                self.log_alpha.clamp_(max=self._log_alpha_max)
            entropy = float(-logp.detach().mean())
            # The soft value an extra step earns, against what success is worth over failure.
            gap = SUCCESS_GAP * cfg.reward_scale
            out.update({"loss/actor": float(actor_loss.detach()), "loss/alpha": float(alpha_loss.detach()),
                        "alpha": self.alpha, "entropy": entropy,
                        "entropy/alpha_x_H": self.alpha * entropy,
                        "entropy/share_of_success_gap": self.alpha * abs(entropy) / gap})

        # -- targets ---------------------------------------------------------------------
        with torch.no_grad():
            for net, tgt in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
                for p, pt in zip(net.parameters(), tgt.parameters()):
                    pt.lerp_(p, cfg.tau)
        return out

    @torch.no_grad()
    def q_filter(self, obs: torch.Tensor, demo_u: torch.Tensor, mean_u: torch.Tensor) -> torch.Tensor:
        """(B,) bool: the pessimistic total return of the demonstrated action ``demo_u`` is
        above that of the actor's mean action ``mean_u`` (both ``(B, A)`` in the unit range)."""
        def total(a: torch.Tensor) -> torch.Tensor:
            return torch.minimum(self.q1(obs, a).sum(1), self.q2(obs, a).sum(1))

        return total(demo_u) > total(mean_u)

    def clone_update(self, batch: Batch) -> float:
        """One behaviour-cloning step of the actor on ``batch`` (the scripted warm start, before
        any SAC update): the negative log-likelihood of the demonstrated actions under the
        Gaussian before the tanh, so the spread shrinks around the demonstrations as the mean
        moves to them. The actions must lie strictly inside the range. Returns the loss."""
        obs, _ = self._with_features(batch)
        mu, log_std = self.actor(obs.detach())
        pre = torch.atanh(self.layout.to_unit(batch.action))
        loss = (0.5 * ((pre - mu) / log_std.exp()).pow(2) + log_std).sum(1).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.config.grad_clip)
        self.actor_opt.step()
        return float(loss.detach())

    def optimizers(self) -> dict[str, Any]:
        return {"actor": self.actor_opt, "critic": self.critic_opt, "alpha": self.alpha_opt}
