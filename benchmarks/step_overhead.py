"""Time per training step outside the gradient update, for one or more source trees in one invocation.

A training step is: act (or a random warm-up action), ``env.step``, the finiteness check, the
replay write, the batch sampling, the gradient update, the episode bookkeeping and the loop's own
work. This script trains a short single-seed run with ``qbins.training.train`` in a fresh process
per source tree (``PYTHONPATH`` set to the tree), timing the whole step loop and, inside it, the
agent's gradient update (``qbins.training.loop.update`` minus the ``ReplayBuffer.sample`` it
calls) and the final test. ``outside`` is the loop's time less those two, per step: everything a
step costs that is not the update. Times are the main thread's CPU time (``time.thread_time``;
with one torch thread all the work runs there), so other processes sharing the core do not count.
Trees are run alternately, ``--repeats`` times each, and the median is printed. Each child runs
with ``python -P`` and checks that it imported the tree's qbins.

Usage (e.g. before and after a change, the old tree as a git worktree):
    git worktree add /tmp/before <old-commit>
    python benchmarks/step_overhead.py /tmp/before . [--agent ce] [--steps 4000] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from identity import IMPORT_FROM_TREE  # the same check that the child imported the tree's qbins

CHILD = (
    IMPORT_FROM_TREE
    + r"""
import json, sys, time
import torch
import qbins
from qbins.buffer import ReplayBuffer
from qbins.training import loop

agent, env, steps, warmup, threads, compiled = sys.argv[1:7]
torch.set_num_threads(int(threads))
spent = {"loop": 0.0, "update": 0.0, "sample": 0.0, "finish": 0.0}

def timed(key, fn):
    def wrapper(*a, **k):
        t0 = time.thread_time()
        try:
            return fn(*a, **k)
        finally:
            spent[key] += time.thread_time() - t0
    return wrapper

loop._loop = timed("loop", loop._loop)
loop.update = timed("update", loop.update)
loop._finish = timed("finish", loop._finish)
ReplayBuffer.sample = timed("sample", ReplayBuffer.sample)
cfg = qbins.make_config(agent, env).replace(
    steps=int(steps), warmup_steps=int(warmup), eval_every=0, test_episodes=1, q_episodes=0,
    compile=compiled == "true", threads=int(threads),
)
summary, _ = loop.train(cfg, None, progress=False)
n, updates = int(steps), int(steps) - int(warmup)
grad = spent["update"] - spent["sample"]
outside = spent["loop"] - spent["finish"] - grad
print(json.dumps({"outside_us": 1e6 * outside / n, "update_us": 1e6 * grad / updates,
                  "sample_us": 1e6 * spent["sample"] / updates}))
"""
)


def run(tree: Path, a: argparse.Namespace) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree.resolve())}
    args = [a.agent, a.env, str(a.steps), str(a.warmup), str(a.threads), a.compile]
    done = subprocess.run([sys.executable, "-P", "-c", CHILD, *args], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{tree} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("trees", nargs="+", type=Path)
    p.add_argument("--agent", default="ce")
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--compile", choices=("true", "false"), default="false")
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    got: dict[Path, list[dict[str, float]]] = {t: [] for t in a.trees}
    for _ in range(a.repeats):
        for t in a.trees:
            got[t].append(run(t, a))
    from qbins.evaluation import cpu_model

    print(
        f"{cpu_model()}, {a.agent} on {a.env}, {a.steps} steps ({a.warmup} warm-up), {a.threads} thread(s), "
        f"compile={a.compile}, median of {a.repeats}:"
    )
    print(f"{'tree':40s} {'outside us/step':>16s} {'sample us':>10s} {'update us':>10s}")
    for t, rows in got.items():
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        print(f"{str(t):40s} {med['outside_us']:16.1f} {med['sample_us']:10.1f} {med['update_us']:10.1f}")


if __name__ == "__main__":
    main()
