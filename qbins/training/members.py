"""The members of a population: one seed's env, agent, buffer, RNG streams and bookkeeping, how it
is built (fresh or from its resume point), and how an unfinished episode is saved and replayed."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qbins import io
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.config import Config
from qbins.envs import dims, make_env
from qbins.errors import QbinsError
from qbins.training.episodes import Episode, check_can_update, step_bound
from qbins.training.recording import Recorder, tb_writer, wandb_run
from qbins.training.rundir import RESUME_FILE, load_into, prepare_run_dir
from qbins.training.state import (
    LoopState,
    get_torch_rng,
    seed_everything,
    set_generator_state,
    set_rng_state,
    set_torch_rng,
)


@dataclass(eq=False)  # members are compared by identity (``m in ready``), never field by field
class Member:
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
    wb: Any = None  # its W&B run (``wandb``), or None
    ep: Episode | None = None
    rng: torch.Tensor | None = None  # its torch RNG state while other seeds draw (populations only)
    ended: bool = False  # its episode ended at this step
    terminated: bool = False  # ... and the MDP terminated (no bootstrap)
    inputs: Any = None  # its last update's inputs
    result: Any = None  # summary, or the exception that stopped it
    final: dict[str, Any] | None = None  # its checkpoint when it finished
    reset_seed: int | None = None  # the seed of its current episode's reset (the first episode's)
    reset_env_rng: dict[str, Any] | None = None  # ... or the env's RNG state just before that reset
    last_save_s: float = field(default_factory=time.monotonic)  # when it last wrote resume.pt (this process)
    saved_episode: dict[str, Any] | None = None  # the unfinished episode of a resume.pt written on a signal
    last_eval: float | None = None  # mean return of its last periodic evaluation (for the progress line)
    callbacks: tuple = ()  # the Python API's callbacks (qbins.training.callbacks)
    stopped_by: str | None = None  # the callback that asked this seed to stop

    def wants_more(self) -> bool:
        if self.stopped_by is not None:
            return False
        return self.state.step < self.cfg.steps and not (self.cfg.episodes and self.state.episode >= self.cfg.episodes)


_SAME_STREAM = contextlib.nullcontext()


def own_rng(m: Member):
    """Draw from ``m``'s own torch stream (a no-op in a population of one: the global stream is its own)."""
    return _SAME_STREAM if m.rng is None else _swapped_rng(m)


@contextlib.contextmanager
def _swapped_rng(m: Member):
    set_torch_rng(m.rng, m.cfg.device)
    try:
        yield
    finally:
        m.rng = get_torch_rng(m.cfg.device)


def make_member(
    cfg: Config, out: Path | None, saved, overwrite: bool, resume: bool, wandb_group: str | None = None
) -> Member:
    seed_everything(cfg.seed)
    env, eval_env = make_env(cfg.env, seed=cfg.seed), make_env(cfg.env)
    obs_dim, act_dim = dims(env)
    bound = step_bound(cfg, env)
    check_can_update(cfg, bound)
    if out is not None and not resume:
        prepare_run_dir(out, overwrite)
    agent = build_agent(cfg, obs_dim, act_dim)
    buffer = ReplayBuffer(min(cfg.buffer_size, max(bound, 1)), obs_dim, act_dim, cfg.gamma, cfg.device, cfg.n_step)
    sampler = torch.Generator().manual_seed(cfg.seed)
    m = Member(cfg, out, env, eval_env, agent, buffer, sampler, LoopState(), bound)
    m.obs, _ = env.reset(seed=cfg.seed)
    m.reset_seed = cfg.seed
    if saved is not None:
        io.remove_stale_temps(out)
        try:
            m.state = LoopState(**saved["loop"])
            load_into(agent, saved["agent"])
            buffer.load_state_dict(saved["buffer"])
        except (KeyError, TypeError, RuntimeError, ValueError) as e:
            reason = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            raise QbinsError(
                f"cannot resume {str(out)!r}: its {RESUME_FILE} does not fit this qbins or this task ({reason})"
            ) from None
        if "episode" in saved:  # written mid-episode on a signal: replay the episode to where it stopped
            replay_episode(m, saved["episode"])
            set_rng_state(saved["rng"], env, sampler)
            m.saved_episode = saved["episode"]
        else:
            set_rng_state(saved["rng"], env, sampler)
            m.reset_seed, m.reset_env_rng = None, dict(saved["rng"]["env"])
            m.obs, _ = env.reset()  # the episode after the checkpoint starts as it did in the original run
    elif out is not None:
        io.write_json(out / "config.json", cfg.to_dict())
    m.tb = tb_writer(out, purge_step=m.state.step + 1 if saved is not None else None)
    m.wb = wandb_run(cfg, out, wandb_group, m.state.wandb_id)
    if m.wb is not None:
        m.state.wandb_id = m.wb.id
    m.record = Recorder(m.state.rows, m.tb, m.wb)
    if m.saved_episode is None:
        agent.reset_noise()  # (a resumed episode keeps its OU state, saved with the agent)
    m.rng = get_torch_rng(cfg.device)  # its torch stream as its single run has it: seeded, then drawn by init
    return m


def episode_state(m: Member) -> dict[str, Any]:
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


def replay_episode(m: Member, saved: dict[str, Any]) -> None:
    """Reset the env as the unfinished episode was reset and step it through that episode's actions
    (the last ``length`` actions in the replay buffer): the env is then where the run stopped."""
    env, buf, n = m.env, m.buffer, int(saved["length"])
    if saved["reset_seed"] is not None:
        obs, _ = env.reset(seed=int(saved["reset_seed"]))
    else:
        set_generator_state(env.unwrapped.np_random, saved["reset_env_rng"])
        obs, _ = env.reset()
    for i in range(n):
        obs, *_ = env.step(buf.act[(buf.ptr - n + i) % buf.capacity].cpu().numpy())
    if not np.array_equal(np.asarray(obs, dtype=np.float64), saved["obs"].numpy()):
        raise QbinsError(
            f"cannot resume {str(m.out)!r} mid-episode: replaying the episode's {n} actions did not reach the "
            "saved observation (the env is not deterministic given its seed and actions)"
        )
    m.obs, m.reset_seed, m.reset_env_rng = obs, saved["reset_seed"], saved["reset_env_rng"]
