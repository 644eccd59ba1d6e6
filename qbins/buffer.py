"""Replay buffer on preallocated tensors, with episodic discounted return-to-go for lower bounds.

``terminated`` (the MDP ended: no bootstrap) is kept apart from truncation (time limit: the
real final observation is stored and bootstrapped from). When an episode ends with
``terminated`` its discounted return-to-go G_t = sum_k gamma^k r_{t+k} is written for each of
its transitions (spec: "Q-value lower bound", episodic); every other transition has -inf.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from qbins.functional.returns import discounted_return_to_go


class Batch(NamedTuple):
    obs: Tensor  # (B, O)
    act: Tensor  # (B, A)
    reward: Tensor  # (B,)
    next_obs: Tensor  # (B, O)
    terminated: Tensor  # (B,) float, 1 = terminal
    return_to_go: Tensor  # (B,) episodic lower bound, -inf where unknown


class ReplayBuffer:
    """Ring buffer of transitions stored as torch tensors on ``device``."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, gamma: float, device: str | torch.device = "cpu"):
        self.capacity, self.gamma, self.device = capacity, gamma, torch.device(device)
        z = dict(dtype=torch.float32, device=self.device)
        self.obs = torch.zeros(capacity, obs_dim, **z)
        self.next_obs = torch.zeros(capacity, obs_dim, **z)
        self.act = torch.zeros(capacity, act_dim, **z)
        self.reward = torch.zeros(capacity, **z)
        self.terminated = torch.zeros(capacity, **z)
        self.return_to_go = torch.full((capacity,), -float("inf"), **z)
        self.ptr = 0
        self.size = 0
        self._episode_rewards: list[float] = []
        # On the CPU each step writes through NumPy views of the same memory: one cheap store per
        # field instead of a torch dispatch each (the same float32 rounding, so the same values).
        self._views = tuple(getattr(self, k).numpy() for k in Batch._fields) if self.device.type == "cpu" else None

    def __len__(self) -> int:
        return self.size

    def add(self, obs, act, reward: float, next_obs, terminated: bool) -> None:
        i = self.ptr
        values = (obs, act, float(reward), next_obs, float(terminated), -float("inf"))  # in Batch._fields order
        if self._views is not None:
            for view, v in zip(self._views, values):
                view[i] = v
        else:
            for k, v in zip(Batch._fields, values):
                getattr(self, k)[i] = torch.as_tensor(v, dtype=torch.float32)
        self._episode_rewards.append(float(reward))
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def end_episode(self, terminated: bool) -> None:
        """Close the current episode; if it terminated, store its discounted return-to-go."""
        rewards = np.asarray(self._episode_rewards[-self.capacity :])
        self._episode_rewards = []
        if not terminated or rewards.size == 0:
            return
        g = torch.as_tensor(discounted_return_to_go(rewards, self.gamma), dtype=torch.float32)
        start = (self.ptr - rewards.size) % self.capacity
        idx = (torch.arange(rewards.size) + start) % self.capacity
        self.return_to_go[idx.to(self.device)] = g.to(self.device)

    def state_dict(self) -> dict:
        """The stored transitions (only the filled part) and the ring pointer, for resume checkpoints."""
        n = self.size
        return {
            "capacity": self.capacity,
            "ptr": self.ptr,
            "size": n,
            "episode_rewards": list(self._episode_rewards),
            **{k: getattr(self, k)[:n].cpu().clone() for k in Batch._fields},
        }

    def load_state_dict(self, state: dict) -> None:
        """Load a ``state_dict``; into a larger buffer too (a run extended to more steps, whose buffer
        was sized to its earlier budget), as long as the saved ring never overwrote a transition:
        the transitions then sit in order from slot 0, as in a buffer that had been larger all along."""
        n, ptr = int(state["size"]), int(state["ptr"])
        saved_capacity = int(state.get("capacity", self.capacity))
        if n > self.capacity:
            raise ValueError(f"buffer state holds {n} transitions, more than the capacity {self.capacity}")
        if saved_capacity != self.capacity:
            if ptr != n % saved_capacity:  # it wrapped: its oldest transitions are gone, the order is rotated
                raise ValueError(
                    f"a replay buffer that wrapped (capacity {saved_capacity}) cannot be loaded into one of "
                    f"capacity {self.capacity}"
                )
            ptr = n % self.capacity
        for k in Batch._fields:
            getattr(self, k)[:n] = state[k].to(self.device)
        self.ptr, self.size = ptr, n
        self._episode_rewards = list(state["episode_rewards"])

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device="cpu").to(self.device)
        pick = [torch.index_select(getattr(self, k), 0, idx) for k in Batch._fields]  # (B, ...) copies
        return Batch(*pick)
