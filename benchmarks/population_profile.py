"""Where a population's update time goes: compiled `ce` updates of S seeds, per seed, under torch.profiler.

Usage: python benchmarks/population_profile.py [--threads 1] [--sizes 1 2 4 8] [--updates 60]
For each population size S (S=1 is the single run's own compiled update) prints seed-updates/s
and the self CPU time per seed-update split into matmuls (mm/bmm/addmm/baddbmm), the compiled
elementwise kernels (inductor's fused loops: Adam, Polyak, activations, losses), dynamo's guard
checks and the rest.
If batching seeds paid, the per-seed matmul or overhead time would fall as S grows.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile

from qbins.bench import update_step
from qbins.evaluation import cpu_model
from qbins.fastpath import matmul_rates

MATMULS = ("aten::mm", "aten::bmm", "aten::baddbmm", "aten::addmm", "aten::matmul")


def measure(size: int, updates: int) -> None:
    step, _ = update_step("ce", 256, size, compile=True)  # size 1: the single run's own compiled update
    for _ in range(20):  # compile, warm up
        step()
    t0 = time.perf_counter()
    for _ in range(updates):
        step()
    rate = updates * size / (time.perf_counter() - t0)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            step()
    events = prof.key_averages()
    per = updates * size  # seed-updates profiled
    total = sum(e.self_cpu_time_total for e in events) / per
    mm = sum(e.self_cpu_time_total for e in events if e.key in MATMULS) / per
    fused = sum(e.self_cpu_time_total for e in events if "CompiledFxGraph" in e.key) / per  # inductor's fused loops
    guards = sum(e.self_cpu_time_total for e in events if "Cache Lookup" in e.key) / per  # dynamo's guard checks
    print(
        f"S={size:>2}: {rate:6.1f} seed-updates/s | self CPU us per seed-update: total {total:7.0f}, "
        f"matmuls {mm:6.0f}, compiled elementwise {fused:5.0f}, dynamo guards {guards:4.0f}, "
        f"other {total - mm - fused - guards:5.0f}",
        flush=True,
    )


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--updates", type=int, default=60)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    rates = matmul_rates()
    print(f"{cpu_model()}, {a.threads} thread(s); matmul 256^3 fp32 {rates['fp32']:.1f} GFLOP/s")
    for size in a.sizes:
        measure(size, a.updates)


if __name__ == "__main__":
    main()
