"""What compiling the update cost and saved on this machine: the measurements ``compile=auto`` decides from.

Every run that makes enough learning steps records, under a key naming what the update's speed
depends on (agent and every setting but the run's length, seed and bookkeeping; observation and
action sizes; device, threads, population size; CPU model; torch and qbins versions), the seconds per
learning step it ran at, eager or compiled, and for a compiled run the seconds its compilation took
(with inductor's cache as it was: cold the first time, warm after). The record is a small JSON
file, ``$XDG_CACHE_HOME/qbins/compile_costs.json`` (``~/.cache/qbins``, beside the inductor cache),
or ``$QBINS_COMPILE_COSTS``; an empty value turns recording and reading off.

``compile=auto`` then compiles a run of U updates exactly when both speeds are known and
U x (eager - compiled seconds per step) > the last compile's seconds; until then it uses the fixed
rule (``fastpath.COMPILE_MIN_UPDATES``). The run's ``compile_reason`` says which.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from qbins import io

ENV_VAR = "QBINS_COMPILE_COSTS"
MIN_LEARN_STEPS = 500  # a shorter run's rate is mostly start-up noise: not recorded
# settings that change neither the update's shapes nor its work per step: the run's length and
# bookkeeping, and numbers that change values only (learning rates, discount, noise scales, bounds)
_NOT_COST = {
    "seed", "steps", "episodes", "warmup_steps", "eval_every", "eval_episodes", "test_episodes", "q_episodes",
    "checkpoint_every", "checkpoint_minutes", "keep_snapshots", "buffer_size", "compile", "threads", "actor_lr",
    "critic_lr", "alpha_lr",
    "gamma", "tau", "v_min", "v_max", "exploration_noise", "noise_clip", "hl_gauss_sigma", "critic_init_value",
    "init_alpha", "target_entropy", "target_entropy_scale", "support_reach",
}  # fmt: skip


def cache_home() -> Path:
    """qbins's cache directory: ``$XDG_CACHE_HOME/qbins`` (``~/.cache/qbins``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "qbins"


def ledger_path() -> Path | None:
    """The record's file, or None when ``$QBINS_COMPILE_COSTS`` is set empty (off)."""
    if ENV_VAR in os.environ:
        return Path(os.environ[ENV_VAR]) if os.environ[ENV_VAR] else None
    return cache_home() / "compile_costs.json"


def cost_key(cfg, obs_dim: int, act_dim: int, threads: int, population: int) -> str:
    """A short hash of what one learning step's speed depends on (see the module docstring)."""
    from qbins import __version__
    from qbins.evaluation import cpu_model

    settings = {k: v for k, v in cfg.to_dict().items() if k not in _NOT_COST}
    what = dict(settings, obs_dim=obs_dim, act_dim=act_dim, threads=threads, population=population,
                cpu=cpu_model(), torch=torch.__version__, qbins=__version__)  # fmt: skip
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _read(path: Path | None) -> dict[str, Any]:
    if path is None or not path.is_file():
        return {}
    try:
        data = io.read_json(path)
    except (OSError, ValueError):  # unreadable: start again rather than fail a run
        return {}
    return data if isinstance(data, dict) else {}


# setups whose compile seconds this process has recorded: a later compilation of the same setup in
# the same process reuses the compiler's in-memory work (~0.01 s against 6-12 s in a new process with
# a warm inductor cache, measured in one `qbins bench` process), which is not what a run pays
_COMPILED_HERE: set[str] = set()


def known_costs(key: str) -> dict[str, float]:
    """The recorded ``eager_step_s``, ``compiled_step_s`` and ``compile_s`` of ``key`` (those known)."""
    entry = _read(ledger_path()).get(key, {})
    return {k: float(v) for k, v in entry.items() if k in ("eager_step_s", "compiled_step_s", "compile_s")}


def record(key: str, summary: dict[str, Any], learn_steps: int) -> None:
    """Add a finished run's seconds per learning step (and its compile seconds) to the record.
    A compiled run's compile seconds are recorded only for this process's first compiled run of the
    setup (later ones reuse the compiler's in-memory work and would make compiling look free).

    Written atomically (read, update, replace); two runs finishing at once may lose one entry,
    never corrupt the file. Never raises: the record only informs later decisions."""
    first_compile = bool(summary.get("compiled")) and key not in _COMPILED_HERE
    if summary.get("compiled"):  # recorded or not (too short, recording off): later ones reuse its work
        _COMPILED_HERE.add(key)
    path = ledger_path()
    rate = summary.get("learn_steps_per_s")
    if path is None or learn_steps < MIN_LEARN_STEPS or not rate or not math.isfinite(rate):
        return
    try:
        data = _read(path)
        entry = data.setdefault(key, {})
        if summary.get("compiled"):
            entry["compiled_step_s"] = 1.0 / rate
            if first_compile:  # only a process's first compilation of a setup is a real cost
                entry["compile_s"] = float(summary.get("compile_time_s") or 0.0)
        else:
            entry["eager_step_s"] = 1.0 / rate
        entry["agent"], entry["env"] = summary.get("agent"), summary.get("env")  # for a reader, not the key
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_json(path, data)
    except OSError:
        return


def decide_from_costs(learn_steps: int, costs: dict[str, float]) -> tuple[bool, str] | None:
    """Compile iff the recorded saving per learning step over ``learn_steps`` exceeds the recorded
    compile time; None when this setup's eager and compiled speeds are not both recorded yet."""
    if not {"eager_step_s", "compiled_step_s", "compile_s"} <= costs.keys():
        return None
    saved_per_step = costs["eager_step_s"] - costs["compiled_step_s"]
    saved, cost = learn_steps * saved_per_step, costs["compile_s"]
    why = (
        f"{learn_steps:,} learning steps x {1e3 * saved_per_step:.2f} ms saved per step = {saved:.1f} s against "
        f"{cost:.1f} s compiling (this machine's earlier runs of this setup)"
    )
    return (True, f"compile=auto: {why}") if saved > cost else (False, f"eager update: {why}")
