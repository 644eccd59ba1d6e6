#!/usr/bin/env python
"""What SimbaV2's own critic-width scaling results predict for a 256- and a 512-wide critic.

Usage: scripts/simbav2_width.py SIMBAV2_REPO  (a clone of github.com/dojeon-ai/SimbaV2, read with git show)
Reads results/scaling/param/{simba,simbaV2}_cwidth{128,256,512,1024}.csv (avg_return), keeps the tasks
every width ran, and prints per architecture and width the mean return over seeds at the evaluation
nearest 100k, 500k and 1M env steps, per task and averaged over each suite (DeepMind Control's dog and
humanoid tasks; HumanoidBench's h1 tasks)."""

from __future__ import annotations

import io
import subprocess
import sys

import pandas as pd


def main(repo: str) -> int:
    frames = []
    for arch in ("simba", "simbaV2"):
        for width in (128, 256, 512, 1024):
            path = f"results/scaling/param/{arch}_cwidth{width}.csv"
            raw = subprocess.run(["git", "-C", repo, "show", f"HEAD:{path}"], check=True, capture_output=True).stdout
            d = pd.read_csv(io.BytesIO(raw))
            d = d[d.metric == "avg_return"]
            frames.append(
                d.assign(arch=arch, width=width, task=d.env_name.str.replace("_", "-").str.replace("-v0", ""))
            )
    d = pd.concat(frames)
    common = set.intersection(*(set(g.task) for _, g in d.groupby(["arch", "width"])))
    d = d[d.task.isin(common)]
    print(f"tasks every width ran ({len(common)}): {', '.join(sorted(common))}")
    for step in (100_000, 500_000, 1_000_000):
        t = d.assign(gap=(d.env_step - step).abs())
        near = t.loc[t.groupby(["arch", "width", "task", "seed"]).gap.idxmin()]
        per_task = near.groupby(["arch", "width", "task"]).value.mean()
        suite = per_task.reset_index().assign(
            suite=lambda x: x.task.str.startswith("h1").map({True: "h1", False: "dmc"})
        )
        print(f"\nat the evaluation nearest {step:,} steps: mean return per suite")
        print(suite.groupby(["arch", "suite", "width"]).value.mean().unstack("width").round(0).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
