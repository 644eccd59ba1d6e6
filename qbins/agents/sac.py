"""SAC v2 (Haarnoja et al. 2018b) with automatic entropy temperature.

Order: temperature, critics, actor, Polyak (as SB3), except that the critic and actor steps use the
temperature after its step (SB3 uses the value from before it; kept so committed studies reproduce).
alpha step: J(alpha) = -E[log alpha (log pi(a|s) + H_target)], H_target = -|A|;
critic step: y = r + gamma (1 - d) (min_j Q_target_j(s', a') - alpha log pi(a'|s')), a' ~ pi(s')
(with ``n_step``: the n-step return and its intermediate entropy bonuses, ``soft_reward``, and gamma^m);
actor step: J(pi) = E[alpha log pi(a|s) - min_j Q_j(s, a)], a ~ pi(s) reparameterised.
With ``policy_delay`` N the temperature and actor steps come every N-th update (FlashSAC: 2); the
critic and its Polyak-averaged target every update.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from qbins.actors import SquashedGaussianActor
from qbins.agents.base import Agent, adam
from qbins.agents.deterministic import frozen_copy
from qbins.buffer import Batch
from qbins.config import Config
from qbins.functional.polyak import polyak_update


class SACAgent(Agent):
    def __init__(self, cfg: Config, obs_dim: int, act_dim: int, critic: nn.Module):
        super().__init__(cfg, obs_dim, act_dim)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, cfg.hidden, cfg.layer_norm)
        self.critic = critic
        self.critic_target = None if cfg.crossq else frozen_copy(critic)  # CrossQ: no target network
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        scale = cfg.target_entropy_scale
        self.target_entropy = -scale * float(act_dim) if cfg.target_entropy is None else cfg.target_entropy
        self.actor_opt = adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), cfg.critic_lr)
        self.alpha_opt = adam([self.log_alpha], cfg.alpha_lr)
        self.compiled = None  # set by enable_compile()

    @torch.no_grad()
    def explore(self, obs: Tensor) -> Tensor:
        return self.actor.explore(obs)

    def alpha_loss(self, log_prob: Tensor) -> Tensor:
        return -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()

    def _target_inputs(
        self, batch: Batch, alpha: Tensor, eps_next: Tensor | None = None, eps_mid: Tensor | None = None
    ) -> tuple:
        """What a critic's TD target takes: (s', a' ~ pi(s'), the soft reward, d, the discount, the
        lower bound, the next entropy bonus -alpha log pi(a'|s'))."""
        next_act, next_log_prob = self.actor.sample(batch.next_obs, eps_next)
        bound = self.lower_bound(batch)
        reward = self.soft_reward(batch, alpha, eps_mid)
        return batch.next_obs, next_act, reward, batch.terminated, self.discount(batch), bound, -alpha * next_log_prob

    def _target(self, batch: Batch, alpha: Tensor, eps_next: Tensor | None = None, eps_mid: Tensor | None = None):
        return self.critic_target.target(*self._target_inputs(batch, alpha, eps_next, eps_mid))

    def soft_reward(self, batch: Batch, alpha: Tensor, eps_mid: Tensor | None = None) -> Tensor:
        """The reward part of the soft TD target: r, or an n-step return with the entropy bonus of
        each intermediate state, sum_{k=1}^{m-1} gamma^k (-alpha log pi(a_k|s_k)), a_k drawn afresh
        from the current policy (the stored actions came from older ones; Haarnoja et al. 2018,
        eq. 3 unrolled). (B,)"""
        if batch.mid_obs is None:
            return batch.reward
        b, k, o = batch.mid_obs.shape
        eps = None if eps_mid is None else eps_mid.reshape(b * k, -1)
        _, log_prob = self.actor.sample(batch.mid_obs.reshape(b * k, o), eps)  # (B k,)
        return batch.reward - alpha * (batch.mid_weight * log_prob.reshape(b, k)).sum(1)

    def critic_loss(self, batch: Batch, alpha: Tensor, eps_next: Tensor | None = None, eps_mid: Tensor | None = None):
        """``(loss, metrics)``; with ``crossq`` ``(loss, metrics, stats)`` of the online critic's joint
        pass (``Critic.joint_loss``), whose statistics ``critic.track`` adds after the step."""
        with torch.no_grad():
            inputs = self._target_inputs(batch, alpha, eps_next, eps_mid)
        if self.critic_target is None:  # CrossQ: the online critic's joint pass gives the target
            return self.critic.joint_loss(batch.obs, batch.act, *inputs)
        with torch.no_grad():
            target = self.critic_target.target(*inputs)
        return self.critic.loss(batch.obs, batch.act, target)

    def actor_loss(self, obs: Tensor, act: Tensor, log_prob: Tensor, alpha: Tensor) -> Tensor:
        """E[alpha log pi - min_j Q_j(s, a)]; the critic's weights are frozen (no gradient)."""
        self.critic.requires_grad_(False)
        try:
            return (alpha * log_prob - self.critic.q_value(obs, act)).mean()
        finally:
            self.critic.requires_grad_(True)

    def enable_compile(self, compile: bool = True) -> None:
        """Run ``update`` as one compiled pure function (``qbins.agents.compiled``)."""
        from qbins.agents.compiled import CompiledSACUpdate

        self.compiled = CompiledSACUpdate(self, compile=compile)

    def update_inputs(self, batch: Batch) -> tuple[tuple[Tensor, ...], bool]:
        """Count the update, prepare the batch (``Agent.prepare``) and draw its randomness:
        ``((*batch, eps_pi, eps_next, eps_mid), do_actor)``, the actor and temperature stepping every
        ``policy_delay``-th update (every update by default); ``eps_mid`` (B, n-1, A) for an n-step
        batch's intermediate states, else None."""
        self.n_updates += 1
        batch = self.prepare(batch)
        do_actor = self.n_updates % self.cfg.policy_delay == 0
        eps_pi, eps_next = torch.randn_like(batch.act), torch.randn_like(batch.act)
        eps_mid = (
            None if batch.mid_obs is None else batch.act.new_empty(*batch.mid_obs.shape[:2], self.act_dim).normal_()
        )
        return (*batch, eps_pi, eps_next, eps_mid), do_actor

    def _update(self, batch: Batch) -> dict[str, Tensor]:
        (*fields, eps_pi, eps_next, eps_mid), do_actor = self.update_inputs(batch)
        batch = Batch(*fields)
        if self.compiled is not None:
            return self.compiled(batch, eps_pi, eps_next, do_actor, eps_mid)
        if do_actor:
            act, log_prob = self.actor.sample(batch.obs, eps_pi)
            alpha_loss = self.alpha_loss(log_prob)
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
        alpha = self.log_alpha.detach().exp()

        loss, metrics, *stats = self.critic_loss(batch, alpha, eps_next, eps_mid)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        if stats:  # CrossQ: the joint pass's batch statistics join the running ones
            self.critic.track(stats[0])

        if not do_actor:  # a delayed step: the critic and its target only
            self._polyak()
            return {**metrics, "critic_loss": loss.detach(), "alpha": alpha}
        actor_loss = self.actor_loss(batch.obs, act, log_prob, alpha)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        self._polyak()
        metrics.update(
            critic_loss=loss.detach(),
            actor_loss=actor_loss.detach(),
            alpha=alpha,
            alpha_loss=alpha_loss.detach(),
            entropy=-log_prob.detach().mean(),
        )
        return metrics

    def _polyak(self) -> None:
        if self.critic_target is not None:
            polyak_update(self.critic, self.critic_target, self.cfg.tau)

    def extra_state(self) -> dict:
        opts = {k: getattr(self, k).state_dict() for k in ("actor_opt", "critic_opt", "alpha_opt")}
        return {**super().extra_state(), **opts}

    def load_extra_state(self, state: dict) -> None:
        super().load_extra_state(state)
        for k in ("actor_opt", "critic_opt", "alpha_opt"):
            if k in state:
                getattr(self, k).load_state_dict(state[k])
