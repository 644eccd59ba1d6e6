"""Replay buffer on preallocated tensors, with episodic discounted return-to-go for lower bounds.

``terminated`` (the MDP ended: no bootstrap) is kept apart from truncation (time limit: the
real final observation is stored and bootstrapped from). When an episode ends with
``terminated`` its discounted return-to-go G_t = sum_k gamma^k r_{t+k} is written for each of
its transitions (spec: "Q-value lower bound", episodic); every other transition has -inf.

With ``n_step`` n > 1 a sampled transition t carries the n-step return instead (Sutton & Barto
2018, eq. 7.1; MR.Q uses n = 3): m = the number of steps from t, at most n, that stay in t's
episode and are already stored; reward R = sum_{k<m} gamma^k r_{t+k}; next_obs, terminated of
transition t+m-1; ``discount`` gamma^m (the bootstrap's factor, B,); ``mid_obs`` the states
s_{t+1}..s_{t+n-1} (B, n-1, O) and ``mid_weight`` gamma^k where step k is in the return, else 0
(B, n-1): SAC adds the policy's entropy bonus at those states. The return-to-go bound of t is
unchanged (it bounds Q(s_t, a_t) whatever the target).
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
    discount: Tensor | None = None  # (B,) gamma^m of an n-step return; None: gamma (one step)
    mid_obs: Tensor | None = None  # (B, n-1, O) the n-step return's intermediate states
    mid_weight: Tensor | None = None  # (B, n-1) gamma^k where intermediate step k is in the return, else 0


STORED = Batch._fields[:6]  # what the buffer holds per transition, in Batch order


class ReplayBuffer:
    """Ring buffer of transitions stored as torch tensors on ``device``."""

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        gamma: float,
        device: str | torch.device = "cpu",
        n_step: int = 1,
    ):
        self.capacity, self.gamma, self.device, self.n_step = capacity, gamma, torch.device(device), n_step
        z = dict(dtype=torch.float32, device=self.device)
        self.obs = torch.zeros(capacity, obs_dim, **z)
        self.next_obs = torch.zeros(capacity, obs_dim, **z)
        self.act = torch.zeros(capacity, act_dim, **z)
        self.reward = torch.zeros(capacity, **z)
        self.terminated = torch.zeros(capacity, **z)
        self.return_to_go = torch.full((capacity,), -float("inf"), **z)
        self.episode_end = torch.zeros(capacity, dtype=torch.bool, device=self.device)  # last of its episode
        self.ptr = 0
        self.size = 0
        self._episode_rewards: list[float] = []
        # On the CPU each step writes through NumPy views of the same memory: one cheap store per
        # field instead of a torch dispatch each (the same float32 rounding, so the same values).
        self._views = tuple(getattr(self, k).numpy() for k in STORED) if self.device.type == "cpu" else None
        self._end = self.episode_end.numpy() if self.device.type == "cpu" else self.episode_end

    def __len__(self) -> int:
        return self.size

    def add(self, obs, act, reward: float, next_obs, terminated: bool) -> None:
        i = self.ptr
        values = (obs, act, float(reward), next_obs, float(terminated), -float("inf"))  # in STORED order
        if self._views is not None:
            for view, v in zip(self._views, values):
                view[i] = v
        else:
            for k, v in zip(STORED, values):
                getattr(self, k)[i] = torch.as_tensor(v, dtype=torch.float32)
        self._end[i] = False
        self._episode_rewards.append(float(reward))
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def end_episode(self, terminated: bool) -> None:
        """Close the current episode; if it terminated, store its discounted return-to-go."""
        rewards = np.asarray(self._episode_rewards[-self.capacity :])
        self._episode_rewards = []
        if rewards.size:
            self.episode_end[(self.ptr - 1) % self.capacity] = True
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
            **{k: getattr(self, k)[:n].cpu().clone() for k in STORED},
            "episode_end": self.episode_end[:n].cpu().clone(),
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
        for k in STORED:
            getattr(self, k)[:n] = state[k].to(self.device)
        if "episode_end" in state:  # older checkpoints (one-step returns only) lack it
            self.episode_end[:n] = state["episode_end"].to(self.device)
        self.ptr, self.size = ptr, n
        self._episode_rewards = list(state["episode_rewards"])

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device="cpu").to(self.device)
        if self.n_step > 1:
            return self._n_step(idx)
        pick = [torch.index_select(getattr(self, k), 0, idx) for k in STORED]  # (B, ...) copies
        return Batch(*pick)

    def _n_step(self, idx: Tensor) -> Batch:
        """The n-step batch of the transitions ``idx`` (module docstring), without a loop over it."""
        n = self.n_step
        j = (idx.unsqueeze(1) + torch.arange(n, device=self.device)) % self.capacity  # (B, n) t, t+1, ...
        latest = (self.ptr - 1) % self.capacity  # its successor is not stored yet
        stop = (self.episode_end[j] | (j == latest)).float()  # (B, n) 1: no successor in the episode
        live = torch.cat([torch.ones_like(stop[:, :1]), torch.cumprod(1.0 - stop[:, :-1], 1)], 1)  # (B, n)
        powers = self.gamma ** torch.arange(n, device=self.device, dtype=torch.float64)
        weight = live * powers.float()  # (B, n) gamma^k where step k is in the return
        m = live.sum(1).long()  # (B,) steps in the return, 1..n
        last = j.gather(1, (m - 1).unsqueeze(1)).squeeze(1)  # (B,) the return's last transition
        return Batch(
            obs=self.obs[idx],
            act=self.act[idx],
            reward=(weight * self.reward[j]).sum(1),
            next_obs=self.next_obs[last],
            terminated=self.terminated[last],
            return_to_go=self.return_to_go[idx],
            discount=(self.gamma ** m.double()).float(),
            mid_obs=self.obs[j[:, 1:]],  # (B, n-1, O)
            mid_weight=weight[:, 1:],
        )
