"""The state a run carries from step to step, all of which goes into ``resume.pt``: the loop's
counters (``LoopState``), its clock, every RNG stream, and writing and reading the resume point."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qbins import io
from qbins.config import Config
from qbins.errors import QbinsError
from qbins.training.rundir import RESUME_FILE, checkpoint


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


@dataclass
class LoopState:
    step: int = 0
    episode: int = 0
    last_return: float | None = None
    last_checkpoint: int = 0  # step of the last resume checkpoint
    train_time_s: float = 0.0  # sum of the training episodes' times
    loop_s_before: float = 0.0  # loop seconds (no evaluation, no compilation) before the last resume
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
    wandb_id: str | None = None  # the run's W&B run (continued on resume)
    extended_from: list[int] = field(default_factory=list)  # earlier step budgets of a run extended to more steps
    # how busy the machine was while the run learned, sampled at its episode ends (``machine_load``)
    load_samples: int = 0
    load_avg_sum: float = 0.0
    runnable_sum: float = 0.0
    runnable_samples: int = 0


class Clock:
    """Loop seconds: wall time since this process started or resumed the run, less evaluation and
    compilation, plus the loop seconds before it resumed."""

    def __init__(self, state: LoopState, compile_s):
        self.state, self.compile_s, self.t0, self.eval_s = state, compile_s, time.perf_counter(), 0.0

    def now(self) -> float:
        return self.state.loop_s_before + time.perf_counter() - self.t0 - self.eval_s - self.compile_s()


def generator_state(rng) -> Any:
    """A NumPy RNG's state as a checkpoint holds it: a Generator's bit-generator dict, or (DeepMind
    Control's tasks draw from a legacy RandomState) its MT19937 state with the key array as a tensor."""
    if isinstance(rng, np.random.RandomState):
        name, keys, *rest = rng.get_state()
        return {"random_state": [name, torch.as_tensor(keys.astype(np.int64)), *rest]}
    return rng.bit_generator.state


def set_generator_state(rng, state: Any) -> None:
    """Restore ``generator_state``'s ``state`` into ``rng`` in place (objects that hold it keep it)."""
    if isinstance(rng, np.random.RandomState):
        name, keys, *rest = state["random_state"]
        rng.set_state((name, np.asarray(keys).astype(np.uint32), *rest))
    else:
        rng.bit_generator.state = state


def rng_state(env, sampler: torch.Generator) -> dict[str, Any]:
    np_state = np.random.get_state()
    cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
    return {
        **({"cuda": torch.cuda.get_rng_state()} if cuda else {}),
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.as_tensor(np_state[1].astype(np.int64)), *np_state[2:]],
        "sampler": sampler.get_state(),
        "env": generator_state(env.unwrapped.np_random),
        "action_space": env.action_space.np_random.bit_generator.state,
    }


def set_rng_state(rng: dict[str, Any], env, sampler: torch.Generator) -> None:
    torch.set_rng_state(rng["torch"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state(rng["cuda"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))
    sampler.set_state(rng["sampler"])
    set_generator_state(env.unwrapped.np_random, rng["env"])
    env.action_space.np_random.bit_generator.state = rng["action_space"]


def get_torch_rng(device: str):
    """The torch RNG state a seed draws from: the CPU generator's, and on CUDA also its device's
    (exploration noise, target smoothing and SAC's noise are drawn there)."""
    cpu = torch.get_rng_state()
    if torch.device(device).type != "cuda":
        return cpu
    return (cpu, torch.cuda.get_rng_state(torch.device(device)))


def set_torch_rng(state, device: str) -> None:
    if isinstance(state, tuple):
        torch.set_rng_state(state[0])
        torch.cuda.set_rng_state(state[1], torch.device(device))
    else:
        torch.set_rng_state(state)


def save_resume(
    out: Path, cfg: Config, state: LoopState, clock: Clock, agent, buffer, env, sampler, episode=None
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
            "rng": rng_state(env, sampler),
            **({"episode": episode} if episode is not None else {}),
        },
    )


def load_resume(cfg: Config, out: Path | None) -> dict[str, Any]:
    if out is None or not (out / RESUME_FILE).is_file():
        raise QbinsError(
            f"cannot resume {str(out)!r}: it has no {RESUME_FILE} (killed before its first save, or "
            "checkpoint_every=0): start it again over it with the command that started it plus --force "
            "(qbins.train(..., overwrite=True))"
        )
    saved = load_torch(out / RESUME_FILE)
    before = Config.from_dict(saved["config"])
    if before.replace(steps=cfg.steps) != cfg:  # only the step budget may change (a run extended)
        raise QbinsError(f"cannot resume {str(out)!r}: its {RESUME_FILE} was written with another config")
    at = int(saved["loop"]["step"])
    if cfg.steps < at:
        raise QbinsError(
            f"cannot resume {str(out)!r} with steps={cfg.steps}: its {RESUME_FILE} is at step {at:,} already"
        )
    if before.steps != cfg.steps:
        saved["loop"]["extended_from"] = [*saved["loop"].get("extended_from", []), before.steps]
    return saved


def _load_reason(e: Exception) -> str:
    """Why ``torch.load`` refused a file, in one whole sentence: never torch's advice to retry with
    ``weights_only=False`` (unsafe for a file from elsewhere), never a sentence cut short."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip()
    if text.startswith("Weights only load failed"):
        cls = re.search(r"GLOBAL (\S+) was not an allowed global", text)
        op = re.search(r"(Unsupported operand \d+)", text)
        what = (
            f"it holds an object of class {cls.group(1)}"
            if cls
            else (op.group(1) if op else "not tensors and plain data")
        )
        return f"{what}; a checkpoint is only read as tensors and plain data, never run as code"
    first = text.split("\n")[0] if text else type(e).__name__
    sentence = re.match(r"(.+?[.!?])(\s|$)", first)
    return (sentence.group(1) if sentence else first).rstrip(".")


def load_torch(path: Path) -> dict[str, Any]:
    """``torch.load`` with ``weights_only=True`` (a checkpoint never runs code); any unreadable,
    truncated or unsafe file raises one QbinsError naming it."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip and torch errors all mean the same thing to a user
        raise QbinsError(f"cannot load {str(path)!r}: not a valid qbins checkpoint ({_load_reason(e)})") from None
    if not isinstance(obj, dict):
        raise QbinsError(f"cannot load {str(path)!r}: not a valid qbins checkpoint (got {type(obj).__name__})")
    return obj
