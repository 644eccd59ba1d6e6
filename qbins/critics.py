"""Critics as components: ``q_value`` (for the actor), ``target`` (TD target) and ``loss``.

Every critic is one batched ensemble module (``EnsembleMLP``): twin or triple critics cost one
matmul per layer. A target is computed by calling ``target`` on the target-network copy.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from qbins.functional import categorical as cat
from qbins.functional.gaussian import fuse, gaussian_kl
from qbins.nets import EnsembleMLP


def _bootstrap(reward: Tensor, terminated: Tensor, gamma: float, next_value: Tensor) -> Tensor:
    return reward + gamma * (1.0 - terminated) * next_value


def _bound(y: Tensor, lower_bound: Tensor | None) -> Tensor:
    return y if lower_bound is None else torch.maximum(y, lower_bound)


class ScalarCritic(nn.Module):
    """E scalar Q-networks (SAC, TD3): MSE to min_j Q_target_j, as in Fujimoto et al. 2018."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden, members: int = 2, actor_reduce: Literal["first", "min"] = "first"
    ):
        super().__init__()
        self.net = EnsembleMLP(members, obs_dim + act_dim, 1, hidden)
        self.actor_reduce = actor_reduce

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.net(torch.cat([obs, act], -1)).squeeze(-1).float()  # (E, B); float32 under bf16 autocast

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        q = self(obs, act)
        return q[0] if self.actor_reduce == "first" else q.min(0).values

    @torch.no_grad()
    def target(self, next_obs, next_act, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Tensor:
        next_q = self(next_obs, next_act).min(0).values  # (B,)
        if next_bonus is not None:
            next_q = next_q + next_bonus
        return _bound(_bootstrap(reward, terminated, gamma, next_q), lower_bound)

    def loss(self, obs, act, target: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        q = self(obs, act)  # (E, B)
        loss = 0.5 * F.mse_loss(q, target.expand_as(q), reduction="none").mean(1).sum()
        return loss, {"q_mean": q.mean().detach(), "target_q_mean": target.mean()}


class CategoricalCritic(nn.Module):
    """Classification critic (Kim 2025, Alg. 1): K logits over fixed atoms, CE or KL loss."""

    def __init__(
        self, obs_dim, act_dim, hidden, v_min: float, v_max: float, num_atoms: int, loss: Literal["ce", "kl"] = "ce"
    ):
        super().__init__()
        self.net = EnsembleMLP(1, obs_dim + act_dim, num_atoms, hidden)
        self.register_buffer("atoms", cat.support(v_min, v_max, num_atoms))
        self.loss_fn = cat.cross_entropy if loss == "ce" else cat.kl_divergence

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.net(torch.cat([obs, act], -1))[0].float()  # (B, K) logits, float32 under bf16 autocast

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        return cat.expectation(self(obs, act), self.atoms)

    @torch.no_grad()
    def target(self, next_obs, next_act, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Tensor:
        next_probs = torch.softmax(self(next_obs, next_act), -1)  # (B, K)
        return cat.project(next_probs, reward, terminated, gamma, self.atoms, lower_bound)

    def loss(self, obs, act, target: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        logits = self(obs, act)
        probs = torch.softmax(logits.detach(), -1)
        metrics = {
            "q_mean": (probs @ self.atoms).mean(),
            "target_q_mean": (target @ self.atoms).mean(),
            "edge_mass": (probs[:, 0] + probs[:, -1]).mean(),
        }
        return self.loss_fn(logits, target).mean(), metrics


class GaussianCritic(nn.Module):
    """CTD4 (Valencia et al. 2024): N critics, each N(mu, sigma) from separate mu and sigma MLPs.

    Members 0..N-1 of one ensemble are the mu heads, N..2N-1 the sigma heads
    (sigma = softplus(.) + 1e-6). Fusion: sequential Kalman (``qbins.functional.gaussian.fuse``).
    """

    def __init__(self, obs_dim, act_dim, hidden, members: int = 3, fusion: str = "interpolated"):
        super().__init__()
        self.n = members
        self.net = EnsembleMLP(2 * members, obs_dim + act_dim, 1, hidden)
        self.fusion = fusion

    def forward(self, obs: Tensor, act: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(torch.cat([obs, act], -1)).squeeze(-1).float()  # (2N, B)
        return out[: self.n], F.softplus(out[self.n :]) + 1e-6  # (N, B), (N, B)

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        return fuse(*self(obs, act), method=self.fusion)[0]

    @torch.no_grad()
    def target(self, next_obs, next_act, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Any:
        mu, sigma = fuse(*self(next_obs, next_act), method=self.fusion)
        mu_t = _bound(_bootstrap(reward, terminated, gamma, mu), lower_bound)
        return mu_t, gamma * sigma  # sigma_T is not masked by done (as in the CTD4 code)

    def loss(self, obs, act, target) -> tuple[Tensor, dict[str, Tensor]]:
        mu_t, sigma_t = target
        mu, sigma = self(obs, act)  # (N, B)
        loss = gaussian_kl(mu, sigma, mu_t, sigma_t).mean(1).sum()
        with torch.no_grad():
            fused_sigma = fuse(mu, sigma, method=self.fusion)[1].mean()
        return loss, {"q_mean": mu.mean().detach(), "target_q_mean": mu_t.mean(), "fused_sigma": fused_sigma}
