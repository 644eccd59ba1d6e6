"""Pendulum variants that fail on purpose, for fault tests: ``tests.faulty_envs:<Id>`` ids.

The fault hits only the training env of seed 2 (the env whose first reset is seeded with 2;
evaluation envs are seeded from 10,000 on), after ``AT_STEP`` steps.
"""

from __future__ import annotations

import os
import signal

import gymnasium as gym
import numpy as np

AT_STEP = 150
FAULT_SEED = 2
SHORT_EPISODE = 50


class Faulty(gym.Wrapper):
    def __init__(self, env: gym.Env, fault: str):
        super().__init__(env)
        self.fault, self.steps, self.armed = fault, 0, False

    def reset(self, *, seed=None, options=None):
        if seed is not None and self.steps == 0:
            self.armed = seed == FAULT_SEED
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if self.armed and self.steps >= AT_STEP:
            if self.fault == "nan_reward":
                reward = float("nan")
            elif self.fault == "nan_obs":
                obs = np.full_like(obs, np.nan)
            elif self.fault == "raise":
                raise RuntimeError("simulated crash inside the env")
            elif self.fault == "sigkill":
                os.kill(os.getpid(), signal.SIGKILL)
            elif self.fault in ("sigint", "sigterm") and self.steps == AT_STEP:
                marker = os.environ.get("QBINS_TEST_SIGNAL_MARKER")  # the signal comes once: not again on resume
                if marker and not os.path.exists(marker):
                    open(marker, "w").close()
                    os.kill(os.getpid(), signal.SIGINT if self.fault == "sigint" else signal.SIGTERM)
            elif self.fault == "parent_sigint" and self.steps == AT_STEP:  # Ctrl-C to the study, not its worker
                marker = os.environ.get("QBINS_TEST_SIGNAL_MARKER")
                if marker and not os.path.exists(marker):
                    open(marker, "w").close()
                    os.kill(os.getppid(), signal.SIGINT)
        if self.armed and self.fault == "short" and self.steps % SHORT_EPISODE == 0:
            truncated = True  # seed 2's episodes end every SHORT_EPISODE steps: it meets an episode budget first
        return obs, reward, terminated, truncated, info


def _make(fault: str, **kwargs):
    return Faulty(gym.make("Pendulum-v1", **kwargs).unwrapped, fault)


for _id, _fault in [
    ("NaNRewardPendulum-v0", "nan_reward"),
    ("NaNObsPendulum-v0", "nan_obs"),
    ("CrashPendulum-v0", "raise"),
    ("KilledPendulum-v0", "sigkill"),
    ("ShortPendulum-v0", "short"),
    ("InterruptedPendulum-v0", "sigint"),
    ("TerminatedPendulum-v0", "sigterm"),
    ("StudyInterruptedPendulum-v0", "parent_sigint"),
]:
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=lambda _f=_fault, **kw: _make(_f, **kw), max_episode_steps=200)
# a custom task registered by importing its module, as users' own tasks are
if "CustomPendulum-v0" not in gym.registry:
    gym.register(
        id="CustomPendulum-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv", max_episode_steps=200
    )


class _Scaled(gym.RewardWrapper):
    def reward(self, reward):
        return 100.0 * reward


# Pendulum with rewards x 100 (the automatic support must find its range without V_min/V_max)
if "ScaledPendulum-v0" not in gym.registry:
    gym.register(
        id="ScaledPendulum-v0",
        entry_point=lambda **kw: _Scaled(gym.make("Pendulum-v1", **kw).unwrapped),
        max_episode_steps=200,
    )
