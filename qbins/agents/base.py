"""What every agent shares: acting, lower-bound targets, optimizers, parameter counts."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from qbins.buffer import Batch
from qbins.config import Config
from qbins.nets import count_params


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

    def set_support(self, v_min: float, v_max: float) -> None:
        """Move a categorical critic's atoms (online and target): the automatic support."""
        raise NotImplementedError(f"{type(self).__name__} has no categorical support")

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
            return self._update(batch)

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
        a = self.actor.forward(x) if deterministic else self.explore(x)  # no module hooks on the acting path
        a = a.numpy() if on_cpu else a.cpu().numpy()
        return a[0] if single else a

    def extra_state(self) -> dict:
        """Optimizer states etc., saved in checkpoints."""
        return {"n_updates": self.n_updates}

    def load_extra_state(self, state: dict) -> None:
        self.n_updates = state.get("n_updates", 0)
