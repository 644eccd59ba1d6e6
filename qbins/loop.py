"""The one training loop shared by every agent: collect, update, evaluate, log, checkpoint.

``train(config, out)`` is what ``qbins train`` runs. Timings in the summary exclude evaluation.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from qbins import io
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.config import Config
from qbins.envs import dims, make_env
from qbins.evaluation import loss_stability, q_accuracy, run_episodes

EVAL_SEED_OFFSET = 10_000
TEST_SEED_OFFSET = 1_000_000
Q_SEED_OFFSET = 2_000_000


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


def set_threads(threads: int) -> None:
    """Limit torch's intra-op threads; also flush denormals to zero (Adam moments of dead ReLUs
    decay into subnormal floats, which are many times slower on CPUs)."""
    if threads > 0:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


class _Progress:
    """tqdm bar on a terminal, a plain line every ~5% otherwise."""

    def __init__(self, total: int, label: str, enabled: bool | None):
        self.total, self.label = total, label
        self.enabled = True if enabled is None else enabled
        self.tty = self.enabled and sys.stderr.isatty()
        self.bar = None
        self.every = max(total // 20, 1)
        self.t0 = time.perf_counter()
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=label, unit="step", dynamic_ncols=True)

    def update(self, step: int, last_return: float | None) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(1)
            if last_return is not None and step % 200 == 0:
                self.bar.set_postfix(ret=f"{last_return:.1f}")
        elif step % self.every == 0 or step == self.total:
            rate = step / max(time.perf_counter() - self.t0, 1e-9)
            ret = "n/a" if last_return is None else f"{last_return:.1f}"
            print(
                f"{self.label} step {step}/{self.total} {rate:.0f} steps/s last_return {ret}",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _compile_time(agent) -> float:
    compiled = getattr(agent, "compiled", None)
    return compiled.compile_time_s if compiled is not None else 0.0


def _tb_writer(out: Path | None):
    if out is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard not installed
        return None
    return SummaryWriter(str(out / "tb"))


def train(cfg: Config, out: str | Path | None = None, *, progress: bool | None = None) -> tuple[dict[str, Any], Any]:
    """Train ``cfg.agent`` on ``cfg.env`` for ``cfg.steps`` steps; write the run to ``out``.

    Returns ``(summary, agent)``; the summary is also written to ``out/summary.json``.
    """
    out = Path(out) if out is not None else None
    seed_everything(cfg.seed)
    set_threads(cfg.threads)
    env = make_env(cfg.env, seed=cfg.seed)
    eval_env = make_env(cfg.env)
    obs_dim, act_dim = dims(env)
    agent = build_agent(cfg, obs_dim, act_dim)
    buffer = ReplayBuffer(min(cfg.buffer_size, max(step_bound(cfg, env), 1)), obs_dim, act_dim, cfg.gamma, cfg.device)
    sampler = torch.Generator().manual_seed(cfg.seed)
    tb = _tb_writer(out)
    if out is not None:
        io.write_json(out / "config.json", cfg.to_dict())

    rows: list[dict[str, Any]] = []

    def log(split: str, step: int, episode: int, wall: float, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            rows.append(dict(split=split, step=step, episode=episode, wall_time_s=wall, metric=k, value=float(v)))
            if tb is not None:
                tb.add_scalar(f"{split}/{k}", v, step)

    bar = _Progress(step_bound(cfg, env), f"{cfg.agent}/{cfg.env}/seed{cfg.seed}", progress)
    obs, _ = env.reset(seed=cfg.seed)
    agent.reset_noise()
    ep, ep_return, ep_len, last_return = 0, 0.0, 0, None
    sums: dict[str, torch.Tensor] = {}
    counts: dict[str, int] = defaultdict(int)
    train_time, ep_start, compile_at_ep_start = 0.0, time.perf_counter(), 0.0
    t_train_start = time.perf_counter()
    eval_time = 0.0
    step = 0
    while step < cfg.steps and not (cfg.episodes and ep >= cfg.episodes):
        step += 1
        if step <= cfg.warmup_steps:
            action = env.action_space.sample()
        else:
            action = agent.act(obs, deterministic=False)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        ep_return += float(reward)
        ep_len += 1
        obs = next_obs
        if step == cfg.warmup_steps:
            t_learn_start, eval_at_learn_start = time.perf_counter(), eval_time
        if step > cfg.warmup_steps and len(buffer) >= cfg.batch_size:
            for k, v in agent.update(buffer.sample(cfg.batch_size, sampler)).items():
                sums[k] = sums[k] + v if k in sums else v
                counts[k] += 1
        if terminated or truncated:
            now = time.perf_counter()
            ep_time = now - ep_start - (_compile_time(agent) - compile_at_ep_start)  # compilation is reported apart
            train_time += ep_time
            ep += 1
            metrics = {"return": ep_return, "length": ep_len, "episode_time_s": ep_time, "train_time_s": train_time}
            metrics.update({k: (sums[k] / counts[k]).item() for k in sums})  # one sync per episode
            log("train", step, ep, train_time, metrics)
            buffer.end_episode(bool(terminated))
            last_return = ep_return
            sums, counts = {}, defaultdict(int)
            obs, _ = env.reset()
            agent.reset_noise()
            ep_return, ep_len = 0.0, 0
            ep_start, compile_at_ep_start = time.perf_counter(), _compile_time(agent)
        if cfg.eval_every and step % cfg.eval_every == 0:
            t0 = time.perf_counter()
            r = run_episodes(agent, eval_env, cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET + step)
            eval_time += time.perf_counter() - t0
            ep_start += time.perf_counter() - t0  # evaluation does not count as training time
            log("eval", step, ep, train_time, {"return_mean": r.mean(), "return_std": r.std()})
        bar.update(step, last_return)
    bar.close()
    train_time += time.perf_counter() - ep_start if ep_len else 0.0
    t_end = time.perf_counter()
    compile_time = _compile_time(agent)
    wall_train = t_end - t_train_start - eval_time - compile_time
    total_steps = step
    learn_steps = total_steps - min(cfg.warmup_steps, total_steps)
    if learn_steps > 0 and cfg.warmup_steps > 0:
        learn_time = t_end - t_learn_start - (eval_time - eval_at_learn_start) - compile_time
    else:
        learn_time = wall_train

    test = np.array([])
    if cfg.test_episodes > 0:
        test = run_episodes(agent, eval_env, cfg.test_episodes, cfg.seed + TEST_SEED_OFFSET)
        for i, r in enumerate(test):
            rows.append(
                dict(
                    split="test", step=total_steps, episode=i + 1, wall_time_s=train_time, metric="return", value=float(r)
                )
            )
    quality: dict[str, Any] = {}
    if cfg.q_episodes > 0:
        quality = q_accuracy(agent, eval_env, cfg.q_episodes, cfg.seed + Q_SEED_OFFSET, cfg.gamma)
    env.close()
    eval_env.close()
    quality.update(episode_stats(rows))

    summary = {
        "agent": cfg.agent,
        "env": cfg.env,
        "seed": cfg.seed,
        "total_steps": total_steps,
        "episodes": ep,
        "wall_time_s": wall_train,
        "train_steps_per_s": total_steps / wall_train if wall_train > 0 else float("nan"),
        "learn_steps_per_s": learn_steps / learn_time if learn_steps > 0 and learn_time > 0 else float("nan"),
        "params_actor": agent.params_actor(),
        "params_critic": agent.params_critic(),
        "params_total": agent.params_actor() + agent.params_critic(),
        "eval_return_mean": float(test.mean()) if test.size else None,
        "eval_return_std": float(test.std()) if test.size else None,
        "eval_episodes": int(test.size),
        "update_steps": agent.n_updates,
        "compile_time_s": compile_time,
        **quality,
        "torch_version": torch.__version__,
    }
    if out is not None:
        io.write_csv(
            out / "metrics.csv",
            pd.DataFrame(rows, columns=["split", "step", "episode", "wall_time_s", "metric", "value"]),
        )
        io.write_torch(out / "checkpoint.pt", checkpoint(agent, cfg))
        io.write_json(out / "summary.json", summary)
    if tb is not None:
        tb.close()
    return summary, agent


def step_bound(cfg: Config, env) -> int:
    """Most env steps the run can take: ``steps``, or fewer when an episode budget with a time limit binds."""
    limit = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    if cfg.episodes and limit:
        return min(cfg.steps, cfg.episodes * int(limit))
    return cfg.steps


def episode_stats(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Loss stability of the per-episode critic/actor losses and the mean wall time of the episodes
    that trained (warm-up episodes make no updates and would dilute the mean)."""
    train = pd.DataFrame([r for r in rows if r["split"] == "train"], columns=["episode", "metric", "value"])
    out: dict[str, float] = {}
    for name in ("critic_loss", "actor_loss"):
        out.update(loss_stability(train[train.metric == name].value, name))
    learning = set(train[train.metric == "critic_loss"].episode)
    times = train[(train.metric == "episode_time_s") & train.episode.isin(learning)].value
    out["train_time_per_episode_s"] = float(times.mean()) if len(times) else float("nan")
    return out


def checkpoint(agent, cfg: Config) -> dict[str, Any]:
    return {
        "config": cfg.to_dict(),
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "state_dict": agent.state_dict(),
        "extra_state": agent.extra_state(),
    }
