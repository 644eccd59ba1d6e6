"""Where an env step's time goes outside the update: env.step, agent.act (exploring), buffer.add.

Usage: python benchmarks/step_profile.py [--threads 2] [--steps 2000]
Times each part of ``qbins.training.collect`` separately on Pendulum-v1 with the default `ce` agent.
"""

from __future__ import annotations

import argparse
import time

import torch

import qbins
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.envs import make_env
from qbins.evaluation import cpu_model


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=2000)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    cfg = qbins.make_config("ce", "Pendulum-v1")
    env = make_env(cfg.env, seed=0)
    agent = build_agent(cfg, 3, 1)
    buf = ReplayBuffer(a.steps + 1, 3, 1, cfg.gamma)
    obs, _ = env.reset(seed=0)
    t = {"act": 0.0, "env.step": 0.0, "buffer.add": 0.0}
    for _ in range(a.steps):
        t0 = time.perf_counter()
        action = agent.act(obs, deterministic=False)
        t1 = time.perf_counter()
        nxt, r, term, trunc, _ = env.step(action)
        t2 = time.perf_counter()
        buf.add(obs, action, r, nxt, term)
        t3 = time.perf_counter()
        t["act"] += t1 - t0
        t["env.step"] += t2 - t1
        t["buffer.add"] += t3 - t2
        obs = env.reset()[0] if term or trunc else nxt
    print(f"{cpu_model()}, {a.threads} thread(s), {a.steps} steps:")
    for k, v in t.items():
        print(f"  {k:11s} {1e3 * v / a.steps:.3f} ms/step")
    print(f"  total       {1e3 * sum(t.values()) / a.steps:.3f} ms/step")


if __name__ == "__main__":
    main()
