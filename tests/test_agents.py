"""Agents: gradient identities and isolation, determinism, parameter counts."""

import pytest
import torch

import qbins
from qbins.agents import AGENTS, build_agent
from qbins.buffer import Batch

B, OBS, ACT = 16, 3, 1


def batch(seed=0, obs=OBS, act=ACT):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(B, obs, generator=g),
        act=torch.rand(B, act, generator=g) * 2 - 1,
        reward=-10 * torch.rand(B, generator=g),
        next_obs=torch.randn(B, obs, generator=g),
        terminated=(torch.rand(B, generator=g) < 0.3).float(),
        return_to_go=torch.where(torch.rand(B, generator=g) < 0.5, -500.0, -float("inf")),
    )


def agent(name, **kw):
    torch.manual_seed(0)
    cfg = qbins.make_config(name, "Pendulum-v1", hidden=(32, 32), **kw)
    return build_agent(cfg, OBS, ACT)


def test_ce_and_kl_gradients_identical():
    ce, kl = agent("ce"), agent("kl")
    kl.load_state_dict(ce.state_dict())
    b = batch()
    grads = []
    for a in (ce, kl):
        loss, _ = a.critic_loss(b)
        a.critic.zero_grad()
        loss.backward()
        grads.append([p.grad.clone() for p in a.critic.parameters()])
    for g_ce, g_kl in zip(*grads):
        assert torch.allclose(g_ce, g_kl, atol=1e-7, rtol=0)
    # but the losses differ by the target's entropy (> 0)
    assert ce.critic_loss(b)[0] > kl.critic_loss(b)[0]


@pytest.mark.parametrize("name", list(AGENTS))
def test_actor_loss_gives_critic_no_gradient(name):
    a = agent(name)
    b = batch()
    if AGENTS[name].actor == "sac":
        act, logp = a.actor.sample(b.obs)
        loss = a.actor_loss(b.obs, act, logp, a.log_alpha.exp().detach())
    else:
        loss = a.actor_loss(b.obs)
    loss.backward()
    assert all(p.grad is None for p in a.critic.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in a.actor.parameters())
    assert all(p.requires_grad for p in a.critic.parameters())  # re-enabled afterwards


@pytest.mark.parametrize("name", list(AGENTS))
def test_critic_loss_gives_actor_no_gradient(name):
    a = agent(name)
    b = batch()
    loss = a.critic_loss(b, torch.tensor(0.1))[0] if AGENTS[name].actor == "sac" else a.critic_loss(b)[0]
    loss.backward()
    assert all(p.grad is None for p in a.actor.parameters())
    assert any(p.grad is not None for p in a.critic.parameters())


@pytest.mark.parametrize("name", list(AGENTS))
def test_update_returns_detached_scalar_metrics(name):
    a = agent(name)
    metrics = a.update(batch())
    assert "critic_loss" in metrics and "q_mean" in metrics
    for k, v in metrics.items():
        assert isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad, k


def test_pendulum_parameter_counts():
    # (3 + 1) -> 256 -> 256 -> out: 1,280 + 65,792 + 257 * out
    counts = {n: build_agent(qbins.make_config(n, "Pendulum-v1"), OBS, ACT).params_critic() for n in AGENTS}
    assert counts == {
        "ce": 80_179,
        "kl": 80_179,
        "sac": 134_658,
        "td3": 134_658,
        "ctd4": 403_974,
        "ctd4_authors": 403_974,
        "hlgauss": 80_179,
        "ce_plus": 2 * 80_179 + 2 * 2 * (256 + 256),  # twin critics, each with two LayerNorms (scale, shift)
        "sac_ce": 2 * 80_179 + 2 * 2 * (256 + 256),  # the same critic as ce_plus
        "sac_ce_recipe": 2 * (80_179 + 50 * 257) + 2 * 2 * (256 + 256),  # sac_ce's, with 101 atoms (support=scaled)
    }
    assert build_agent(qbins.make_config("ce", "Pendulum-v1"), OBS, ACT).params_actor() == 1_024 + 65_792 + 257


def test_lower_bound_episodic_raises_scalar_target():
    a = agent("td3", lower_bound="episodic")
    b = batch()
    with torch.no_grad():
        y = a.critic_target.target(b.next_obs, a.actor_target(b.next_obs), b.reward, b.terminated, 0.99, b.return_to_go)
        y0 = a.critic_target.target(b.next_obs, a.actor_target(b.next_obs), b.reward, b.terminated, 0.99, None)
    assert torch.equal(y, torch.maximum(y0, b.return_to_go))


def _params(a):
    return torch.cat([p.detach().flatten() for p in a.parameters()])


@pytest.mark.parametrize("name", list(AGENTS))
def test_same_seed_same_run(name, train_tiny):
    r1, r2 = train_tiny(name), train_tiny(name)
    assert r1.summary["eval_return_mean"] == r2.summary["eval_return_mean"]
    assert torch.equal(_params(r1.agent), _params(r2.agent))
    r3 = train_tiny(name, seed=2)
    assert not torch.equal(_params(r1.agent), _params(r3.agent))


def test_ce_and_kl_train_identically(train_tiny):
    ce, kl = train_tiny("ce"), train_tiny("kl")
    assert torch.allclose(_params(ce.agent), _params(kl.agent), atol=1e-5)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_hook_free_forward_is_the_module_call(layer_norm):
    """``nets.run`` (the acting path) computes exactly what calling the module does."""
    from qbins.actors import SquashedGaussianActor
    from qbins.nets import mlp, run

    torch.manual_seed(0)
    x = torch.randn(5, 3)
    net = mlp(3, 2, (16, 16), layer_norm)
    assert torch.equal(run(net, x), net(x))
    actor = SquashedGaussianActor(3, 2, (16, 16), layer_norm)
    assert torch.equal(actor.forward(x), torch.tanh(actor.mu(actor.trunk(x))))
    inplace = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(inplace=True), torch.nn.Linear(4, 2))
    assert torch.equal(run(inplace, x), inplace(x))  # an in-place ReLU goes through its own forward


@pytest.mark.parametrize("exploration", ["gaussian", "ou"])
def test_deterministic_explore_is_the_noisy_clipped_action(exploration):
    """The in-place exploring action equals clip(pi(s) + noise, -1, 1) from the same draws, and
    leaves the OU state (its noise) as the draw made it."""
    sigma = 0.5 if exploration == "gaussian" else 20.0  # OU's step noise is sigma sqrt(dt): large enough to clip
    ce = agent("ce", exploration=exploration, exploration_noise=sigma)
    obs = torch.randn(64, OBS)
    ce.reset_noise()
    torch.manual_seed(5)
    explored = ce.explore(obs)
    noise = ce.ou_state.clone() if exploration == "ou" else None
    torch.manual_seed(5)
    if exploration == "ou":
        ce.reset_noise()
        expected_noise = sigma * 1e-2**0.5 * torch.randn_like(ce.ou_state)  # no theta term: the state starts at 0
        assert torch.equal(noise, expected_noise)
    else:
        expected_noise = sigma * torch.randn(64, ce.act_dim)
    expected = (ce.actor(obs) + expected_noise).clamp(-1.0, 1.0)
    assert torch.equal(explored, expected) and (explored.abs() == 1).any()


def test_sac_explores_with_samples_action_and_draws():
    """SAC's exploring action skips the log-probability: the same action from the same draws."""
    sac = agent("sac")
    obs = torch.randn(4, OBS)
    torch.manual_seed(3)
    explored = sac.explore(obs)
    after = torch.randn(1)
    torch.manual_seed(3)
    sampled, _ = sac.actor.sample(obs)
    assert torch.equal(explored, sampled) and torch.equal(after, torch.randn(1))


def test_device_is_cached_and_follows_the_module():
    ce = agent("ce")
    assert ce.device == torch.device("cpu")
    ce.to("meta")
    assert ce.device == torch.device("meta")
