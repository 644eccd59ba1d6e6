#!/usr/bin/env python
"""Stable-Baselines3's SAC with qbins's settings for a task, scored by qbins's protocol: an outside
SAC to check qbins's own `sac` against where the published curves' settings are not known.

Each seed trains SB3 SAC on the env qbins trains on (``qbins.envs.make_env``) with the task preset's
lr, batch, gamma, tau, warm-up, network and buffer (``qbins.make_config("sac", ENV)``), entropy
temperature "auto" (SB3's: starts at 1.0, target entropy -|A|, as qbins's `sac`), one update per
env step; evaluates every ``eval_every`` steps over ``eval_episodes`` deterministic episodes and
ends with the ``test_episodes`` test, both seeded as qbins seeds them. A seed writes
OUT/ENV/sb3_sac/seed_N/{config.json, metrics.csv, summary.json} (summary last, atomically); a
finished seed is skipped on a rerun (an unfinished one starts again: there is no resume).

    python scripts/sb3_reference.py --env HalfCheetah-v4 --seeds 1-3 --steps 100000 --eval-every 10000 \
        --out docs/studies/sb3-reference
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import pandas as pd
import torch

import qbins
from qbins import io
from qbins.envs import make_env
from qbins.errors import QbinsError
from qbins.evaluation import run_episodes
from qbins.study.grid import PRESETS, parse_seeds
from qbins.training.episodes import EVAL_SEED_OFFSET
from qbins.training.recording import TEST_SEED_OFFSET

MUJOCO = PRESETS["mujoco"]["sets"]  # the protocol qbins's MuJoCo runs are scored by


class _Policy:
    """SB3's model behind qbins's ``act`` (what ``run_episodes`` calls)."""

    def __init__(self, model):
        self.model = model

    def act(self, obs, deterministic: bool = True):
        return self.model.predict(obs, deterministic=deterministic)[0]


def settings(env: str, steps: int, eval_every: int, test_episodes: int = MUJOCO["test_episodes"]) -> dict:
    """The task preset's settings under the ``mujoco`` study's protocol (10 evaluation episodes, a
    ``test_episodes`` test whose episodes are seeded as qbins's own test)."""
    cfg = qbins.make_config(
        "sac",
        env,
        steps=steps,
        eval_every=eval_every,
        eval_episodes=MUJOCO["eval_episodes"],
        test_episodes=test_episodes,
    )
    return dict(
        env=cfg.env, steps=cfg.steps, warmup_steps=cfg.warmup_steps, eval_every=cfg.eval_every,
        eval_episodes=cfg.eval_episodes, test_episodes=cfg.test_episodes, hidden=list(cfg.hidden),
        lr=cfg.critic_lr, actor_lr=cfg.actor_lr, batch_size=cfg.batch_size, gamma=cfg.gamma, tau=cfg.tau,
        buffer_size=min(cfg.buffer_size, cfg.steps),
    )  # fmt: skip


def run_seed(s: dict, seed: int, out: Path) -> dict:
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import BaseCallback

    if s["actor_lr"] != s["lr"]:
        raise SystemExit(f"SB3's SAC has one learning rate: actor_lr={s['actor_lr']} != critic_lr={s['lr']}")
    train_env, eval_env = make_env(s["env"]), make_env(s["env"])
    model = sb3.SAC(
        "MlpPolicy", train_env, learning_rate=s["lr"], buffer_size=s["buffer_size"],
        learning_starts=s["warmup_steps"], batch_size=s["batch_size"], tau=s["tau"], gamma=s["gamma"],
        train_freq=1, gradient_steps=1, ent_coef="auto", policy_kwargs=dict(net_arch=s["hidden"]),
        seed=seed, device="cpu", verbose=0,
    )  # fmt: skip
    policy, rows = _Policy(model), []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            step = self.num_timesteps
            if s["eval_every"] and step % s["eval_every"] == 0:
                r = run_episodes(policy, eval_env, s["eval_episodes"], seed + EVAL_SEED_OFFSET + step)
                rows.append(dict(step=step, eval_return_mean=float(r.mean()), eval_return_std=float(r.std())))
            return True

    t0 = time.perf_counter()
    model.learn(s["steps"], callback=Evaluate())
    train_s = time.perf_counter() - t0
    test = run_episodes(policy, eval_env, s["test_episodes"], seed + TEST_SEED_OFFSET)
    io.write_csv(out / "metrics.csv", pd.DataFrame(rows))
    return {
        "agent": "sb3_sac", "env": s["env"], "seed": seed, "steps": s["steps"],
        "final_return_mean": float(test.mean()), "final_return_std": float(test.std()),
        "test_returns": test.tolist(), "train_time_s": train_s,
        "stable_baselines3": sb3.__version__, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, help="a task qbins has a preset for, e.g. HalfCheetah-v4")
    p.add_argument("--seeds", default="1", help="e.g. 1-3 or 1,4")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument(
        "--test-episodes", type=int, default=MUJOCO["test_episodes"],
        help="episodes of the final test (default: the mujoco study's); the first N of a longer test are qbins's N",
    )  # fmt: skip
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default="docs/studies/sb3-reference")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    try:
        s, seeds = settings(a.env, a.steps, a.eval_every, a.test_episodes), parse_seeds(a.seeds)
    except QbinsError as e:
        print(f"sb3_reference: error: {e}", file=sys.stderr)
        return 2
    for seed in seeds:
        out = Path(a.out) / s["env"] / "sb3_sac" / f"seed_{seed}"
        if (out / "summary.json").is_file():
            print(f"{out}: finished, skipped")
            continue
        out.mkdir(parents=True, exist_ok=True)
        io.write_json(out / "config.json", {**s, "seed": seed})
        summary = run_seed(s, seed, out)
        io.write_json(out / "summary.json", summary)
        print(json.dumps({k: summary[k] for k in ("env", "seed", "final_return_mean", "train_time_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
