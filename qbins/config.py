"""Typed, frozen run configuration, per-task presets (the paper's Table 2) and ``--set`` parsing.

One flat config holds the run settings and every agent's hyperparameters: an agent reads the
fields it uses and ignores the others (``qbins.agents.AGENTS[name].uses`` lists them). A config
is resolved in layers, each over the one before: qbins's field defaults < the task preset < the
agent's own defaults (the settings that define it, e.g. ctd4_authors' learning rates) < the user's
overrides (``--set``, keyword arguments).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import typing
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal, get_args, get_origin

from qbins.errors import QbinsError, QbinsWarning

LowerBound = Literal["none", "vmin", "episodic"]
Exploration = Literal["gaussian", "ou"]
Fusion = Literal["interpolated", "kalman"]
Precision = Literal["fp32", "bf16"]
Target = Literal["c51", "hl_gauss", "two_hot"]
Loss = Literal["ce", "kl", "hellinger", "wasserstein", "mse"]
TwinReduce = Literal["min", "mean"]
CriticInit = Literal["default", "neutral"]
Support = Literal["fixed", "auto", "scaled"]
RewardScale = Literal["none", "auto"]
CompileMode = bool | Literal["auto"]


def _f(default: Any, help: str) -> Any:
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class Config:
    """Everything one training run needs. Every field has a help string (``qbins train --help-set``)."""

    agent: str = _f(
        "ce", "agent name, a key of qbins.agents.AGENTS (qbins train --help lists them; ce_plus recommended)"
    )
    env: str = _f("Pendulum-v1", "Gymnasium id of a task with a Box action space")
    seed: int = _f(1, "seed for torch, numpy, the env and its action space")
    steps: int = _f(20_000, "environment steps of training (an upper bound when `episodes` is set)")
    episodes: int = _f(0, "train until N training episodes have ended (0: no episode budget, `steps` alone)")
    warmup_steps: int = _f(1_000, "initial steps with uniformly random actions, no updates")
    eval_every: int = _f(2_000, "evaluate the deterministic policy every N steps (0: never)")
    eval_episodes: int = _f(10, "episodes per periodic evaluation")
    test_episodes: int = _f(100, "episodes of the final deterministic test (0: skip)")
    q_episodes: int = _f(10, "episodes whose first-half states measure Q-value accuracy at the end (0: skip)")
    device: str = _f("cpu", "torch device: cpu, cuda, cuda:0, ...")
    precision: Precision = _f("fp32", "matmul precision of the update: fp32, bf16 (autocast; experimental)")
    compile: CompileMode = _f(
        "auto",
        "run the whole update as one torch.compile'd pure function: true, false, or auto (compiled when a "
        "compiler works here and the run makes >= 10,000 updates)",
    )
    checkpoint_every: int = _f(
        10_000, "save everything needed to resume the run every N steps, at the next episode end (0: never)"
    )
    checkpoint_minutes: float = _f(
        5.0,
        "also save it once N minutes of wall time have passed since the last save (at the next episode end), "
        "so that a killed run of any budget loses at most about that much (0: by steps only)",
    )
    keep_resume: bool = _f(
        True,
        "keep resume.pt when the run finishes (networks, optimisers, replay buffer, RNG streams), so that "
        "`qbins train --resume DIR --steps N` can extend it; false deletes it (it holds the whole replay buffer)",
    )
    keep_snapshots: bool = _f(
        False,
        "keep the policy at every periodic evaluation in snapshots/step_N.pt (networks and statistics, no "
        "optimisers), so that `qbins evaluate RUN --step N` evaluates it as it was then",
    )
    wandb: str = _f(
        "",
        'Weights & Biases project to log the run to (pip install -e ".[wandb]"): the scalars TensorBoard gets, '
        "the config and the summary; a study logs each run as its own W&B run in one group ('': off)",
    )
    threads: int = _f(
        0,
        "torch intra-op threads (0: the CPUs divided among the qbins trainers running when the run starts, kept for "
        "its life; N: exactly N)",
    )
    hidden: tuple[int, ...] = _f((256, 256), "hidden layer sizes of every MLP")
    actor_lr: float = _f(3e-4, "actor Adam learning rate (Table 2)")
    critic_lr: float = _f(3e-4, "critic Adam learning rate (Table 2)")
    lr_end_scale: float = _f(
        1.0,
        "the actor's and critics' learning rates at the last step as a fraction of actor_lr and critic_lr: "
        "they decay linearly from the first update to step `steps` (1: constant; FlashSAC: 0.5); the SAC "
        "temperature's alpha_lr stays",
    )
    gamma: float = _f(
        0.99,
        "discount factor, or auto: clip((T/5 - 1) / (T/5), 0.95, 0.995) for the task's time limit T (0.995 at 1,000)",
    )
    tau: float = _f(0.005, "Polyak rate of the target networks")
    batch_size: int = _f(256, "minibatch size")
    buffer_size: int = _f(1_000_000, "replay buffer capacity")
    num_atoms: int = _f(51, "categorical critic: number of atoms K")
    v_min: float = _f(-1000.0, "lowest atom / lower bound 'vmin' (Table 2, per task)")
    v_max: float = _f(1000.0, "highest atom (Table 2, per task)")
    lower_bound: LowerBound = _f("none", "Q-target lower bound: none, vmin, episodic")
    exploration: Exploration = _f("gaussian", "action noise of deterministic actors: gaussian, ou")
    exploration_noise: float = _f(0.1, "std of the exploration noise, in [-1, 1] action units")
    policy_delay: int = _f(
        1, "actor and target updates every N critic updates (SAC: its actor and temperature; its target every update)"
    )
    n_step: int = _f(
        1,
        "n-step returns: the TD target sums up to n rewards of the stored trajectory (not past its episode's "
        "end) before it bootstraps with gamma^m; SAC adds the current policy's entropy bonus at the states "
        "in between (MR.Q: 3)",
    )
    target_noise: float = _f(0.0, "target policy smoothing noise std (0: none)")
    noise_clip: float = _f(0.5, "clip of the target smoothing noise")
    n_critics: int = _f(1, "ensemble size of the critic")
    fusion: Fusion = _f("interpolated", "CTD4 Kalman fusion: interpolated, kalman")
    target: Target = _f(
        "c51",
        "categorical critic's target: c51 (project r + gamma z, Alg. 1), hl_gauss or two_hot (of r + gamma E[Z'])",
    )
    loss: Loss = _f(
        "ce",
        "categorical critic's loss: ce, kl (same gradient as ce), hellinger, wasserstein, or mse (the same network "
        "regressed: 0.5 (E[Z] - y)^2 to the scalar target clamped into the support; an ablation)",
    )
    hl_gauss_sigma: float = _f(0.75, "HL-Gauss sigma as a ratio of the bin width dz (Stop Regressing: 0.75)")
    twin_reduce: TwinReduce = _f(
        "min", "two categorical critics: min (target of the smaller-mean critic, per sample) or mean (of the two)"
    )
    critic_init: CriticInit = _f(
        "default",
        "categorical and scalar critics' output layer: default, or neutral (weights shrunk 100-fold, first prediction "
        "centred at critic_init_value: a near-flat Q)",
    )
    critic_init_value: float | None = _f(None, "centre of the neutral start (None: 0, clamped into the support)")
    layer_norm: bool = _f(False, "LayerNorm before every hidden ReLU of every MLP (actor and critics)")
    crossq: bool = _f(
        False,
        "CrossQ (Bhatt et al. 2024), behind a SAC actor: BatchRenorm before every critic Linear (instead of "
        "LayerNorm there), no target network, and (s, a) and (s', a') through one joint training-mode pass",
    )
    renorm_warmup: int = _f(
        100_000, "crossq: critic updates during which BatchRenorm is plain BatchNorm (r = 1, d = 0; CrossQ: 100,000)"
    )
    critic_blocks: int = _f(
        0,
        "residual critic (Simba): an embedding to width hidden[0], then N blocks x + W2 relu(W1 LN(x)) (W1 to 4x the "
        "width), a final LayerNorm and the head (0: the plain MLP of hidden)",
    )
    support: Support = _f(
        "fixed",
        "categorical support: fixed ([v_min, v_max]), auto (set from the warm-up's returns) or scaled "
        "(rewards divided online by max(std(G), max|G| / reward_g_max), atoms fixed on [-reward_g_max, reward_g_max], "
        "101 of them unless num_atoms/v_min/v_max are given)",
    )
    support_reach: float = _f(
        0.0,
        "support=auto: widen each side by at least N x the warm-up's largest |reward| / (1 - gamma) (0: by the "
        "warm-up returns' own range only); tasks without a hand-set support get 4",
    )
    reward_scale: RewardScale = _f(
        "none",
        "scalar and Gaussian critics: none, or auto (the rewards divided as support=scaled divides them; the matched "
        "control of a scaled categorical critic)",
    )
    reward_g_max: float = _f(5.0, "support=scaled / reward_scale=auto: G_max, the scaled returns' bound (SimbaV2: 5)")
    obs_norm: bool = _f(False, "normalise observations with their running mean and variance (float64, per seed)")
    updates_per_step: int = _f(1, "gradient updates per environment step after the warm-up")
    alpha_lr: float = _f(3e-4, "SAC temperature learning rate")
    init_alpha: float = _f(
        1.0, "SAC initial temperature (0.01 where rewards are scaled: support=scaled or reward_scale=auto, as SimbaV2)"
    )
    target_entropy: float | None = _f(None, "SAC target entropy (None: -target_entropy_scale x |A|)")
    target_entropy_scale: float = _f(
        1.0,
        "SAC target entropy per action dimension where target_entropy is None: -scale x |A| (SimbaV2, FlashSAC: 0.5)",
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_type(f.name, getattr(self, f.name)))
        for f in dataclasses.fields(self):
            allowed = _literal_values(f.name)
            if allowed and getattr(self, f.name) not in allowed:
                raise QbinsError(f"{f.name}={getattr(self, f.name)!r} is invalid: allowed {', '.join(allowed)}")
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise QbinsError(f"{f.name}={value} is invalid: must be a finite number")
        _check_ranges(self)
        check_device_name(self.device)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        if not isinstance(d, dict):
            raise QbinsError(f"a config must be a JSON object of KEY: VALUE, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise QbinsError(f"unknown config keys {unknown}: allowed {', '.join(sorted(known))}")
        return cls(**d)  # __post_init__ type-checks every value like --set does

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


def _check_ranges(cfg: Config) -> None:
    """Each field's allowed range and the fields that must agree; a QbinsError naming the first
    bad value and what is allowed."""
    bad = sorted(set(cfg.wandb) & set(WANDB_FORBIDDEN))
    if bad:
        raise QbinsError(f"wandb={cfg.wandb!r} is invalid: a W&B project name cannot contain {' '.join(bad)}")
    if not 0 <= cfg.seed <= MAX_SEED:
        raise QbinsError(f"seed={cfg.seed} is invalid: allowed 0 <= seed <= {MAX_SEED} (2**32 - 1)")
    positive = [
        "batch_size",
        "buffer_size",
        "eval_episodes",
        "policy_delay",
        "n_critics",
        "updates_per_step",
        "n_step",
    ]
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise QbinsError(f"{name}={getattr(cfg, name)} is invalid: must be a positive integer")
    for name in [
        "steps",
        "episodes",
        "warmup_steps",
        "eval_every",
        "test_episodes",
        "q_episodes",
        "threads",
        "renorm_warmup",
        "critic_blocks",
    ]:
        if getattr(cfg, name) < 0:
            raise QbinsError(f"{name}={getattr(cfg, name)} is invalid: must be >= 0")
    if cfg.checkpoint_every < 0:
        raise QbinsError(f"checkpoint_every={cfg.checkpoint_every} is invalid: must be >= 0 (0: no checkpoints)")
    if cfg.critic_blocks and cfg.crossq:
        raise QbinsError(
            f"critic_blocks={cfg.critic_blocks} with crossq=true is invalid: the residual critic has LayerNorm, "
            "CrossQ's BatchRenorm; choose one"
        )
    if not cfg.checkpoint_minutes >= 0:
        raise QbinsError(f"checkpoint_minutes={cfg.checkpoint_minutes} is invalid: must be >= 0 (0: by steps only)")
    if not cfg.reward_g_max > 0:  # before the support check: support=scaled derives v_min/v_max from it
        raise QbinsError(f"reward_g_max={cfg.reward_g_max} is invalid: must be > 0")
    if cfg.num_atoms < 2:
        raise QbinsError(f"num_atoms={cfg.num_atoms} is invalid: need at least 2")
    if not cfg.v_min < cfg.v_max:
        raise QbinsError(f"v_min={cfg.v_min} >= v_max={cfg.v_max}: v_min must be < v_max")
    if not 0.0 < cfg.gamma <= 1.0:
        raise QbinsError(f"gamma={cfg.gamma} is invalid: allowed 0 < gamma <= 1")
    if not 0.0 < cfg.tau <= 1.0:
        raise QbinsError(f"tau={cfg.tau} is invalid: allowed 0 < tau <= 1")
    for name in ["actor_lr", "critic_lr", "alpha_lr", "init_alpha"]:
        if not getattr(cfg, name) > 0:
            raise QbinsError(f"{name}={getattr(cfg, name)} is invalid: must be > 0")
    for name in ["exploration_noise", "target_noise", "noise_clip", "support_reach", "lr_end_scale"]:
        if getattr(cfg, name) < 0:
            raise QbinsError(f"{name}={getattr(cfg, name)} is invalid: must be >= 0")
    if not cfg.hidden or any(h <= 0 for h in cfg.hidden):
        raise QbinsError(f"hidden={cfg.hidden} is invalid: need one or more positive sizes")
    if not cfg.hl_gauss_sigma > 0:
        raise QbinsError(f"hl_gauss_sigma={cfg.hl_gauss_sigma} is invalid: must be > 0 (a ratio of dz)")
    if cfg.support == "auto" and cfg.warmup_steps == 0:
        raise QbinsError("support=auto is invalid with warmup_steps=0: the support is set from the warm-up")
    if cfg.buffer_size < cfg.batch_size:
        raise QbinsError(f"buffer_size={cfg.buffer_size} is smaller than batch_size={cfg.batch_size}")


MAX_SEED = 2**32 - 1
WANDB_FORBIDDEN = "/\\#?%:"  # characters a W&B project name cannot hold


@functools.cache
def _hints() -> dict[str, Any]:
    return typing.get_type_hints(Config)


def _type_name(t: Any, key: str = "") -> str:
    if key == "gamma":
        return "a number, 0 < gamma <= 1, or auto (set from the task's time limit)"
    if get_origin(t) is Literal:
        return "one of " + ", ".join(get_args(t))
    if t == tuple[int, ...]:
        return "a list of integers, e.g. 256,256 (--set hidden=256,256; in Python hidden=(256, 256))"
    if t == (float | None):
        return "a number or null"
    if t == CompileMode:
        return "true, false or auto"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(t, str(t))


def check_type(key: str, value: Any) -> Any:
    """``value`` as field ``key``'s type (ints are accepted where floats are; lists where tuples
    are); anything else raises QbinsError naming the key, the value and the type allowed. JSON
    strings are never coerced: ``"compile": "false"`` is an error, not a truthy string."""
    t = _hints()[key]
    if key == "gamma" and value == "auto":
        raise QbinsError(
            "gamma='auto' is set from a task's time limit when a config is resolved for it (--set gamma=auto, "
            "qbins.make_config(..., gamma='auto')): a Config takes a number, 0 < gamma <= 1"
        )
    ok = None
    if t == CompileMode:
        ok = value if isinstance(value, bool) or value == "auto" else None
    elif get_origin(t) is Literal or t is str:
        ok = value if isinstance(value, str) else None
    elif t is bool:
        ok = value if isinstance(value, bool) else None
    elif t is int:
        ok = whole_number(value)
    elif t is float or t == (float | None):
        if value is None and t is not float:
            return None
        if isinstance(value, int | float) and not isinstance(value, bool):
            ok = float(value)
    elif t == tuple[int, ...]:
        if isinstance(value, list | tuple) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            ok = tuple(value)
    if ok is None:
        raise QbinsError(f"{key}={value!r} is invalid: expected {_type_name(t, key)}")
    return ok


def whole_number(value: Any) -> int | None:
    """``value`` as an int where it is a whole number (an int, a NumPy integer, or an int-valued float
    such as 1e5: the rule the command line's 1e5 / 100k follow); None for anything else (bools,
    fractions, strings: a JSON string is never coerced)."""
    import numbers

    if isinstance(value, bool):
        return None
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    return None


def count_arg(flag: str):
    """argparse type of a count flag (``--episodes``): 100, 1e2, 1k as ``--steps`` takes them."""
    import argparse

    def parse(text: str) -> int:
        try:
            return parse_count(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of {flag}: e.g. 100, 1e2 or 1k") from None

    return parse


def check_device_name(device: str) -> None:
    """Raise QbinsError unless ``device`` is a torch device string (cpu, cuda, cuda:1, mps, ...)."""
    import torch

    try:
        torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise QbinsError(f"device={device!r} is invalid: allowed a torch device such as cpu, cuda, cuda:0") from None


def check_device_available(device: str) -> None:
    """Raise QbinsError unless ``device`` exists on this machine."""
    import torch

    d = torch.device(device)
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise QbinsError(f"device={device!r} is not available: this torch has no usable CUDA GPU; use cpu")
        if d.index is not None and d.index >= torch.cuda.device_count():
            raise QbinsError(f"device={device!r} is not available: {torch.cuda.device_count()} CUDA device(s) here")
    elif d.type == "mps" and not torch.backends.mps.is_available():
        raise QbinsError(f"device={device!r} is not available here; use cpu")
    elif d.type not in ("cpu", "cuda", "mps"):
        raise QbinsError(f"device={device!r} is not supported: allowed cpu, cuda[:N], mps")


def _literal_values(name: str) -> tuple[str, ...]:
    t = _hints()[name]
    return get_args(t) if get_origin(t) is Literal else ()


def scales_rewards(cfg: Config) -> bool:
    """Whether the networks see rewards divided by a running scale (support=scaled, reward_scale=auto)."""
    return cfg.support == "scaled" or cfg.reward_scale == "auto"


def config_defaults() -> dict[str, Any]:
    """Field name -> default: what a key missing from an older run's config.json counts as."""
    return {f.name: f.default for f in dataclasses.fields(Config) if f.default is not dataclasses.MISSING}


def field_help() -> dict[str, str]:
    """Field name -> help string."""
    return {f.name: f.metadata["help"] for f in dataclasses.fields(Config)}


def parse_value(key: str, text: str) -> Any:
    """Parse ``text`` as the type of config field ``key``; raise QbinsError naming both."""
    hints = _hints()
    if key not in hints:
        import difflib

        close = difflib.get_close_matches(key, list(hints), n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(close)}? " if close else ""
        raise QbinsError(f"unknown config key {key!r}: {hint}`qbins train --help` lists every key")
    t = hints[key]
    try:
        if get_origin(t) is Literal:
            return text
        if (t == CompileMode or key == "gamma") and text.lower() == "auto":
            return "auto"
        if t is bool or t == CompileMode:
            if text.lower() in ("1", "true", "yes"):
                return True
            if text.lower() in ("0", "false", "no"):
                return False
            raise ValueError
        if t == (float | None):
            return None if text.lower() in ("none", "null", "") else float(text)
        if t == tuple[int, ...]:
            return tuple(int(x) for x in text.split(",") if x.strip())
        if t is int:
            return parse_count(text)
        return t(text)
    except (ValueError, OverflowError):
        raise QbinsError(f"{key}={text!r} is invalid: expected {_type_name(t, key)}") from None


_SUFFIXES = {"k": 1_000, "m": 1_000_000}


def parse_count(text: str) -> int:
    """An integer written as 20000, 20_000, 2e4, 20k or 1.5M (an int-valued float or a k/M suffix);
    ValueError for anything else (a fraction, 1.5k of 1,500.5 ...)."""
    t = str(text).strip().replace("_", "")
    scale = _SUFFIXES.get(t[-1:].lower(), 1) if t else 1
    if scale != 1:
        t = t[:-1]
    f = float(t) * scale
    if not math.isfinite(f) or f != int(f):
        raise ValueError(f"{text!r} is not a whole number")
    return int(f)


def steps_arg(text: str) -> int:
    """argparse type of ``--steps``: ``parse_count`` with the error naming the flag."""
    import argparse

    try:
        return parse_count(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a whole number of steps: e.g. 100000, 1e5, 100k or 1M"
        ) from None


def parse_sets(items: list[str] | None) -> dict[str, Any]:
    """Parse ``["KEY=VALUE", ...]`` into typed overrides."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise QbinsError(f"--set {item!r} is invalid: expected KEY=VALUE")
        key, value = item.split("=", 1)
        out[key.strip()] = parse_value(key.strip(), value.strip())
    return out


# Table 2 of the paper, plus a step budget (RL Zoo's), warm-up and evaluation cadence per task.
# MountainCarContinuous: Gaussian noise 0.1 rarely finds the goal; RL Zoo uses OU noise with
# sigma 0.5 for TD3, so the preset gives every deterministic-actor agent the same.
PRESETS: dict[str, dict[str, Any]] = {
    "Pendulum-v1": dict(v_min=-1000.0, v_max=0.0, steps=20_000, warmup_steps=1_000, eval_every=2_000),
    "MountainCarContinuous-v0": dict(
        v_min=-200.0,
        v_max=100.0,
        steps=50_000,
        warmup_steps=1_000,
        eval_every=5_000,
        exploration="ou",
        exploration_noise=0.5,
    ),
    "LunarLanderContinuous-v3": dict(v_min=-500.0, v_max=500.0, steps=500_000, warmup_steps=10_000, eval_every=20_000),
    "BipedalWalker-v3": dict(v_min=-100.0, v_max=400.0, steps=500_000, warmup_steps=10_000, eval_every=20_000),
}

# MuJoCo locomotion (Gymnasium's ``[mujoco]`` extra). The SAC and TD3 references' settings: lr 3e-4,
# batch 256, gamma 0.99, tau 0.005, one update per env step (Haarnoja et al. 2018, Table 1;
# Fujimoto et al. 2018, sec. 6.1 and the author's TD3 repository), 5,000 uniformly random warm-up
# steps, a budget of 1M steps (the references' curves), evaluation every 5,000 steps (TD3's). No
# V_min/V_max: returns range from hundreds below zero to ~12,000 and differ per task, so the
# categorical critics take ``support=auto`` (see ``resolve``). v5 changed the tasks' models and
# defaults (e.g. Ant's contact forces), so its ids are presets of their own with the same settings.
MUJOCO_TASKS = ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Humanoid")
_MUJOCO = dict(
    steps=1_000_000,
    warmup_steps=5_000,
    eval_every=5_000,
    actor_lr=3e-4,
    critic_lr=3e-4,
    batch_size=256,
    gamma=0.99,
    tau=0.005,
)
MUJOCO_IDS = tuple(f"{t}-{v}" for t in MUJOCO_TASKS for v in ("v4", "v5"))
PRESETS.update({env_id: dict(_MUJOCO) for env_id in MUJOCO_IDS})


def resolve(agent: str, env: str, overrides: dict[str, Any] | None = None) -> Config:
    """Config for ``agent`` on ``env``: defaults < task preset < agent defaults < ``overrides``."""
    from qbins.envs import canonical_env_id
    from qbins.registry import get_agent_spec

    spec = get_agent_spec(agent)
    env = canonical_env_id(env)
    for key, chosen in (("agent", agent), ("env", env)):
        if key in (overrides or {}) and overrides[key] != chosen:
            how = f"--{key}" if SYNTAX["style"] == "cli" else f"the {key} argument"
            raise QbinsError(f"{key}={overrides[key]!r} cannot be overridden: choose it with {how} (here {chosen!r})")
    user = dict(overrides or {})
    values: dict[str, Any] = {"agent": agent, "env": env}
    values.update(PRESETS.get(env, {}))
    values.update(spec.defaults)  # an agent's defining settings beat a task's preset
    values.update(user)
    values["agent"], values["env"] = agent, canonical_env_id(values.get("env", env))
    if values.get("gamma") == "auto":
        from qbins.envs import time_limit
        from qbins.normalise import auto_gamma

        values["gamma"] = auto_gamma(time_limit(values["env"]), values["env"])
    if (
        spec.actor == "sac"
        and "init_alpha" not in user
        and (values.get("support") == "scaled" or values.get("reward_scale") == "auto")
    ):  # rewards of a few hundredths a step: a temperature of 1 would drown them (SimbaV2 starts at 0.01)
        values["init_alpha"] = SCALED_INIT_ALPHA
    if values.get("support") == "scaled":  # a fixed support in scaled units, unless the user sets one
        g_max = values.get("reward_g_max", 5.0)
        values.update({k: v for k, v in (("v_min", -g_max), ("v_max", g_max), ("num_atoms", 101)) if k not in user})
    if spec.critic == "categorical" and "v_min" not in PRESETS.get(values["env"], {}):
        # no hand-set support for this task: the automatic one, widened for unseen rewards (docs/agents.md, "support")
        chosen = {"support", "v_min", "v_max"} & (user.keys() | spec.defaults.keys())  # e.g. sac_ce_recipe's scaled
        if not chosen and values.get("warmup_steps", 1) > 0:
            values["support"] = "auto"
            values["support_reach"] = user.get("support_reach", AUTO_REACH)
    cfg = Config.from_dict(values)
    check_used(spec, cfg, user)
    if cfg.reward_scale == "auto" and spec.critic == "categorical":
        raise QbinsError(
            f"reward_scale=auto is invalid for {spec.name}: a categorical critic scales its rewards with "
            "support=scaled (which also fixes its atoms)"
        )
    if cfg.env not in PRESETS:
        from qbins.envs import check_usable

        check_usable(cfg.env)  # an unknown or unusable task fails here, before a warning about its preset
        warn_guessed(cfg, user)
    return cfg


PRESET_KEYS = ("steps", "warmup_steps", "eval_every")  # the per-task budget a task preset sets
# How messages name a setting: "python" (keyword arguments, the default) or "cli" (``--set``; the CLI
# sets it when it starts), so that a warning raised from the Python API speaks Python.
SYNTAX = {"style": "python"}


def how_to_set(keys) -> str:
    """How the user changes ``keys``, in the syntax of what they are running."""
    if SYNTAX["style"] == "cli":
        return " ".join(f"--set {k}=N" for k in keys)
    return "qbins.train(..., " + ", ".join(f"{k}=N" for k in keys) + ") or qbins.make_config(...)"


def warn_guessed(cfg: Config, user: dict[str, Any]) -> None:
    """One line for a task without a preset, naming the per-task settings qbins had to guess (the
    budget the user did not give), and how to change them."""
    guessed = [k for k in PRESET_KEYS if k not in user]
    if not guessed:
        return
    values = ", ".join(f"{k}={getattr(cfg, k):,}" for k in guessed)
    warnings.warn(
        f"{cfg.env} has no task preset: it trains with qbins's defaults {values} (change them with "
        f"{how_to_set(guessed)})",
        QbinsWarning,
        stacklevel=3,
    )


SCALED_INIT_ALPHA = 0.01  # SAC's initial temperature where rewards are scaled (SimbaV2's temp_initial_value)
AUTO_REACH = 4.0  # support_reach of the tasks without a hand-set support (see auto_support)


def check_used(spec, cfg: Config, user: dict[str, Any]) -> None:
    """Refuse a user setting that cannot work with this agent; warn about one it ignores."""
    from qbins.registry import users_of

    for key, value in user.items():
        if key in ("agent", "env") or spec.uses(key, cfg) or value == config_defaults().get(key, object()):
            continue
        who = users_of(key)
        if key == "support" and value in ("auto", "scaled"):
            hint = "; scale a scalar critic's rewards with reward_scale=auto" if value == "scaled" else ""
            raise QbinsError(
                f"support={value} is invalid for {spec.name}: only categorical critics have a support "
                f"(agents {', '.join(who)}){hint}"
            )
        why = f"used by {', '.join(who)}" if not spec.uses(key) else "switched off by this config's other settings"
        warnings.warn(f"{key}={value!r} is ignored by {spec.name} ({why})", QbinsWarning, stacklevel=3)


def load_config(path: str) -> Config:
    """Read a ``config.json``; an unreadable or invalid file raises QbinsError naming it."""
    try:
        with open(path) as fh:
            d = json.load(fh)
    except (OSError, ValueError) as e:
        raise QbinsError(f"cannot read config {str(path)!r}: {e}") from None
    try:
        return Config.from_dict(d)
    except QbinsError as e:
        raise QbinsError(f"{str(path)!r}: {e}") from None
