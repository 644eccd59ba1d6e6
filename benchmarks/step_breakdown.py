"""Where a training step's CPU time goes inside the real loop (caches as the update leaves them).

``step_profile.py`` times each part of a step alone, warm; here a short run of
``qbins.training.train`` is timed in place: each part (acting, ``env.step``, the finiteness
check, the replay write, the batch sampling, the per-update metric sums, the episode end) is
wrapped with the main thread's CPU time (``time.thread_time``: other processes on the core do not
count), so it costs what it costs right after a gradient update. Each wrapper adds ~1 us per call.

With ``--threads 2`` (or more) the clock is wall time, since the main thread's CPU time would miss
the other threads' share of each part: run that on an otherwise idle machine. ``--compile`` times
the compiled update (its compilation then counts in the update's first call).

Usage: python benchmarks/step_breakdown.py [--agent ce] [--env Pendulum-v1] [--steps 4000] [--warmup 1000]
                                           [--threads 1] [--compile]
"""

from __future__ import annotations

import argparse
import collections
import gc
import statistics
import time

import torch

import qbins
from qbins.agents.base import Agent
from qbins.buffer import ReplayBuffer
from qbins.evaluation import cpu_model
from qbins.training import episodes, loop, members


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agent", default="ce")
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--compile", action="store_true", help="the compiled update (default eager)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    clock, what = (time.thread_time, "CPU time") if a.threads == 1 else (time.perf_counter, "wall time")
    spent: dict[str, float] = collections.defaultdict(float)
    calls: dict[str, int] = collections.defaultdict(int)

    gc_stats = {"n": 0, "s": 0.0, "late_n": 0, "late_s": 0.0, "gen": collections.Counter(), "t0": 0.0}

    def on_gc(phase, info) -> None:
        if phase == "start":
            gc_stats["t0"] = time.perf_counter()
        else:
            dt = time.perf_counter() - gc_stats["t0"]
            gc_stats["n"] += 1
            gc_stats["gen"][info["generation"]] += 1
            gc_stats["s"] += dt
            if len(updates) > 5:  # past the compiling first updates
                gc_stats["late_n"] += 1
                gc_stats["late_s"] += dt

    gc.callbacks.append(on_gc)
    updates: list[float] = []  # each update's time: the median leaves out the compiling first call
    in_test = [False]  # the final test's acts and env steps are not the loop's

    def timed(key, fn):
        def wrapper(*args, **kwargs):
            t0 = clock()
            if key == "final test":
                in_test[0] = True
            try:
                return fn(*args, **kwargs)
            finally:
                if key == "final test":
                    in_test[0] = False
                if key == "final test" or not in_test[0]:
                    dt = clock() - t0
                    spent[key] += dt
                    calls[key] += 1
                    if key == "update (with sampling)":
                        updates.append(dt)

        return wrapper

    loop._loop = timed("whole loop", loop._loop)
    loop.update = timed("update (with sampling)", loop.update)
    loop._after_step = timed("episode end / evaluation", loop._after_step)
    loop._finish = timed("final test", loop._finish)
    ReplayBuffer.sample = timed("batch sampling", ReplayBuffer.sample)
    ReplayBuffer.add = timed("replay write", ReplayBuffer.add)
    Agent.act = timed("act (exploring)", Agent.act)
    episodes.Episode.add_update = timed("update metric sums", episodes.Episode.add_update)
    episodes.check_finite_step = timed("finiteness check", episodes.check_finite_step)
    make_env = members.make_env

    def timed_env(*args, **kwargs):
        env = make_env(*args, **kwargs)
        env.step = timed("env.step", env.step)
        return env

    members.make_env = timed_env
    cfg = qbins.make_config(a.agent, a.env).replace(
        steps=a.steps,
        warmup_steps=a.warmup,
        eval_every=0,
        test_episodes=1,
        q_episodes=0,
        compile=a.compile,
        threads=a.threads,
    )
    summary, _ = loop.train(cfg, None, progress=False)
    outside = spent["whole loop"] - spent["final test"] - spent["update (with sampling)"] + spent["batch sampling"]
    how = "compiled" if a.compile else "eager"
    setup = f"{a.steps} steps ({a.warmup} warm-up), {a.threads} thread(s), {how}, {what}"
    print(f"{cpu_model()}, {a.agent} on {a.env}, {setup}:")
    print(f"  {'outside the update':28s} {1e6 * outside / a.steps:8.1f} us/step")
    for k in sorted(spent, key=lambda k: -spent[k]):
        if k in ("whole loop", "final test"):
            continue
        per_step, per_call = 1e6 * spent[k] / a.steps, 1e6 * spent[k] / calls[k]
        print(f"  {k:28s} {per_step:8.1f} us/step  {per_call:8.1f} us/call  ({calls[k]} calls)")
    if updates:
        later = sorted(updates[5:])  # past the compiling first calls
        pct = lambda q: 1e6 * later[int(q * (len(later) - 1))]  # noqa: E731
        print(
            f"  update (with sampling) past its first 5 calls: mean {1e6 * statistics.fmean(later):.1f} us, "
            f"median {pct(0.5):.1f}, p90 {pct(0.9):.1f}, p99 {pct(0.99):.1f}, max {pct(1.0):.1f}"
        )
        print(
            f"  garbage collections during the run: {gc_stats['n']} ({dict(gc_stats['gen'])}), "
            f"{1e3 * gc_stats['s']:.1f} ms in all; past the first 5 updates {gc_stats['late_n']}, "
            f"{1e3 * gc_stats['late_s']:.1f} ms"
        )
        med = 1e6 * statistics.median(updates)
    learn_step = 1e6 / summary["learn_steps_per_s"]
    print(
        f"  the run's own learn_steps_per_s: {summary['learn_steps_per_s']:.1f} ({learn_step:.1f} us per learning "
        f"step, compile {summary['compile_time_s']:.1f} s excluded)"
        + (f"; minus the median update: {learn_step - med:.1f} us" if updates else "")
    )


if __name__ == "__main__":
    main()
