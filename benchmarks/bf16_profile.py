"""Where the bf16 update's time goes: torch.profiler over eager `ce` updates, fp32 vs bf16 autocast.

Usage: python benchmarks/bf16_profile.py [--threads 1] [--updates 100]
Prints, per precision, updates/s and the ops with the most self CPU time (matmuls, casts, the rest).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile

from qbins.bench import _filled_agent
from qbins.evaluation import cpu_model
from qbins.fastpath import matmul_rates

MATMULS = ("aten::mm", "aten::bmm", "aten::baddbmm", "aten::addmm", "aten::matmul")
CASTS = ("aten::_to_copy", "aten::copy_", "aten::to")


def profile_precision(precision: str, updates: int, compile: bool) -> None:
    agent, buf = _filled_agent("ce", 256, precision=precision, compile=compile)
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        agent.update(buf.sample(256, g))
    t0 = time.perf_counter()
    for _ in range(updates):
        agent.update(buf.sample(256, g))
    rate = updates / (time.perf_counter() - t0)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            agent.update(buf.sample(256, g))
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    share = lambda names: 100 * sum(e.self_cpu_time_total for e in events if e.key in names) / total  # noqa: E731
    print(
        f"\n== ce {precision} {'compiled' if compile else 'eager'}: {rate:.1f} updates/s; self CPU time: "
        f"matmuls {share(MATMULS):.1f}%, casts {share(CASTS):.1f}%"
    )
    print(events.table(sort_by="self_cpu_time_total", row_limit=12))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--updates", type=int, default=100)
    p.add_argument("--compile", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    mm = matmul_rates()
    print(f"{cpu_model()}, {a.threads} thread(s); matmul 256^3 fp32 {mm['fp32']:.1f} GFLOP/s, bf16 {mm['bf16']:.1f}")
    for precision in ("fp32", "bf16"):
        profile_precision(precision, a.updates, a.compile)


if __name__ == "__main__":
    main()
