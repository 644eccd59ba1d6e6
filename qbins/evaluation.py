"""Deterministic test episodes."""

from __future__ import annotations

import os

import numpy as np

from qbins.envs import make_env


def run_episodes(agent, env, episodes: int, seed: int) -> np.ndarray:
    """Returns of ``episodes`` deterministic episodes on ``env`` (first reset seeded with ``seed``)."""
    returns = np.zeros(episodes)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed if ep == 0 else None)
        done = False
        while not done:
            obs, r, term, trunc, _ = env.step(agent.act(obs, deterministic=True))
            returns[ep] += r
            done = term or trunc
    return returns


def evaluate_agent(agent, env_id: str, episodes: int = 10, seed: int = 0) -> np.ndarray:
    """Returns of ``episodes`` deterministic test episodes of ``agent`` on a fresh ``env_id``."""
    env = make_env(env_id)
    try:
        return run_episodes(agent, env, episodes, seed)
    finally:
        env.close()


def rollout(agent, env, seed: int | None) -> tuple[np.ndarray, np.ndarray]:
    """One deterministic episode: (observations (T, O), rewards (T,))."""
    obs, _ = env.reset(seed=seed)
    observations, rewards = [], []
    done = False
    while not done:
        observations.append(np.asarray(obs, dtype=np.float32))
        obs, r, term, trunc, _ = env.step(agent.act(obs, deterministic=True))
        rewards.append(float(r))
        done = term or trunc
    return np.stack(observations), np.asarray(rewards)


def q_accuracy(agent, env, episodes: int, seed: int, gamma: float) -> dict[str, float]:
    """Critic's Q(s, pi(s)) vs the Monte-Carlo discounted return of the deterministic policy.

    Spec "Measurements" 4: states from the first half of each of ``episodes`` deterministic
    episodes (the time-limit tail is counted as it is); error = pred - true. Returns MAE, bias,
    variance of the error, the number of states, and for categorical critics the mean predicted
    mass on the two edge atoms.
    """
    import torch

    from qbins.functional.returns import discounted_return_to_go

    states, returns = [], []
    for ep in range(episodes):
        obs, rewards = rollout(agent, env, seed + ep)
        g = discounted_return_to_go(rewards, gamma)
        half = max(len(rewards) // 2, 1)
        states.append(obs[:half])
        returns.append(g[:half])
    s = torch.as_tensor(np.concatenate(states), device=agent.device)
    true = np.concatenate(returns)
    with torch.no_grad():
        q, probs = agent.policy_q(s)  # in the task's units, whatever the networks see
        pred = q.double().cpu().numpy()
        out = {}
        if probs is not None:
            out["q_edge_mass"] = float((probs[:, 0] + probs[:, -1]).mean())
    err = pred - true
    return {
        "q_mae": float(np.abs(err).mean()),
        "q_bias": float(err.mean()),
        "q_err_var": float(err.var()),
        "q_true_mean": float(true.mean()),
        "q_pred_mean": float(pred.mean()),
        "q_states": int(err.size),
        **out,
    }


def volatility(series) -> float:
    """Loss volatility: standard deviation of the first differences of a per-episode series."""
    x = np.asarray(series, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.diff(x).std()) if x.size >= 3 else float("nan")


def loss_stability(values, name: str) -> dict[str, float]:
    """``{name}_volatility`` (std of first differences) and ``{name}_max_abs`` of a series."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    return {f"{name}_volatility": volatility(x), f"{name}_max_abs": float(np.abs(x).max()) if x.size else float("nan")}


def _cpuinfo(key: str) -> str | None:
    """The value of the first ``key`` line of Linux's /proc/cpuinfo; None where there is none."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.split(":", 1)[0].strip() == key:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; platform.processor() elsewhere)."""
    model = _cpuinfo("model name")
    if model is not None:
        return model
    import platform

    return platform.processor() or "unknown"


VERSIONED = ("torch", "numpy", "gymnasium", "mujoco", "dm_control", "shimmy")


def package_versions() -> dict[str, str | None]:
    """The versions a run's numbers depend on: python and the simulator stack (None where a package
    is not installed), recorded in summary.json and study.json so that runs on other versions show."""
    import platform
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def cpu_flags() -> str:
    """The CPU features that set matmul speed (AVX2, AVX-512, AVX512-BF16, AMX), space-separated; two
    CPUs with one model name (e.g. "AMD EPYC") can differ in them. Empty off Linux."""
    have = set((_cpuinfo("flags") or "").split())
    return " ".join(f for f in ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16") if f in have)


def machine_load() -> tuple[float, float | None]:
    """(1-minute load average, tasks runnable right now including this one) of the machine.

    The runnable count (Linux /proc/loadavg, fourth field) is a snapshot with no lag: a run alone on
    an idle machine reads ~1 (itself) whatever its thread count, since its threads wait between steps
    where it is sampled; every other job that wants a CPU adds ~1. None where /proc is absent."""
    try:
        with open("/proc/loadavg") as fh:
            fields = fh.read().split()
        return float(fields[0]), float(fields[3].split("/")[0])
    except (OSError, IndexError, ValueError):
        pass
    try:
        return float(os.getloadavg()[0]), None
    except (OSError, AttributeError):
        return float("nan"), None


def code_version() -> str:
    """qbins' version, plus the git commit of its source tree when it runs from a checkout."""
    import subprocess
    from pathlib import Path

    import qbins

    here = Path(qbins.__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{qbins.__version__}+{commit}" if commit else qbins.__version__
