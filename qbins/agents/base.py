"""What every agent shares: acting, lower-bound targets, optimizers, parameter counts."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from qbins.buffer import Batch
from qbins.config import Config, scales_rewards
from qbins.nets import count_params
from qbins.normalise import ObsNormaliser, RewardScaler


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one pass over all parameters; ~2.5x the foreach step on CPU)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except RuntimeError:  # a device without a fused kernel
        return torch.optim.Adam(params, lr=lr, foreach=True)


def lower_bound_tensor(cfg: Config, batch: Batch, v_min: Tensor | None = None) -> Tensor | None:
    """Per-sample lower bound of the TD target (spec "Q-value lower bound"); ``v_min`` overrides
    ``cfg.v_min`` (a categorical critic's lowest atom, which the automatic support moves)."""
    if cfg.lower_bound == "none":
        return None
    if cfg.lower_bound == "vmin":
        return torch.full_like(batch.reward, cfg.v_min) if v_min is None else v_min.expand_as(batch.reward)
    return batch.return_to_go  # -inf where the episode did not terminate


class Agent(nn.Module):
    """Base of the two agent families: holds ``actor``, ``critic`` and the config."""

    actor: nn.Module
    critic: nn.Module

    def __init__(self, cfg: Config, obs_dim: int, act_dim: int):
        super().__init__()
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.n_updates = 0
        self._device: torch.device | None = None  # cached: ``act`` asks at every env step
        self.precision, self.precision_reason = cfg.precision, f"precision={cfg.precision}"  # set by build_agent
        # The field's cheap ingredients (qbins.normalise): the networks see normalised observations and
        # rewards divided by ``value_scale``; buffers only where switched on (older checkpoints load as before).
        self.obs_normaliser = ObsNormaliser(obs_dim) if cfg.obs_norm else None
        self.reward_scaler = RewardScaler(cfg.gamma, cfg.reward_g_max) if scales_rewards(cfg) else None
        if self.obs_normaliser is not None:
            self.register_buffer("obs_mean", torch.zeros(obs_dim))
            self.register_buffer("obs_std", torch.ones(obs_dim))
        if self.reward_scaler is not None:
            self.register_buffer("value_scale", torch.ones(()))
        if cfg.lr_end_scale != 1.0:  # the learning-rate schedule's factor, set from the step (not saved)
            self.register_buffer("lr_scale", torch.ones(()), persistent=False)

    def set_lr_scale(self, scale: float) -> None:
        """Scale the actor's and critics' learning rates to ``scale`` x actor_lr / critic_lr (the
        ``lr_end_scale`` schedule; the pure update reads the ``lr_scale`` buffer, Adam its groups)."""
        self.lr_scale.fill_(scale)
        for opt, lr in ((self.actor_opt, self.cfg.actor_lr), (self.critic_opt, self.cfg.critic_lr)):
            for group in opt.param_groups:
                group["lr"] = lr * scale

    @property
    def device(self) -> torch.device:
        if self._device is None:
            self._device = next(self.parameters()).device
        return self._device

    def _apply(self, fn, recurse=True):  # .to(), .cuda(), .cpu() ...: the device may change
        self._device = None
        return super()._apply(fn, recurse)

    def params_actor(self) -> int:
        return count_params(self.actor)

    def params_critic(self) -> int:
        return count_params(self.critic)

    @torch.no_grad()
    def set_support(self, v_min: float, v_max: float) -> None:
        """Move a categorical critic's atoms (online and target): the automatic support."""
        if not hasattr(self.critic, "set_support"):
            raise NotImplementedError(f"{type(self.critic).__name__} has no categorical support")
        self.critic.set_support(v_min, v_max)
        if self.cfg.critic_init == "neutral":  # re-centre the (still untrained) output on the new atoms
            self.critic.init_neutral(self.cfg.critic_init_value, shrink=False)
        if self.critic_target is not None:  # CrossQ has none
            self.critic_target.load_state_dict(self.critic.state_dict())

    def discount(self, batch: Batch) -> float | Tensor:
        """The bootstrap's discount: gamma, or an n-step batch's gamma^m per sample, (B,)."""
        return self.cfg.gamma if batch.discount is None else batch.discount

    def lower_bound(self, batch: Batch) -> Tensor | None:
        """The TD target's lower bound for ``batch``, in the networks' units ('vmin': a categorical
        critic's lowest atom; for other critics ``v_min``, given in task units, divided by the reward
        scale of the moment as the rewards are)."""
        atoms = getattr(self.critic if self.critic_target is None else self.critic_target, "atoms", None)
        bound = lower_bound_tensor(self.cfg, batch, None if atoms is None else atoms[0])
        if atoms is None and self.reward_scaler is not None and self.cfg.lower_bound == "vmin":
            bound = bound / self.value_scale
        return bound

    # --- observation normalisation and reward scale ---------------------------------------------
    def observe(self, obs) -> None:
        """Add an observation the agent is about to act on in training to the running statistics."""
        if self.obs_normaliser is not None:
            self.obs_normaliser.update(obs)
            mean, std = self.obs_normaliser.mean_std()
            self.obs_mean.copy_(torch.from_numpy(mean))
            self.obs_std.copy_(torch.from_numpy(std))

    def observe_reward(self, reward: float, episode_ended: bool) -> None:
        """Add a collected reward to the reward scale's running return statistics."""
        if self.reward_scaler is not None:
            self.reward_scaler.update(reward, episode_ended)

    def norm_obs(self, obs: Tensor) -> Tensor:
        """Observations as the networks see them (normalised with ``obs_norm``, else unchanged)."""
        return obs if self.obs_normaliser is None else (obs - self.obs_mean) / self.obs_std

    def prepare(self, batch: Batch) -> Batch:
        """A sampled batch (raw, as the buffer stores it) as the networks see it: observations
        normalised and rewards and return-to-go bounds divided by the scale of the moment."""
        if self.obs_normaliser is not None:
            batch = batch._replace(obs=self.norm_obs(batch.obs), next_obs=self.norm_obs(batch.next_obs))
            if batch.mid_obs is not None:
                batch = batch._replace(mid_obs=self.norm_obs(batch.mid_obs))
        if self.reward_scaler is not None:
            self.value_scale.fill_(self.reward_scaler.scale)
            batch = batch._replace(
                reward=batch.reward / self.value_scale, return_to_go=batch.return_to_go / self.value_scale
            )
        return batch

    def task_units(self, metrics: dict[str, Tensor]) -> dict[str, Tensor]:
        """An update's Q metrics back in the task's units (losses stay as the networks see them)."""
        if self.reward_scaler is None:
            return metrics
        return {k: v * self.value_scale if k in ("q_mean", "target_q_mean") else v for k, v in metrics.items()}

    @torch.no_grad()
    def policy_q(self, obs: Tensor) -> tuple[Tensor, Tensor | None]:
        """Q(s, pi(s)) of the deterministic policy in the task's units, (B,), and a categorical
        critic's distribution there, (B, K) (None for other critics)."""
        x = self.norm_obs(obs)
        act = self.actor(x)
        q = self.critic.q_value(x, act)
        if self.reward_scaler is not None:
            q = q * self.value_scale
        return q, (self.critic.probs(x, act) if hasattr(self.critic, "atoms") else None)

    def reset_noise(self) -> None:
        """Called at the start of every training episode."""

    def explore(self, obs: Tensor) -> Tensor:
        """Exploration action in [-1, 1]^A for a batch of observations."""
        raise NotImplementedError

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One gradient update; returns detached scalar tensors (no host sync).

        With ``precision="bf16"`` the matmuls run under bfloat16 autocast (parameters, gradients
        and Adam stay float32)."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            return self.task_units(self._update(batch))

    def _update(self, batch: Batch) -> dict[str, Tensor]:
        raise NotImplementedError

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action in [-1, 1]^A for one observation (or a batch)."""
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32))
        on_cpu = self.device.type == "cpu"
        if not on_cpu:
            x = x.to(self.device)
        single = x.dim() == 1
        x = x.reshape(1, -1) if single else x
        if self.obs_normaliser is not None:
            x = self.norm_obs(x)
        a = self.actor.forward(x) if deterministic else self.explore(x)  # no module hooks on the acting path
        a = a.numpy() if on_cpu else a.cpu().numpy()
        return a[0] if single else a

    def extra_state(self) -> dict:
        """Optimizer states, the running statistics etc., saved in checkpoints."""
        out: dict = {"n_updates": self.n_updates}
        for key, stats in (("obs_stats", self.obs_normaliser), ("reward_stats", self.reward_scaler)):
            if stats is not None:
                out[key] = stats.state_dict()
        return out

    def load_extra_state(self, state: dict) -> None:
        self.n_updates = state.get("n_updates", 0)
        for key, stats in (("obs_stats", self.obs_normaliser), ("reward_stats", self.reward_scaler)):
            if stats is not None and key in state:
                stats.load_state_dict(state[key])
