"""SAC, TD3 and CTD4 specifics: temperature, policy delay, ensembles."""

import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.critics import GaussianCritic, ScalarCritic
from tests.test_agents import batch


def make(name, **kw):
    torch.manual_seed(0)
    return build_agent(qbins.make_config(name, "Pendulum-v1", hidden=(32, 32), **kw), 3, 1)


@pytest.mark.parametrize("offset", [2.0, -2.0])
def test_sac_temperature_drives_entropy_toward_target(offset):
    b = batch()
    a = make("sac")
    with torch.no_grad():
        entropy0 = -a.actor.sample(b.obs)[1].mean().item()
    a = make("sac", target_entropy=entropy0 + offset, alpha_lr=3e-3, actor_lr=3e-3)
    direction = 1 if offset > 0 else -1
    for _ in range(200):
        m = a.update(b)
    # entropy below target: alpha rises, and the entropy rises toward the target (and vice versa)
    assert (m["alpha"].item() - 1.0) * direction > 0
    if direction > 0:  # a larger alpha weights the entropy bonus more: the policy widens
        with torch.no_grad():
            entropy = -a.actor.sample(b.obs)[1].mean().item()
        assert entropy > entropy0
    # the temperature gradient is (entropy - target)
    act, logp = a.actor.sample(b.obs)
    a.log_alpha.grad = None
    a.alpha_loss(logp).backward()
    assert torch.allclose(a.log_alpha.grad, -(logp.detach() + a.target_entropy).mean())


def _flat(module):
    return torch.cat([p.detach().flatten() for p in module.parameters()]).clone()


@pytest.mark.parametrize("name", ["td3", "ctd4"])
def test_actor_and_targets_update_every_second_step(name):
    a = make(name)
    b = batch()
    changed = []
    for _ in range(4):
        before = [_flat(m) for m in (a.actor, a.actor_target, a.critic_target, a.critic)]
        m = a.update(b)
        after = [_flat(m_) for m_ in (a.actor, a.actor_target, a.critic_target, a.critic)]
        changed.append([not torch.equal(x, y) for x, y in zip(before, after)] + ["actor_loss" in m])
    assert changed == [[False, False, False, True, False], [True, True, True, True, True]] * 2


def test_ce_updates_actor_every_step():
    a = make("ce")
    before = _flat(a.actor)
    a.update(batch())
    assert not torch.equal(before, _flat(a.actor))


@pytest.mark.parametrize("critic", [ScalarCritic(3, 1, (32, 32), 2), GaussianCritic(3, 1, (32, 32), 3)])
def test_ensemble_members_differ_at_init(critic):
    for layer in critic.net.layers:
        w = layer.weight  # (E, I, O)
        for i in range(w.shape[0]):
            for j in range(i + 1, w.shape[0]):
                assert not torch.equal(w[i], w[j])


def test_ensemble_is_one_batched_module_matching_separate_mlps():
    critic = ScalarCritic(3, 1, (8, 8), 2)
    x = torch.randn(5, 4)
    q = critic.net(x)  # (2, 5, 1)
    for e in range(2):
        h = x
        for i, layer in enumerate(critic.net.layers):
            h = h @ layer.weight[e] + layer.bias[e, 0]
            h = torch.relu(h) if i < 2 else h
        assert torch.allclose(q[e], h, atol=1e-6)


def test_ctd4_sigma_positive_and_fusion_option():
    a = make("ctd4", fusion="kalman")
    mu, sigma = a.critic(torch.randn(4, 3), torch.rand(4, 1))
    assert mu.shape == (3, 4) and (sigma > 0).all()
    assert a.critic.fusion == "kalman"


@pytest.mark.parametrize("name", ["sac", "td3", "ctd4"])
@pytest.mark.parametrize("lower_bound", ["vmin", "episodic"])
def test_lower_bound_runs_for_every_agent(name, lower_bound):
    a = make(name, lower_bound=lower_bound)
    m = a.update(batch())
    assert torch.isfinite(m["critic_loss"])


# sac learns Pendulum in 10k steps (-134 to -163 over seeds 1-5 in docs/studies/critic-ablation); td3 needs
# more there (-392 and -326 on two of those seeds at 10k): 20k; ctd4 evaluated -154 to -203 at 15k on seeds 1-5
# of docs/studies/paper-5seeds (-150 to -563 at 10k): 15k (this test measured -135.2 on a 2-core AMD EPYC)
LEARN_STEPS = {"sac": 10_000, "td3": 20_000, "ctd4": 15_000}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sac", "td3", "ctd4"])
def test_baseline_learns_pendulum(name):
    run = qbins.train(name, "Pendulum-v1", seed=1, steps=LEARN_STEPS[name], test_episodes=20, eval_every=0)
    assert run.summary["eval_return_mean"] >= -300, run.summary


def test_ctd4_authors_preset_learning_rates():
    cfg = qbins.make_config("ctd4_authors", "Pendulum-v1")
    assert (cfg.actor_lr, cfg.critic_lr, cfg.policy_delay, cfg.n_critics) == (1e-4, 1e-3, 2, 3)
    assert qbins.make_config("ctd4", "Pendulum-v1").critic_lr == 3e-4  # Table 2 by default
