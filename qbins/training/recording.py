"""Recording a run: the progress line, metric rows and their TensorBoard mirror, the machine's
load, and the summary (final test, Q-value accuracy, loss stability, timings)."""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from qbins.config import Config
from qbins.errors import QbinsError
from qbins.evaluation import (
    code_version,
    cpu_flags,
    cpu_model,
    loss_stability,
    machine_load,
    package_versions,
    q_accuracy,
    run_episodes,
)
from qbins.training.state import Clock, LoopState

TEST_SEED_OFFSET = 1_000_000


Q_SEED_OFFSET = 2_000_000


def format_duration(seconds: float) -> str:
    """12 -> '12s', 754 -> '12m34s', 7384 -> '2h03m'; 'n/a' when unknown."""
    if not np.isfinite(seconds) or seconds < 0:
        return "n/a"
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class Progress:
    """The progress of a run: a tqdm bar on a terminal, a plain line every ~5% of the steps otherwise.

    Both show the same numbers: the env step, the rate in env steps per wall-clock second smoothed over
    the recent steps (tqdm's moving average; the plain line: over the steps since its previous line,
    marked "warm-up" while the actions are random), the ETA at that rate, and the returns of the last
    training episode and of the last evaluation. The plain line's rate includes evaluation but not
    compilation (a one-off cost: the line whose interval compiled says how long it took), so that the
    ETA holds. The run's speed is the summary's ``learn_steps_per_s`` (learning steps per second after
    the warm-up, evaluation and compilation excluded). ``compile_s``: the run's compile seconds so far."""

    def __init__(
        self, total: int, label: str, enabled: bool | None, initial: int = 0, warmup: int = 0, compile_s=None,
        eval_every: int | None = None,
    ):  # fmt: skip
        """``eval_every``: the run's evaluation period (0, or longer than ``total``: no evaluation before
        the end, which the line says instead of n/a; None: not known)."""
        self.total, self.label, self.warmup = total, label, warmup
        self.no_eval = eval_every is not None and (eval_every <= 0 or eval_every > total)
        self.compile_s = compile_s or (lambda: 0.0)
        self.last_compile = self.compile_s()
        self.enabled = True if enabled is None else enabled
        self.tty = self.enabled and sys.stderr.isatty()
        self.bar = None
        self.every = max(total // 20, 1)
        self.last_t, self.last_step = time.perf_counter(), initial
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=label, unit="step", dynamic_ncols=True)

    def _returns(self, last_return: float | None, last_eval: float | None) -> str:
        ret = "n/a" if last_return is None else f"{last_return:.1f}"
        if last_eval is None and self.no_eval:
            return f"last_return {ret} (no evaluation before the end)"
        ev = "n/a" if last_eval is None else f"{last_eval:.1f}"
        return f"last_return {ret} last_eval {ev}"

    def update(self, step: int, last_return: float | None, last_eval: float | None = None) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(step - self.bar.n)
            if step % 200 == 0:
                self.bar.set_postfix_str(self._returns(last_return, last_eval))
        elif step % self.every == 0 or step == self.total:
            now, compiled = time.perf_counter(), self.compile_s()
            took = compiled - self.last_compile  # compiling in this interval: not part of the rate
            rate = (step - self.last_step) / max(now - self.last_t - took, 1e-9)
            self.last_t, self.last_step, self.last_compile = now, step, compiled
            if step < self.warmup:  # random actions are far cheaper than learning: no ETA from their rate
                left = (self.warmup - step) / rate if rate > 0 else float("nan")
                soon = f", ~{format_duration(left)}" if left >= 1 else ""  # random steps are fast: often < 1 s
                when = f"ETA after the warm-up ({self.warmup - step:,} random steps to go{soon})"
            elif step == self.warmup:
                when = "ETA on the next line (learning starts)"
            else:
                when = f"ETA {format_duration((self.total - step) / rate if rate > 0 else float('nan'))}"
            phase = " (warm-up)" if step <= self.warmup else f" (compiling took {took:.1f} s)" if took > 0 else ""
            print(
                f"{self.label} step {step:,}/{self.total:,} {rate:.0f} steps/s{phase} {when} "
                f"{self._returns(last_return, last_eval)}",
                file=sys.stderr,
                flush=True,
            )
        if step == self.warmup and self.bar is None:  # the next line's rate is the learning part's alone
            self.last_t, self.last_step, self.last_compile = time.perf_counter(), step, self.compile_s()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def compile_time(agent) -> float:
    compiled = getattr(agent, "compiled", None)
    return compiled.compile_time_s if compiled is not None else 0.0


def tb_writer(out: Path | None, purge_step: int | None = None):
    if out is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard not installed
        return None
    return SummaryWriter(str(out / "tb"), purge_step=purge_step)


def import_wandb():
    """The ``wandb`` module, or one QbinsError saying how to install it."""
    try:
        import wandb
    except ImportError:
        raise QbinsError(
            'the wandb setting needs Weights & Biases: pip install -e ".[wandb]" (or pip install wandb)'
        ) from None
    return wandb


def wandb_run(cfg: Config, out: Path | None, group: str | None = None, run_id: str | None = None):
    """The run's W&B run in project ``cfg.wandb`` (None when that is empty): named after its run
    directory within a study (``group``: the study), else agent/env/seed; its files under ``out/wandb``.
    ``run_id``: the W&B run of a resumed run, continued."""
    if not cfg.wandb:
        return None
    wandb = import_wandb()
    name = (
        "/".join(out.parts[-3:]) if group is not None and out is not None else f"{cfg.agent}/{cfg.env}/seed{cfg.seed}"
    )
    return wandb.init(
        project=cfg.wandb,
        name=name,
        group=group,
        config=cfg.to_dict(),
        dir=str(out) if out is not None else None,
        id=run_id,
        resume="allow" if run_id else None,
        reinit="create_new",
        settings=wandb.Settings(console="off"),
    )


class Recorder:
    """Metric rows (for metrics.csv) and their TensorBoard and W&B mirrors (``split/metric`` at the env step)."""

    def __init__(self, rows: list[dict[str, Any]], tb, wb=None):
        self.rows, self.tb, self.wb = rows, tb, wb

    def __call__(self, split: str, step: int, episode: int, wall: float, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            self.rows.append(dict(split=split, step=step, episode=episode, wall_time_s=wall, metric=k, value=float(v)))
            if self.tb is not None:
                self.tb.add_scalar(f"{split}/{k}", v, step)
        if self.wb is not None:
            self.wb.log({f"{split}/{k}": float(v) for k, v in metrics.items()}, step=step)


def sample_load(state: LoopState) -> None:
    """Add one sample of the machine's load to the run's (it never touches an RNG or the clock)."""
    load, runnable = machine_load()
    state.load_samples += 1
    state.load_avg_sum += load
    if runnable is not None:
        state.runnable_samples += 1
        state.runnable_sum += runnable


def load_summary(state: LoopState) -> dict[str, Any]:
    """The machine's load while the run learned: the mean 1-minute load average and the mean number of
    runnable tasks (itself included: ~1 on an otherwise idle machine) over its samples, and the
    machine's CPU count; None where nothing was sampled."""
    mean = lambda total, n: total / n if n else None  # noqa: E731
    return {
        "load_avg": mean(state.load_avg_sum, state.load_samples),
        "runnable_avg": mean(state.runnable_sum, state.runnable_samples),
        "load_samples": state.load_samples,
        "cpu_count": os.cpu_count(),
    }


def final_test(cfg: Config, state: LoopState, agent, eval_env) -> np.ndarray:
    """The final deterministic test's returns (``test_episodes`` episodes, seeded apart from training
    and evaluation), each added to the run's metric rows."""
    if cfg.test_episodes <= 0:
        return np.array([])
    test = run_episodes(agent, eval_env, cfg.test_episodes, cfg.seed + TEST_SEED_OFFSET)
    for i, r in enumerate(test):
        row = dict(split="test", step=state.step, episode=i + 1, wall_time_s=state.train_time_s)
        state.rows.append({**row, "metric": "return", "value": float(r)})
    return test


def summarise(cfg: Config, state: LoopState, clock: Clock, agent, eval_env) -> dict[str, Any]:
    """Final test, Q-value accuracy, loss stability and timings: the run's ``summary.json``.

    Its speed numbers, each with one definition (loop seconds exclude evaluation and compilation):
    ``learn_steps_per_s`` is the run's speed: env steps after the warm-up (each with its update) per
    loop second after the warm-up; the report shows it as ms per learning step (1000 divided by it,
    per seed of a population). ``train_steps_per_s``: every env step, the random warm-up's included,
    per loop second. ``wall_time_s``: loop seconds in all; ``compile_time_s``: compilation."""
    wall_train = clock.now()
    compile_time = state.compile_s_before + clock.compile_s()
    total_steps = state.step
    learn_steps = total_steps - min(cfg.warmup_steps, total_steps)
    learn_time = wall_train - state.learn_start_s if state.learn_start_s is not None else wall_train
    test = final_test(cfg, state, agent, eval_env)
    quality: dict[str, Any] = {}
    if cfg.q_episodes > 0:
        quality = q_accuracy(agent, eval_env, cfg.q_episodes, cfg.seed + Q_SEED_OFFSET, cfg.gamma)
    quality.update(episode_stats(state.rows))
    if state.load_samples == 0 and learn_steps > 0:
        sample_load(state)  # a run with no episode end after its warm-up still says how busy it was
    summary = {
        "agent": cfg.agent,
        "env": cfg.env,
        "seed": cfg.seed,
        "total_steps": total_steps,
        "episodes": state.episode,
        "wall_time_s": wall_train,
        "train_steps_per_s": total_steps / wall_train if wall_train > 0 else float("nan"),
        "learn_steps_per_s": learn_steps / learn_time if learn_steps > 0 and learn_time > 0 else float("nan"),
        "params_actor": agent.params_actor(),
        "params_critic": agent.params_critic(),
        "params_total": agent.params_actor() + agent.params_critic(),
        "eval_return_mean": float(test.mean()) if test.size else None,
        "eval_return_std": float(test.std()) if test.size else None,
        "eval_episodes": int(test.size),
        "update_steps": agent.n_updates,
        "compile_time_s": compile_time,
        **quality,
        "torch_version": torch.__version__,
        "device": str(agent.device),
        "cpu": cpu_model(),
        "cpu_flags": cpu_flags(),
        "versions": package_versions(),
        "qbins_version": code_version(),
        "torch_threads": torch.get_num_threads(),
        **load_summary(state),
    }
    if agent.n_updates == 0:
        msg = f"no gradient update happened: the run ended after {total_steps} steps, within the warm-up"
        warnings.warn(msg, stacklevel=3)
        summary["warnings"] = [msg]
    return summary


def episode_stats(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Loss stability of the per-episode critic/actor losses and the mean wall time of the episodes
    that trained (warm-up episodes make no updates and would dilute the mean)."""
    train = pd.DataFrame([r for r in rows if r["split"] == "train"], columns=["episode", "metric", "value"])
    out: dict[str, float] = {}
    for name in ("critic_loss", "actor_loss"):
        out.update(loss_stability(train[train.metric == name].value, name))
    learning = set(train[train.metric == "critic_loss"].episode)
    times = train[(train.metric == "episode_time_s") & train.episode.isin(learning)].value
    out["train_time_per_episode_s"] = float(times.mean()) if len(times) else float("nan")
    return out
