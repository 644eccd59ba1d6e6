"""Critics as components: ``q_value`` (for the actor), ``target`` (TD target) and ``loss``.

Every critic is one batched ensemble module (``EnsembleMLP``): twin or triple critics cost one
matmul per layer. A target is computed by calling ``target`` on the target-network copy.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from qbins.errors import QbinsError
from qbins.functional import categorical as cat
from qbins.functional.gaussian import fuse, gaussian_kl
from qbins.nets import EnsembleMLP


def _bootstrap(reward: Tensor, terminated: Tensor, gamma: float, next_value: Tensor) -> Tensor:
    return reward + gamma * (1.0 - terminated) * next_value


def _bound(y: Tensor, lower_bound: Tensor | None) -> Tensor:
    return y if lower_bound is None else torch.maximum(y, lower_bound)


class Critic(nn.Module):
    """What every critic shares: its ``net`` (an ``EnsembleMLP`` over [s, a]) and the TD target and
    loss computed from that network's output (``target_from``, ``loss_from``), so that one forward
    pass can serve both (``joint_loss``)."""

    net: EnsembleMLP

    def out(self, obs: Tensor, act: Tensor, stats: list | None = None) -> Tensor:
        return self.net(torch.cat([obs, act], -1), stats)  # (E, B, O)

    @torch.no_grad()
    def target(self, next_obs, next_act, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Any:
        """The TD target at (s', a') (called on the target network)."""
        return self.target_from(self.out(next_obs, next_act), reward, terminated, gamma, lower_bound, next_bonus)

    def loss(self, obs, act, target) -> tuple[Tensor, dict[str, Tensor]]:
        return self.loss_from(self.out(obs, act), target)

    def joint_loss(self, obs, act, next_obs, next_act, reward, terminated, gamma, lower_bound=None, next_bonus=None):
        """CrossQ's critic loss (Bhatt et al. 2024, eq. 4): (s, a) and (s', a') through one
        training-mode pass of the online network, so that its BatchRenorm layers normalise both
        halves with the statistics of their mixture; the target comes from the (s', a') half,
        stop-gradient, with no target network. Returns ``(loss, metrics, stats)``: ``stats`` the
        pass's batch statistics, for ``net.track`` after the step."""
        stats: list = []
        b = obs.shape[0]
        x = torch.cat([torch.cat([obs, act], -1), torch.cat([next_obs, next_act], -1)], 0)  # (2B, O + A)
        out = self.net(x, stats)  # (E, 2B, O)
        with torch.no_grad():
            target = self.target_from(out[:, b:].detach(), reward, terminated, gamma, lower_bound, next_bonus)
        loss, metrics = self.loss_from(out[:, :b], target)
        return loss, metrics, stats

    def track(self, stats) -> None:
        self.net.track(stats)


class ScalarCritic(Critic):
    """E scalar Q-networks (SAC, TD3): MSE to min_j Q_target_j, as in Fujimoto et al. 2018."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden,
        members: int = 2,
        actor_reduce: Literal["first", "min"] = "first",
        layer_norm: bool = False,
        **renorm,
    ):
        super().__init__()
        self.net = EnsembleMLP(members, obs_dim + act_dim, 1, hidden, layer_norm, **renorm)
        self.actor_reduce = actor_reduce

    @staticmethod
    def _q(out: Tensor) -> Tensor:
        return out.squeeze(-1).float()  # (E, B); float32 under bf16 autocast

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self._q(self.out(obs, act))

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        q = self(obs, act)
        return q[0] if self.actor_reduce == "first" else q.min(0).values

    def target_from(self, out, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Tensor:
        next_q = self._q(out).min(0).values  # (B,)
        if next_bonus is not None:
            next_q = next_q + next_bonus
        return _bound(_bootstrap(reward, terminated, gamma, next_q), lower_bound)

    def loss_from(self, out: Tensor, target: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        q = self._q(out)  # (E, B)
        loss = 0.5 * F.mse_loss(q, target.expand_as(q), reduction="none").mean(1).sum()
        return loss, {"q_mean": q.mean().detach(), "target_q_mean": target.mean()}

    @torch.no_grad()
    def init_neutral(self, value: float | None = None) -> None:
        """The categorical critic's neutral start in scalar form: the output layer's weights shrink
        100-fold and its bias becomes ``value`` (0 if None), so that Q starts near-flat at that value
        over states and actions (its spread and its action gradient 100 times smaller)."""
        last = self.net.layers[-1]
        last.weight.mul_(0.01)
        last.bias.fill_(0.0 if value is None else float(value))


class CategoricalCritic(Critic):
    """Classification critic: E members (1, or 2 for twin critics) of K logits over fixed atoms.

    Targets (``target``): ``c51`` projects the Bellman-shifted next distribution r + gamma z
    onto the atoms (Kim 2025, Alg. 1; Bellemare et al. 2017); ``two_hot`` / ``hl_gauss`` encode the
    scalar TD target y = r + gamma (1 - d) E[Z'] ("Stop Regressing", Farebrother et al. 2024).
    Losses (``loss``): ce, kl, hellinger, wasserstein (``qbins.functional.categorical``); ``mse``
    regresses the expected value E_p[Z] on the scalar target clamped into the support (an ablation).
    Twin members (``twin_reduce``): ``min`` takes, per sample, the next distribution of the member
    whose expected value is smaller (FastTD3), and the actor maximises the smaller expectation;
    ``mean`` averages the two distributions (BRC). Expectations run in float32 under autocast.
    """

    def __init__(
        self,
        obs_dim,
        act_dim,
        hidden,
        v_min: float,
        v_max: float,
        num_atoms: int,
        loss: str = "ce",
        target: str = "c51",
        sigma_ratio: float = 0.75,
        members: int = 1,
        twin_reduce: str = "min",
        layer_norm: bool = False,
        **renorm,
    ):
        super().__init__()
        if members not in (1, 2):
            raise QbinsError(f"n_critics={members} is invalid for a categorical critic: allowed 1, 2")
        self.net = EnsembleMLP(members, obs_dim + act_dim, num_atoms, hidden, layer_norm, **renorm)
        self.register_buffer("atoms", cat.support(v_min, v_max, num_atoms))
        self.loss_name, self.target_kind, self.sigma_ratio = loss, target, sigma_ratio
        self.members, self.twin_reduce = members, twin_reduce

    def all_logits(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.out(obs, act).float()  # (E, B, K), float32 under bf16 autocast

    def _combine(self, probs: Tensor) -> Tensor:
        """(E, B, K) member distributions -> (B, K) combined one (twin min / mean)."""
        if self.members == 1:
            return probs[0]
        if self.twin_reduce == "mean":
            return probs.mean(0)
        pick = (probs * self.atoms).sum(-1).argmin(0)  # (B,): the member with the smaller mean
        return probs.gather(0, pick.view(1, -1, 1).expand(1, *probs.shape[1:]))[0]

    def probs(self, obs: Tensor, act: Tensor) -> Tensor:
        """The critic's combined distribution over the atoms, (B, K)."""
        return self._combine(torch.softmax(self.all_logits(obs, act), -1))

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        q = cat.expectation(self.all_logits(obs, act), self.atoms)  # (E, B)
        return q[0] if self.members == 1 else (q.min(0).values if self.twin_reduce == "min" else q.mean(0))

    @property
    def dz(self) -> Tensor:
        return (self.atoms[-1] - self.atoms[0]) / (self.atoms.shape[0] - 1)

    def target_from(self, out, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Tensor:
        next_probs = self._combine(torch.softmax(out.float(), -1))  # (B, K)
        if self.target_kind == "c51" and self.loss_name != "mse":  # the bonus shifts every atom of the next one
            return cat.project(next_probs, reward, terminated, gamma, self.atoms, lower_bound, next_bonus)
        next_value = (next_probs * self.atoms).sum(-1)  # (B,)
        if next_bonus is not None:  # two-hot / HL-Gauss: added to the scalar target, as a scalar critic does
            next_value = next_value + next_bonus
        y = _bound(_bootstrap(reward, terminated, gamma, next_value), lower_bound)  # (B,)
        if self.loss_name == "mse":  # the scalar target, clamped into the support as two-hot / HL-Gauss clamp it
            return y.clamp(self.atoms[0], self.atoms[-1])
        if self.target_kind == "two_hot":
            return cat.two_hot(y, self.atoms)
        return cat.hl_gauss(y, self.atoms, self.sigma_ratio * self.dz)

    def _loss(self, logits: Tensor, target: Tensor) -> Tensor:
        if self.loss_name == "ce":
            return cat.cross_entropy(logits, target)
        if self.loss_name == "kl":
            return cat.kl_divergence(logits, target)
        if self.loss_name == "hellinger":
            return cat.hellinger(logits, target)
        return cat.wasserstein(logits, target, self.atoms)

    def loss_from(self, out: Tensor, target: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Sum over members of the batch mean of the distribution loss; ``loss="mse"``: of
        0.5 (E_p[Z] - y)^2 with ``target`` the scalar y (B,), as ``ScalarCritic.loss`` (an ablation:
        the same network and start, regressed)."""
        logits = out.float()  # (E, B, K)
        probs = self._combine(torch.softmax(logits.detach(), -1))  # (B, K)
        mse = self.loss_name == "mse"
        metrics = {
            "q_mean": (probs * self.atoms).sum(-1).mean(),
            "target_q_mean": target.mean() if mse else (target * self.atoms).sum(-1).mean(),
            "edge_mass": (probs[:, 0] + probs[:, -1]).mean(),
        }
        if mse:
            q = cat.expectation(logits, self.atoms)  # (E, B)
            return 0.5 * (q - target).square().mean(-1).sum(), metrics
        return self._loss(logits, target).mean(-1).sum(), metrics  # (E, B) -> sum over members of the means

    @torch.no_grad()
    def set_support(self, v_min: float, v_max: float) -> None:
        """Move the atoms in place (the automatic support, set once after the warm-up)."""
        self.atoms.copy_(cat.support(v_min, v_max, self.atoms.shape[0], device=self.atoms.device))

    @torch.no_grad()
    def init_neutral(self, value: float | None = None, shrink: bool = True) -> None:
        """Start from a near-constant prediction centred at ``value`` (0 if None), clamped into the
        support: the output layer's weights shrink 100-fold and its bias becomes the log of an
        HL-Gauss distribution (sigma 0.75 dz) at that value, as a scalar critic starts near 0."""
        centre = torch.tensor([0.0 if value is None else float(value)], device=self.atoms.device)
        p = cat.hl_gauss(centre, self.atoms, 0.75 * self.dz)[0].clamp_min(1e-6)  # (K,)
        last = self.net.layers[-1]
        if shrink:
            last.weight.mul_(0.01)
        last.bias.copy_(torch.log(p / p.sum()).expand_as(last.bias))


class GaussianCritic(Critic):
    """CTD4 (Valencia et al. 2024): N critics, each N(mu, sigma) from separate mu and sigma MLPs.

    Members 0..N-1 of one ensemble are the mu heads, N..2N-1 the sigma heads
    (sigma = softplus(.) + 1e-6). Fusion: sequential Kalman (``qbins.functional.gaussian.fuse``).
    """

    def __init__(
        self, obs_dim, act_dim, hidden, members: int = 3, fusion: str = "interpolated", layer_norm=False, **renorm
    ):
        super().__init__()
        self.n = members
        self.net = EnsembleMLP(2 * members, obs_dim + act_dim, 1, hidden, layer_norm, **renorm)
        self.fusion = fusion

    def _split(self, out: Tensor) -> tuple[Tensor, Tensor]:
        out = out.squeeze(-1).float()  # (2N, B)
        return out[: self.n], F.softplus(out[self.n :]) + 1e-6  # (N, B), (N, B)

    def forward(self, obs: Tensor, act: Tensor) -> tuple[Tensor, Tensor]:
        return self._split(self.out(obs, act))

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        return fuse(*self(obs, act), method=self.fusion)[0]

    def target_from(self, out, reward, terminated, gamma, lower_bound=None, next_bonus=None) -> Any:
        mu, sigma = fuse(*self._split(out), method=self.fusion)
        if next_bonus is not None:  # shifts the fused mean; the spread is unchanged
            mu = mu + next_bonus
        mu_t = _bound(_bootstrap(reward, terminated, gamma, mu), lower_bound)
        return mu_t, gamma * sigma  # sigma_T is not masked by done (as in the CTD4 code)

    def loss_from(self, out: Tensor, target) -> tuple[Tensor, dict[str, Tensor]]:
        mu_t, sigma_t = target
        mu, sigma = self._split(out)  # (N, B)
        loss = gaussian_kl(mu, sigma, mu_t, sigma_t).mean(1).sum()
        with torch.no_grad():
            fused_sigma = fuse(mu, sigma, method=self.fusion)[1].mean()
        return loss, {"q_mean": mu.mean().detach(), "target_q_mean": mu_t.mean(), "fused_sigma": fused_sigma}
