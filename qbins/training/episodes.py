"""Episodes and collection: one env step, one gradient update, one periodic evaluation, the
running sums of a training episode, and the checks that stop a diverged run."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import torch

from qbins.buffer import ReplayBuffer
from qbins.config import Config
from qbins.errors import QbinsError
from qbins.evaluation import run_episodes
from qbins.functional.categorical import auto_support
from qbins.training.state import LoopState

EVAL_SEED_OFFSET = 10_000


class DivergedError(QbinsError):
    """The run produced a non-finite observation, reward, loss or parameter."""


def step_bound(cfg: Config, env) -> int:
    """Most env steps the run can take: ``steps``, or fewer when an episode budget with a time limit binds."""
    limit = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    if cfg.episodes and limit:
        return min(cfg.steps, cfg.episodes * int(limit))
    return cfg.steps


def check_can_update(cfg: Config, bound: int) -> None:
    """Raise QbinsError when no gradient update can happen within ``bound`` steps."""
    if bound <= cfg.warmup_steps or bound < cfg.batch_size:
        raise QbinsError(
            f"steps={bound} trains nothing: updates start after warmup_steps={cfg.warmup_steps} random steps, once "
            f"the buffer holds batch_size={cfg.batch_size} transitions; give more steps or a shorter warm-up"
        )


def check_finite_step(step: int, episode: int, obs, reward) -> None:
    if not math.isfinite(float(reward)):
        raise DivergedError(f"non-finite reward {reward} at step {step} (episode {episode}): the run is stopped")
    if not np.isfinite(obs).all():  # the method: ~half np.all's cost, at every env step
        raise DivergedError(f"non-finite observation {np.asarray(obs).tolist()} at step {step} (episode {episode})")


def check_finite_episode(step: int, episode: int, metrics: dict[str, float], agent) -> None:
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise DivergedError(f"non-finite {', '.join(bad)} at step {step} (episode {episode}): the run diverged")
    ok = torch.stack([p.isfinite().all() for p in agent.parameters()]).all()
    if not bool(ok):  # one host sync per episode, never in the update
        names = [n for n, p in agent.named_parameters() if not bool(p.isfinite().all())]
        raise DivergedError(f"non-finite parameters {names[:3]} at step {step} (episode {episode}): the run diverged")


class Episode:
    """The running sums of one training episode: return, length, loss sums (tensors, no sync)."""

    def __init__(self, start_s: float):
        self.start_s, self.ret, self.length = start_s, 0.0, 0
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = defaultdict(int)

    def add_step(self, reward: float) -> None:
        self.ret += float(reward)
        self.length += 1

    def add_update(self, metrics: dict[str, torch.Tensor]) -> None:
        sums, values = [], []
        for k, v in metrics.items():
            self.counts[k] += 1
            if k in self.sums:
                sums.append(self.sums[k])
                values.append(v)
            else:  # the episode's first: a copy of its own (v may be a view of a population's metrics)
                self.sums[k] = v.clone()
        if sums:  # one dispatch for all the metrics: the same additions as one `+` each
            torch._foreach_add_(sums, values)

    def metrics(self, time_s: float, train_time_s: float) -> dict[str, float]:
        """The episode's row of metrics: return, length, times, the mean of every update metric."""
        out = {"return": self.ret, "length": self.length, "episode_time_s": time_s, "train_time_s": train_time_s}
        out.update({k: (self.sums[k] / self.counts[k]).item() for k in self.sums})  # one sync per episode
        return out


def collect(cfg: Config, env, agent, buffer: ReplayBuffer, obs, step: int, episode: int):
    """One env step: a uniform random action during the warm-up, the exploring policy after;
    the transition goes into the buffer (raw: the agent normalises and scales what it samples).
    The observation acted on and the reward join the agent's running statistics (``obs_norm``, the
    reward scale). Returns ``(next_obs, reward, terminated, truncated)``."""
    if agent.obs_normaliser is not None:
        agent.observe(obs)
    action = env.action_space.sample() if step <= cfg.warmup_steps else agent.act(obs, deterministic=False)
    next_obs, reward, terminated, truncated, _ = env.step(action)
    check_finite_step(step, episode, next_obs, reward)
    if agent.reward_scaler is not None:
        agent.observe_reward(reward, bool(terminated or truncated))
    buffer.add(obs, action, reward, next_obs, terminated)
    return next_obs, reward, terminated, truncated


def lr_scale(cfg: Config, step: int) -> float:
    """The learning rates' factor at env ``step`` under ``lr_end_scale``: 1 at the first update
    (step warmup_steps + 1), ``lr_end_scale`` at the last (step ``steps``), linear in between.

    lr(t) = lr_0 (1 + (s - 1) u),  u = clip((t - w - 1) / (T - w - 1), 0, 1)."""
    span = cfg.steps - cfg.warmup_steps - 1
    u = min(max((step - cfg.warmup_steps - 1) / span, 0.0), 1.0) if span > 0 else 1.0
    return 1.0 + (cfg.lr_end_scale - 1.0) * u


def schedule(cfg: Config, agent, step: int) -> None:
    """Set the agent's learning rates for the updates of env ``step`` (nothing when they are constant)."""
    if cfg.lr_end_scale != 1.0:
        agent.set_lr_scale(lr_scale(cfg, step))


def update(cfg: Config, agent, buffer: ReplayBuffer, sampler: torch.Generator, step: int) -> dict[str, torch.Tensor]:
    """One gradient update once the warm-up is over and the buffer holds a batch (else nothing)."""
    if step > cfg.warmup_steps and len(buffer) >= cfg.batch_size:
        return agent.update(buffer.sample(cfg.batch_size, sampler))
    return {}


def updates(cfg: Config, agent, buffer: ReplayBuffer, sampler: torch.Generator, step: int, episode) -> None:
    """``updates_per_step`` gradient updates of one env step, each added to ``episode``'s sums."""
    schedule(cfg, agent, step)
    for _ in range(cfg.updates_per_step):
        episode.add_update(update(cfg, agent, buffer, sampler, step))


def eval_seed(seed: int, step: int) -> int:
    """The first reset's seed of the periodic evaluation at ``step``: seed + 10,000 + step below the
    final test's seed (seed + 1,000,000), and from there on moved 3,000,000 further, past the test's
    and the Q-accuracy episodes' seeds (seed + 2,000,000 + episode), so that none of them coincide
    whatever the budget (they would at step 990,000 of a 1M-step run); earlier steps keep their seeds."""
    from qbins.training.recording import TEST_SEED_OFFSET

    base = EVAL_SEED_OFFSET + step
    return seed + (base if base < TEST_SEED_OFFSET else base + 3 * TEST_SEED_OFFSET)


def evaluate(cfg: Config, agent, eval_env, step: int) -> dict[str, float]:
    """Periodic evaluation on its own env, seeded from the step: it consumes no training RNG."""
    r = run_episodes(agent, eval_env, cfg.eval_episodes, eval_seed(cfg.seed, step))
    return {"return_mean": r.mean(), "return_std": r.std()}


def set_auto_support(state: LoopState, agent, cfg: Config, step: int, reward: float, ended: bool) -> None:
    """Record the warm-up's rewards; at its last step, set the critic's support from them."""
    state.warmup_rewards.append(reward)
    if ended:
        state.warmup_ends.append(step - 1)
    if step == cfg.warmup_steps:
        lo, hi = auto_support(state.warmup_rewards, state.warmup_ends, cfg.gamma, cfg.support_reach)
        agent.set_support(lo, hi)
        for name, value in (("support_v_min", lo), ("support_v_max", hi)):
            state.rows.append(
                dict(split="train", step=step, episode=state.episode, wall_time_s=0.0, metric=name, value=value)
            )
