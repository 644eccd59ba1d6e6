"""``qbins bench``: qbins agents and their peers (SB3, sbx) timed side by side, one machine, one run.

Every contender trains each task asked for (Pendulum-v1 by default; any Gymnasium id, such as
HalfCheetah-v4) with 2x256 MLPs, batch 256, one update per env step after the same warm-up of
random actions; "env steps/s" counts the steps after the warm-up (env stepping,
acting, storing and updating). "updates/s" times the update alone on a filled buffer. FLOPs per
update are counted by ``torch.utils.flop_counter`` (forward and backward of every matmul); the
roofline is the machine's measured matmul rate at 1024^3 in the variant's precision (fp32, or bf16 for +bf16).
"""

from __future__ import annotations

import functools
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from qbins import io
from qbins.evaluation import cpu_model
from qbins.fastpath import matmul_rate, matmul_rates

ENV = "Pendulum-v1"


@functools.cache
def _env_dims(env: str) -> tuple[int, int]:
    """(observation size, action size) of ``env``, made once per process."""
    from qbins.envs import dims, make_env

    e = make_env(env)
    try:
        return dims(e)
    finally:
        e.close()


def _filled_agent(agent_name: str, batch: int, env: str = ENV, **overrides):
    import qbins
    from qbins.agents import build_agent
    from qbins.buffer import ReplayBuffer

    cfg = qbins.make_config(agent_name, env, **{"batch_size": batch, **overrides})
    n_obs, n_act = _env_dims(cfg.env)
    agent = build_agent(cfg, n_obs, n_act)
    buf = ReplayBuffer(5000, n_obs, n_act, cfg.gamma)
    for _ in range(5000):
        obs, next_obs = np.random.randn(n_obs), np.random.randn(n_obs)
        buf.add(obs, np.random.uniform(-1, 1, n_act), -np.random.rand(), next_obs, False)
    return agent, buf


def update_step(agent_name: str, batch: int = 256, population: int = 1, env: str = ENV, **overrides):
    """A function running one update on filled buffers: the agent's own (``population`` 1), or one
    vmapped update of ``population`` seeds (``PopulationUpdate``). Returns (step, seeds per call)."""
    overrides.setdefault("compile", default_compile(agent_name, env=env, **overrides))
    g = torch.Generator().manual_seed(0)
    if population == 1:
        agent, buf = _filled_agent(agent_name, batch, env, **overrides)
        batch = agent.cfg.batch_size  # a variant may set its own
        return (lambda: agent.update(buf.sample(batch, g))), 1
    from qbins.agents.compiled import PopulationUpdate

    compile = overrides.pop("compile")
    seeds = range(1, population + 1)
    pairs = [_filled_agent(agent_name, batch, env, **overrides, compile=False, seed=s) for s in seeds]
    pop = PopulationUpdate([a for a, _ in pairs], compile=compile)
    batch = pairs[0][0].cfg.batch_size
    return (lambda: pop([a.update_inputs(b.sample(batch, g)) for a, b in pairs])), population


def update_rate(
    agent_name: str, updates: int, batch: int = 256, population: int = 1, env: str = ENV, **overrides
) -> float:
    """Updates per second on a filled buffer; for a population, seed-updates per second (S per call)."""
    step, seeds = update_step(agent_name, batch, population, env, **overrides)
    for _ in range(20):
        step()
    t0 = time.perf_counter()
    for _ in range(updates):
        metrics = step()
    float(metrics["critic_loss"].sum())  # wait for the last update
    return updates * seeds / (time.perf_counter() - t0)


def update_flops(agent_name: str, batch: int = 256, env: str = ENV, **overrides) -> float:
    """FLOPs of one update (averaged over ``policy_delay`` updates), counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    overrides.pop("compile", None)  # count the eager update's FLOPs (the compiled one does the same maths)
    overrides.pop("population", None)  # per seed: a population does S times one seed's maths
    agent, buf = _filled_agent(agent_name, batch, env, **overrides)
    batch = agent.cfg.batch_size  # a variant may set its own
    delay = agent.cfg.policy_delay
    with FlopCounterMode(display=False) as fc:
        for _ in range(delay):
            agent.update(buf.sample(batch))
    return fc.get_total_flops() / delay


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """'ce+compile+bf16+loss=hellinger' -> ('ce', {'compile': True, 'precision': 'bf16', 'loss': 'hellinger'});
    ``+popS`` runs S seeds as one population (``{'population': S}``)."""
    from qbins.agents import get_agent_spec
    from qbins.config import parse_value
    from qbins.errors import QbinsError

    agent, *flags = text.split("+")
    get_agent_spec(agent)
    known = {"compile": ("compile", True), "eager": ("compile", False), "bf16": ("precision", "bf16")}
    out = {}
    for f in flags:
        if "=" in f:
            key, value = f.split("=", 1)
            out[key] = parse_value(key, value)
        elif f in known:
            out[known[f][0]] = known[f][1]
        elif f.startswith("pop") and f[3:].isdigit() and int(f[3:]) >= 1:
            out["population"] = int(f[3:])
        else:
            raise QbinsError(
                f"bench variant {text!r}: unknown flag {f!r}; allowed {', '.join(known)}, popS (S >= 1) or KEY=VALUE"
            )
    return agent, out


def default_compile(agent_name: str, env: str = ENV, **overrides) -> bool:
    """What ``compile=auto`` chooses for a default-length run of this variant (the preset's steps):
    the bench's short segments would otherwise always resolve to eager."""
    import qbins
    from qbins.fastpath import decide_compile

    cfg = qbins.make_config(agent_name, env, **{k: v for k, v in overrides.items() if k != "population"})
    return decide_compile(cfg.compile, cfg.device, cfg.steps - cfg.warmup_steps, None, cfg.updates_per_step)[0]


def qbins_env_rate(agent_name: str, warmup: int, steps: int, population: int = 1, env: str = ENV, **overrides) -> float:
    """Env steps per second after the warm-up (compile time excluded, as the run reports it);
    for a population, the steps of all its seeds per second."""
    import qbins

    overrides.setdefault("compile", default_compile(agent_name, env=env, **overrides))
    runs = qbins.train_population(
        agent_name,
        env,
        seeds=range(1, population + 1),
        steps=warmup + steps,
        warmup_steps=warmup,
        eval_every=0,
        test_episodes=0,
        q_episodes=0,
        **overrides,
    )
    return population * runs[0].summary["learn_steps_per_s"]  # every seed steps once per population step


def _peer_settings(warmup: int) -> dict[str, Any]:
    """SB3 / sbx settings matching qbins': 2x256, batch 256, one update per env step after ``warmup``."""
    return dict(
        learning_starts=warmup,
        batch_size=256,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs=dict(net_arch=[256, 256]),
        seed=1,
        verbose=0,
    )


def sb3_env_rate(algo: str, warmup: int, steps: int, env: str = ENV) -> float | None:
    try:
        import stable_baselines3 as sb3
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError:
        return None

    class Clock(BaseCallback):
        t_learn = None

        def _on_step(self) -> bool:
            if self.num_timesteps == warmup:
                Clock.t_learn = time.perf_counter()
            return True

    from qbins.envs import canonical_env_id  # peers make the Gymnasium id themselves (and rescale actions)

    model = {"SAC": sb3.SAC, "TD3": sb3.TD3}[algo](
        "MlpPolicy", canonical_env_id(env), device="cpu", **_peer_settings(warmup)
    )
    model.learn(warmup + steps, callback=Clock())
    return steps / (time.perf_counter() - Clock.t_learn)


def sbx_env_rate(algo: str, warmup: int, steps: int, env: str = ENV) -> float | None:
    """sbx (JAX): the first gradient steps are JIT-compiled outside the timed part."""
    try:
        import sbx
    except ImportError:
        return None
    from qbins.envs import canonical_env_id

    model = {"SAC": sbx.SAC, "TD3": sbx.TD3}[algo]("MlpPolicy", canonical_env_id(env), **_peer_settings(warmup))
    model.learn(warmup + 50)
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - t0)


# bare names run as ``qbins train`` does by default (compile=auto: compiled for the preset's 20k steps);
# ``sac+updates_per_step=2``: what one env step costs at two updates per step
DEFAULT_VARIANTS = (
    "ce",
    "ce+eager",
    "kl",
    "sac",
    "sac+eager",
    "td3",
    "ctd4",
    "ce+bf16",
    "sac_ce",
    "sac+updates_per_step=2",
)
# the MuJoCo recipe's ingredients, each against sac (docs/performance.md): qbins bench --agents *RECIPE_VARIANTS
RECIPE_VARIANTS = (
    "sac",
    "sac+reward_scale=auto",
    "sac+obs_norm=true",
    "sac+updates_per_step=2",
    "sac_ce",  # support=auto on MuJoCo
    "sac_ce+support=scaled",
    "sac_ce+support=scaled+obs_norm=true",
)
# the cheap ingredients of the best one-update-per-step agents, each on the recipe (docs/mujoco.md,
# "Level with the best UTD-1 agents"): qbins bench --agents *LEVEL_VARIANTS
_RECIPE_SETS = "support=scaled+obs_norm=true+gamma=auto"
LEVEL_VARIANTS = (
    "sac",
    f"sac_ce+{_RECIPE_SETS}",
    f"sac_ce+{_RECIPE_SETS}+target_entropy_scale=0.5",
    f"sac_ce+{_RECIPE_SETS}+crossq=true",
    f"sac_ce+{_RECIPE_SETS}+n_step=3",
    f"sac_ce+{_RECIPE_SETS}+tau=0.01+policy_delay=2+lr_end_scale=0.5",
    f"sac_ce+{_RECIPE_SETS}+batch_size=512",
    f"sac_ce+{_RECIPE_SETS}+updates_per_step=2",
)


def _time_contender(
    name, fn, agent, repeats: int, updates: int, peak: float, peak_bf16: float, env: str = ENV
) -> dict[str, Any]:
    """One bench row: the median env steps/s of ``repeats`` calls of ``fn`` (None: not installed), and
    for a qbins variant ``agent`` = (name, options) its update rate and share of the matmul peak."""
    rates = []
    for _ in range(repeats):
        r = fn()
        if r is None:
            break
        rates.append(r)
    if not rates:
        return {"env": env, "contender": name, "note": "not installed: skipped"}
    row = {
        "env": env,
        "contender": name,
        "env_steps_per_s": statistics.median(rates),
        "min": min(rates),
        "max": max(rates),
        "repeats": len(rates),
    }
    if agent is not None:
        ups = [update_rate(agent[0], updates, env=env, **agent[1]) for _ in range(repeats)]
        flops = update_flops(agent[0], env=env, **agent[1])
        top = peak_bf16 if agent[1].get("precision") == "bf16" else peak  # the variant's own precision
        row.update(
            updates_per_s=statistics.median(ups),
            mflop_per_update=flops / 1e6,
            roofline_pct=100 * flops * statistics.median(ups) / (top * 1e9),
        )
    return row


def with_x_sb3_sac(table: pd.DataFrame) -> pd.DataFrame:
    """Add ``x_sb3_sac``: each row's env steps/s over SB3 SAC's on the same env (left out where no
    env has an SB3 SAC rate; NaN for an env without one)."""
    if "env_steps_per_s" not in table:
        return table
    ref = table[table.contender == "SB3 SAC"].set_index("env")["env_steps_per_s"].dropna()
    if len(ref):
        table = table.assign(x_sb3_sac=table.env_steps_per_s / table.env.map(ref))
    return table


def _contenders(env: str, variants, warmup: int, steps: int, peers: bool) -> list[tuple]:
    """(name, env-rate function, (agent, options) or None for a peer) for every contender on ``env``."""
    out = [
        (f"qbins {v}", lambda a=a, o=o: qbins_env_rate(a, warmup, steps, env=env, **o), (a, o)) for v, a, o in variants
    ]
    if peers:
        out += [(f"SB3 {x}", lambda x=x: sb3_env_rate(x, warmup, steps, env), None) for x in ("SAC", "TD3")]
        out += [(f"sbx {x}", lambda x=x: sbx_env_rate(x, warmup, steps, env), None) for x in ("SAC", "TD3")]
    return out


def run_bench(
    agents=DEFAULT_VARIANTS,
    steps: int = 2000,
    warmup: int = 1000,
    repeats: int = 3,
    updates: int = 300,
    threads: int = 0,
    out: str | Path | None = None,
    peers: bool = True,
    envs=(ENV,),
) -> pd.DataFrame:
    """Time every contender ``repeats`` times on each of ``envs``; returns (and writes) the table,
    one row per (env, contender), ``x_sb3_sac`` relative to SB3 SAC on the same env.

    ``agents``: qbins variants, an agent name with optional ``+compile`` / ``+bf16`` flags."""
    from qbins.envs import canonical_env_id, check_usable

    envs = [canonical_env_id(e) for e in envs]
    for e in envs:  # a bad id fails before anything is timed
        check_usable(e)
    variants = [(v, *parse_variant(v)) for v in agents]
    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    peak = matmul_rate(torch.float32, n=1024, seconds=0.2)
    peak_bf16 = matmul_rate(torch.bfloat16, n=1024, seconds=0.2)
    mm = matmul_rates()
    print(f"machine: {cpu_model()}; matmul 256^3: fp32 {mm['fp32']:.1f} GFLOP/s, bf16 {mm['bf16']:.1f}", flush=True)
    rows: list[dict[str, Any]] = []
    for env in envs:
        for name, fn, agent in _contenders(env, variants, warmup, steps, peers):
            row = _time_contender(name, fn, agent, repeats, updates, peak, peak_bf16, env)
            rows.append(row)
            if "note" in row:
                print(f"{env} {name}: not installed, skipped", flush=True)
            else:
                print(json.dumps({k: round(v, 1) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    table = with_x_sb3_sac(pd.DataFrame(rows))
    table.attrs = {
        "peak_gflops": peak,
        "peak_bf16_gflops": peak_bf16,
        "matmul256_fp32_gflops": mm["fp32"],
        "matmul256_bf16_gflops": mm["bf16"],
        "machine": f"{cpu_model()}, {platform.platform()}, {torch.get_num_threads()} torch threads",
        "torch": torch.__version__,
        "steps": steps,
        "warmup": warmup,
        "repeats": repeats,
        "envs": envs,
    }
    if out is not None:
        out = Path(out)
        io.write_csv(out / "bench.csv", table)
        io.write_json(out / "bench.json", {"meta": table.attrs, "rows": table.to_dict(orient="records")})
    return table


def to_markdown(table: pd.DataFrame, command: str) -> str:
    meta = table.attrs
    cols = [
        c
        for c in [
            "env",
            "contender",
            "env_steps_per_s",
            "min",
            "max",
            "x_sb3_sac",
            "updates_per_s",
            "mflop_per_update",
            "roofline_pct",
            "note",
        ]
        if c in table
    ]
    lines = [
        "# Performance",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {meta['machine']}; torch {meta['torch']}; measured fp32 matmul peak "
        f"{meta['peak_gflops']:.0f} GFLOP/s (1024^3; bf16 {meta.get('peak_bf16_gflops', float('nan')):.0f}, "
        "the roofline of +bf16 rows); at the networks' 256^3 shape fp32 "
        f"{meta.get('matmul256_fp32_gflops', float('nan')):.1f} and bf16 "
        f"{meta.get('matmul256_bf16_gflops', float('nan')):.1f} GFLOP/s. "
        f"{', '.join(meta.get('envs', [ENV]))}; 2x256 MLPs, batch 256, {meta['warmup']} warm-up steps, "
        f"then {meta['steps']} timed steps; median of {meta['repeats']} repetitions (min, max).",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for row in table[cols].itertuples(index=False):
        cells = [
            "" if (isinstance(v, float) and np.isnan(v)) else (f"{v:.2f}" if isinstance(v, float) else str(v))
            for v in row
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
