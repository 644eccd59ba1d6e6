"""Each piece of the agents' updates on a hand-computed batch, through the agents' own code paths, so
that deleting or altering the piece fails a test: the lower bounds (vmin, episodic), SAC's entropy
term, TD3's target smoothing (noise scale, clip, action clamp), terminal handling, the twin min,
Polyak averaging, the policy delay and the actor's objective. (The categorical targets' entropy
bonus and projection are in test_recipe.py and test_categorical.py.)"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from qbins.agents import build_agent
from qbins.buffer import Batch
from qbins.config import resolve
from qbins.functional.polyak import polyak_update
from tests.helpers import random_batch


def _q_equals_action(critic, members=2, offsets=(0.0, 0.0)) -> None:
    """Make every member of a scalar critic with hidden=(4,) compute Q_j(s, a) = a_0 + offsets[j]:
    hidden unit 0 = relu(a_0 + 2) (positive for a_0 in [-1, 1]), output = h_0 - 2 + offset."""
    net = critic.net
    with torch.no_grad():
        for layer in net.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        obs_dim = net.layers[0].weight.shape[1] - 1  # one action dimension
        net.layers[0].weight[:, obs_dim, 0] = 1.0
        net.layers[0].bias[:, 0, 0] = 2.0
        net.layers[1].weight[:, 0, 0] = 1.0
        for j in range(members):
            net.layers[1].bias[j, 0, 0] = -2.0 + offsets[j]


def _constant_actor(actor, value: float) -> None:
    """A deterministic tanh actor whose output is ``value`` everywhere."""
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
        actor.net[-1].bias.fill_(math.atanh(value))


def _batch(reward, terminated=None, rtg=None, n=None) -> Batch:
    n = n or len(reward)
    return Batch(
        torch.zeros(n, 3),
        torch.zeros(n, 1),
        torch.tensor(reward, dtype=torch.float32),
        torch.zeros(n, 3),
        torch.tensor(terminated if terminated is not None else [0.0] * n),
        torch.tensor(rtg if rtg is not None else [-math.inf] * n),
    )


def _td3(**sets):
    cfg = resolve("td3", "Pendulum-v1", {"hidden": (4,), **sets})
    agent = build_agent(cfg, 3, 1)
    _q_equals_action(agent.critic_target, offsets=(0.0, 0.0))
    return agent


@pytest.mark.parametrize(
    "pi, noise, want",
    [
        (0.3, 1.0, 0.5),  # a' = 0.3 + 0.2 * 1.0 (target_noise 0.2)
        (0.3, 5.0, 0.8),  # the noise 0.2 * 5 = 1.0 is clipped at 0.5
        (0.3, -5.0, -0.2),  # ... on both sides
        (0.9, 2.0, 1.0),  # 0.9 + 0.4 = 1.3: the action is clamped to [-1, 1]
        (-0.9, -2.0, -1.0),  # ... on both sides
    ],
)
def test_td3_target_smoothing_by_hand(pi, noise, want):
    agent = _td3()
    _constant_actor(agent.actor_target, pi)
    b = _batch([1.0])
    y = agent._target(b, torch.full((1, 1), noise))
    assert y.item() == pytest.approx(1.0 + 0.99 * want, abs=1e-5)


def test_no_smoothing_when_target_noise_is_zero():
    agent = _td3(target_noise=0.0)
    _constant_actor(agent.actor_target, 0.3)
    y = agent._target(_batch([1.0]), torch.full((1, 1), 5.0))
    assert y.item() == pytest.approx(1.0 + 0.99 * 0.3, abs=1e-5)


def test_terminal_transitions_do_not_bootstrap():
    agent = _td3(target_noise=0.0)
    _constant_actor(agent.actor_target, 0.5)
    y = agent._target(_batch([1.0, 1.0], terminated=[1.0, 0.0]), torch.zeros(2, 1))
    torch.testing.assert_close(y, torch.tensor([1.0, 1.0 + 0.99 * 0.5]))


def test_twin_critics_bootstrap_from_the_smaller():
    agent = _td3(target_noise=0.0)
    _q_equals_action(agent.critic_target, offsets=(0.7, -0.4))  # Q_1 = a + 0.7, Q_2 = a - 0.4
    _constant_actor(agent.actor_target, 0.5)
    y = agent._target(_batch([0.0]), torch.zeros(1, 1))
    assert y.item() == pytest.approx(0.99 * (0.5 - 0.4), abs=1e-5)


@pytest.mark.parametrize("kind, floor", [("episodic", 0.25), ("vmin", -0.2), ("none", None)])
def test_lower_bounds_raise_the_target(kind, floor):
    agent = _td3(target_noise=0.0, lower_bound=kind, v_min=-0.2)
    _constant_actor(agent.actor_target, -0.9)  # y = r + 0.99 * -0.9
    b = _batch([-1.0, 2.0], rtg=[0.25, 0.25])
    y = agent._target(b, torch.zeros(2, 1))
    raw = torch.tensor([-1.0 - 0.891, 2.0 - 0.891])
    if floor is None:  # 'none': neither the finite return-to-go nor v_min raises it
        torch.testing.assert_close(y, raw)
    else:  # the first is raised, not the second
        torch.testing.assert_close(y, torch.maximum(raw, torch.tensor(floor)))
        assert y[0].item() == pytest.approx(floor)


def test_the_vmin_bound_of_a_categorical_agent_is_its_target_critics_lowest_atom():
    # the automatic support moves the atoms away from cfg.v_min: the bound follows the target critic's
    agent = build_agent(resolve("ce", "Pendulum-v1", {"hidden": (4,), "lower_bound": "vmin", "v_min": -10.0}), 3, 1)
    agent.set_support(-4.0, 6.0)
    b = _batch([0.0, 1.0, 2.0])
    torch.testing.assert_close(agent.lower_bound(b), torch.full((3,), -4.0))
    with torch.no_grad():  # the target critic's atoms, not the online critic's
        agent.critic_target.atoms.copy_(torch.linspace(-3.0, 6.0, agent.critic_target.atoms.shape[0]))
    torch.testing.assert_close(agent.lower_bound(b), torch.full((3,), -3.0))
    # a scalar critic has no atoms: cfg.v_min
    torch.testing.assert_close(_td3(lower_bound="vmin", v_min=-0.2).lower_bound(b), torch.full((3,), -0.2))


@pytest.mark.parametrize("name", ["td3", "sac", "ce", "ctd4"])
def test_target_networks_need_no_gradient(name):
    agent = build_agent(resolve(name, "Pendulum-v1", {"hidden": (4,)}), 3, 1)
    targets = [m for n, m in agent.named_children() if n.endswith("_target")]
    assert targets and all(not p.requires_grad for m in targets for p in m.parameters())
    assert all(p.requires_grad for p in agent.critic.parameters())


def test_an_agent_moves_with_its_networks():
    agent = build_agent(resolve("sac_ce", "Pendulum-v1", {"hidden": (4,)}), 3, 1).to(torch.float64)
    assert {p.dtype for p in agent.parameters()} == {torch.float64}
    assert agent.critic.atoms.dtype == torch.float64 and agent.device == torch.device("cpu")


def test_adam_is_fused_and_falls_back_to_foreach_without_a_fused_kernel(monkeypatch):
    from qbins.agents.base import adam

    w = torch.nn.Parameter(torch.zeros(3))
    opt = adam([w], lr=0.01)
    assert opt.defaults["fused"] is True and opt.defaults["lr"] == 0.01
    real = torch.optim.Adam

    def no_fused(params, **kw):
        if kw.get("fused"):
            raise RuntimeError("no fused kernel here")
        return real(params, **kw)

    monkeypatch.setattr(torch.optim, "Adam", no_fused)
    opt = adam([w], lr=0.02)
    assert opt.defaults["foreach"] is True and not opt.defaults["fused"] and opt.defaults["lr"] == 0.02
    assert opt.param_groups[0]["params"] == [w]


def test_sac_target_carries_the_entropy_term_by_hand():
    cfg = resolve("sac", "Pendulum-v1", {"hidden": (4,)})
    agent = build_agent(cfg, 3, 1)
    _q_equals_action(agent.critic_target, offsets=(0.3, 0.1))
    b = _batch([0.5, -0.5])
    eps = torch.tensor([[0.2], [-1.0]])
    alpha = torch.tensor(0.4)
    a_next, logp = agent.actor.sample(b.next_obs, eps)
    want = b.reward + cfg.gamma * (a_next[:, 0] + 0.1 - 0.4 * logp)
    torch.testing.assert_close(agent._target(b, alpha, eps), want)
    # a terminal transition: the reward alone, neither Q' nor the entropy term
    bt = b._replace(terminated=torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(agent._target(bt, alpha, eps), bt.reward)


def test_sac_actor_objective_is_alpha_log_pi_minus_min_q():
    cfg = resolve("sac", "Pendulum-v1", {"hidden": (4,)})
    agent = build_agent(cfg, 3, 1)
    _q_equals_action(agent.critic, offsets=(0.3, -0.2))
    obs = torch.zeros(2, 3)
    act, logp = agent.actor.sample(obs, torch.tensor([[0.5], [-0.5]]))
    got = agent.actor_loss(obs, act, logp, torch.tensor(0.25))
    want = (0.25 * logp - (act[:, 0] - 0.2)).mean()
    torch.testing.assert_close(got, want)


def test_deterministic_actor_objective_maximises_the_first_critic():
    agent = _td3()
    _q_equals_action(agent.critic, offsets=(0.3, -5.0))  # TD3's actor uses Q_1 only
    _constant_actor(agent.actor, 0.4)
    assert agent.actor_loss(torch.zeros(3, 3)).item() == pytest.approx(-(0.4 + 0.3), abs=1e-5)


def test_polyak_update_by_hand():
    online, target = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1)
    with torch.no_grad():
        online.weight.fill_(1.0), online.bias.fill_(-2.0), target.weight.fill_(0.0), target.bias.fill_(2.0)
    polyak_update(online, target, 0.25)
    assert target.weight.item() == pytest.approx(0.25) and target.bias.item() == pytest.approx(1.0)


@pytest.mark.parametrize("compile_", [False, True])
def test_policy_delay_and_polyak_in_the_update(compile_):
    """TD3: the critic learns every update; the actor and both targets move every second one, by tau."""
    cfg = resolve("td3", "Pendulum-v1", {"hidden": (8,), "batch_size": 4, "compile": compile_})
    agent = build_agent(cfg, 3, 1)
    b = random_batch(4)

    def flat(m):
        return torch.cat([p.detach().flatten() for p in m.parameters()]).clone()

    a0, c0, ct0, at0 = flat(agent.actor), flat(agent.critic), flat(agent.critic_target), flat(agent.actor_target)
    agent.update(b)  # update 1: critic only
    assert torch.equal(flat(agent.actor), a0) and not torch.equal(flat(agent.critic), c0)
    assert torch.equal(flat(agent.critic_target), ct0) and torch.equal(flat(agent.actor_target), at0)
    c1 = flat(agent.critic)
    agent.update(b)  # update 2: critic, actor, then the targets by tau
    assert not torch.equal(flat(agent.actor), a0)
    c2, a2 = flat(agent.critic), flat(agent.actor)
    torch.testing.assert_close(flat(agent.critic_target), ct0 + cfg.tau * (c2 - ct0))
    torch.testing.assert_close(flat(agent.actor_target), at0 + cfg.tau * (a2 - at0))
    assert not torch.equal(c1, c2)


def test_smoothing_noise_is_drawn_only_when_smoothing_is_on():
    b = _batch([0.0] * 256)
    on = _td3()._noise(b)  # target_noise 0.2: standard normal draws, scaled in _target
    assert on.shape == b.act.shape and 0.8 < on.std().item() < 1.2
    assert torch.equal(_td3(target_noise=0.0)._noise(b), torch.zeros_like(b.act))


def test_critic_loss_uses_the_noise_it_is_given_and_draws_its_own_otherwise():
    agent = _td3()
    b = random_batch(8)
    noise = torch.full((8, 1), 1.5)
    with torch.no_grad():
        want = agent.critic.loss(b.obs, b.act, agent._target(b, noise))[0]
    torch.testing.assert_close(agent.critic_loss(b, noise)[0], want)
    torch.manual_seed(7)
    drawn = agent._noise(b)
    torch.manual_seed(7)
    with torch.no_grad():
        want = agent.critic.loss(b.obs, b.act, agent._target(b, drawn))[0]
    torch.testing.assert_close(agent.critic_loss(b)[0], want)


def test_sac_critic_loss_uses_the_noise_it_is_given():
    agent = build_agent(resolve("sac", "Pendulum-v1", {"hidden": (4,)}), 3, 1)
    b, eps, alpha = random_batch(8), torch.full((8, 1), 0.7), torch.tensor(0.3)
    with torch.no_grad():
        want = agent.critic.loss(b.obs, b.act, agent._target(b, alpha, eps))[0]
    torch.testing.assert_close(agent.critic_loss(b, alpha, eps)[0], want)


@pytest.mark.parametrize("name", ["td3", "sac"])
def test_an_update_uses_the_randomness_update_inputs_drew(name):
    """The update's critic loss is the one of the noise ``update_inputs`` drew (not of fresh draws)."""
    import copy

    cfg = resolve(name, "Pendulum-v1", {"hidden": (8,), "batch_size": 8})
    agent = build_agent(cfg, 3, 1)
    ref = copy.deepcopy(agent)
    b = random_batch(8)
    torch.manual_seed(3)
    metrics = agent.update(b)
    got = metrics["critic_loss"]
    torch.manual_seed(3)
    inputs, _ = ref.update_inputs(b)
    n_draws = 3 if name == "sac" else 1  # sac: eps_pi, eps_next, eps_mid (None for one-step returns)
    batch, draws = type(b)(*inputs[:-n_draws]), inputs[-n_draws:]
    if name == "sac":  # the temperature's step comes first; the critic sees alpha after it
        _, log_prob = ref.actor.sample(batch.obs, draws[0])
        ref.alpha_opt.zero_grad()
        ref.alpha_loss(log_prob).backward()
        ref.alpha_opt.step()
        alpha = ref.log_alpha.detach().exp()
        want = ref.critic_loss(batch, alpha, draws[1])[0]
        assert set(metrics) >= {"critic_loss", "actor_loss", "alpha", "alpha_loss", "entropy", "q_mean"}
        torch.testing.assert_close(metrics["entropy"], -log_prob.detach().mean())
        torch.testing.assert_close(metrics["alpha"], alpha)
    else:
        want = ref.critic_loss(batch, draws[0])[0]
    torch.testing.assert_close(got, want.detach())


def test_updates_are_counted_and_the_policy_delay_follows_the_count():
    agent = _td3(policy_delay=3)
    flags = [agent.update_inputs(random_batch(4))[1] for _ in range(6)]
    assert agent.n_updates == 6 and flags == [False, False, True, False, False, True]
    sac = build_agent(resolve("sac", "Pendulum-v1", {"hidden": (4,)}), 3, 1)
    assert sac.update_inputs(random_batch(4))[1] is True  # SAC's actor learns at every update (populations read it)


@pytest.mark.parametrize("name", ["td3", "sac"])
def test_the_actor_loss_gives_the_critic_no_gradient(name):
    agent = build_agent(resolve(name, "Pendulum-v1", {"hidden": (4,)}), 3, 1)
    obs = torch.randn(4, 3)
    if name == "sac":
        act, logp = agent.actor.sample(obs, torch.randn(4, 1))
        loss = agent.actor_loss(obs, act, logp, torch.tensor(0.2))
    else:
        loss = agent.actor_loss(obs)
    loss.backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is not None for p in agent.actor.parameters())
    assert all(p.requires_grad for p in agent.critic.parameters())  # unfrozen again for its own step


def test_observe_reward_restarts_the_scalers_return_at_an_episode_end():
    agent = build_agent(resolve("sac", "Pendulum-v1", {"hidden": (4,), "reward_scale": "auto"}), 3, 1)
    agent.observe_reward(1.0, True)  # G = 1, then restarted
    agent.observe_reward(2.0, False)  # G = 2 (not 2 + gamma)
    assert agent.reward_scaler.g == 2.0 and agent.reward_scaler.g_abs_max == 2.0


@pytest.mark.parametrize("name", ["td3", "sac"])
def test_extra_state_round_trip_continues_the_same_updates(name):
    """Weights + ``extra_state`` (update count, optimisers' moments, running statistics) into a fresh
    agent: the next updates are the same numbers as the original's."""
    import copy

    sets = {"hidden": (8,), "batch_size": 8, "obs_norm": True, "reward_scale": "auto"}
    cfg = resolve(name, "Pendulum-v1", sets)
    agent, fresh = build_agent(cfg, 3, 1), build_agent(cfg, 3, 1)
    for i in range(3):
        agent.observe(torch.randn(3).numpy())
        agent.observe_reward(float(i), i == 1)
        agent.update(random_batch(8, seed=i))
    fresh.load_state_dict(agent.state_dict())
    fresh.load_extra_state(copy.deepcopy(agent.extra_state()))  # a copy, as checkpoints hold
    assert fresh.n_updates == agent.n_updates == 3
    assert fresh.reward_scaler.state_dict() == agent.reward_scaler.state_dict()
    for a in (agent, fresh):
        torch.manual_seed(5)
        for i in range(2):
            a.observe(np.full(3, 2.0 + i))  # the statistics go on from where they were
            a.observe_reward(1.0, False)
            a.update(random_batch(8, seed=10 + i))
    for (k, p), q in zip(agent.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(p, q), k


def test_a_checkpoint_without_an_update_count_starts_counting_at_zero():
    agent = _td3()
    agent.n_updates = 5
    agent.load_extra_state({})
    assert agent.n_updates == 0


@pytest.mark.parametrize("kind", ["episodic", "vmin"])
def test_sac_targets_have_the_lower_bounds_too(kind):
    agent = build_agent(
        resolve("sac", "Pendulum-v1", {"hidden": (4,), "lower_bound": kind, "v_min": 3.0, "v_max": 10.0}), 3, 1
    )
    _q_equals_action(agent.critic_target, offsets=(0.0, 0.0))  # Q' = a' <= 1
    b = _batch([-1.0, 0.5], rtg=[3.0, 3.0])
    eps, alpha = torch.tensor([[0.2], [-0.4]]), torch.tensor(0.1)
    a_next, logp = agent.actor.sample(b.next_obs, eps)
    raw = b.reward + 0.99 * (a_next[:, 0] - 0.1 * logp)  # both below 3
    assert (raw < 3.0).all()
    torch.testing.assert_close(agent._target(b, alpha, eps), torch.full((2,), 3.0))


def test_sac_target_entropy_is_minus_the_action_dimension_unless_set():
    assert build_agent(resolve("sac", "Pendulum-v1", {"hidden": (4,)}), 3, 4).target_entropy == -4.0
    assert (
        build_agent(resolve("sac", "Pendulum-v1", {"hidden": (4,), "target_entropy": -0.5}), 3, 4).target_entropy
        == -0.5
    )


@pytest.mark.parametrize("name", ["td3", "sac", "ce", "ctd4"])
def test_agents_keep_their_sizes(name):
    agent = build_agent(resolve(name, "Pendulum-v1", {"hidden": (4,)}), 5, 2)
    assert (agent.obs_dim, agent.act_dim) == (5, 2)
