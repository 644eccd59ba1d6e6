"""Running statistics for the field's cheap ingredients: observation normalisation and the reward
scale that puts returns into a fixed support (SimbaV2, Lee et al. 2025, sec. 4.3; XQC).

Both are kept in float64 from the transitions a run collects, one set per seed (each agent owns
its own), and go into checkpoints and ``resume.pt`` as tensors (loaded with ``weights_only=True``).
The replay buffer keeps raw observations and rewards; the agent applies the statistics of the
moment when it samples a batch, and when it acts.
"""

from __future__ import annotations

import math

import numpy as np
import torch

OBS_EPS = 1e-8  # added to the variance before its square root (SimbaV2, Gymnasium's NormalizeObservation)
SCALE_EPS = 1e-8


def auto_gamma(time_limit: int | None, env_id: str = "") -> float:
    """gamma = clip((T/5 - 1) / (T/5), 0.95, 0.995) for a time limit of T steps (SimbaV2, XQC: an
    effective horizon of a fifth of the episode): 0.995 for T = 1,000, 0.975 for T = 200."""
    from qbins.errors import QbinsError

    if not time_limit or time_limit <= 0:
        raise QbinsError(
            f"gamma=auto is invalid for {env_id or 'this task'}: it has no time limit (max_episode_steps) to set "
            "the discount from; give a number, e.g. gamma=0.99"
        )
    h = time_limit / 5.0
    return float(min(max((h - 1.0) / h, 0.95), 0.995))


class RunningMeanVar:
    """Mean and (population) variance of a stream of vectors, Welford's update in float64."""

    def __init__(self, shape: tuple[int, ...] = ()):
        self.count = 0
        self.mean = np.zeros(shape, dtype=np.float64)
        self.m2 = np.zeros(shape, dtype=np.float64)

    def update(self, x) -> None:
        x = np.asarray(x, dtype=np.float64)
        self.count += 1
        delta = x - self.mean
        self.mean = self.mean + delta / self.count
        self.m2 = self.m2 + delta * (x - self.mean)

    @property
    def var(self) -> np.ndarray:
        return self.m2 / self.count if self.count else np.ones_like(self.m2)

    def state_dict(self) -> dict:
        mean, m2 = (torch.from_numpy(np.array(a, dtype=np.float64)) for a in (self.mean, self.m2))
        return {"count": self.count, "mean": mean, "m2": m2}

    def load_state_dict(self, state: dict) -> None:
        self.count = int(state["count"])
        self.mean = np.array(state["mean"].double().numpy(), dtype=np.float64)
        self.m2 = np.array(state["m2"].double().numpy(), dtype=np.float64)


class ObsNormaliser:
    """Running mean and variance of the observations a seed collects: x -> (x - mean) / sqrt(var + 1e-8)."""

    def __init__(self, obs_dim: int):
        self.stats = RunningMeanVar((obs_dim,))

    def update(self, obs) -> None:
        self.stats.update(np.asarray(obs, dtype=np.float64).reshape(-1))

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        """float64 (mean, std) of the observations so far (0 and 1 before the first)."""
        return self.stats.mean, np.sqrt(self.stats.var + OBS_EPS)

    def state_dict(self) -> dict:
        return self.stats.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stats.load_state_dict(state)


class RewardScaler:
    """SimbaV2's reward scale: rewards are divided by max(std(G), max |G| / G_max), G the running
    discounted return of the collected rewards (G <- gamma G + r, restarted at every episode end),
    its standard deviation and largest magnitude over every step so far. Scaled returns then
    stay within about [-G_max, G_max], the fixed support's range."""

    def __init__(self, gamma: float, g_max: float):
        self.gamma, self.g_max = gamma, g_max
        self.g = 0.0
        self.g_abs_max = 0.0
        self.stats = RunningMeanVar()

    def update(self, reward: float, episode_ended: bool) -> None:
        self.g = self.gamma * self.g + float(reward)
        self.stats.update(self.g)
        self.g_abs_max = max(self.g_abs_max, abs(self.g))
        if episode_ended:
            self.g = 0.0

    @property
    def scale(self) -> float:
        """The divisor of the rewards (1 before the first reward; never below 1e-8)."""
        if not self.stats.count:
            return 1.0
        return max(math.sqrt(float(self.stats.var) + SCALE_EPS), self.g_abs_max / self.g_max, SCALE_EPS)

    def state_dict(self) -> dict:
        return {"g": self.g, "g_abs_max": self.g_abs_max, "stats": self.stats.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.g, self.g_abs_max = float(state["g"]), float(state["g_abs_max"])
        self.stats.load_state_dict(state["stats"])
