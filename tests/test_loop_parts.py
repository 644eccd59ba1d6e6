"""The training loop's parts, each alone: Episode sums, collect, update, evaluate, and ThreadShare."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.envs import make_env
from qbins.fastpath import ThreadShare
from qbins.training import Episode, collect, evaluate, update


def test_episode_means_update_metrics_and_sums_rewards():
    ep = Episode(start_s=2.0)
    for r in (-1.0, -2.5, 0.5):
        ep.add_step(r)
    ep.add_update({"critic_loss": torch.tensor(1.0)})
    ep.add_update({"critic_loss": torch.tensor(3.0), "actor_loss": torch.tensor(-4.0)})
    ep.add_update({})  # a step without an update (warm-up) adds nothing
    population = torch.tensor([5.0, 7.0])  # a population's metric: each seed's sum starts from a view
    ours = Episode(start_s=0.0)
    ours.add_update({"critic_loss": population[0]})
    ours.add_update({"critic_loss": population[1]})
    assert population.tolist() == [5.0, 7.0] and ours.sums["critic_loss"].item() == 12.0  # summed into a copy
    m = ep.metrics(time_s=1.5, train_time_s=10.0)
    assert m == {
        "return": -3.0,
        "length": 3,
        "episode_time_s": 1.5,
        "train_time_s": 10.0,
        "critic_loss": 2.0,
        "actor_loss": -4.0,
    }


@pytest.fixture
def parts():
    cfg = qbins.make_config("ce", "Pendulum-v1", warmup_steps=3, batch_size=2, hidden=(8, 8), eval_episodes=1)
    env = make_env(cfg.env, seed=0)
    agent = build_agent(cfg, 3, 1)
    buffer = ReplayBuffer(100, 3, 1, cfg.gamma)
    return cfg, env, agent, buffer


def test_collect_stores_the_transition_it_returns(parts):
    cfg, env, agent, buffer = parts
    obs, _ = env.reset(seed=0)
    next_obs, reward, terminated, truncated = collect(cfg, env, agent, buffer, obs, step=1, episode=1)
    assert len(buffer) == 1 and not terminated and not truncated
    np.testing.assert_allclose(buffer.obs[0].numpy(), obs, rtol=1e-6)
    np.testing.assert_allclose(buffer.next_obs[0].numpy(), next_obs, rtol=1e-6)
    assert float(buffer.reward[0]) == pytest.approx(reward)


def test_update_waits_for_the_warmup_and_a_batch(parts):
    cfg, env, agent, buffer = parts
    sampler = torch.Generator().manual_seed(0)
    obs, _ = env.reset(seed=0)
    for step in range(1, 4):
        obs, *_ = collect(cfg, env, agent, buffer, obs, step, 1)
        assert update(cfg, agent, buffer, sampler, step) == {}  # warm-up
    obs, *_ = collect(cfg, env, agent, buffer, obs, 4, 1)
    metrics = update(cfg, agent, buffer, sampler, 4)
    assert "critic_loss" in metrics and agent.n_updates == 1


def test_evaluate_is_seeded_by_the_step(parts):
    cfg, env, agent, _ = parts
    eval_env = make_env(cfg.env)
    a, b, c = evaluate(cfg, agent, eval_env, 10), evaluate(cfg, agent, eval_env, 10), evaluate(cfg, agent, eval_env, 11)
    assert a == b and a != c


def test_thread_share_counts_live_trainers_only(tmp_path):
    cpus = torch.get_num_threads()
    first = ThreadShare(0, directory=str(tmp_path))
    try:
        assert first.trainers() == 1 and first.refresh() == max(1, first.cpus)
        (first.dir / "stale-file").write_text("")  # a killed trainer's file: nobody holds its lock
        # another process holding a lock counts; it is gone once that process ends
        code = textwrap.dedent(
            f"""
            import fcntl, sys, time
            fh = open({str(first.dir / "other")!r}, "w")
            fcntl.flock(fh, fcntl.LOCK_EX)
            print("locked", flush=True)
            sys.stdin.readline()
            """
        )
        other = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert other.stdout.readline().strip() == "locked"
        assert first.trainers() == 2
        assert not (first.dir / "stale-file").exists()
        assert first.refresh() == max(1, first.cpus // 2)
        other.communicate("\n")
        assert first.trainers() == 1 and first.refresh() == max(1, first.cpus)
    finally:
        first.close()
    assert not any(first.dir.iterdir()) and torch.get_num_threads() == min(cpus, first.cpus)


def test_trainers_given_a_thread_count_leave_the_rest_to_the_others(tmp_path):
    """A 2-worker study's runs (threads=1 each) beside a run with threads=0: it takes what they leave."""
    before = torch.get_num_threads()
    auto = ThreadShare(0, directory=str(tmp_path))
    try:
        fixed = ThreadShare(2, directory=str(tmp_path))  # registers itself, with its count
        assert sorted(auto.others()) == [0, 2] and torch.get_num_threads() == 2
        auto.cpus = 8  # as on an 8-core machine
        assert auto.refresh() == 6  # (8 CPUs - 2 fixed threads) // 1 trainer sharing the rest
        code = textwrap.dedent(
            f"""
            import fcntl, sys
            fh = open({str(auto.dir / "other")!r}, "w")
            fcntl.flock(fh, fcntl.LOCK_EX)
            fh.write("0"); fh.flush()
            print("locked", flush=True)
            sys.stdin.readline()
            """
        )
        other = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert other.stdout.readline().strip() == "locked"
        assert auto.refresh() == 3  # (8 - 2) // 2 trainers sharing
        other.communicate("\n")
        fixed.close()
        auto.cpus = 3
        assert auto.refresh() == 3 and fixed.file is None
    finally:
        auto.close()
        torch.set_num_threads(before)


def test_explicit_threads_are_never_changed(tmp_path):
    before = torch.get_num_threads()
    try:
        share = ThreadShare(1, directory=str(tmp_path))
        assert torch.get_num_threads() == 1 and share.refresh() == 1
        share.close()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_the_progress_line_marks_the_warm_up_and_leaves_compilation_out_of_its_rate(monkeypatch, capsys):
    from qbins.training import recording

    clock = {"t": 0.0, "compile": 0.0}
    monkeypatch.setattr(recording.time, "perf_counter", lambda: clock["t"])
    bar = recording.Progress(100, "ce/Pendulum-v1/seed1", True, warmup=20, compile_s=lambda: clock["compile"])
    for step, dt, compiling in ((20, 0.01, 0.0), (40, 12.0, 10.0), (60, 2.0, 0.0)):
        clock["t"] += dt
        clock["compile"] += compiling
        bar.update(step, -1200.0 if step > 20 else None)
    lines = capsys.readouterr().err.strip().splitlines()
    # the warm-up's random actions give no ETA: it comes once learning has a rate of its own
    assert lines[0] == (
        "ce/Pendulum-v1/seed1 step 20/100 2000 steps/s (warm-up) ETA on the next line (learning starts) "
        "last_return n/a last_eval n/a"
    )
    # 20 steps in 12 s of which 10 s compiling: 10 steps/s, and the line says what compiling took
    assert lines[1].startswith("ce/Pendulum-v1/seed1 step 40/100 10 steps/s (compiling took 10.0 s) ETA 6s"), lines[1]
    assert lines[2].startswith("ce/Pendulum-v1/seed1 step 60/100 10 steps/s ETA 4s last_return -1200.0"), lines[2]


def test_the_warm_up_gives_no_eta_and_the_learning_rate_starts_after_it(monkeypatch, capsys):
    from qbins.training import recording

    clock = {"t": 0.0}
    monkeypatch.setattr(recording.time, "perf_counter", lambda: clock["t"])
    bar = recording.Progress(300, "x", True, warmup=50)  # lines every 15 steps
    for step in range(1, 91):
        clock["t"] += 0.001 if step <= 50 else 1.0  # random actions 1 ms, learning steps 1 s
        bar.update(step, None)
    lines = capsys.readouterr().err.strip().splitlines()
    assert "step 15/300 1000 steps/s (warm-up) ETA after the warm-up (35 random steps to go)" in lines[0]
    assert "(warm-up) ETA after the warm-up (5 random steps to go)" in lines[2]  # each line its own count
    # step 60: the interval since 45 held 5 warm-up steps, but the rate is timed from the warm-up's end
    assert "step 60/300 1 steps/s ETA 4m00s" in lines[3], lines[3]


def test_the_progress_line_says_when_no_evaluation_comes_before_the_end(capsys):
    from qbins.training import recording

    for eval_every, want in ((0, True), (500, True), (100, False), (None, False)):
        bar = recording.Progress(300, "x", True, eval_every=eval_every)
        bar.update(300, -5.0)
        line = capsys.readouterr().err
        assert ("last_return -5.0 (no evaluation before the end)" in line) == want, line
        assert ("last_eval n/a" in line) != want


def test_periodic_evaluation_seeds_never_meet_the_final_tests():
    from qbins.training.episodes import eval_seed
    from qbins.training.recording import Q_SEED_OFFSET, TEST_SEED_OFFSET

    assert eval_seed(3, 5_000) == 3 + 10_000 + 5_000  # as before for every budget below 990,000 steps
    assert eval_seed(3, 980_000) == 3 + 990_000
    seeds = {eval_seed(3, s) for s in range(0, 3_000_001, 5_000)}
    fixed = {3 + TEST_SEED_OFFSET} | {3 + Q_SEED_OFFSET + ep for ep in range(1_000)}
    assert not seeds & fixed and len(seeds) == 601  # distinct, and never the test's or the Q episodes'


def test_a_runs_thread_count_is_decided_once_when_it_starts(monkeypatch):
    """threads=0: other trainers starting or stopping mid-run do not change this run's count."""
    import qbins
    from qbins import fastpath

    calls = []
    real = fastpath.ThreadShare.refresh
    monkeypatch.setattr(fastpath.ThreadShare, "refresh", lambda self: calls.append(1) or real(self))
    tiny = dict(steps=900, warmup_steps=100, hidden=(16, 16), batch_size=16, test_episodes=1, q_episodes=1)
    run = qbins.train("ce", "Pendulum-v1", threads=0, eval_every=0, progress=False, **tiny)  # 4 episode ends
    assert calls == [1] and run.summary["torch_threads"] >= 1
