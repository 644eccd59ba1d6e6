"""Categorical (fixed-bin) value distributions: support, projection, expectation, losses.

References: Bellemare et al. 2017 (C51), Algorithm 1; the seed paper (Kim 2025), Algorithm 1
and eq. for the expected Q-value; spec ``algorithms.md`` ("Classification critic").
"""

from __future__ import annotations

import torch
from torch import Tensor


def support(v_min: float, v_max: float, num_atoms: int, *, dtype=torch.float32, device=None) -> Tensor:
    """Atoms z_i = V_min + i * dz, dz = (V_max - V_min) / (K - 1), i = 0..K-1 (Algorithm 1, l. 4-5)."""
    if num_atoms < 2:
        raise ValueError(f"num_atoms={num_atoms} is invalid: need at least 2 atoms")
    if not v_min < v_max:
        raise ValueError(f"v_min={v_min} must be < v_max={v_max}")
    return torch.linspace(v_min, v_max, num_atoms, dtype=dtype, device=device)


def expectation(logits: Tensor, atoms: Tensor) -> Tensor:
    """Q(s, a) = sum_i softmax(logits)_i z_i, over the last dim: (..., K) -> (...)."""
    return torch.softmax(logits, dim=-1) @ atoms


def project(
    next_probs: Tensor,
    rewards: Tensor,
    terminated: Tensor,
    gamma: float,
    support: Tensor,
    lower_bound: Tensor | None = None,
) -> Tensor:
    """Project the Bellman-shifted distribution r + gamma z (1 - d) back onto ``support``.

    C51 projection (Bellemare et al. 2017, Alg. 1; Kim 2025, Alg. 1):
    Tz_i = r + gamma z_i (1 - terminated); optionally Tz_i = max(Tz_i, G) (lower bound, spec
    "Q-value lower bound", applied before the clamp); clamp to [V_min, V_max];
    b = (Tz_i - V_min) / dz; mass p_i goes to floor(b) with weight (1 - frac(b)) and to
    floor(b) + 1 with weight frac(b). When b is an integer all the mass stays on that atom, so
    mass is conserved exactly (the l == u case that loses mass in naive code cannot occur); b
    within a few ulps of an integer (float rounding of a target on an atom) counts as on it.

    Args:
        next_probs: (B, K) target-network probabilities at (s', a').
        rewards, terminated: (B,). ``terminated`` is 1 where the episode ended by termination.
        gamma: discount.
        support: (K,) evenly spaced atoms.
        lower_bound: optional (B,) per-sample lower bound (use -inf for "no bound").
    Returns:
        (B, K) projected target probabilities, same dtype as ``next_probs``.
    """
    k = support.shape[0]
    v_min, v_max = support[0], support[-1]
    dz = (v_max - v_min) / (k - 1)
    not_done = (1.0 - terminated.to(next_probs.dtype)).unsqueeze(-1)  # (B, 1)
    tz = rewards.to(next_probs.dtype).unsqueeze(-1) + gamma * not_done * support  # (B, K)
    if lower_bound is not None:
        tz = torch.maximum(tz, lower_bound.to(tz.dtype).unsqueeze(-1))
    tz = tz.clamp(v_min, v_max)
    b = (tz - v_min) / dz  # (B, K), in [0, K-1]
    # A target on an atom can come out a few ulps off an integer (float32 V_max: 94.99999 for 95);
    # snap it, or a sliver of its mass would leak to the neighbour below.
    snap = 8 * torch.finfo(b.dtype).eps * (k - 1)
    rounded = b.round()
    b = torch.where((b - rounded).abs() <= snap, rounded, b)
    lower = b.floor().clamp(0, k - 1)
    frac = b - lower  # weight for the upper neighbour, in [0, 1)
    lower_idx = lower.long()
    upper_idx = (lower_idx + 1).clamp(max=k - 1)  # frac == 0 whenever upper would overflow
    out = torch.zeros_like(next_probs)
    out.scatter_add_(-1, lower_idx, next_probs * (1.0 - frac))
    out.scatter_add_(-1, upper_idx, next_probs * frac)
    return out


def cross_entropy(logits: Tensor, target_probs: Tensor) -> Tensor:
    """Per-sample CE: -sum_i P_i log softmax(logits)_i, (B, K) -> (B,)."""
    return -(target_probs * torch.log_softmax(logits, dim=-1)).sum(-1)


def kl_divergence(logits: Tensor, target_probs: Tensor) -> Tensor:
    """Per-sample KL(P || softmax(logits)) = sum_i P_i (log P_i - log q_i), with 0 log 0 = 0."""
    log_q = torch.log_softmax(logits, dim=-1)
    return (torch.xlogy(target_probs, target_probs) - target_probs * log_q).sum(-1)
