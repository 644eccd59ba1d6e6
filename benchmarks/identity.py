"""Behaviour unchanged: the same short runs and small study made by two source trees, compared.

A refactor must keep behaviour bit for bit, so that committed studies stay reproducible and
resumable. This script trains short Pendulum-v1 runs of ce, sac, td3 and ce_plus, eager and
compiled, and a 2-agent x 2-seed study (one seed per process, then populations of two), once with
each source tree (each in its own process, with ``PYTHONPATH`` set to the tree and ``python -P``, so
that the tree's qbins is imported whatever the working directory; the child checks it), and
compares every run's metrics.csv and the study's results.csv with the columns that are times (wall
clock, episode times, steps per second, compile time), the machine's load and the code version left
out: everything else must be equal, bit for bit.

Usage (e.g. before and after a restructuring, the old tree as a git worktree):
    git worktree add /tmp/before <old-commit>
    python benchmarks/identity.py /tmp/before .
Prints one line per compared file and exits 1 on any difference.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

AGENTS = ("ce", "sac", "td3", "ce_plus")
SETS = dict(steps=1200, warmup_steps=400, eval_every=400, eval_episodes=2, test_episodes=2, q_episodes=1, threads=1)
TIME_METRICS = {"episode_time_s", "train_time_s"}
# results.csv columns that measure the machine or name the code, not the run's behaviour
VOLATILE = {
    "wall_time_s",
    "train_steps_per_s",
    "learn_steps_per_s",
    "compile_time_s",
    "train_time_per_episode_s",
    "qbins_version",
    "load_avg",
    "runnable_avg",
    "load_samples",
    "cpu_count",
    "path",
}


IMPORT_FROM_TREE = (
    "import os, sys, qbins; tree = os.path.realpath(os.environ['PYTHONPATH']); "
    "here = os.path.realpath(qbins.__file__); "
    "assert here.startswith(tree + os.sep), f'qbins imported from {here}, not from {tree}'; "
)


def _qbins(tree: Path, args: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree.resolve())}
    # -P: the working directory is not put first on sys.path, so the tree's qbins is the one imported
    # (not the one in the directory this script is started from); the child checks it
    cmd = [sys.executable, "-P", "-c", IMPORT_FROM_TREE + "from qbins.cli import main; sys.exit(main())", *args]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(args[:1])} with {tree} failed:\n{done.stderr[-2000:]}")


def _train_args(agent: str, compiled: str, out: Path) -> list[str]:
    args = ["train", "--agent", agent, "--env", "Pendulum-v1", "--seed", "3", "--out", str(out)]
    for k, v in {**SETS, "compile": compiled}.items():
        args += ["--set", f"{k}={v}"]
    return args


def _study_args(out: Path, population: int = 1) -> list[str]:
    args = ["study", "--envs", "Pendulum-v1", "--agents", "ce", "sac", "--seeds", "1-2", "--workers", "1"]
    args += ["--out", str(out), "--population", str(population)]
    for k, v in {**SETS, "steps": 800, "warmup_steps": 300, "compile": "false"}.items():
        args += ["--set", f"{k}={v}"]
    return args


def runs_of(tree: Path, out: Path) -> None:
    for agent in AGENTS:
        for compiled in ("false", "true"):
            _qbins(tree, _train_args(agent, compiled, out / f"{agent}-compile-{compiled}"))
    _qbins(tree, _study_args(out / "study"))
    _qbins(tree, _study_args(out / "population", population=2))  # the vmapped update of 2 seeds


def _metrics(path: Path) -> pd.DataFrame:
    m = pd.read_csv(path)
    return m[~m.metric.isin(TIME_METRICS)].drop(columns=["wall_time_s"]).reset_index(drop=True)


def _results(path: Path) -> pd.DataFrame:
    r = pd.read_csv(path)
    return r.drop(columns=[c for c in r.columns if c in VOLATILE]).reset_index(drop=True)


def compare(a: Path, b: Path) -> list[str]:
    """One line per compared file: 'same' or what differs."""
    lines = []
    for m in sorted(a.rglob("metrics.csv")):
        rel = m.relative_to(a)
        other = b / rel
        if not other.is_file():
            lines.append(f"{rel}: missing in the second tree's output")
            continue
        x, y = _metrics(m), _metrics(other)
        same = x.shape == y.shape and x.equals(y)
        lines.append(f"{rel}: {'same' if same else 'DIFFERENT'} ({len(x)} rows)")
    x, y = _results(a / "study" / "results.csv"), _results(b / "study" / "results.csv")
    common = [c for c in x.columns if c in y.columns]
    only = sorted(set(x.columns) ^ set(y.columns))
    same = x[common].equals(y[common])
    extra = f"; columns in one tree only (new summary keys): {', '.join(only)}" if only else ""
    lines.append(f"study/results.csv: {'same' if same else 'DIFFERENT'} ({len(x)} runs, {len(common)} columns){extra}")
    return lines


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[-3], file=sys.stderr)
        return 2
    before, after = (Path(p) for p in argv)
    with tempfile.TemporaryDirectory() as tmp:
        outs = Path(tmp) / "before", Path(tmp) / "after"
        for tree, out in zip((before, after), outs):
            runs_of(tree, out)
        lines = compare(*outs)
    print("\n".join(lines))
    return 0 if all("DIFFERENT" not in x and "missing" not in x for x in lines) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
