"""The classification critic's options: targets, losses, twin critics, neutral start, LayerNorm, auto support."""

import numpy as np
import pytest
import torch

import qbins
from qbins.agents import AGENTS
from qbins.critics import CategoricalCritic
from qbins.envs import PAPER_TASKS
from qbins.functional.categorical import auto_support, project

SMOKE = dict(
    steps=300,
    warmup_steps=100,
    batch_size=32,
    hidden=(32, 32),
    eval_every=0,
    test_episodes=1,
    q_episodes=1,
    buffer_size=1000,
)
OPTIONS = {
    "hl_gauss": dict(target="hl_gauss"),
    "two_hot": dict(target="two_hot"),
    "hellinger": dict(loss="hellinger"),
    "wasserstein": dict(loss="wasserstein"),
    "twin_min": dict(n_critics=2, twin_reduce="min", target_noise=0.2, policy_delay=2),
    "twin_mean": dict(n_critics=2, twin_reduce="mean"),
    "neutral": dict(critic_init="neutral"),
    "layer_norm": dict(layer_norm=True),
    "auto_support": dict(support="auto"),
}


@pytest.mark.parametrize("option", list(OPTIONS))
@pytest.mark.parametrize("env", PAPER_TASKS)
def test_every_option_trains_on_every_paper_task(env, option):
    run = qbins.train("ce", env, lower_bound="vmin", **SMOKE, **OPTIONS[option])
    s = run.summary
    assert s["update_steps"] > 0 and np.isfinite(s["eval_return_mean"]) and np.isfinite(s["q_mae"])


@pytest.mark.parametrize("agent", ["hlgauss", "ce_plus"])
def test_new_agents_are_registered_and_train(agent):
    assert agent in AGENTS
    run = qbins.train(agent, "Pendulum-v1", lower_bound="episodic", **SMOKE)
    assert np.isfinite(run.summary["eval_return_mean"])


def _critic(members=2, reduce="min"):
    torch.manual_seed(0)
    return CategoricalCritic(3, 1, (8,), 0.0, 4.0, 5, members=members, twin_reduce=reduce)


def test_twin_min_takes_the_smaller_mean_critics_target_per_sample(monkeypatch):
    c = _critic()
    p0 = torch.tensor([[0.0, 0, 0, 0.5, 0.5], [0.5, 0.5, 0, 0, 0]])  # member 0: high mean, then low mean
    p1 = torch.tensor([[0.2, 0.2, 0.2, 0.2, 0.2], [0.2, 0.2, 0.2, 0.2, 0.2]])  # member 1: mean 2 on both
    logits = torch.log(torch.stack([p0, p1]).clamp_min(1e-12))  # (E, B, K)
    monkeypatch.setattr(c, "out", lambda obs, act, stats=None: logits)  # the network's output
    obs, act = torch.zeros(2, 3), torch.zeros(2, 1)
    r, d = torch.zeros(2), torch.zeros(2)
    target = c.target(obs, act, r, d, 1.0)  # r = 0, gamma = 1: projection is the identity
    expected = torch.stack([p1[0], p0[1]])  # sample 0: member 1 (mean 2 < 3.5); sample 1: member 0 (0.5 < 2)
    torch.testing.assert_close(target, project(expected, r, d, 1.0, c.atoms), atol=1e-6, rtol=0)
    torch.testing.assert_close(c.q_value(obs, act), torch.tensor([2.0, 0.5]), atol=1e-5, rtol=0)
    mean = _critic(reduce="mean")
    monkeypatch.setattr(mean, "out", lambda obs, act, stats=None: logits)
    torch.testing.assert_close(mean.target(obs, act, r, d, 1.0), (p0 + p1) / 2, atol=1e-6, rtol=0)


@pytest.mark.parametrize("v_min,v_max,value", [(-1000, 0, None), (-500, 500, None), (-100, 400, None), (-100, 400, 50)])
def test_neutral_start_is_within_one_bin_of_its_centre(v_min, v_max, value):
    torch.manual_seed(0)
    c = CategoricalCritic(8, 2, (64, 64), v_min, v_max, 51)
    c.init_neutral(value)
    q = c.q_value(torch.randn(256, 8) * 3, torch.rand(256, 2) * 2 - 1)
    centre = float(np.clip(0.0 if value is None else value, v_min, v_max))
    dz = (v_max - v_min) / 50
    assert (q - centre).abs().max() <= dz, (q.min(), q.max())


def test_default_start_is_near_the_middle_of_the_support():
    torch.manual_seed(0)
    c = CategoricalCritic(3, 1, (64, 64), -1000, 0, 51)
    q = c.q_value(torch.randn(256, 3), torch.rand(256, 1))
    assert (q + 500).abs().max() < 50  # the bias issue 10 fixes: Pendulum's Q starts at -500


def test_layer_norm_adds_its_parameters():
    plain = qbins.train("ce", "Pendulum-v1", **{**SMOKE, "steps": 150, "warmup_steps": 100, "test_episodes": 0})
    ln = qbins.train(
        "ce", "Pendulum-v1", layer_norm=True, **{**SMOKE, "steps": 150, "warmup_steps": 100, "test_episodes": 0}
    )
    assert ln.summary["params_critic"] == plain.summary["params_critic"] + 2 * (32 + 32)
    assert ln.summary["params_actor"] == plain.summary["params_actor"] + 2 * (32 + 32)


def test_auto_support_rule_by_hand():
    # two episodes: rewards [-1, -1] (ended at index 1) and [2] (unfinished), gamma 0.5
    lo, hi = auto_support([-1.0, -1.0, 2.0], [1], 0.5)
    # G = [-1.5, -1, 2]: lo = -1.5, hi = 2, span 3.5 -> [-5, 5.5]
    assert (lo, hi) == pytest.approx((-5.0, 5.5))
    lo, hi = auto_support([-3.0, -3.0], [], 1.0)  # all negative: the support still holds 0
    assert (lo, hi) == pytest.approx((-12.0, 6.0))


@pytest.mark.parametrize(
    "rewards, ends, gamma, reach, want",
    [
        # episodes [1, 2] and [3, 4]: G = [1 + 2/2, 2, 3 + 4/2, 4] = [2, 2, 5, 4]; lo = 0 (all G > 0), span 5
        ([1.0, 2.0, 3.0, 4.0], [1], 0.5, 0.0, (-5.0, 10.0)),
        # an episode ending at index 0: G = [4, 2 + 2/2, 2] (not 4 + 3/2); hi 4
        ([4.0, 2.0, 2.0], [0], 0.5, 0.0, (-4.0, 8.0)),
        # an end at the last index changes nothing (the unfinished episode ends there anyway)
        ([4.0, 2.0, 2.0], [0, 2], 0.5, 0.0, (-4.0, 8.0)),
        # reach 1: w = max(5, 1 * max|r| 4 * 1 / (1 - 0.5)) = 8
        ([1.0, 2.0, 3.0, 4.0], [1], 0.5, 1.0, (-8.0, 13.0)),
        # reach 0.5: w = max(5, 0.5 * 4 * 2) = 5 -> the range term
        ([1.0, 2.0, 3.0, 4.0], [1], 0.5, 0.5, (-5.0, 10.0)),
        # reach 0.75: w = 0.75 * 4 * 2 = 6
        ([1.0, 2.0, 3.0, 4.0], [1], 0.5, 0.75, (-6.0, 11.0)),
        # gamma 1: the horizon is the warm-up's length (4): G = [10, 9, 7, 4], w = max(10, 1 * 4 * 4) = 16
        ([1.0, 2.0, 3.0, 4.0], [], 1.0, 1.0, (-16.0, 26.0)),
        # one transition
        ([3.0], [], 0.5, 0.0, (-3.0, 6.0)),
        # G = [-1 + 4/2, 4] = [1, 4]: the last step of an episode has the largest return
        ([-1.0, 4.0], [], 0.5, 0.0, (-4.0, 8.0)),
        # all rewards zero: the span's floor 1e-3
        ([0.0, 0.0], [], 0.9, 0.0, (-1e-3, 1e-3)),
    ],
)
def test_auto_support_pieces_by_hand(rewards, ends, gamma, reach, want):
    assert auto_support(rewards, ends, gamma, reach) == pytest.approx(want, abs=1e-9)


def test_auto_support_needs_a_transition():
    with pytest.raises(ValueError, match="^the automatic support needs at least one warm-up transition$"):
        auto_support([], [], 0.99)


def test_auto_support_moves_online_and_target_atoms_and_keeps_task_units():
    run = qbins.train("ce", "Pendulum-v1", support="auto", **SMOKE)
    a = run.agent
    assert torch.equal(a.critic.atoms, a.critic_target.atoms)
    assert a.critic.atoms[0] < -200 and a.critic.atoms[-1] > 0  # Pendulum's random returns are hundreds below 0


def test_bf16_autocast_keeps_expectation_and_projection_in_float32():
    c = _critic(members=1)
    obs, act = torch.randn(4, 3), torch.rand(4, 1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q = c.q_value(obs, act)
        t = c.target(obs, act, torch.ones(4), torch.zeros(4), 0.99)
    assert q.dtype == torch.float32 and t.dtype == torch.float32
    torch.testing.assert_close(t.sum(-1), torch.ones(4), atol=1e-6, rtol=0)


@pytest.mark.slow
def test_auto_support_learns_rewards_scaled_by_100():
    run = qbins.train(
        "ce",
        "tests.faulty_envs:ScaledPendulum-v0",
        seed=1,
        steps=20_000,
        support="auto",
        test_episodes=20,
        eval_every=0,
    )
    assert run.summary["eval_return_mean"] >= -250 * 100, run.summary
