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
    """Q(s, a) = sum_i softmax(logits)_i z_i, over the last dim: (..., K) -> (...).

    An element-wise product and sum, not a matmul, so bf16 autocast never lowers its precision."""
    return (torch.softmax(logits.float(), dim=-1) * atoms).sum(-1)


def snap_to_atoms(b: Tensor, k: int) -> Tensor:
    """Fractional atom positions b in [0, K-1], with values within a few ulps of an integer made
    that integer: a target on an atom can come out a few ulps off (float32 V_max: 94.99999 for 95),
    and would leak a sliver of its mass to the neighbour below."""
    snap = 8 * torch.finfo(b.dtype).eps * (k - 1)
    rounded = b.round()
    return torch.where((b - rounded).abs() <= snap, rounded, b)


def project(
    next_probs: Tensor,
    rewards: Tensor,
    terminated: Tensor,
    gamma: float | Tensor,
    support: Tensor,
    lower_bound: Tensor | None = None,
    next_bonus: Tensor | None = None,
) -> Tensor:
    """Project the Bellman-shifted distribution r + gamma (1 - d) (z + c) back onto ``support``.

    C51 projection (Bellemare et al. 2017, Alg. 1; Kim 2025, Alg. 1):
    Tz_i = r + gamma (z_i + c) (1 - terminated), c a per-sample bonus of the next state (SAC's
    entropy term -alpha log pi(a'|s'), 0 when ``next_bonus`` is None: each atom is shifted by it, as
    the scalar target adds it to min Q'); optionally Tz_i = max(Tz_i, G) (lower bound, spec
    "Q-value lower bound", applied before the clamp); clamp to [V_min, V_max];
    b = (Tz_i - V_min) / dz; mass p_i goes to floor(b) with weight (1 - frac(b)) and to
    floor(b) + 1 with weight frac(b). When b is an integer all the mass stays on that atom, so
    mass is conserved exactly (the l == u case that loses mass in naive code cannot occur); b
    within a few ulps of an integer (float rounding of a target on an atom) counts as on it.

    Args:
        next_probs: (B, K) target-network probabilities at (s', a').
        rewards, terminated: (B,). ``terminated`` is 1 where the episode ended by termination.
        gamma: discount, or a per-sample discount (B,) (an n-step return's gamma^m).
        support: (K,) evenly spaced atoms.
        lower_bound: optional (B,) per-sample lower bound (use -inf for "no bound").
        next_bonus: optional (B,) per-sample shift of the next state's atoms.
    Returns:
        (B, K) projected target probabilities, same dtype as ``next_probs``.
    """
    k = support.shape[0]
    v_min, v_max = support[0], support[-1]
    dz = (v_max - v_min) / (k - 1)
    not_done = (1.0 - terminated.to(next_probs.dtype)).unsqueeze(-1)  # (B, 1)
    atoms = support if next_bonus is None else support + next_bonus.to(next_probs.dtype).unsqueeze(-1)  # (B, K)
    if isinstance(gamma, Tensor):  # a per-sample discount (n-step returns: gamma^m), (B,)
        not_done = not_done * gamma.to(next_probs.dtype).unsqueeze(-1)
        gamma = 1.0
    tz = rewards.to(next_probs.dtype).unsqueeze(-1) + gamma * not_done * atoms  # (B, K)
    if lower_bound is not None:
        tz = torch.maximum(tz, lower_bound.to(tz.dtype).unsqueeze(-1))
    tz = tz.clamp(v_min, v_max)
    b = snap_to_atoms((tz - v_min) / dz, k)  # (B, K), in [0, K-1]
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


def _clamp_to(values: Tensor, support: Tensor) -> Tensor:
    return values.clamp(support[0], support[-1])


def two_hot(values: Tensor, support: Tensor) -> Tensor:
    """Two-hot encoding of scalar targets ("Stop Regressing", Farebrother et al. 2024, sec. 3):
    y (B,) clamped to [z_0, z_{K-1}]; with b = (y - z_0) / dz, mass 1 - frac(b) on atom floor(b)
    and frac(b) on floor(b) + 1; all of it on one atom when y lands on it. (B,) -> (B, K).
    Its mean is y exactly for y inside the support."""
    k = support.shape[0]
    dz = (support[-1] - support[0]) / (k - 1)
    b = snap_to_atoms((_clamp_to(values, support) - support[0]) / dz, k)  # (B,)
    lower = b.floor().clamp(0, k - 1)
    frac = (b - lower).unsqueeze(-1)  # (B, 1)
    lower_idx = lower.long().unsqueeze(-1)  # (B, 1)
    upper_idx = (lower_idx + 1).clamp(max=k - 1)
    out = torch.zeros(*values.shape, k, dtype=values.dtype, device=values.device)  # (B, K)
    out.scatter_add_(-1, lower_idx, 1.0 - frac)
    out.scatter_add_(-1, upper_idx, frac)
    return out


def hl_gauss(values: Tensor, support: Tensor, sigma: float | Tensor) -> Tensor:
    """HL-Gauss target ("Stop Regressing", Farebrother et al. 2024, eq. 3; Imani & White 2018):
    the normal N(y, sigma^2) integrated over each atom's bin, renormalised to sum to 1.

    Bins are centred on the atoms, with edges halfway between neighbours and the outer edges
    dz/2 beyond the end atoms: e_0 = z_0 - dz/2, e_i = z_{i-1} + dz/2, e_K = z_{K-1} + dz/2;
    p_i = Phi((e_{i+1} - y) / sigma) - Phi((e_i - y) / sigma), y clamped to [z_0, z_{K-1}] first.
    ``sigma`` is in value units ("Stop Regressing" uses 0.75 dz). (B,) -> (B, K)."""
    k = support.shape[0]
    dz = (support[-1] - support[0]) / (k - 1)
    edges = torch.cat([support[:1] - dz / 2, support + dz / 2])  # (K + 1,)
    y = _clamp_to(values, support).unsqueeze(-1)  # (B, 1)
    cdf = torch.special.ndtr((edges - y) / sigma)  # (B, K + 1)
    p = cdf[..., 1:] - cdf[..., :-1]  # (B, K)
    return p / p.sum(-1, keepdim=True)


def hellinger(logits: Tensor, target_probs: Tensor) -> Tensor:
    """Per-sample squared Hellinger distance H^2(P, Q) = 1 - sum_i sqrt(p_i q_i), Q = softmax(logits).

    Written as sum_i sqrt(p_i) exp(log q_i / 2), so its gradient is finite where p_i = 0.
    (B, K) -> (B,)."""
    sqrt_q = torch.exp(0.5 * torch.log_softmax(logits, dim=-1))
    return 1.0 - (target_probs.clamp_min(0).sqrt() * sqrt_q).sum(-1)


def wasserstein(logits: Tensor, target_probs: Tensor, support: Tensor) -> Tensor:
    """Per-sample 1-Wasserstein distance between P and Q = softmax(logits) on one evenly spaced
    support, in value units: W1 = dz * sum_{i < K-1} |CDF_P(i) - CDF_Q(i)| (the 1-D closed form:
    O(K), no optimal-transport solve). (B, K) -> (B,)."""
    dz = (support[-1] - support[0]) / (support.shape[0] - 1)
    diff = torch.cumsum(torch.softmax(logits, dim=-1) - target_probs, dim=-1)[..., :-1]  # (B, K - 1)
    return dz * diff.abs().sum(-1)


def auto_support(rewards, episode_ends, gamma: float, reach: float = 0.0) -> tuple[float, float]:
    """The automatic support (qbins' rule; the paper leaves adaptive binning to future work).

    From the warm-up's transitions: G_t, the discounted return-to-go within each episode
    (``episode_ends``: indices of the last transition of each finished episode; the last, unfinished
    episode counts as it is); lo = min(min G, 0), hi = max(max G, 0), span = hi - lo; the support is
    [lo - w, hi + w] with w = max(span, reach * max_t |r_t| / (1 - gamma)): the returns of random
    play widened on each side by their own range or, with ``reach`` > 0, by ``reach`` times the
    value of the warm-up's largest reward held for ever (1 / (1 - gamma) steps), whichever is
    larger. The second term is for tasks where a learned policy earns several times random play's
    best reward per step (MuJoCo locomotion: random play's discounted returns reach ~100-180, a
    trained policy's ~350-1,100). Always holds 0; everything stays in the task's units.
    """
    import numpy as np

    from qbins.functional.returns import discounted_return_to_go

    r = np.asarray(rewards, dtype=np.float64)
    if r.size == 0:
        raise ValueError("the automatic support needs at least one warm-up transition")
    bounds = sorted({int(e) + 1 for e in episode_ends if 0 <= int(e) < r.size - 1} | {0, r.size})
    g = np.concatenate([discounted_return_to_go(r[a:b], gamma) for a, b in zip(bounds[:-1], bounds[1:])])
    lo, hi = min(float(g.min()), 0.0), max(float(g.max()), 0.0)
    span = max(hi - lo, 1e-3)
    if reach > 0:
        horizon = 1.0 / (1.0 - gamma) if gamma < 1 else float(r.size)
        span = max(span, reach * float(np.abs(r).max()) * horizon)
    return lo - span, hi + span
