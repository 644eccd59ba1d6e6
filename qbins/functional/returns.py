"""Discounted returns of an episode's rewards."""

from __future__ import annotations

import numpy as np


def discounted_return_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1}, G_T = r_T (reverse discounted cumulative sum), in float64.

    One pass from the episode's end, the same operations in the same order as SciPy's
    ``lfilter([1], [1, -gamma], reversed rewards)`` (equal to it bit for bit) without importing
    SciPy's signal package (~1.2 s at every process start); ~0.1 ms for a 1,000-step episode,
    once per episode.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    out, g = np.empty(rewards.shape[0]), 0.0
    for t, r in zip(range(rewards.shape[0] - 1, -1, -1), rewards[::-1].tolist()):
        g = r + gamma * g
        out[t] = g
    return out
