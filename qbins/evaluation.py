"""Deterministic test episodes."""

from __future__ import annotations

import numpy as np

from qbins.envs import make_env


def run_episodes(agent, env, episodes: int, seed: int) -> np.ndarray:
    """Returns of ``episodes`` deterministic episodes on ``env`` (first reset seeded with ``seed``)."""
    returns = np.zeros(episodes)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed if ep == 0 else None)
        done = False
        while not done:
            obs, r, term, trunc, _ = env.step(agent.act(obs, deterministic=True))
            returns[ep] += r
            done = term or trunc
    return returns


def evaluate_agent(agent, env_id: str, episodes: int = 10, seed: int = 0) -> np.ndarray:
    """Returns of ``episodes`` deterministic test episodes of ``agent`` on a fresh ``env_id``."""
    env = make_env(env_id)
    try:
        return run_episodes(agent, env, episodes, seed)
    finally:
        env.close()
