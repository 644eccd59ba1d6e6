"""Polyak (soft) target updates."""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def polyak_update(online: nn.Module, target: nn.Module, tau: float) -> None:
    """theta_target <- (1 - tau) theta_target + tau theta_online, one fused foreach op."""
    t = [p for p in target.parameters()]
    o = [p for p in online.parameters()]
    torch._foreach_lerp_(t, o, tau)
