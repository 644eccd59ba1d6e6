"""Env construction: id aliases, Box-action check, rescaling of actions from [-1, 1], seeding."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np

from qbins.errors import QbinsError

ALIASES = {"LunarLanderContinuous-v2": "LunarLanderContinuous-v3"}
PAPER_TASKS = ("Pendulum-v1", "MountainCarContinuous-v0", "LunarLanderContinuous-v3", "BipedalWalker-v3")


def canonical_env_id(env_id: str) -> str:
    """Map deprecated ids to their Gymnasium 1.x successor (with a warning)."""
    if env_id in ALIASES:
        new = ALIASES[env_id]
        warnings.warn(f"{env_id} is deprecated in Gymnasium 1.x; using {new}", stacklevel=2)
        return new
    return env_id


def check_env_id(env_id: str) -> None:
    """Raise QbinsError unless ``env_id`` is a registered Gymnasium id."""
    if env_id not in gym.registry:
        raise QbinsError(
            f"unknown env id {env_id!r}: allowed any registered Gymnasium id with a Box action space, "
            f"e.g. {', '.join(PAPER_TASKS)}"
        )


def make_env(env_id: str, seed: int | None = None) -> gym.Env:
    """Make ``env_id`` with actions rescaled from [-1, 1] to its bounds; float32 observations."""
    env_id = canonical_env_id(env_id)
    check_env_id(env_id)
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:  # e.g. missing extra dependency
        raise QbinsError(f"cannot make env {env_id!r}: {e}") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise QbinsError(f"env {env_id!r} has action space {space}: qbins needs a continuous Box action space")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        env.close()
        raise QbinsError(f"env {env_id!r} has an unbounded action space {space}: qbins needs finite bounds")
    ones = np.ones(space.shape, dtype=np.float32)
    env = gym.wrappers.RescaleAction(env, -ones, ones)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def dims(env: gym.Env) -> tuple[int, int]:
    """(observation size, action size) of a flat Box/Box env."""
    return int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
