"""Gaussian critics (CTD4, Valencia et al. 2024): Kalman fusion of an ensemble, Gaussian KL."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

FUSION_METHODS = ("interpolated", "kalman")


def fuse(
    mu: Tensor, sigma: Tensor, method: Literal["interpolated", "kalman"] = "interpolated"
) -> tuple[Tensor, Tensor]:
    """Sequential Kalman fusion of N Gaussian estimates: (N, B), (N, B) -> (B,), (B,).

    Critic 0 is fused with critic 1, then the result with critic 2, ... (CTD4, eq. 7-9):
    K = s1^2 / (s1^2 + s2^2); mu = m1 + K (m2 - m1);
    "kalman": sigma^2 = (1 - K) s1^2;
    "interpolated" (the CTD4 authors' default since mid-2024): sigma^2 = (1 - K) s1^2 + K s2^2 + 1e-6.
    """
    if method not in FUSION_METHODS:
        raise ValueError(f"fusion method {method!r} is unknown: allowed {', '.join(FUSION_METHODS)}")
    m, var = mu[0], sigma[0].square()
    for i in range(1, mu.shape[0]):  # loop over the (tiny) ensemble, not the batch
        var2 = sigma[i].square()
        gain = var / (var + var2)
        m = m + gain * (mu[i] - m)
        if method == "kalman":
            var = (1.0 - gain) * var
        else:
            var = (1.0 - gain) * var + gain * var2 + 1e-6
    return m, var.sqrt()


def gaussian_kl(mu_p: Tensor, sigma_p: Tensor, mu_q: Tensor, sigma_q: Tensor) -> Tensor:
    """Elementwise KL(N(mu_p, sigma_p^2) || N(mu_q, sigma_q^2)).

    = log(sigma_q / sigma_p) + (sigma_p^2 + (mu_p - mu_q)^2) / (2 sigma_q^2) - 1/2.
    """
    return torch.log(sigma_q / sigma_p) + (sigma_p.square() + (mu_p - mu_q).square()) / (2.0 * sigma_q.square()) - 0.5
