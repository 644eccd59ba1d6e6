"""The field's cheap ingredients (issue: the MuJoCo recipe): agents composed from any critic and
either actor, the entropy bonus in every critic's target, the reward scale into a fixed support,
observation normalisation, gamma from the horizon and several updates per env step."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import qbins
import tests.faulty_envs  # noqa: F401  (registers ScaledPendulum-v0: Pendulum's rewards x 100)
from qbins.agents import ACTORS, AGENTS, CRITICS, build_agent
from qbins.agents.sac import SACAgent
from qbins.buffer import Batch
from qbins.config import Config, parse_value, resolve
from qbins.critics import CategoricalCritic, GaussianCritic, ScalarCritic
from qbins.errors import QbinsError
from qbins.functional import categorical as cat
from qbins.normalise import ObsNormaliser, RewardScaler, RunningMeanVar, auto_gamma
from qbins.training import train_population
from tests.helpers import random_batch

SHORT = dict(steps=700, warmup_steps=300, batch_size=32, hidden=(32, 32), eval_every=0, test_episodes=2, q_episodes=1)
SHORT |= dict(threads=1, compile=False)


# --- composition ------------------------------------------------------------------------------------
def test_sac_ce_is_the_sac_actor_over_the_recommended_categorical_critic():
    cfg = resolve("sac_ce", "Pendulum-v1")
    agent = build_agent(cfg, 3, 1)
    assert isinstance(agent, SACAgent) and isinstance(agent.critic, CategoricalCritic)
    assert (cfg.target, cfg.n_critics, cfg.twin_reduce, cfg.critic_init, cfg.layer_norm) == (
        "hl_gauss",
        2,
        "min",
        "neutral",
        True,
    )
    assert cfg.policy_delay == 1 and cfg.target_noise == 0  # SAC: no delay, no target smoothing


@pytest.mark.parametrize("critic", sorted(CRITICS))
@pytest.mark.parametrize("actor", sorted(ACTORS))
def test_any_critic_composes_with_either_actor(critic, actor, monkeypatch):
    from qbins import registry

    monkeypatch.setitem(registry.AGENTS, "pair", registry.AgentSpec("pair", "test", {}, critic, actor))
    cfg = Config(agent="pair", n_critics=2, hidden=(8,), v_min=-10.0, v_max=10.0)
    agent = build_agent(cfg, 3, 1)
    assert isinstance(agent, ACTORS[actor])
    assert type(agent.critic).__name__.lower().startswith(critic)
    batch = random_batch(5)
    before = [p.detach().clone() for p in agent.critic.parameters()]
    metrics = agent.update(batch)
    assert all(torch.isfinite(v).all() for v in metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.critic.parameters()))


def test_scalar_critic_behind_each_actor_reduces_as_its_reference():
    td3 = build_agent(resolve("td3", "Pendulum-v1"), 3, 1)
    sac = build_agent(resolve("sac", "Pendulum-v1"), 3, 1)
    assert td3.critic.actor_reduce == "first" and sac.critic.actor_reduce == "min"


# --- the entropy bonus in each critic's target, by hand ---------------------------------------------
ATOMS = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])


def _fixed_categorical(target: str) -> CategoricalCritic:
    c = CategoricalCritic(1, 1, (4,), -2.0, 2.0, 5, target=target)
    with torch.no_grad():
        for layer in c.net.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        # the next distribution: all mass on atom 0 (z = 0) for every (s', a')
        c.net.layers[-1].bias.copy_(torch.tensor([-1e4, -1e4, 0.0, -1e4, -1e4]).view(1, 1, 5))
    return c


def test_c51_target_shifts_every_atom_by_the_bonus():
    c = _fixed_categorical("c51")
    s, a = torch.zeros(2, 1), torch.zeros(2, 1)
    # y = r + gamma (z + c): r = 0.5, gamma = 0.5, c = 1.0 -> 0.5 + 0.5 * 1.0 = 1.0 (lands on atom 3)
    #                        r = 0,   gamma = 0.5, c = -1.5 -> -0.75: 0.75 on atom 1 (-1), 0.25 on atom 2 (0)
    t = c.target(s, a, torch.tensor([0.5, 0.0]), torch.zeros(2), 0.5, next_bonus=torch.tensor([1.0, -1.5]))
    torch.testing.assert_close(t, torch.tensor([[0, 0, 0, 1.0, 0], [0, 0.75, 0.25, 0, 0]]), atol=1e-6, rtol=0)
    # without a bonus the same batch lands at 0.5 and 0
    t0 = c.target(s, a, torch.tensor([0.5, 0.0]), torch.zeros(2), 0.5)
    torch.testing.assert_close(t0, torch.tensor([[0, 0, 0.5, 0.5, 0], [0, 0, 1.0, 0, 0]]), atol=1e-6, rtol=0)
    # a terminal transition bootstraps neither the next value nor its bonus
    td = c.target(s[:1], a[:1], torch.tensor([0.5]), torch.ones(1), 0.5, next_bonus=torch.tensor([1.0]))
    torch.testing.assert_close(td, torch.tensor([[0, 0, 0.5, 0.5, 0]]), atol=1e-6, rtol=0)


def test_project_with_a_bonus_by_hand():
    probs = torch.tensor([[0.5, 0.0, 0.5, 0.0, 0.0]])  # mass at -2 and 0
    # r = 0, gamma = 1, c = 0.5: atoms -1.5 and 0.5 -> half each to (-2, -1) and (0, 1)
    out = cat.project(probs, torch.zeros(1), torch.zeros(1), 1.0, ATOMS, next_bonus=torch.tensor([0.5]))
    torch.testing.assert_close(out, torch.tensor([[0.25, 0.25, 0.25, 0.25, 0.0]]))
    assert out.sum().item() == pytest.approx(1.0)


@pytest.mark.parametrize("target", ["hl_gauss", "two_hot"])
def test_scalar_encoded_targets_add_the_bonus_to_the_scalar_target(target):
    c = _fixed_categorical(target)
    s, a = torch.zeros(1, 1), torch.zeros(1, 1)
    # E[Z'] = 0: y = r + gamma (0 + c) = 0.25 + 0.5 * 1.5 = 1.0
    t = c.target(s, a, torch.tensor([0.25]), torch.zeros(1), 0.5, next_bonus=torch.tensor([1.5]))
    y = torch.tensor([1.0])
    want = cat.two_hot(y, c.atoms) if target == "two_hot" else cat.hl_gauss(y, c.atoms, 0.75 * c.dz)
    torch.testing.assert_close(t, want)
    if target == "two_hot":  # (HL-Gauss's mean is pulled in by the support's edge on 5 atoms)
        assert (t * c.atoms).sum().item() == pytest.approx(1.0, abs=1e-6)


def test_scalar_and_gaussian_targets_add_the_bonus():
    s, a = torch.zeros(1, 1), torch.zeros(1, 1)
    q = ScalarCritic(1, 1, (4,), members=2)
    g = GaussianCritic(1, 1, (4,), members=1)
    for c in (q, g):
        with torch.no_grad():
            for layer in c.net.layers:
                layer.weight.zero_()
                layer.bias.zero_()
    with torch.no_grad():
        q.net.layers[-1].bias.copy_(torch.tensor([3.0, 2.0]).view(2, 1, 1))  # min_j Q'_j = 2
        g.net.layers[-1].bias[0].fill_(2.0)  # mu' = 2
    r, d = torch.tensor([1.0]), torch.zeros(1)
    # y = 1 + 0.5 (2 + 0.6) = 2.3
    assert q.target(s, a, r, d, 0.5, next_bonus=torch.tensor([0.6])).item() == pytest.approx(2.3)
    assert g.target(s, a, r, d, 0.5, next_bonus=torch.tensor([0.6]))[0].item() == pytest.approx(2.3)


def test_sac_over_a_categorical_critic_puts_the_entropy_term_in_its_target():
    cfg = resolve("sac_ce", "Pendulum-v1", dict(hidden=(8,), v_min=-10.0, v_max=10.0, support="fixed"))
    torch.manual_seed(0)
    agent = build_agent(cfg, 3, 1)
    g = torch.Generator().manual_seed(1)
    batch = Batch(
        torch.randn(4, 3, generator=g),
        torch.zeros(4, 1),
        torch.randn(4, generator=g),
        torch.randn(4, 3, generator=g),
        torch.zeros(4),
        torch.full((4,), -math.inf),
    )
    eps = torch.randn(4, 1, generator=g)
    alpha = torch.tensor(0.7)
    got = agent._target(batch, alpha, eps)
    next_act, log_prob = agent.actor.sample(batch.next_obs, eps)
    next_probs = agent.critic_target.probs(batch.next_obs, next_act)
    y = batch.reward + cfg.gamma * ((next_probs * agent.critic.atoms).sum(-1) - 0.7 * log_prob)
    torch.testing.assert_close(got, cat.hl_gauss(y, agent.critic.atoms, 0.75 * agent.critic.dz))


# --- running statistics -----------------------------------------------------------------------------
def test_running_mean_var_matches_numpy():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=(500, 4))
    rm = RunningMeanVar((4,))
    for row in x:
        rm.update(row)
    np.testing.assert_allclose(rm.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(rm.var, x.var(0), rtol=1e-10)
    assert rm.mean.dtype == np.float64


def test_reward_scale_follows_simbav2s_rule_by_hand():
    s = RewardScaler(gamma=0.5, g_max=5.0)
    assert s.scale == 1.0  # nothing seen yet
    for r, end in [(2.0, False), (2.0, False), (10.0, True), (1.0, False)]:
        s.update(r, end)
    g = np.array([2.0, 3.0, 11.5, 1.0])  # G <- 0.5 G + r, restarted after the episode end
    assert s.g_abs_max == 11.5 and s.g == 1.0
    assert s.scale == pytest.approx(max(math.sqrt(g.var() + 1e-8), 11.5 / 5.0))
    big = RewardScaler(gamma=0.5, g_max=1.0)
    for r in (100.0, 100.0):
        big.update(r, False)
    assert big.scale == pytest.approx(150.0)  # max |G| / G_max (150 / 1) beats std(G) (25)


def test_statistics_state_round_trips():
    s, o = RewardScaler(0.9, 5.0), ObsNormaliser(2)
    for i in range(7):
        s.update(float(i), i == 3)
        o.update([i, -2.0 * i])
    s2, o2 = RewardScaler(0.9, 5.0), ObsNormaliser(2)
    s2.load_state_dict(s.state_dict())
    o2.load_state_dict(o.state_dict())
    assert s2.scale == s.scale and s2.g == s.g
    np.testing.assert_array_equal(o2.mean_std()[1], o.mean_std()[1])


# --- gamma=auto -------------------------------------------------------------------------------------
def test_auto_gamma_values():
    assert auto_gamma(1000) == pytest.approx(0.995)
    assert auto_gamma(200) == pytest.approx(0.975)
    assert auto_gamma(50) == pytest.approx(0.95)  # clipped: (10 - 1) / 10 = 0.9
    assert auto_gamma(1_000_000) == pytest.approx(0.995)
    assert resolve("sac", "Pendulum-v1", {"gamma": "auto"}).gamma == pytest.approx(0.975)
    assert resolve("sac_ce", "Hopper-v4", {"gamma": parse_value("gamma", "auto")}).gamma == pytest.approx(0.995)


def test_auto_gamma_without_a_time_limit_names_the_task():
    with pytest.raises(QbinsError, match="gamma=auto is invalid for Unlimited.*no time limit"):
        auto_gamma(None, "Unlimited-v0")


# --- bad values of each new key: one line naming what is allowed ------------------------------------
@pytest.mark.parametrize(
    "agent, sets, match",
    [
        ("sac_ce", {"support": "scale"}, "support='scale' is invalid: allowed fixed, auto, scaled"),
        ("sac", {"reward_scale": "on"}, "reward_scale='on' is invalid: allowed none, auto"),
        ("sac", {"obs_norm": "yes"}, "obs_norm='yes' is invalid: expected true or false"),
        ("sac", {"updates_per_step": 0}, "updates_per_step=0 is invalid: must be a positive integer"),
        ("sac_ce", {"support": "scaled", "reward_g_max": 0.0}, "reward_g_max=0.0 is invalid: must be > 0"),
        ("sac", {"gamma": "often"}, "gamma='often' is invalid: expected a number"),
        ("sac", {"support": "scaled"}, "support=scaled is invalid for sac.*reward_scale=auto"),
        ("ce_plus", {"reward_scale": "auto"}, "reward_scale=auto is invalid for ce_plus.*support=scaled"),
    ],
)
def test_bad_values_of_the_new_keys(agent, sets, match):
    with pytest.raises(QbinsError, match=match) as e:
        resolve(agent, "Pendulum-v1", sets)
    assert "\n" not in str(e.value)


def test_cli_parses_the_new_keys():
    assert parse_value("gamma", "auto") == "auto" and parse_value("gamma", "0.9") == 0.9
    assert parse_value("obs_norm", "true") is True and parse_value("updates_per_step", "2") == 2
    with pytest.raises(QbinsError, match="updates_per_step='x' is invalid: expected an integer"):
        parse_value("updates_per_step", "x")
    with pytest.raises(QbinsError, match="gamma='auto' is set from a task's time limit"):
        Config(gamma="auto")


def test_scaled_support_defaults_to_101_atoms_on_plus_minus_g_max():
    cfg = resolve("sac_ce", "HalfCheetah-v4", {"support": "scaled"})
    assert (cfg.v_min, cfg.v_max, cfg.num_atoms) == (-5.0, 5.0, 101)
    cfg = resolve("ce", "Pendulum-v1", {"support": "scaled", "reward_g_max": 10.0, "num_atoms": 51})
    assert (cfg.v_min, cfg.v_max, cfg.num_atoms) == (-10.0, 10.0, 51)  # the preset's [-1000, 0] is replaced


# --- the networks see scaled values; qbins reports task units ---------------------------------------
def _trained(env, **sets):
    [(summary, agent)] = train_population([resolve("sac_ce", env, {**SHORT, **sets})], progress=False)
    assert isinstance(summary, dict), summary
    return summary, agent


def test_scaled_support_learns_the_same_on_rewards_times_100():
    sets = dict(support="scaled", steps=400, warmup_steps=300)
    s1, a1 = _trained("Pendulum-v1", **sets)
    s100, a100 = _trained("tests.faulty_envs:ScaledPendulum-v0", **sets)
    # the scale is 100 times larger; what the networks see and output is the same up to float rounding
    assert a100.value_scale.item() == pytest.approx(100 * a1.value_scale.item(), rel=1e-6)
    for (n, p1), p100 in zip(a1.named_parameters(), a100.parameters()):
        torch.testing.assert_close(p1, p100, rtol=1e-4, atol=1e-4, msg=n)
    # ... and every reported Q number is in each task's own units
    assert s100["q_mae"] == pytest.approx(100 * s1["q_mae"], rel=1e-3)
    obs = torch.randn(8, 3)
    q1, q100 = a1.policy_q(obs)[0], a100.policy_q(obs)[0]
    torch.testing.assert_close(q100, 100 * q1, rtol=1e-3, atol=1e-2)


def _raw_batch() -> Batch:
    """One transition as the buffer stores it: obs (2, 1), reward 6, next obs (1, 1), return-to-go -3."""
    return Batch(
        torch.tensor([[2.0, 1.0]]),
        torch.zeros(1, 1),
        torch.tensor([6.0]),
        torch.tensor([[1.0, 1.0]]),
        torch.zeros(1),
        torch.tensor([-3.0]),
    )


def test_scaled_batch_is_divided_by_the_scale_of_the_moment():
    cfg = resolve("sac", "Pendulum-v1", {"reward_scale": "auto", "obs_norm": True, "hidden": (8,)})
    agent = build_agent(cfg, 2, 1)
    for r, o in [(4.0, [1.0, 0.0]), (-2.0, [3.0, 2.0])]:
        agent.observe(o)
        agent.observe_reward(r, False)
    batch = _raw_batch()
    out = agent.prepare(batch)
    scale = agent.reward_scaler.scale
    assert out.reward.item() == pytest.approx(6.0 / scale) and out.return_to_go.item() == pytest.approx(-3.0 / scale)
    mean, std = np.array([2.0, 1.0]), np.sqrt(np.array([1.0, 1.0]) + 1e-8)
    np.testing.assert_allclose(out.obs.numpy(), ((np.array([[2.0, 1.0]]) - mean) / std), rtol=1e-6)
    np.testing.assert_allclose(out.next_obs.numpy(), ((np.array([[1.0, 1.0]]) - mean) / std), rtol=1e-6)
    metrics = agent.task_units(
        {"q_mean": torch.tensor(2.0), "target_q_mean": torch.tensor(-1.0), "critic_loss": torch.tensor(2.0)}
    )
    assert metrics["q_mean"].item() == pytest.approx(2.0 * scale) and metrics["critic_loss"].item() == 2.0
    assert metrics["target_q_mean"].item() == pytest.approx(-1.0 * scale)


@pytest.mark.parametrize("name, sets", [("sac", {}), ("sac_ce", {"support": "fixed"}), ("td3", {})])
def test_without_the_ingredients_an_agent_keeps_no_statistics_and_prepares_nothing(name, sets):
    agent = build_agent(resolve(name, "Pendulum-v1", {"hidden": (8,), **sets}), 2, 1)
    for r, o in [(40.0, [10.0, 0.0]), (-20.0, [30.0, 20.0])]:
        agent.observe(o)
        agent.observe_reward(r, False)
    assert agent.obs_normaliser is None and agent.reward_scaler is None
    assert not {"obs_mean", "obs_std", "value_scale"} & set(agent.state_dict())  # older checkpoints load as before
    batch = _raw_batch()
    out = agent.prepare(batch)
    assert all(a is b if a is None else torch.equal(a, b) for a, b in zip(out, batch))
    metrics = {"q_mean": torch.tensor(2.0), "target_q_mean": torch.tensor(-1.0)}
    assert agent.task_units(metrics) == metrics


def test_obs_norm_is_applied_when_acting():
    cfg = resolve("sac_ce", "Pendulum-v1", {"obs_norm": True, "hidden": (8,), "support": "fixed"})
    agent = build_agent(cfg, 3, 1)
    for o in ([1.0, 2.0, 3.0], [3.0, 6.0, 9.0]):
        agent.observe(o)
    x = np.array([5.0, -1.0, 2.0], dtype=np.float32)
    want = agent.actor(torch.as_tensor((x - np.array([2.0, 4.0, 6.0])) / np.sqrt([1.0, 4.0, 9.0]), dtype=torch.float32))
    np.testing.assert_allclose(agent.act(x), want.detach().numpy(), rtol=1e-5)


def test_obs_norm_survives_save_load_predict(tmp_path):
    run = qbins.train("sac_ce", "Pendulum-v1", out=tmp_path / "r", obs_norm=True, support="scaled", **SHORT)
    loaded = qbins.load(tmp_path / "r")
    mean = run.agent.obs_mean.clone()
    assert not torch.equal(mean, torch.zeros(3)) and torch.equal(loaded.agent.obs_mean, mean)
    assert loaded.agent.reward_scaler.scale == run.agent.reward_scaler.scale
    obs = np.array([0.3, -0.8, 1.5], dtype=np.float32)
    np.testing.assert_array_equal(loaded.predict(obs), run.predict(obs))
    np.testing.assert_array_equal(loaded.evaluate(episodes=2, seed=5), run.evaluate(episodes=2, seed=5))


def test_one_scaler_per_population_seed(tmp_path):
    """Seed 1's statistics are the same whichever seed shares its population."""
    sets = {**SHORT, "obs_norm": True, "support": "scaled"}
    stats = []
    for other in (2, 3):
        cfgs = [resolve("sac_ce", "Pendulum-v1", {**sets, "seed": s}) for s in (1, other)]
        (r1, a1), (_, a_other) = train_population(cfgs, progress=False)
        assert isinstance(r1, dict), r1
        assert a1.reward_scaler is not a_other.reward_scaler
        assert a1.reward_scaler.scale != a_other.reward_scaler.scale  # each seed its own
        stats.append((a1.reward_scaler.state_dict(), a1.obs_normaliser.state_dict(), a1.value_scale.clone()))
    (ra, oa, va), (rb, ob, vb) = stats
    assert ra["g_abs_max"] == rb["g_abs_max"] and torch.equal(ra["stats"]["m2"], rb["stats"]["m2"])
    assert torch.equal(oa["mean"], ob["mean"]) and torch.equal(oa["m2"], ob["m2"]) and torch.equal(va, vb)


def test_updates_per_step_makes_that_many_updates():
    s1, a1 = _trained("Pendulum-v1", updates_per_step=1, steps=400)
    s2, a2 = _trained("Pendulum-v1", updates_per_step=2, steps=400)
    learn = 400 - 300
    assert a1.n_updates == learn and a2.n_updates == 2 * learn


def test_updates_per_step_in_a_population():
    cfgs = [resolve("sac", "Pendulum-v1", {**SHORT, "steps": 400, "updates_per_step": 3, "seed": s}) for s in (1, 2)]
    for summary, agent in train_population(cfgs, progress=False):
        assert isinstance(summary, dict), summary
        assert agent.n_updates == 3 * 100


def test_every_registered_agent_resolves_with_every_ingredient():
    for name, spec in AGENTS.items():
        sets = {"obs_norm": True, "gamma": "auto", "updates_per_step": 2}
        sets |= {"support": "scaled"} if spec.critic == "categorical" else {"reward_scale": "auto"}
        cfg = resolve(name, "Hopper-v4", sets)
        assert cfg.gamma == pytest.approx(0.995) and cfg.obs_norm


@pytest.mark.slow
def test_sac_ce_with_the_ingredients_learns_pendulum():
    # the recipe's categorical agent with every ingredient at one update per step
    run = qbins.train(
        "sac_ce",
        "Pendulum-v1",
        seed=1,
        steps=10_000,
        support="scaled",
        obs_norm=True,
        gamma="auto",
        test_episodes=20,
        eval_every=0,
    )
    assert run.summary["eval_return_mean"] >= -250, run.summary


def test_scaled_rewards_start_sacs_temperature_at_a_hundredth():
    # rewards of a few hundredths a step: a temperature of 1 drowns them (SimbaV2 starts at 0.01)
    assert resolve("sac_ce", "Hopper-v4", {"support": "scaled"}).init_alpha == 0.01
    assert resolve("sac", "Hopper-v4", {"reward_scale": "auto"}).init_alpha == 0.01
    assert resolve("sac_ce", "Hopper-v4", {"support": "scaled", "init_alpha": 1.0}).init_alpha == 1.0  # the user's
    assert resolve("sac_ce", "Hopper-v4").init_alpha == 1.0 and resolve("sac", "Hopper-v4").init_alpha == 1.0


@pytest.mark.slow
@pytest.mark.parametrize(
    "ingredient", [dict(crossq=True), dict(n_step=3), dict(tau=0.01, policy_delay=2, lr_end_scale=0.5)], ids=str
)
def test_the_recipe_with_each_cheap_ingredient_learns_pendulum(ingredient):
    # the ingredients of the best one-update-per-step agents (docs/mujoco.md), each on the recipe; 2x64
    # networks keep it to about a minute (seed 1: -132.9 crossq, -133.7 n_step=3, -139.9 FlashSAC's schedule)
    sets = dict(support="scaled", obs_norm=True, gamma="auto", test_episodes=20, eval_every=0, hidden=(64, 64))
    sets.update(ingredient)
    run = qbins.train("sac_ce", "Pendulum-v1", seed=1, steps=10_000, **sets)
    assert run.summary["eval_return_mean"] >= -250, run.summary
