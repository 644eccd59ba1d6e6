"""What one exploring ``act`` costs warm, after a memory sweep, and right after an update (as in training).

Usage: python benchmarks/act_cold.py [--agent ce] [--calls 400] [--threads 1]
Default networks on Pendulum-v1's shapes. With one thread, the main thread's CPU time per call
(other processes on the core do not count); with more, wall time (the other threads' share would
be missed by the main thread's clock), so run those on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import qbins
from qbins.agents import build_agent
from qbins.buffer import Batch
from qbins.evaluation import cpu_model


def per_call(fn, before=lambda: None, calls: int = 400, clock=time.thread_time) -> float:
    """Mean microseconds of ``fn`` on ``clock`` over ``calls`` calls, each after ``before`` (not timed)."""
    spent = 0.0
    for _ in range(calls):
        before()
        t0 = clock()
        fn()
        spent += clock() - t0
    return 1e6 * spent / calls


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--agent", default="ce")
    p.add_argument("--calls", type=int, default=400)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    clock, what = (time.thread_time, "CPU") if a.threads == 1 else (time.perf_counter, "wall")
    agent = build_agent(qbins.make_config(a.agent, "Pendulum-v1"), 3, 1)
    obs = np.array([0.1, 0.2, 0.3], dtype=np.float32)
    g = torch.Generator().manual_seed(0)
    n = 256
    batch = Batch(
        torch.randn(n, 3, generator=g),
        torch.rand(n, 1, generator=g) * 2 - 1,
        -torch.rand(n, generator=g),
        torch.randn(n, 3, generator=g),
        torch.zeros(n),
        torch.full((n,), -float("inf")),
    )
    sweep = torch.randn(4_000_000, generator=g)  # 16 MB, more than this CPU's caches per core
    act = lambda: agent.act(obs, deterministic=False)  # noqa: E731
    per_call(act, calls=50)  # warm-up
    print(f"{cpu_model()}, {a.agent}, {a.threads} thread(s), {what} us per exploring act ({a.calls} calls each):")
    print(f"  warm (acting only)          {per_call(act, calls=a.calls, clock=clock):7.1f}")
    print(f"  after a 16 MB memory sweep  {per_call(act, lambda: sweep.mul_(1.0), a.calls, clock):7.1f}")
    print(f"  after a gradient update     {per_call(act, lambda: agent.update(batch), a.calls, clock):7.1f}")


if __name__ == "__main__":
    main()
