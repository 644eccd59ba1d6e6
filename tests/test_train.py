"""The loop and the Python API end to end; slow tests check that agents really learn."""

import json

import numpy as np
import pandas as pd
import pytest

import qbins
from qbins.envs import PAPER_TASKS

SMOKE = dict(steps=300, warmup_steps=100, batch_size=32, eval_every=0, test_episodes=1, buffer_size=1000)


@pytest.mark.parametrize("agent", ["ce", "kl", "sac", "td3", "ctd4"])
@pytest.mark.parametrize("env", PAPER_TASKS)
def test_smoke_train_each_task(env, agent, tmp_path):
    run = qbins.train(agent, env, out=tmp_path / "r", **SMOKE)
    s = run.summary
    assert s["env"] == env and s["total_steps"] == 300 and np.isfinite(s["eval_return_mean"])
    m = pd.read_csv(tmp_path / "r" / "metrics.csv")
    assert set(m.columns) == {"split", "step", "episode", "wall_time_s", "metric", "value"}
    assert np.isfinite(m["value"]).all()


def test_lunar_lander_v2_alias_warns():
    with pytest.warns(UserWarning, match="LunarLanderContinuous-v3"):
        cfg = qbins.make_config("ce", "LunarLanderContinuous-v2")
    assert cfg.env == "LunarLanderContinuous-v3" and (cfg.v_min, cfg.v_max) == (-500.0, 500.0)


def test_presets_follow_table_2():
    ranges = {e: (qbins.make_config("ce", e).v_min, qbins.make_config("ce", e).v_max) for e in PAPER_TASKS}
    assert ranges == {
        "Pendulum-v1": (-1000, 0),
        "MountainCarContinuous-v0": (-200, 100),
        "LunarLanderContinuous-v3": (-500, 500),
        "BipedalWalker-v3": (-100, 400),
    }
    cfg = qbins.make_config("ce", "Pendulum-v1")
    assert (cfg.actor_lr, cfg.gamma, cfg.batch_size, cfg.num_atoms, cfg.tau, cfg.buffer_size) == (
        3e-4,
        0.99,
        256,
        51,
        0.005,
        1_000_000,
    )


def test_episode_and_eval_metrics_logged(train_tiny, tmp_path):
    train_tiny("ce", out=tmp_path / "r")
    m = pd.read_csv(tmp_path / "r" / "metrics.csv")
    train = m[m.split == "train"]
    assert {"return", "length", "episode_time_s", "train_time_s", "critic_loss", "actor_loss", "q_mean"} <= set(
        train.metric
    )
    assert set(m[m.split == "eval"].step) == {200, 400}
    assert len(m[(m.split == "test") & (m.metric == "return")]) == 2
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    assert cfg["hidden"] == [32, 32] and cfg["agent"] == "ce"


def test_load_predict_evaluate(train_tiny, tmp_path):
    run = train_tiny("td3", out=tmp_path / "r")
    loaded = qbins.load(tmp_path / "r")
    obs = np.zeros(3, dtype=np.float32)
    assert np.array_equal(loaded.predict(obs), run.predict(obs))
    assert -2.0 <= float(loaded.predict(obs)[0]) <= 2.0  # Pendulum's own bounds
    r1 = loaded.evaluate(episodes=2)
    assert r1.shape == (2,) and np.array_equal(r1, loaded.evaluate(episodes=2))


def test_load_errors(tmp_path):
    with pytest.raises(qbins.QbinsError, match="does not exist"):
        qbins.load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(qbins.QbinsError, match="neither checkpoint.pt nor resume.pt"):
        qbins.load(tmp_path / "empty")


@pytest.mark.slow
def test_ce_learns_pendulum():
    # 10k steps: ce reached -133 to -164 on seeds 1-5 in docs/studies/critic-ablation (a random policy: ~-1,200);
    # one seed catches an agent that stopped learning (test_critic_options' ce on ScaledPendulum is a second)
    run = qbins.train("ce", "Pendulum-v1", seed=1, steps=10_000, test_episodes=20, eval_every=0)
    assert run.summary["eval_return_mean"] >= -250, run.summary
