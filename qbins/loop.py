"""The one training loop shared by every agent: collect, update, evaluate, record, summarise.

``train(config, out)`` is what ``qbins train`` runs. Timings in the summary exclude evaluation
and compilation. Every ``checkpoint_every`` steps, at the next episode end, the whole state of
the run (networks, optimizers, replay buffer, every RNG, counters, metrics so far) is written
atomically to ``out/resume.pt``; ``train(config, out, resume=True)`` continues from it and ends
bit-identical to the uninterrupted run (timings aside).
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal
import sys
import threading
import time
import warnings
from collections import defaultdict
from collections.abc import Sequence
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
from qbins.evaluation import (
    code_version,
    cpu_flags,
    cpu_model,
    loss_stability,
    machine_load,
    q_accuracy,
    run_episodes,
)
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


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the run; each unfinished seed wrote ``resume.pt`` at the step it was at."""

    def __init__(self, signum: int, step: int, outs: list[Path]):
        self.signum, self.step, self.outs = signum, step, outs
        name = signal.Signals(signum).name
        if outs:
            how = "; ".join(f"qbins train --resume {str(o)!r}" for o in outs[:3]) + (" ..." if len(outs) > 3 else "")
            msg = f"{name} at step {step}: resume.pt written; continue with {how}"
        else:
            msg = f"{name} at step {step}: the run had no output directory, nothing was saved"
        super().__init__(msg)


class _Signals:
    """SIGINT / SIGTERM set ``signum`` (the loop then saves and stops at the step's end); a second
    one stops at once. Installed only in the main thread (elsewhere Python cannot)."""

    def __init__(self):
        self.signum: int | None = None
        self.old: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            if signum == signal.SIGINT:  # a second Ctrl-C: stop now, unsaved
                raise KeyboardInterrupt
            return  # a SIGTERM while saving (e.g. from the study that got the same Ctrl-C) changes nothing
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self.old.items():
            signal.signal(sig, handler)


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
    io.remove_stale_temps(out)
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
    # what the run decided when it started (a resumed run keeps it: other choices change the bits)
    compiled: bool | None = None
    compile_reason: str | None = None
    precision: str | None = None
    threads: int | None = None  # torch threads when the resume point was written
    # how busy the machine was while the run learned, sampled at its episode ends (``machine_load``)
    load_samples: int = 0
    load_avg_sum: float = 0.0
    runnable_sum: float = 0.0
    runnable_samples: int = 0


class _Clock:
    """Loop seconds: wall time of this session less evaluation and compilation, plus earlier sessions'."""

    def __init__(self, state: LoopState, compile_s):
        self.state, self.compile_s, self.t0, self.eval_s = state, compile_s, time.perf_counter(), 0.0

    def now(self) -> float:
        return self.state.loop_s_before + time.perf_counter() - self.t0 - self.eval_s - self.compile_s()


def _rng_state(env, sampler: torch.Generator) -> dict[str, Any]:
    np_state = np.random.get_state()
    cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
    return {
        **({"cuda": torch.cuda.get_rng_state()} if cuda else {}),
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.as_tensor(np_state[1].astype(np.int64)), *np_state[2:]],
        "sampler": sampler.get_state(),
        "env": env.unwrapped.np_random.bit_generator.state,
        "action_space": env.action_space.np_random.bit_generator.state,
    }


def _set_rng_state(rng: dict[str, Any], env, sampler: torch.Generator) -> None:
    torch.set_rng_state(rng["torch"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state(rng["cuda"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))
    sampler.set_state(rng["sampler"])
    env.unwrapped.np_random.bit_generator.state = rng["env"]
    env.action_space.np_random.bit_generator.state = rng["action_space"]


def _save_resume(
    out: Path, cfg: Config, state: LoopState, clock: _Clock, agent, buffer, env, sampler, episode=None
) -> None:
    """Everything the run needs to continue; ``episode``: the unfinished episode (written on a
    signal, mid-episode), which the resumed run replays from its reset to the same state."""
    snapshot = asdict(state)
    snapshot.update(
        loop_s_before=clock.now(),
        compile_s_before=state.compile_s_before + clock.compile_s(),
        eval_s_before=state.eval_s_before + clock.eval_s,
        threads=torch.get_num_threads(),
        precision=agent.precision,
    )
    io.write_torch(
        out / RESUME_FILE,
        {
            "config": cfg.to_dict(),
            "loop": snapshot,
            "agent": checkpoint(agent, cfg),
            "buffer": buffer.state_dict(),
            "rng": _rng_state(env, sampler),
            **({"episode": episode} if episode is not None else {}),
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
    write the run to ``out``. It is ``train_population([cfg], [out])``: a population of one.

    ``out`` must not already hold a run unless ``overwrite`` (start again) or ``resume``
    (continue from ``out/resume.pt``). Returns ``(summary, agent)``; the summary is also
    written to ``out/summary.json``, last and atomically. A run that fails raises.
    """
    [(result, agent)] = train_population([cfg], [out], progress=progress, overwrite=overwrite, resume=resume)
    if isinstance(result, BaseException):
        raise result
    return result, agent


def train_population(
    cfgs: Sequence[Config],
    outs: Sequence[str | Path | None] | None = None,
    *,
    progress: bool | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> list[tuple[dict[str, Any] | BaseException, Any]]:
    """Train S seeds of one (task, agent) config in one process: a population.

    ``cfgs`` must differ only in ``seed``. Each seed has its own env, replay buffer, RNG streams
    (its torch stream is swapped in whenever it draws), episode bookkeeping, evaluation and run
    directory ``outs[k]``, written exactly as ``train`` writes a single run. For S >= 2 the
    updates of all seeds are one ``torch.func.vmap``-ed function over stacked networks
    (``qbins.agents.compiled.PopulationUpdate``): seed k's results do not depend on which seeds
    share its population (bit for bit among populations of one size; across sizes, up to the
    rounding of differently shaped matmul kernels). A seed that fails (e.g. diverges) stops
    alone. Returns ``(summary or the exception, agent)`` per seed, in order.
    """
    cfgs = list(cfgs)
    outs = [None] * len(cfgs) if outs is None else [Path(o) if o is not None else None for o in outs]
    if not cfgs or len(outs) != len(cfgs):
        raise QbinsError(f"a population needs one out per config: got {len(cfgs)} configs, {len(outs)} outs")
    base = cfgs[0]
    for c in cfgs[1:]:
        if c.replace(seed=base.seed) != base:
            diff = next(k for k, v in c.to_dict().items() if k != "seed" and v != base.to_dict()[k])
            raise QbinsError(f"a population's configs may differ only in seed: {diff} differs")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise QbinsError(f"a population's seeds must differ: got {seeds}")
    check_device_available(base.device)
    saved = [_load_resume(c, o) if resume else None for c, o in zip(cfgs, outs)]
    if resume and len({s["loop"]["step"] for s in saved}) > 1:
        steps = ", ".join(f"seed {c.seed}: {s['loop']['step']}" for c, s in zip(cfgs, saved))
        raise QbinsError(f"cannot resume the population: its checkpoints are at different steps ({steps})")
    torch.set_flush_denormal(True)  # Adam moments of dead ReLUs decay into slow subnormal floats
    pinned = saved[0]["loop"].get("threads") if resume and base.threads == 0 else None
    threads = ThreadShare(pinned or base.threads)  # resumed with threads=0: the count it had when it saved
    try:
        return _train(cfgs, outs, saved, threads, progress, overwrite, resume)
    finally:
        threads.close()


@dataclass(eq=False)  # members are compared by identity (``m in ready``), never field by field
class _Member:
    """One seed of a population: env, agent, buffer, RNG streams, bookkeeping, run directory."""

    cfg: Config
    out: Path | None
    env: Any
    eval_env: Any
    agent: Any
    buffer: ReplayBuffer
    sampler: torch.Generator
    state: LoopState
    bound: int
    obs: Any = None
    record: Any = None
    tb: Any = None
    ep: Episode | None = None
    rng: torch.Tensor | None = None  # its torch RNG state while other seeds draw (populations only)
    ended: bool = False  # its episode ended at this step
    terminated: bool = False  # ... and the MDP terminated (no bootstrap)
    inputs: Any = None  # its last update's inputs
    result: Any = None  # summary, or the exception that stopped it
    final: dict[str, Any] | None = None  # its checkpoint when it finished
    reset_seed: int | None = None  # the seed of its current episode's reset (the first episode's)
    reset_env_rng: dict[str, Any] | None = None  # ... or the env's RNG state just before that reset
    saved_episode: dict[str, Any] | None = None  # the unfinished episode of a resume.pt written on a signal

    def wants_more(self) -> bool:
        return self.state.step < self.cfg.steps and not (self.cfg.episodes and self.state.episode >= self.cfg.episodes)


@contextlib.contextmanager
def _own_rng(m: _Member):
    """Draw from ``m``'s own torch stream (a no-op in a population of one)."""
    if m.rng is None:
        yield
        return
    _set_torch_rng(m.rng, m.cfg.device)
    try:
        yield
    finally:
        m.rng = _get_torch_rng(m.cfg.device)


def _get_torch_rng(device: str):
    """The torch RNG state a seed draws from: the CPU generator's, and on CUDA also its device's
    (exploration noise, target smoothing and SAC's noise are drawn there)."""
    cpu = torch.get_rng_state()
    if torch.device(device).type != "cuda":
        return cpu
    return (cpu, torch.cuda.get_rng_state(torch.device(device)))


def _set_torch_rng(state, device: str) -> None:
    if isinstance(state, tuple):
        torch.set_rng_state(state[0])
        torch.cuda.set_rng_state(state[1], torch.device(device))
    else:
        torch.set_rng_state(state)


def _member(cfg: Config, out: Path | None, saved, overwrite: bool, resume: bool) -> _Member:
    seed_everything(cfg.seed)
    env, eval_env = make_env(cfg.env, seed=cfg.seed), make_env(cfg.env)
    obs_dim, act_dim = dims(env)
    bound = step_bound(cfg, env)
    check_can_update(cfg, bound)
    if out is not None and not resume:
        prepare_run_dir(out, overwrite)
    agent = build_agent(cfg, obs_dim, act_dim)
    buffer = ReplayBuffer(min(cfg.buffer_size, max(bound, 1)), obs_dim, act_dim, cfg.gamma, cfg.device)
    sampler = torch.Generator().manual_seed(cfg.seed)
    m = _Member(cfg, out, env, eval_env, agent, buffer, sampler, LoopState(), bound)
    m.obs, _ = env.reset(seed=cfg.seed)
    m.reset_seed = cfg.seed
    if saved is not None:
        io.remove_stale_temps(out)
        m.state = LoopState(**saved["loop"])
        load_into(agent, saved["agent"])
        buffer.load_state_dict(saved["buffer"])
        if "episode" in saved:  # written mid-episode on a signal: replay the episode to where it stopped
            _replay_episode(m, saved["episode"])
            _set_rng_state(saved["rng"], env, sampler)
            m.saved_episode = saved["episode"]
        else:
            _set_rng_state(saved["rng"], env, sampler)
            m.reset_seed, m.reset_env_rng = None, dict(saved["rng"]["env"])
            m.obs, _ = env.reset()  # the episode after the checkpoint starts as it did in the original run
    elif out is not None:
        io.write_json(out / "config.json", cfg.to_dict())
    m.tb = _tb_writer(out, purge_step=m.state.step + 1 if saved is not None else None)
    m.record = _Recorder(m.state.rows, m.tb)
    if m.saved_episode is None:
        agent.reset_noise()  # (a resumed episode keeps its OU state, saved with the agent)
    m.rng = _get_torch_rng(cfg.device)  # its torch stream as its single run has it: seeded, then drawn by init
    return m


def _episode_state(m: _Member) -> dict[str, Any]:
    """The unfinished episode: how its env was reset, its observation now and its running sums."""
    ep = m.ep
    return {
        "reset_seed": m.reset_seed,
        "reset_env_rng": m.reset_env_rng,
        "obs": torch.as_tensor(np.asarray(m.obs, dtype=np.float64)),
        "ret": ep.ret,
        "length": ep.length,
        "start_s": ep.start_s,
        "sums": {k: v.detach().clone() for k, v in ep.sums.items()},
        "counts": dict(ep.counts),
    }


def _replay_episode(m: _Member, saved: dict[str, Any]) -> None:
    """Reset the env as the unfinished episode was reset and step it through that episode's actions
    (the last ``length`` actions in the replay buffer): the env is then where the run stopped."""
    env, buf, n = m.env, m.buffer, int(saved["length"])
    if saved["reset_seed"] is not None:
        obs, _ = env.reset(seed=int(saved["reset_seed"]))
    else:
        env.unwrapped.np_random.bit_generator.state = saved["reset_env_rng"]
        obs, _ = env.reset()
    for i in range(n):
        obs, *_ = env.step(buf.act[(buf.ptr - n + i) % buf.capacity].cpu().numpy())
    if not np.array_equal(np.asarray(obs, dtype=np.float64), saved["obs"].numpy()):
        raise QbinsError(
            f"cannot resume {str(m.out)!r} mid-episode: replaying the episode's {n} actions did not reach the "
            "saved observation (the env is not deterministic given its seed and actions)"
        )
    m.obs, m.reset_seed, m.reset_env_rng = obs, saved["reset_seed"], saved["reset_env_rng"]


def _train(cfgs, outs, saved, threads: ThreadShare, progress, overwrite: bool, resume: bool):
    members = [_member(c, o, s, overwrite, resume) for c, o, s in zip(cfgs, outs, saved)]
    first, cfg = members[0], cfgs[0]
    if first.state.compiled is not None:  # resumed: as the run decided when it started
        compiled, compile_reason = first.state.compiled, first.state.compile_reason
    else:
        compiled, compile_reason = decide_compile(
            cfg.compile, cfg.device, first.bound - min(cfg.warmup_steps, first.bound)
        )
    for m in members:
        m.state.compiled, m.state.compile_reason = compiled, compile_reason
        if m.state.precision is not None:
            m.agent.precision = m.state.precision
    population = None
    if len(members) == 1:
        first.rng = None  # the global stream is its own
        if compiled and getattr(first.agent, "compiled", None) is None:
            first.agent.enable_compile()
    else:
        from qbins.agents.compiled import PopulationUpdate

        for m in members:
            m.agent.compiled = None
        population = PopulationUpdate([m.agent for m in members], compile=compiled)
    if progress is not False and cfg.compile == "auto" and not compiled:
        print(f"qbins: eager update: {compile_reason}", file=sys.stderr, flush=True)
    seeds = ",".join(str(c.seed) for c in cfgs)
    label = f"{cfg.agent}/{cfg.env}/seed{seeds}" if len(cfgs) == 1 else f"{cfg.agent}/{cfg.env}/seeds {seeds}"
    bar = _Progress(max(m.bound for m in members), label, progress, initial=first.state.step)
    compile_s = (lambda: population.compile_time_s) if population is not None else (lambda: _compile_time(first.agent))
    clock = _Clock(first.state, compile_s)
    for m in members:
        m.ep = Episode(clock.now())
        if m.saved_episode is not None:
            e = m.saved_episode
            m.ep.start_s, m.ep.ret, m.ep.length, m.ep.sums = e["start_s"], e["ret"], e["length"], dict(e["sums"])
            m.ep.counts.update(e["counts"])
        _guard(m, lambda m=m: _check_finite_step(m.state.step, m.state.episode + 1, m.obs, 0.0))
    extra = dict(compiled=compiled, compile_reason=compile_reason, population_size=len(members))
    with _Signals() as signals:
        _loop(members, population, clock, extra, threads, bar, signals)
    bar.close()
    results = []
    for m in members:
        if population is not None:  # give the agent its own tensors again, as it was when it finished
            for t in [*m.agent.parameters(), *m.agent.buffers()]:
                t.data = t.data.clone()
            if m.final is not None:
                load_into(m.agent, m.final)
        results.append((m.result, m.agent))
    return results


def _loop(members: list[_Member], population, clock: _Clock, extra, threads: ThreadShare, bar, signals) -> None:
    """Step every unfinished seed in lockstep until all are done (or a signal stops them)."""
    first = members[0]
    while True:
        if signals.signum is not None:
            bar.close()
            raise _interrupt(members, clock, signals.signum)
        for m in members:
            if m.result is None and not m.wants_more():
                _finish(m, clock, extra)
        active = [m for m in members if m.result is None]
        if not active:
            break
        for m in active:
            _guard(m, lambda m=m: _collect_step(m, clock))
        _update_step([m for m in active if m.result is None], members, population)
        running = [m for m in active if m.result is None]
        save = bool(running) and all(m.ended and _checkpoint_due(m) for m in running)
        for m in running:
            _guard(m, lambda m=m, save=save: _after_step(m, clock, save))
        if any(m.ended for m in running):
            threads.refresh()
        bar.update(max(m.state.step for m in active), first.state.last_return)


def _interrupt(members: list[_Member], clock: _Clock, signum: int) -> Interrupted:
    """Write every unfinished seed's resume.pt at the step it is at (mid-episode); the error to raise."""
    saved = []
    for m in members:
        if m.result is None and m.out is not None:
            m.state.last_checkpoint = m.state.step
            _guard(
                m,
                lambda m=m: _save_resume(
                    m.out, m.cfg, m.state, clock, m.agent, m.buffer, m.env, m.sampler, _episode_state(m)
                ),
            )
            if m.tb is not None:
                m.tb.flush()
            saved.append(m.out)
    return Interrupted(signum, max(m.state.step for m in members), saved)


def _guard(m: _Member, fn) -> None:
    """Run one of a seed's steps; an exception stops that seed alone (its result is the exception)."""
    try:
        with _own_rng(m):
            fn()
    except Exception as e:  # a diverged or failing seed must not stop the others
        m.result = e
        for env in (m.env, m.eval_env):
            env.close()
        if m.tb is not None:
            m.tb.close()


def _checkpoint_due(m: _Member) -> bool:
    every = m.cfg.checkpoint_every
    return m.out is not None and bool(every) and m.state.step - m.state.last_checkpoint >= every


def _collect_step(m: _Member, clock: _Clock) -> None:
    cfg, state = m.cfg, m.state
    state.step += 1
    step = state.step
    m.obs, reward, terminated, truncated = collect(cfg, m.env, m.agent, m.buffer, m.obs, step, state.episode + 1)
    m.ended, m.terminated = bool(terminated or truncated), bool(terminated)
    m.ep.add_step(reward)
    if cfg.support == "auto" and step <= cfg.warmup_steps:
        set_auto_support(state, m.agent, cfg, step, float(reward), m.ended)
    if step == cfg.warmup_steps:
        state.learn_start_s = clock.now()


def _update_step(active: list[_Member], members: list[_Member], population) -> None:
    """One gradient update for every seed past its warm-up: its own agent's in a population of one,
    one vmapped update of all seeds otherwise (finished seeds' slices run on, discarded)."""
    ready = [m for m in active if m.state.step > m.cfg.warmup_steps and len(m.buffer) >= m.cfg.batch_size]
    if population is None:
        for m in ready:
            m.ep.add_update(update(m.cfg, m.agent, m.buffer, m.sampler, m.state.step))
        return
    if not ready:
        return
    for m in ready:
        with _own_rng(m):
            m.inputs = m.agent.update_inputs(m.buffer.sample(m.cfg.batch_size, m.sampler))
    flags = {m.inputs[1] for m in ready}
    if len(flags) > 1:
        raise QbinsError("the population's seeds are out of step (their policy-delay phases differ)")
    # The running seeds decide the actor flag; a stopped or finished seed's slice runs on a running
    # seed's inputs (its results are discarded), never on its own stale ones.
    filler = ready[0].inputs
    metrics = population([m.inputs if m in ready else filler for m in members], flag=flags.pop())
    for i, m in enumerate(members):
        if m in ready:
            m.ep.add_update({k: v[i] for k, v in metrics.items()})


def _after_step(m: _Member, clock: _Clock, save: bool) -> None:
    """Episode end (record, checkpoint, reset) and periodic evaluation of one seed."""
    cfg, state, step = m.cfg, m.state, m.state.step
    if m.ended:  # record the episode
        ep_time = clock.now() - m.ep.start_s
        state.train_time_s += ep_time
        state.episode += 1
        metrics = m.ep.metrics(ep_time, state.train_time_s)
        _check_finite_episode(step, state.episode, metrics, m.agent)
        m.record("train", step, state.episode, state.train_time_s, metrics)
        m.buffer.end_episode(m.terminated)
        state.last_return = m.ep.ret
        if step > cfg.warmup_steps:
            sample_load(state)
    if cfg.eval_every and step % cfg.eval_every == 0:
        t0 = time.perf_counter()
        metrics = evaluate(cfg, m.agent, m.eval_env, step)
        clock.eval_s += time.perf_counter() - t0
        m.record("eval", step, state.episode, state.train_time_s, metrics)
    if m.ended:  # checkpoint before the reset (the env's RNG is then all its state)
        if save:
            state.last_checkpoint = step
            _save_resume(m.out, cfg, state, clock, m.agent, m.buffer, m.env, m.sampler)
        m.reset_seed, m.reset_env_rng = None, dict(m.env.unwrapped.np_random.bit_generator.state)
        m.obs, _ = m.env.reset()
        _check_finite_step(step, state.episode + 1, m.obs, 0.0)
        m.agent.reset_noise()
        m.ep = Episode(clock.now())


def _finish(m: _Member, clock: _Clock, extra: dict[str, Any]) -> None:
    """Final test, summary and run files of one seed (its test episodes count as evaluation time)."""
    t0 = time.perf_counter()

    def finish() -> None:
        cfg, agent = m.cfg, m.agent
        if m.ep.length:
            m.state.train_time_s += clock.now() - m.ep.start_s
        summary = summarise(cfg, m.state, clock, agent, m.eval_env)
        summary.update(**extra, precision_used=agent.precision)
        if agent.precision != cfg.precision:
            summary["warnings"] = [*summary.get("warnings", []), agent.precision_reason]
        m.env.close()
        m.eval_env.close()
        m.final = checkpoint(agent, cfg)
        if m.out is not None:
            _write_run(m.out, m.state, summary, m.final)
        if m.tb is not None:
            m.tb.close()
        m.result = summary

    _guard(m, finish)
    clock.eval_s += time.perf_counter() - t0


def _load_resume(cfg: Config, out: Path | None) -> dict[str, Any]:
    if out is None or not (out / RESUME_FILE).is_file():
        raise QbinsError(f"cannot resume {str(out)!r}: it has no {RESUME_FILE} (checkpoint_every=0, or killed early)")
    saved = load_torch(out / RESUME_FILE)
    if Config.from_dict(saved["config"]) != cfg:
        raise QbinsError(f"cannot resume {str(out)!r}: its {RESUME_FILE} was written with another config")
    return saved


def _write_run(out: Path, state: LoopState, summary: dict[str, Any], ckpt: dict[str, Any]) -> None:
    """The run's files; summary.json last (its presence means the run finished)."""
    io.write_csv(out / "metrics.csv", pd.DataFrame(state.rows, columns=METRIC_COLUMNS))
    io.write_torch(out / "checkpoint.pt", ckpt)
    io.write_json(out / "summary.json", summary)
    (out / RESUME_FILE).unlink(missing_ok=True)  # the run is finished: its resume state is not needed


def set_auto_support(state: LoopState, agent, cfg: Config, step: int, reward: float, ended: bool) -> None:
    """Record the warm-up's rewards; at its last step, set the critic's support from them."""
    state.warmup_rewards.append(reward)
    if ended:
        state.warmup_ends.append(step - 1)
    if step == cfg.warmup_steps:
        lo, hi = auto_support(state.warmup_rewards, state.warmup_ends, cfg.gamma, cfg.support_reach)
        agent.set_support(lo, hi)
        for name, value in (("support_v_min", lo), ("support_v_max", hi)):
            state.rows.append(
                dict(split="train", step=step, episode=state.episode, wall_time_s=0.0, metric=name, value=value)
            )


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
        "cpu": cpu_model(),
        "cpu_flags": cpu_flags(),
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


def _own_copy(obj):
    """Tensors cloned (a population's tensors are views of stacks: saved as they are, every seed's
    file would hold the whole stack)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: _own_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_own_copy(v) for v in obj)
    return obj


def checkpoint(agent, cfg: Config) -> dict[str, Any]:
    return {
        "config": cfg.to_dict(),
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "state_dict": _own_copy(agent.state_dict()),
        "extra_state": _own_copy(agent.extra_state()),
    }


def load_into(agent, ckpt: dict[str, Any]) -> None:
    """Load a ``checkpoint`` dict into a freshly built agent (and rebuild its compiled update,
    which holds the optimizers' state tensors)."""
    agent.load_state_dict(ckpt["state_dict"])
    agent.load_extra_state(ckpt["extra_state"])
    if getattr(agent, "compiled", None) is not None:
        agent.enable_compile()
