"""Shared test settings and command lines."""

import math
import signal
import sys

# overrides for very short study runs (seconds each)
TINY_RUN = dict(
    steps=250,
    warmup_steps=100,
    batch_size=16,
    hidden=(16, 16),
    test_episodes=1,
    q_episodes=1,
    eval_every=0,
    buffer_size=500,
)


def cli_sets(overrides: dict) -> list[str]:
    """{'hidden': (16, 16), 'steps': 5} -> ['--set', 'hidden=16,16', '--set', 'steps=5']."""
    out = []
    for k, v in overrides.items():
        out += ["--set", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"]
    return out


def study_cmd(out, agents, seeds, workers, sets, env="Pendulum-v1"):
    """The `qbins study` command line for a one-task grid."""
    return [
        sys.executable,
        "-m",
        "qbins.cli",
        "study",
        "--envs",
        env,
        "--agents",
        *agents,
        "--seeds",
        seeds,
        "--out",
        str(out),
        "--workers",
        str(workers),
        *cli_sets(sets),
    ]


def at_a_terminal() -> None:
    """preexec_fn for a child that stands for a command typed at a terminal: Ctrl-C (SIGINT) reaches
    it whatever pytest was started from (a script's background job starts with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def in_the_background() -> None:
    """preexec_fn for a child started as a script's background job (``cmd &``): SIGINT ignored."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def random_batch(n: int, obs_dim: int = 3, act_dim: int = 1, seed: int = 0):
    """A Batch of ``n`` random non-terminal transitions, actions in [-1, 1], no return-to-go bound."""
    import torch

    from qbins.buffer import Batch

    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(n, obs_dim, generator=g),
        torch.rand(n, act_dim, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, obs_dim, generator=g),
        torch.zeros(n),
        torch.full((n,), -math.inf),
    )


# summary keys that time the run or the machine, not what it learned
TIMING = {"wall_time_s", "train_steps_per_s", "learn_steps_per_s", "train_time_per_episode_s", "compile_time_s"}
TIMING |= {"load_avg", "runnable_avg", "load_samples"}  # the machine's load while the run ran, not the run
TIMING |= {"qbins_version"}  # names the checkout's HEAD, which a commit beside the test can move between runs


def assert_same_run(ref, run, skip=()):
    """Two run directories hold the same run: weights, metrics.csv and summary.json (timings and ``skip`` aside)."""
    import pandas as pd
    import torch

    from qbins import io

    a, b = torch.load(ref / "checkpoint.pt", weights_only=True), torch.load(run / "checkpoint.pt", weights_only=True)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    ma, mb = (pd.read_csv(d / "metrics.csv") for d in (ref, run))
    ma, mb = (m[~m.metric.isin(["episode_time_s", "train_time_s"])].drop(columns="wall_time_s") for m in (ma, mb))
    pd.testing.assert_frame_equal(ma.reset_index(drop=True), mb.reset_index(drop=True))
    sa, sb = io.read_json(ref / "summary.json"), io.read_json(run / "summary.json")
    assert {k: v for k, v in sa.items() if k not in TIMING | set(skip)} == {
        k: v for k, v in sb.items() if k not in TIMING | set(skip)
    }


def assert_population_matches_singles(cfg, make_batch, seeds=(1, 2), updates: int = 3, obs_dim=3, act_dim=1):
    """Agents of ``cfg`` at ``seeds`` in one ``PopulationUpdate``, against a pure-update twin of each
    from the same start: every update's critic loss and the final parameters agree (up to the rounding
    of differently shaped matmul kernels). Update ``i`` of seed ``k`` draws its noise from stream
    ``100 i + k`` and trains on ``make_batch(seed=10 k + i)``. Returns ``(agents, twins)``."""
    import torch

    from qbins.agents import build_agent
    from qbins.agents.compiled import PopulationUpdate

    agents, singles = [], []
    for seed in seeds:
        torch.manual_seed(seed)
        agents.append(build_agent(cfg.replace(seed=seed), obs_dim, act_dim))
        twin = build_agent(cfg.replace(seed=seed), obs_dim, act_dim)
        twin.load_state_dict(agents[-1].state_dict())
        twin.enable_compile(compile=False)
        singles.append(twin)
    pop = PopulationUpdate(agents, compile=False)

    def drawn(agent, k, i):  # each seed's update draws its noise from a stream of its own
        torch.manual_seed(100 * i + k)
        return agent.update_inputs(make_batch(seed=10 * k + i))

    for i in range(updates):
        metrics = pop([drawn(a, k, i) for k, a in enumerate(agents)])
        for k, s in enumerate(singles):
            torch.manual_seed(100 * i + k)
            own = s.update(make_batch(seed=10 * k + i))
            assert torch.allclose(metrics["critic_loss"][k], own["critic_loss"], rtol=1e-5)
    for a, s in zip(agents, singles):
        for (param, p), q in zip(a.named_parameters(), s.parameters()):
            assert torch.allclose(p, q, atol=1e-6, rtol=1e-5), param
    return agents, singles
