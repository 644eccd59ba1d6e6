"""The one training loop shared by every agent: collect, update, evaluate, record, summarise.

``train(config, out)`` is what ``qbins train`` runs. Timings in the summary exclude evaluation
and compilation. Every ``checkpoint_every`` steps, at the next episode end, the whole state of
the run (networks, optimizers, replay buffer, every RNG, counters, metrics so far) is written
atomically to ``out/resume.pt``; ``train(config, out, resume=True)`` continues from it and ends
bit-identical to the uninterrupted run (timings aside).
"""

from __future__ import annotations

import math
import shutil
import sys
import time
import warnings
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from qbins import io
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.config import Config, check_device_available
from qbins.envs import dims, make_env
from qbins.errors import QbinsError
from qbins.evaluation import code_version, cpu_model, loss_stability, q_accuracy, run_episodes
from qbins.fastpath import ThreadShare, decide_compile
from qbins.functional.categorical import auto_support

EVAL_SEED_OFFSET = 10_000
TEST_SEED_OFFSET = 1_000_000
Q_SEED_OFFSET = 2_000_000
RESUME_FILE = "resume.pt"
RUN_FILES = ("config.json", "summary.json", "metrics.csv", "checkpoint.pt", RESUME_FILE, "tb", "error.json")
METRIC_COLUMNS = ["split", "step", "episode", "wall_time_s", "metric", "value"]


class DivergedError(QbinsError):
    """The run produced a non-finite observation, reward, loss or parameter."""


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


class _Progress:
    """tqdm bar on a terminal, a plain line every ~5% otherwise."""

    def __init__(self, total: int, label: str, enabled: bool | None, initial: int = 0):
        self.total, self.label = total, label
        self.enabled = True if enabled is None else enabled
        self.tty = self.enabled and sys.stderr.isatty()
        self.bar = None
        self.every = max(total // 20, 1)
        self.t0, self.initial = time.perf_counter(), initial
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=label, unit="step", dynamic_ncols=True)

    def update(self, step: int, last_return: float | None) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(1)
            if last_return is not None and step % 200 == 0:
                self.bar.set_postfix(ret=f"{last_return:.1f}")
        elif step % self.every == 0 or step == self.total:
            rate = (step - self.initial) / max(time.perf_counter() - self.t0, 1e-9)
            ret = "n/a" if last_return is None else f"{last_return:.1f}"
            print(
                f"{self.label} step {step}/{self.total} {rate:.0f} steps/s last_return {ret}",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _compile_time(agent) -> float:
    compiled = getattr(agent, "compiled", None)
    return compiled.compile_time_s if compiled is not None else 0.0


def _tb_writer(out: Path | None, purge_step: int | None = None):
    if out is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard not installed
        return None
    return SummaryWriter(str(out / "tb"), purge_step=purge_step)


def step_bound(cfg: Config, env) -> int:
    """Most env steps the run can take: ``steps``, or fewer when an episode budget with a time limit binds."""
    limit = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    if cfg.episodes and limit:
        return min(cfg.steps, cfg.episodes * int(limit))
    return cfg.steps


def check_can_update(cfg: Config, bound: int) -> None:
    """Raise QbinsError when no gradient update can happen within ``bound`` steps."""
    if bound <= cfg.warmup_steps or bound < cfg.batch_size:
        raise QbinsError(
            f"steps={bound} trains nothing: updates start after warmup_steps={cfg.warmup_steps} random steps, once "
            f"the buffer holds batch_size={cfg.batch_size} transitions; give more steps or a shorter warm-up"
        )


def prepare_run_dir(out: Path, overwrite: bool) -> None:
    """Refuse a directory that already holds a run (unless ``overwrite``: then remove its run files)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise QbinsError(f"--out {str(out)!r} is a file: give a directory")
    found = [name for name in RUN_FILES if (out / name).exists()]
    if found and not overwrite:
        raise QbinsError(
            f"{str(out)!r} already holds a run ({', '.join(found)}): pass --force to overwrite it, "
            f"--resume {str(out)!r} to continue it, or choose another --out"
        )
    for name in found:
        p = out / name
        shutil.rmtree(p) if p.is_dir() else p.unlink()


# --- the state the loop carries from step to step (all of it goes into resume.pt) -------------
@dataclass
class LoopState:
    step: int = 0
    episode: int = 0
    last_return: float | None = None
    last_checkpoint: int = 0  # step of the last resume checkpoint
    train_time_s: float = 0.0  # sum of the training episodes' times
    loop_s_before: float = 0.0  # loop seconds (no evaluation, no compilation) of earlier sessions
    compile_s_before: float = 0.0
    eval_s_before: float = 0.0
    learn_start_s: float | None = None  # loop seconds when the warm-up ended
    warmup_rewards: list[float] = field(default_factory=list)  # for support=auto only
    warmup_ends: list[int] = field(default_factory=list)  # index of each warm-up episode's last transition
    rows: list[dict[str, Any]] = field(default_factory=list)


class _Clock:
    """Loop seconds: wall time of this session less evaluation and compilation, plus earlier sessions'."""

    def __init__(self, state: LoopState, agent):
        self.state, self.agent, self.t0, self.eval_s = state, agent, time.perf_counter(), 0.0

    def compile_s(self) -> float:
        return _compile_time(self.agent)

    def now(self) -> float:
        return self.state.loop_s_before + time.perf_counter() - self.t0 - self.eval_s - self.compile_s()


def _rng_state(env, sampler: torch.Generator) -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.as_tensor(np_state[1].astype(np.int64)), *np_state[2:]],
        "sampler": sampler.get_state(),
        "env": env.unwrapped.np_random.bit_generator.state,
        "action_space": env.action_space.np_random.bit_generator.state,
    }


def _set_rng_state(rng: dict[str, Any], env, sampler: torch.Generator) -> None:
    torch.set_rng_state(rng["torch"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))
    sampler.set_state(rng["sampler"])
    env.unwrapped.np_random.bit_generator.state = rng["env"]
    env.action_space.np_random.bit_generator.state = rng["action_space"]


def _save_resume(out: Path, cfg: Config, state: LoopState, clock: _Clock, agent, buffer, env, sampler) -> None:
    snapshot = asdict(state)
    snapshot.update(
        loop_s_before=clock.now(),
        compile_s_before=state.compile_s_before + clock.compile_s(),
        eval_s_before=state.eval_s_before + clock.eval_s,
    )
    io.write_torch(
        out / RESUME_FILE,
        {
            "config": cfg.to_dict(),
            "loop": snapshot,
            "agent": checkpoint(agent, cfg),
            "buffer": buffer.state_dict(),
            "rng": _rng_state(env, sampler),
        },
    )


def load_torch(path: Path) -> dict[str, Any]:
    """``torch.load`` with ``weights_only=True`` (a checkpoint never runs code); any unreadable,
    truncated or unsafe file raises one QbinsError naming it."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip and torch errors all mean the same thing to a user
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise QbinsError(f"cannot load {str(path)!r}: not a valid qbins checkpoint ({reason[:200]})") from None
    if not isinstance(obj, dict):
        raise QbinsError(f"cannot load {str(path)!r}: not a valid qbins checkpoint (got {type(obj).__name__})")
    return obj


def _check_finite_step(step: int, episode: int, obs, reward) -> None:
    if not math.isfinite(float(reward)):
        raise DivergedError(f"non-finite reward {reward} at step {step} (episode {episode}): the run is stopped")
    if not np.all(np.isfinite(obs)):
        raise DivergedError(f"non-finite observation {np.asarray(obs).tolist()} at step {step} (episode {episode})")


def _check_finite_episode(step: int, episode: int, metrics: dict[str, float], agent) -> None:
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise DivergedError(f"non-finite {', '.join(bad)} at step {step} (episode {episode}): the run diverged")
    ok = torch.stack([p.isfinite().all() for p in agent.parameters()]).all()
    if not bool(ok):  # one host sync per episode, never in the update
        names = [n for n, p in agent.named_parameters() if not bool(p.isfinite().all())]
        raise DivergedError(f"non-finite parameters {names[:3]} at step {step} (episode {episode}): the run diverged")


class Episode:
    """The running sums of one training episode: return, length, loss sums (tensors, no sync)."""

    def __init__(self, start_s: float):
        self.start_s, self.ret, self.length = start_s, 0.0, 0
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = defaultdict(int)

    def add_step(self, reward: float) -> None:
        self.ret += float(reward)
        self.length += 1

    def add_update(self, metrics: dict[str, torch.Tensor]) -> None:
        for k, v in metrics.items():
            self.sums[k] = self.sums[k] + v if k in self.sums else v
            self.counts[k] += 1

    def metrics(self, time_s: float, train_time_s: float) -> dict[str, float]:
        """The episode's row of metrics: return, length, times, the mean of every update metric."""
        out = {"return": self.ret, "length": self.length, "episode_time_s": time_s, "train_time_s": train_time_s}
        out.update({k: (self.sums[k] / self.counts[k]).item() for k in self.sums})  # one sync per episode
        return out


def collect(cfg: Config, env, agent, buffer: ReplayBuffer, obs, step: int, episode: int):
    """One env step: a uniform random action during the warm-up, the exploring policy after;
    the transition goes into the buffer. Returns ``(next_obs, reward, terminated, truncated)``."""
    action = env.action_space.sample() if step <= cfg.warmup_steps else agent.act(obs, deterministic=False)
    next_obs, reward, terminated, truncated, _ = env.step(action)
    _check_finite_step(step, episode, next_obs, reward)
    buffer.add(obs, action, reward, next_obs, terminated)
    return next_obs, reward, terminated, truncated


def update(cfg: Config, agent, buffer: ReplayBuffer, sampler: torch.Generator, step: int) -> dict[str, torch.Tensor]:
    """One gradient update once the warm-up is over and the buffer holds a batch (else nothing)."""
    if step > cfg.warmup_steps and len(buffer) >= cfg.batch_size:
        return agent.update(buffer.sample(cfg.batch_size, sampler))
    return {}


def evaluate(cfg: Config, agent, eval_env, step: int) -> dict[str, float]:
    """Periodic evaluation on its own env, seeded from the step: it consumes no training RNG."""
    r = run_episodes(agent, eval_env, cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET + step)
    return {"return_mean": r.mean(), "return_std": r.std()}


class _Recorder:
    """Metric rows (for metrics.csv) and their TensorBoard mirror."""

    def __init__(self, rows: list[dict[str, Any]], tb):
        self.rows, self.tb = rows, tb

    def __call__(self, split: str, step: int, episode: int, wall: float, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            self.rows.append(dict(split=split, step=step, episode=episode, wall_time_s=wall, metric=k, value=float(v)))
            if self.tb is not None:
                self.tb.add_scalar(f"{split}/{k}", v, step)


def train(
    cfg: Config,
    out: str | Path | None = None,
    *,
    progress: bool | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> tuple[dict[str, Any], Any]:
    """Train ``cfg.agent`` on ``cfg.env`` for ``cfg.steps`` steps (or ``cfg.episodes`` episodes);
    write the run to ``out``.

    ``out`` must not already hold a run unless ``overwrite`` (start again) or ``resume``
    (continue from ``out/resume.pt``). Returns ``(summary, agent)``; the summary is also
    written to ``out/summary.json``, last and atomically.
    """
    out = Path(out) if out is not None else None
    check_device_available(cfg.device)
    saved = _load_resume(cfg, out) if resume else None
    seed_everything(cfg.seed)
    torch.set_flush_denormal(True)  # Adam moments of dead ReLUs decay into slow subnormal floats
    threads = ThreadShare(cfg.threads)
    try:
        return _train(cfg, out, saved, threads, progress, overwrite, resume)
    finally:
        threads.close()


def _train(cfg: Config, out: Path | None, saved, threads: ThreadShare, progress, overwrite: bool, resume: bool):
    env, eval_env = make_env(cfg.env, seed=cfg.seed), make_env(cfg.env)
    obs_dim, act_dim = dims(env)
    bound = step_bound(cfg, env)
    check_can_update(cfg, bound)
    if out is not None and not resume:
        prepare_run_dir(out, overwrite)
    agent = build_agent(cfg, obs_dim, act_dim)
    compiled, compile_reason = decide_compile(cfg.compile, cfg.device, bound - min(cfg.warmup_steps, bound))
    if compiled and getattr(agent, "compiled", None) is None:
        agent.enable_compile()
    if progress is not False and cfg.compile == "auto" and not compiled:
        print(f"qbins: eager update: {compile_reason}", file=sys.stderr, flush=True)
    buffer = ReplayBuffer(min(cfg.buffer_size, max(bound, 1)), obs_dim, act_dim, cfg.gamma, cfg.device)
    sampler = torch.Generator().manual_seed(cfg.seed)
    obs, _ = env.reset(seed=cfg.seed)
    state = LoopState()
    if saved is not None:
        state = LoopState(**saved["loop"])
        load_into(agent, saved["agent"])
        buffer.load_state_dict(saved["buffer"])
        _set_rng_state(saved["rng"], env, sampler)
        obs, _ = env.reset()  # the episode after the checkpoint starts as it did in the original run
    elif out is not None:
        io.write_json(out / "config.json", cfg.to_dict())
    tb = _tb_writer(out, purge_step=state.step + 1 if saved is not None else None)
    record = _Recorder(state.rows, tb)
    bar = _Progress(bound, f"{cfg.agent}/{cfg.env}/seed{cfg.seed}", progress, initial=state.step)
    agent.reset_noise()
    clock = _Clock(state, agent)
    ep = Episode(clock.now())
    _check_finite_step(state.step, state.episode + 1, obs, 0.0)
    while state.step < cfg.steps and not (cfg.episodes and state.episode >= cfg.episodes):
        state.step += 1
        step = state.step
        obs, reward, terminated, truncated = collect(cfg, env, agent, buffer, obs, step, state.episode + 1)
        ep.add_step(reward)
        if cfg.support == "auto" and step <= cfg.warmup_steps:
            set_auto_support(state, agent, cfg, step, float(reward), terminated or truncated)
        if step == cfg.warmup_steps:
            state.learn_start_s = clock.now()
        ep.add_update(update(cfg, agent, buffer, sampler, step))
        if terminated or truncated:  # record the episode
            ep_time = clock.now() - ep.start_s
            state.train_time_s += ep_time
            state.episode += 1
            metrics = ep.metrics(ep_time, state.train_time_s)
            _check_finite_episode(step, state.episode, metrics, agent)
            record("train", step, state.episode, state.train_time_s, metrics)
            buffer.end_episode(bool(terminated))
            state.last_return = ep.ret
            threads.refresh()
        if cfg.eval_every and step % cfg.eval_every == 0:
            t0 = time.perf_counter()
            metrics = evaluate(cfg, agent, eval_env, step)
            clock.eval_s += time.perf_counter() - t0
            record("eval", step, state.episode, state.train_time_s, metrics)
        if terminated or truncated:  # checkpoint before the reset (the env's RNG is then all its state)
            if out is not None and cfg.checkpoint_every and step - state.last_checkpoint >= cfg.checkpoint_every:
                state.last_checkpoint = step
                _save_resume(out, cfg, state, clock, agent, buffer, env, sampler)
            obs, _ = env.reset()
            _check_finite_step(step, state.episode + 1, obs, 0.0)
            agent.reset_noise()
            ep = Episode(clock.now())
        bar.update(step, state.last_return)
    bar.close()
    if ep.length:
        state.train_time_s += clock.now() - ep.start_s
    summary = summarise(cfg, state, clock, agent, eval_env)
    summary.update(compiled=compiled, compile_reason=compile_reason, precision_used=agent.precision)
    if agent.precision != cfg.precision:
        summary["warnings"] = [*summary.get("warnings", []), agent.precision_reason]
    env.close()
    eval_env.close()
    if out is not None:
        _write_run(out, cfg, state, agent, summary)
    if tb is not None:
        tb.close()
    return summary, agent


def _load_resume(cfg: Config, out: Path | None) -> dict[str, Any]:
    if out is None or not (out / RESUME_FILE).is_file():
        raise QbinsError(f"cannot resume {str(out)!r}: it has no {RESUME_FILE} (checkpoint_every=0, or killed early)")
    saved = load_torch(out / RESUME_FILE)
    if Config.from_dict(saved["config"]) != cfg:
        raise QbinsError(f"cannot resume {str(out)!r}: its {RESUME_FILE} was written with another config")
    return saved


def _write_run(out: Path, cfg: Config, state: LoopState, agent, summary: dict[str, Any]) -> None:
    """The run's files; summary.json last (its presence means the run finished)."""
    io.write_csv(out / "metrics.csv", pd.DataFrame(state.rows, columns=METRIC_COLUMNS))
    io.write_torch(out / "checkpoint.pt", checkpoint(agent, cfg))
    io.write_json(out / "summary.json", summary)
    (out / RESUME_FILE).unlink(missing_ok=True)  # the run is finished: its resume state is not needed


def set_auto_support(state: LoopState, agent, cfg: Config, step: int, reward: float, ended: bool) -> None:
    """Record the warm-up's rewards; at its last step, set the critic's support from them."""
    state.warmup_rewards.append(reward)
    if ended:
        state.warmup_ends.append(step - 1)
    if step == cfg.warmup_steps:
        lo, hi = auto_support(state.warmup_rewards, state.warmup_ends, cfg.gamma)
        agent.set_support(lo, hi)
        for name, value in (("support_v_min", lo), ("support_v_max", hi)):
            state.rows.append(
                dict(split="train", step=step, episode=state.episode, wall_time_s=0.0, metric=name, value=value)
            )


def summarise(cfg: Config, state: LoopState, clock: _Clock, agent, eval_env) -> dict[str, Any]:
    """Final test, Q-value accuracy, loss stability and timings: the run's ``summary.json``."""
    wall_train = clock.now()
    compile_time = state.compile_s_before + clock.compile_s()
    total_steps = state.step
    learn_steps = total_steps - min(cfg.warmup_steps, total_steps)
    learn_time = wall_train - state.learn_start_s if state.learn_start_s is not None else wall_train
    test = np.array([])
    if cfg.test_episodes > 0:
        test = run_episodes(agent, eval_env, cfg.test_episodes, cfg.seed + TEST_SEED_OFFSET)
        for i, r in enumerate(test):
            state.rows.append(
                dict(
                    split="test",
                    step=total_steps,
                    episode=i + 1,
                    wall_time_s=state.train_time_s,
                    metric="return",
                    value=float(r),
                )
            )
    quality: dict[str, Any] = {}
    if cfg.q_episodes > 0:
        quality = q_accuracy(agent, eval_env, cfg.q_episodes, cfg.seed + Q_SEED_OFFSET, cfg.gamma)
    quality.update(episode_stats(state.rows))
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
        "cpu": cpu_model(),
        "qbins_version": code_version(),
        "torch_threads": torch.get_num_threads(),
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


def checkpoint(agent, cfg: Config) -> dict[str, Any]:
    return {
        "config": cfg.to_dict(),
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "state_dict": agent.state_dict(),
        "extra_state": agent.extra_state(),
    }


def load_into(agent, ckpt: dict[str, Any]) -> None:
    """Load a ``checkpoint`` dict into a freshly built agent (and rebuild its compiled update,
    which holds the optimizers' state tensors)."""
    agent.load_state_dict(ckpt["state_dict"])
    agent.load_extra_state(ckpt["extra_state"])
    if getattr(agent, "compiled", None) is not None:
        agent.enable_compile()
