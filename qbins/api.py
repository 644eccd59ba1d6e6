"""The Python API: everything the CLI does is one call here.

import qbins
run = qbins.train("ce", "Pendulum-v1", seed=1, steps=20_000, out="runs/ce")
runs = qbins.train_population("ce", "Pendulum-v1", seeds=range(1, 9), out="runs/ce8")  # runs/ce8/seed_<n>
run = qbins.load("runs/ce")
action = run.predict(obs)            # in the env's own action bounds
returns = run.evaluate(episodes=100)  # deterministic test episodes
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from qbins import io
from qbins.agents import Agent, build_agent
from qbins.config import Config, load_config, resolve
from qbins.envs import make_env
from qbins.errors import QbinsError
from qbins.evaluation import evaluate_agent
from qbins.loop import TEST_SEED_OFFSET, load_into, load_torch
from qbins.loop import train as _train
from qbins.loop import train_population as _train_population


@dataclass
class Run:
    """A trained agent with its config, summary and (if saved) run directory."""

    config: Config
    agent: Agent
    summary: dict[str, Any]
    path: Path | None = None

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action for ``obs`` in the env's action bounds (like SB3's ``predict``, without state)."""
        low, high = self.action_bounds
        a = self.agent.act(obs, deterministic=deterministic)
        return low + (a + 1.0) * 0.5 * (high - low)

    @cached_property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the env's own action space."""
        env = make_env(self.config.env)
        space = env.unwrapped.action_space
        env.close()
        return space.low, space.high

    def evaluate(self, episodes: int = 100, seed: int | None = None) -> np.ndarray:
        """Returns of ``episodes`` deterministic test episodes."""
        if episodes <= 0:
            raise QbinsError(f"episodes={episodes} is invalid: must be a positive integer")
        seed = self.config.seed + TEST_SEED_OFFSET if seed is None else seed
        return evaluate_agent(self.agent, self.config.env, episodes, seed)


def make_config(agent: str = "ce", env: str = "Pendulum-v1", /, **overrides: Any) -> Config:
    """Resolved config: field defaults < agent defaults < task preset (Table 2) < ``overrides``."""
    return resolve(agent, env, overrides)


def train(
    agent: str | Config = "ce",
    env: str = "Pendulum-v1",
    out: str | Path | None = None,
    progress: bool | None = False,
    overwrite: bool = False,
    **overrides: Any,
) -> Run:
    """Train an agent (name or full Config) and return the Run; writes ``out`` if given.

    ``out`` must not hold a run already unless ``overwrite=True``; ``resume`` continues one."""
    cfg = agent if isinstance(agent, Config) else make_config(agent, env, **overrides)
    summary, trained = _train(cfg, out, progress=progress, overwrite=overwrite)
    return Run(cfg, trained, summary, Path(out) if out is not None else None)


def train_population(
    agent: str | Config = "ce",
    env: str = "Pendulum-v1",
    seeds=(1, 2, 3, 4),
    out: str | Path | None = None,
    progress: bool | None = False,
    overwrite: bool = False,
    **overrides: Any,
) -> list[Run]:
    """Train several seeds of one config in one process (their updates batched, one matmul per
    layer for all seeds); seed ``n`` is written to ``out/seed_<n>`` exactly as ``train`` writes a
    run. Returns one Run per seed; raises the first seed's error if any seed failed (the others'
    run directories are complete)."""
    base = agent if isinstance(agent, Config) else make_config(agent, env, **overrides)
    seeds = [int(s) for s in seeds]
    cfgs = [base.replace(seed=s) for s in seeds]
    outs = [Path(out) / f"seed_{s}" for s in seeds] if out is not None else None
    results = _train_population(cfgs, outs, progress=progress, overwrite=overwrite)
    for result, _ in results:
        if isinstance(result, BaseException):
            raise result
    return [
        Run(c, a, r, Path(o) if o is not None else None)
        for c, (r, a), o in zip(cfgs, results, outs or [None] * len(cfgs))
    ]


def resume(run_dir: str | Path, progress: bool | None = False) -> Run:
    """Continue a killed run from its last periodic checkpoint (``run_dir/resume.pt``); the
    finished run is bit-identical to one that was never interrupted (timings aside)."""
    path = Path(run_dir)
    if not path.is_dir():
        raise QbinsError(f"run directory {str(path)!r} does not exist")
    if (path / "summary.json").is_file():
        raise QbinsError(f"run directory {str(path)!r} holds a finished run: nothing to resume")
    cfg = load_config(str(path / "config.json"))
    summary, trained = _train(cfg, path, progress=progress, resume=True)
    return Run(cfg, trained, summary, path)


def load(run_dir: str | Path) -> Run:
    """Load a run directory written by ``train`` (config.json, checkpoint.pt, summary.json)."""
    path = Path(run_dir)
    ckpt_path = path / "checkpoint.pt"
    if not path.is_dir():
        raise QbinsError(f"run directory {str(path)!r} does not exist")
    if not ckpt_path.is_file():
        raise QbinsError(f"run directory {str(path)!r} has no checkpoint.pt: is it a finished qbins run?")
    ckpt = load_torch(ckpt_path)
    try:
        cfg = Config.from_dict(ckpt["config"]).replace(device="cpu")
        agent = build_agent(cfg, int(ckpt["obs_dim"]), int(ckpt["act_dim"]))
        load_into(agent, ckpt)
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise QbinsError(f"cannot load {str(ckpt_path)!r}: not a valid qbins checkpoint ({reason[:200]})") from None
    summary = io.read_json(path / "summary.json") if (path / "summary.json").is_file() else {}
    return Run(cfg, agent, summary, path)
