"""Deterministic-actor agents on one update rule: the classification agent, TD3 and CTD4.

They differ only in the critic component and two numbers (spec ``algorithms.md``):

| agent  | critic                       | policy_delay | target smoothing |
|--------|------------------------------|--------------|------------------|
| ce/kl  | categorical, 51 atoms, CE/KL | 1            | none             |
| td3    | twin scalar, MSE             | 2            | 0.2, clip 0.5    |
| ctd4   | 3 Gaussian, Kalman fusion    | 2            | 0.2, clip 0.5    |

Update (Kim 2025 Alg. 1; Fujimoto et al. 2018 Alg. 1; Valencia et al. 2024 Alg. 1):
a' = pi_target(s') (+ clip(N(0, s), -c, c), clipped to [-1, 1]); critic step on its TD target;
every ``policy_delay`` updates: actor step on -mean Q(s, pi(s)) and Polyak target updates.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from qbins.actors import DeterministicActor
from qbins.agents.base import Agent, adam
from qbins.buffer import Batch
from qbins.config import Config
from qbins.functional.polyak import polyak_update


def frozen_copy(module: nn.Module) -> nn.Module:
    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


class DeterministicAgent(Agent):
    """Deterministic tanh actor + any critic component + Gaussian or OU exploration noise."""

    def __init__(self, cfg: Config, obs_dim: int, act_dim: int, critic: nn.Module):
        super().__init__(cfg, obs_dim, act_dim)
        self.actor = DeterministicActor(obs_dim, act_dim, cfg.hidden, cfg.layer_norm)
        self.critic = critic
        self.actor_target = frozen_copy(self.actor)
        self.critic_target = frozen_copy(self.critic)
        self.actor_opt = adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), cfg.critic_lr)
        self.register_buffer("ou_state", torch.zeros(act_dim))
        self.compiled = None  # set by enable_compile()

    def enable_compile(self, compile: bool = True) -> None:
        """Run ``update`` as one compiled pure function (``qbins.agents.compiled``)."""
        from qbins.agents.compiled import CompiledUpdate

        self.compiled = CompiledUpdate(self, compile=compile)

    def reset_noise(self) -> None:
        self.ou_state.zero_()

    @torch.no_grad()
    def explore(self, obs: Tensor) -> Tensor:
        a = self.actor.forward(obs)
        sigma = self.cfg.exploration_noise
        if self.cfg.exploration == "ou":  # Ornstein-Uhlenbeck, theta 0.15, dt 1e-2 (as RL Zoo)
            theta, dt = 0.15, 1e-2
            self.ou_state += -theta * self.ou_state * dt + sigma * dt**0.5 * torch.randn_like(self.ou_state)
            noise = self.ou_state
        else:
            noise = sigma * torch.randn_like(a)
        return a.add_(noise).clamp_(-1.0, 1.0)  # a is the actor's fresh output: in place, the same numbers

    def _noise(self, batch: Batch) -> Tensor:
        """Standard normal draws for target policy smoothing (zeros when it is off)."""
        return torch.randn_like(batch.act) if self.cfg.target_noise > 0 else torch.zeros_like(batch.act)

    def _target(self, batch: Batch, noise: Tensor):
        """TD target of the target networks at (s', a'), a' = pi_target(s') + clip(sigma noise, -c, c)."""
        cfg = self.cfg
        next_act = self.actor_target(batch.next_obs)
        if cfg.target_noise > 0:
            next_act = (next_act + (noise * cfg.target_noise).clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(-1.0, 1.0)
        bound = self.lower_bound(batch)
        gamma = self.discount(batch)
        return self.critic_target.target(batch.next_obs, next_act, batch.reward, batch.terminated, gamma, bound)

    def critic_loss(self, batch: Batch, noise: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        with torch.no_grad():
            target = self._target(batch, self._noise(batch) if noise is None else noise)
        return self.critic.loss(batch.obs, batch.act, target)

    def actor_loss(self, obs: Tensor) -> Tensor:
        """-mean_b Q(s_b, pi(s_b)); the critic's weights are frozen so they get no gradient."""
        self.critic.requires_grad_(False)
        try:
            return -self.critic.q_value(obs, self.actor(obs)).mean()
        finally:
            self.critic.requires_grad_(True)

    def update_inputs(self, batch: Batch) -> tuple[tuple[Tensor, ...], bool]:
        """Count the update, prepare the batch (``Agent.prepare``) and draw its randomness:
        ``((*batch, noise), do_actor)``."""
        self.n_updates += 1
        batch = self.prepare(batch)
        return (*batch, self._noise(batch)), self.n_updates % self.cfg.policy_delay == 0

    def _update(self, batch: Batch) -> dict[str, Tensor]:
        (*fields, noise), do_actor = self.update_inputs(batch)
        batch = Batch(*fields)
        if self.compiled is not None:
            return self.compiled(batch, noise, do_actor)
        loss, metrics = self.critic_loss(batch, noise)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        metrics["critic_loss"] = loss.detach()
        if do_actor:
            actor_loss = self.actor_loss(batch.obs)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            polyak_update(self.critic, self.critic_target, self.cfg.tau)
            polyak_update(self.actor, self.actor_target, self.cfg.tau)
            metrics["actor_loss"] = actor_loss.detach()
        return metrics

    def extra_state(self) -> dict:
        return {
            **super().extra_state(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }

    def load_extra_state(self, state: dict) -> None:
        super().load_extra_state(state)
        if "actor_opt" in state:
            self.actor_opt.load_state_dict(state["actor_opt"])
            self.critic_opt.load_state_dict(state["critic_opt"])
