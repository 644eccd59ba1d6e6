"""What a gradient update costs back to back (as ``qbins bench`` times it) and inside a training step.

``qbins bench``'s ``updates_per_s`` times updates back to back on a filled buffer; a training step
also acts, steps the env and writes the replay buffer before its update. The two rates' gap is
then not all work outside the update: the update itself may run slower after the rest of the step
has used the caches. This script tells the two apart in one process. Between one update and the
next it does, in turn, nothing (back to back), one exploring ``act``, or a whole collection step
(``act``, ``env.step`` and the replay write), cycling through the three at every update so that
a machine whose speed drifts (a shared VM) drifts for all three alike, and prints the median time
of the update (with its batch sampling) and of the whole step in each context.

Usage: python benchmarks/loop_context.py [--agent ce] [--env Pendulum-v1] [--threads 2] [--eager] [--updates 900]
Wall time (``time.perf_counter``) at any thread count: run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import qbins
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.envs import make_env
from qbins.evaluation import cpu_model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agent", default="ce")
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--eager", action="store_true", help="the eager update (default compiled)")
    p.add_argument("--updates", type=int, default=900, help="timed updates per context")
    p.add_argument("--fill", type=int, default=5000, help="random transitions in the buffer before timing")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)  # as qbins.train does
    cfg = qbins.make_config(a.agent, a.env)
    env = make_env(cfg.env, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = build_agent(cfg, obs_dim, act_dim)
    if not a.eager:
        agent.enable_compile()
    buf = ReplayBuffer(max(cfg.buffer_size, a.fill + 10_000), obs_dim, act_dim, cfg.gamma)
    sampler = torch.Generator().manual_seed(0)
    state = {"obs": env.reset(seed=0)[0]}

    def env_step(action) -> None:
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buf.add(state["obs"], action, reward, next_obs, terminated)
        state["obs"] = env.reset()[0] if terminated or truncated else next_obs

    for _ in range(a.fill):
        env_step(env.action_space.sample())
    update = lambda: agent.update(buf.sample(cfg.batch_size, sampler))  # noqa: E731
    act = lambda: agent.act(state["obs"], deterministic=False)  # noqa: E731
    for _ in range(30):  # compile, warm up
        update()
        env_step(act())
    contexts = {
        "back to back": lambda: None,
        "after an act": act,
        "after a collection step": lambda: env_step(act()),
    }
    upd: dict[str, list[float]] = {k: [] for k in contexts}
    whole: dict[str, list[float]] = {k: [] for k in contexts}
    for _ in range(a.updates):
        for name, before in contexts.items():
            t0 = time.perf_counter()
            before()
            t1 = time.perf_counter()
            update()
            t2 = time.perf_counter()
            upd[name].append(t2 - t1)
            whole[name].append(t2 - t0)
    how = "eager" if a.eager else "compiled"
    print(
        f"{cpu_model()}, {a.agent} on {a.env}, {a.threads} thread(s), {how} update, wall time, "
        f"median of {a.updates} per context:"
    )
    print(f"  {'context':26s} {'update+sampling us':>19s} {'whole us':>10s} {'before the update us':>21s}")
    for name in contexts:
        u, w = 1e6 * statistics.median(upd[name]), 1e6 * statistics.median(whole[name])
        print(f"  {name:26s} {u:19.1f} {w:10.1f} {w - u:21.1f}")
    base = statistics.median(upd["back to back"])
    step = statistics.median(whole["after a collection step"])
    slower = statistics.median(upd["after a collection step"]) - base
    print(
        f"  a training step costs {1e6 * (step - base):.1f} us more than a back-to-back update: "
        f"{1e6 * (step - base - slower):.1f} us of work before the update and {1e6 * slower:.1f} us of "
        f"the update itself running slower after it"
    )


if __name__ == "__main__":
    main()
