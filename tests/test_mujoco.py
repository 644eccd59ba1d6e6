"""MuJoCo tasks: presets for every id, a missing MuJoCo named in one line, every agent trains on
every task (a few hundred steps, tiny networks), the automatic support on tasks without a hand-set one."""

from __future__ import annotations

import warnings

import pytest

import qbins
from qbins.agents import AGENTS
from qbins.config import MUJOCO_IDS, PRESETS
from qbins.errors import QbinsError

pytest.importorskip("mujoco")

TASKS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Ant-v4")
TINY = dict(
    steps=300, warmup_steps=100, hidden=(32, 32), batch_size=32, eval_every=0, test_episodes=0, q_episodes=0,
    threads=1, compile=False, buffer_size=1_000,
)  # fmt: skip


@pytest.mark.parametrize("env", MUJOCO_IDS)
def test_presets_resolve_for_every_mujoco_id(env):
    for agent in AGENTS:
        cfg = qbins.make_config(agent, env)
        own = AGENTS[agent].defaults  # an agent's own settings beat the preset (ctd4_authors' lrs, the recipe's)
        gamma = 0.995 if own.get("gamma") == "auto" else 0.99  # auto: the 1,000-step time limit's
        assert (cfg.steps, cfg.warmup_steps, cfg.batch_size, cfg.gamma, cfg.tau) == (
            1_000_000,
            5_000,
            256,
            gamma,
            0.005,
        )
        assert (cfg.actor_lr, cfg.critic_lr) == (own.get("actor_lr", 3e-4), own.get("critic_lr", 3e-4))
        categorical = AGENTS[agent].critic == "categorical"
        support = (own["support"], 0.0) if "support" in own else (("auto", 4.0) if categorical else ("fixed", 0.0))
        assert (cfg.support, cfg.support_reach) == support
    assert "v_min" not in PRESETS[env]  # no hand-set support


def test_precedence_user_over_agent_over_preset_over_defaults():
    cfg = qbins.make_config("ctd4_authors", "HalfCheetah-v4")
    assert (cfg.actor_lr, cfg.critic_lr) == (1e-4, 1e-3)  # the agent's own, over the preset's 3e-4
    assert cfg.steps == 1_000_000 and cfg.warmup_steps == 5_000  # the preset's, over qbins's defaults
    assert qbins.make_config("ctd4_authors", "HalfCheetah-v4", critic_lr=5e-4).critic_lr == 5e-4  # the user's
    assert qbins.make_config("ce", "Pendulum-v1").gamma == 0.99  # qbins's default where no layer sets it


@pytest.mark.parametrize("agent", list(AGENTS))
@pytest.mark.parametrize("env", TASKS)
def test_every_agent_trains_on_every_mujoco_task(agent, env):
    run = qbins.train(agent, env, progress=False, **TINY)
    assert run.summary["total_steps"] == 300 and run.summary["update_steps"] == 200
    if AGENTS[agent].critic == "categorical":  # the support was set from the warm-up, in the task's units
        lo, hi = (float(v) for v in run.agent.critic.atoms[[0, -1]])
        if run.config.support == "scaled":  # fixed in scaled units
            assert (lo, hi) == (-5.0, 5.0)
        else:
            assert lo < 0 < hi and hi - lo > 10


def test_without_mujoco_a_mujoco_id_is_one_line(monkeypatch):
    import gymnasium as gym

    from qbins import envs

    def missing(*a, **k):
        raise gym.error.DependencyNotInstalled("No module named 'mujoco'")

    monkeypatch.setattr(envs.gym, "make", missing)
    with pytest.raises(QbinsError, match=r'MuJoCo is not installed: pip install -e "\.\[mujoco\]"'):
        envs.make_env("Hopper-v4")


def test_making_a_v4_task_is_quiet_and_other_mujoco_warnings_still_print(capfd):
    import mujoco

    from qbins import envs

    with warnings.catch_warnings():
        warnings.simplefilter(
            "error"
        )  # the CLI shows DeprecationWarnings: Gymnasium's "v4 is out of date" must not come
        envs.make_env("HalfCheetah-v4", seed=0).close()
    assert "settotalmass" not in capfd.readouterr().err  # Gymnasium's own model file, filtered
    mujoco.get_mju_user_warning()("nan in qpos")  # any other MuJoCo warning is printed as MuJoCo prints it
    assert "WARNING: nan in qpos" in capfd.readouterr().err
