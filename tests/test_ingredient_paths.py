"""The paths of the cheap ingredients that a count alone cannot check: each test here fails for a
mutant that the rest of the suite lets through (docs/testing.md, "Mutation testing")."""

import numpy as np
import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.buffer import ReplayBuffer
from qbins.normalise import RewardScaler
from qbins.training.episodes import Episode, updates

SMALL = dict(hidden=(16, 16), batch_size=8, warmup_steps=50, threads=1, compile=False)


class _Recorder:
    """Stands for an agent: records the observations of every batch it is updated on."""

    def __init__(self):
        self.batches = []

    def update(self, batch):
        self.batches.append(batch.obs.clone())
        return {}


def _filled_buffer(n=200, obs_dim=3):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(n, obs_dim, 1, 0.99, "cpu")
    for i in range(n):
        buf.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, size=1), float(i), rng.normal(size=obs_dim), False)
    return buf


def test_each_of_the_updates_of_one_step_gets_its_own_batch():
    cfg = qbins.make_config("sac", "Pendulum-v1", updates_per_step=3, **SMALL)
    agent, buf = _Recorder(), _filled_buffer()
    updates(cfg, agent, buf, torch.Generator().manual_seed(0), step=100, episode=Episode(0.0))
    assert len(agent.batches) == 3
    assert not any(torch.equal(a, b) for i, a in enumerate(agent.batches) for b in agent.batches[i + 1 :])


def test_a_population_draws_a_batch_per_update(monkeypatch):
    """Two seeds at 2 updates per step: every update of every seed samples afresh."""
    calls = []
    original = ReplayBuffer.sample

    def sample(self, *a, **k):
        calls.append(id(self))
        return original(self, *a, **k)

    monkeypatch.setattr(ReplayBuffer, "sample", sample)
    sets = dict(SMALL, steps=60, eval_every=0, test_episodes=0, q_episodes=0, updates_per_step=2)
    qbins.train_population("sac", "Pendulum-v1", seeds=(1, 2), progress=False, **sets)
    assert len(calls) == 2 * 2 * (60 - 50)  # seeds x updates x learning steps
    assert len(set(calls)) == 2


def test_the_observation_normaliser_sees_training_observations_only():
    """Periodic evaluations, the final test and the Q-accuracy episodes never feed it: after a run its
    count is the number of observations acted on in training, one per env step."""
    sets = dict(SMALL, steps=300, eval_every=100, eval_episodes=2, test_episodes=2, q_episodes=1, obs_norm=True)
    run = qbins.train("sac", "Pendulum-v1", progress=False, **sets)
    assert run.agent.obs_normaliser.stats.count == 300


def test_policy_q_normalises_observations_as_the_networks_see_them():
    torch.manual_seed(0)
    agent = build_agent(qbins.make_config("sac_ce", "Pendulum-v1", obs_norm=True, support="scaled", **SMALL), 3, 1)
    for x in np.random.default_rng(1).normal(5.0, 2.0, size=(500, 3)):
        agent.observe(x)
    mean, std = agent.obs_normaliser.mean_std()
    obs = torch.randn(16, 3) * 2 + 5
    x = (obs - torch.as_tensor(mean, dtype=torch.float32)) / torch.as_tensor(std, dtype=torch.float32)
    with torch.no_grad():
        want = agent.critic.q_value(x, agent.actor(x)) * agent.value_scale
        raw = agent.critic.q_value(obs, agent.actor(obs)) * agent.value_scale
    q, _ = agent.policy_q(obs)
    assert torch.allclose(q, want, atol=1e-6) and not torch.allclose(q, raw, atol=1e-6)


def test_the_reward_scale_discounts_with_the_runs_gamma():
    cfg = qbins.make_config("sac_ce", "Hopper-v4", support="scaled", gamma="auto", hidden=(8,))
    agent = build_agent(cfg, 11, 3)
    assert cfg.gamma == pytest.approx(0.995) and agent.reward_scaler.gamma == cfg.gamma
    scaler = RewardScaler(0.5, 5.0)
    for r in (1.0, 1.0, 1.0):
        scaler.update(r, False)
    assert scaler.g == pytest.approx(1.75)  # 1, 1 + 0.5, 1 + 0.75
    g = np.array([1.0, 1.5, 1.75])
    assert scaler.scale == pytest.approx(max(g.std(), 1.75 / 5.0), rel=1e-6)


def test_sac_target_entropy_scale():
    def target(**sets):
        return build_agent(qbins.make_config("sac", "Hopper-v4", hidden=(8,), **sets), 11, 3).target_entropy

    assert target() == -3.0 and target(target_entropy_scale=0.5) == -1.5  # -|A|, -|A| / 2 (SimbaV2)
    assert target(target_entropy=-2.0, target_entropy_scale=0.5) == -2.0  # an explicit target wins


@pytest.mark.parametrize("compile", [False, True])
def test_sac_policy_delay_steps_actor_and_temperature_every_nth_update(compile):
    """At policy_delay=2 the first update moves the critic and its target only; the second moves the
    actor and the temperature too. Eager and compiled take the same steps."""
    from tests.test_agents import batch

    torch.manual_seed(0)
    a = build_agent(qbins.make_config("sac", "Pendulum-v1", hidden=(16,), policy_delay=2, compile=False), 3, 1)
    if compile:
        a.enable_compile(compile=False)  # the pure update, as compiled (uncompiled: the same maths, fast)
    snap = lambda m: [p.detach().clone() for p in m.parameters()]  # noqa: E731
    actor, critic, target, alpha = snap(a.actor), snap(a.critic), snap(a.critic_target), a.log_alpha.item()
    m1 = a.update(batch(seed=0))
    assert all(torch.equal(x, y) for x, y in zip(actor, snap(a.actor))) and a.log_alpha.item() == alpha
    assert not all(torch.equal(x, y) for x, y in zip(critic, snap(a.critic)))
    assert not all(torch.equal(x, y) for x, y in zip(target, snap(a.critic_target)))
    assert "actor_loss" not in m1 and "critic_loss" in m1
    m2 = a.update(batch(seed=1))
    assert not all(torch.equal(x, y) for x, y in zip(actor, snap(a.actor))) and a.log_alpha.item() != alpha
    assert "actor_loss" in m2 and "entropy" in m2


def test_sac_policy_delay_of_one_is_the_plain_update():
    """policy_delay=1 (SAC's default) steps everything at every update, eager and pure alike."""
    from tests.test_compiled import assert_same, pair, run

    eager, fn = pair("sac", compile=False)
    assert_same(eager, fn, run(eager), run(fn), atol=1e-6)
    delayed_eager, delayed_fn = pair("sac", compile=False, policy_delay=2)
    assert_same(delayed_eager, delayed_fn, run(delayed_eager), run(delayed_fn), atol=1e-6)


def test_each_actor_maximises_its_own_reduction_of_the_scalar_twins():
    """Behind SAC's actor the smaller of the twin Q-values, behind a TD3-style actor Q_1."""
    obs, act = torch.randn(5, 3), torch.rand(5, 1) * 2 - 1
    for agent, reduce in (("sac", "min"), ("td3", "first")):
        a = build_agent(qbins.make_config(agent, "Pendulum-v1", hidden=(8,)), 3, 1)
        q = a.critic(obs, act)  # (2, B)
        want = q.min(0).values if reduce == "min" else q[0]
        assert a.critic.actor_reduce == reduce and torch.equal(a.critic.q_value(obs, act), want)
