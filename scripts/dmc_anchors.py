#!/usr/bin/env python
"""Build qbins/references/dmc-published.{csv,json} (package data): published DeepMind Control learning
curves from the SimbaV2 and TD-MPC2 repositories' own result files, with their provenance.

Usage: scripts/dmc_anchors.py SIMBAV2_REPO TDMPC2_REPO [OUT_DIR]
where the repositories are clones of github.com/dojeon-ai/SimbaV2 and github.com/nicklashansen/tdmpc2
(bare or not: files are read with `git show COMMIT:PATH`). Tasks are named as shimmy registers them
(cheetah-run for dm_control/cheetah-run-v0); tasks that are not DeepMind Control's (TD-MPC2's own
variants such as cheetah-run-back) are left out. Only steps <= 1M are kept.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pandas as pd

MAX_STEP = 1_000_000
COLUMNS = ["source", "algorithm", "task", "env", "seed", "step", "value"]
SIMBAV2_PROTOCOL = (
    "run by the SimbaV2 authors on DeepMind Control with action repeat 2 (configs/env/dmc.yaml); env_step "
    "counts simulator steps (configs/online_rl.yaml divides it by the action repeat); the value is the mean "
    "return of the evaluation episodes (avg_return)"
)
TDMPC2_PROTOCOL = (
    "the TD-MPC2 authors' own results (results/<algorithm>/<task>.csv: step, reward, seed); their DeepMind "
    "Control wrapper repeats each action twice (tdmpc2/envs/dmcontrol.py) and the trainer counts one step per "
    "call of it (tdmpc2/trainer/online_trainer.py), so a step there is two simulator steps; evaluation every "
    "100,000 steps"
)


def _git(repo: Path, *args: str) -> bytes:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True).stdout


def dmc_tasks() -> dict[str, str]:
    """Every DeepMind Control task as shimmy registers it, keyed by its name with '-' as '_'
    (the result files spell ball_in_cup-catch, ball_in_cup_catch and ball-in-cup-catch)."""
    import gymnasium as gym
    import shimmy  # noqa: F401 (registers dm_control/DOMAIN-TASK-v0)

    names = [k[len("dm_control/") : -len("-v0")] for k in gym.registry if k.startswith("dm_control/")]
    return {n.replace("-", "_"): n for n in names if "compatibility" not in n}


def canonical(name: str, tasks: dict[str, str]) -> str | None:
    return tasks.get(name.replace("-", "_").lower())


def simbav2(repo: Path, commit: str, tasks: dict[str, str]) -> tuple[pd.DataFrame, list[dict]]:
    files = (
        ("results/baseline/sac.csv", "SAC"),
        ("results/scaling/utd/simbaV2_utd1.csv", "SimbaV2 (UTD 1)"),
        ("results/baseline/simbaV2_utd2.csv", "SimbaV2 (UTD 2)"),
        ("results/baseline/mrq.csv", "MR.Q"),
    )  # its results/baseline/tdmpc2.csv is TD-MPC2's own results again: those are read from TD-MPC2's repository
    frames, prov = [], []
    for path, algorithm in files:
        d = pd.read_csv(io.BytesIO(_git(repo, "show", f"{commit}:{path}")))
        d = d.assign(task=d.env_name.map(lambda n: canonical(str(n), tasks)))
        d = d[(d.metric == "avg_return") & d.task.notna() & (d.env_step <= MAX_STEP)]
        frames.append(_rows("SimbaV2", algorithm, d.task, d.seed, d.env_step, d.value))
        url = "https://github.com/dojeon-ai/SimbaV2"
        prov.append(_prov("SimbaV2", algorithm, url, path, commit, d, SIMBAV2_PROTOCOL))
    return pd.concat(frames), prov


def tdmpc2(repo: Path, commit: str, tasks: dict[str, str]) -> tuple[pd.DataFrame, list[dict]]:
    frames, prov = [], []
    for folder, algorithm in (("tdmpc2", "TD-MPC2"), ("sac", "SAC")):
        paths = _git(repo, "ls-tree", "--name-only", f"{commit}:results/{folder}").decode().split()
        parts = []
        for name in paths:
            task = canonical(name.removesuffix(".csv"), tasks)
            if task is None:
                continue
            d = pd.read_csv(io.BytesIO(_git(repo, "show", f"{commit}:results/{folder}/{name}")))
            parts.append(d[d.step <= MAX_STEP].assign(task=task))
        d = pd.concat(parts)
        frames.append(_rows("TD-MPC2", algorithm, d.task, d.seed, d.step, d.reward))
        url, path = "https://github.com/nicklashansen/tdmpc2", f"results/{folder}/<task>.csv"
        prov.append(_prov("TD-MPC2", algorithm, url, path, commit, d, TDMPC2_PROTOCOL))
    return pd.concat(frames), prov


def _rows(source, algorithm, task, seed, step, value) -> pd.DataFrame:
    return pd.DataFrame(
        dict(
            source=source,
            algorithm=algorithm,
            task=task.to_numpy(),
            env=[f"dm_control/{t}-v0" for t in task],
            seed=seed.astype(int).to_numpy(),
            step=step.astype(int).to_numpy(),
            value=value.astype(float).to_numpy(),
        ),
        columns=COLUMNS,
    )


def _prov(source, algorithm, url, path, commit, d, protocol) -> dict:
    return dict(
        source=source,
        algorithm=algorithm,
        repository=url,
        path=path,
        commit=commit,
        seeds=int(d.groupby("task").seed.nunique().max()),
        protocol=protocol,
    )


def main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("simbav2")
    p.add_argument("tdmpc2")
    p.add_argument("out", nargs="?", default="qbins/references")
    args = p.parse_args(argv)
    head = lambda repo: _git(repo, "rev-parse", "HEAD").decode().strip()  # noqa: E731
    tasks = dmc_tasks()
    parts = [
        simbav2(Path(args.simbav2), head(Path(args.simbav2)), tasks),
        tdmpc2(Path(args.tdmpc2), head(Path(args.tdmpc2)), tasks),
    ]
    out = Path(args.out)
    table = pd.concat([t for t, _ in parts], ignore_index=True).sort_values(
        ["source", "algorithm", "task", "seed", "step"]
    )
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "dmc-published.csv", index=False)
    meta = {"curves": [c for _, prov in parts for c in prov]}
    (out / "dmc-published.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"{len(table)} rows, {table.task.nunique()} tasks; {out}/dmc-published.csv and .json")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
