"""Actors: deterministic tanh policy (TD3, CTD4, classification) and squashed Gaussian (SAC)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from qbins.nets import mlp, run

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class DeterministicActor(nn.Module):
    """a = tanh(MLP(s)), in [-1, 1]^A."""

    def __init__(self, obs_dim: int, act_dim: int, hidden, layer_norm: bool = False):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden, layer_norm)

    def forward(self, obs: Tensor) -> Tensor:
        return torch.tanh(run(self.net, obs).float())


class SquashedGaussianActor(nn.Module):
    """SAC actor (Haarnoja et al. 2018, App. C): u ~ N(mu(s), sigma(s)), a = tanh(u).

    log pi(a|s) = log N(u) - sum log(1 - tanh(u)^2), the correction written in the stable form
    2 (log 2 - u - softplus(-2u)). log sigma is clamped to [-5, 2].
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden, layer_norm: bool = False):
        super().__init__()
        norm = [nn.LayerNorm(hidden[-1])] if layer_norm else []
        self.trunk = nn.Sequential(mlp(obs_dim, hidden[-1], hidden[:-1], layer_norm), *norm, nn.ReLU())
        self.mu = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def forward(self, obs: Tensor) -> Tensor:
        """Deterministic action tanh(mu(s))."""
        return torch.tanh(run(self.mu, run(self.trunk, obs)).float())

    def _gaussian(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """mu(s) and the clamped log sigma(s): (B, A) each."""
        h = run(self.trunk, obs)
        return run(self.mu, h).float(), run(self.log_std, h).float().clamp(LOG_STD_MIN, LOG_STD_MAX)

    def explore(self, obs: Tensor) -> Tensor:
        """An exploring action tanh(mu + sigma eps): ``sample``'s action, without its log-probability."""
        mu, log_std = self._gaussian(obs)
        # tanh(mu + exp(log_std) eps) in place on the fresh tensors: the same numbers, fewer allocations
        return log_std.exp_().mul_(torch.randn_like(mu)).add_(mu).tanh_()

    def sample(self, obs: Tensor, eps: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Reparameterised sample u = mu + sigma eps and its log-probability: (B, A), (B,)."""
        mu, log_std = self._gaussian(obs)
        u = mu + log_std.exp() * (torch.randn_like(mu) if eps is None else eps)
        log_prob = (-0.5 * ((u - mu) / log_std.exp()).square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob
