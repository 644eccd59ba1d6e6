"""CrossQ (``crossq``): BatchRenorm on hand-computed batches, the joint pass of (s, a) and (s', a')
with no target network, and the eager, pure, compiled and population updates agreeing."""

import math
import warnings

import numpy as np
import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.critics import ScalarCritic
from qbins.errors import QbinsError, QbinsWarning
from qbins.nets import RENORM_EPS, EnsembleBatchRenorm
from tests.helpers import assert_population_matches_singles
from tests.test_agents import batch
from tests.test_compiled import assert_same, pair

X = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1)  # (E=1, B=4, H=1): mean 2.5, biased var 1.25


def test_batch_renorm_in_its_warm_up_is_batch_norm_and_reports_the_batch_statistics():
    norm = EnsembleBatchRenorm(1, 1, warmup=10)
    stats = []
    x = X.clone().requires_grad_(True)
    y = norm(x, stats)
    torch.testing.assert_close(y.detach().flatten(), (X.flatten() - 2.5) / math.sqrt(1.25 + RENORM_EPS))
    # the gradient goes through sigma_B too: sum(y^2) = B var / (var + eps), so
    # d/dx_i = 2 (x_i - mu) eps / (var + eps)^2 (it would be 2 (x_i - mu) / (var + eps) with sigma_B fixed)
    (y**2).sum().backward()
    want = 2 * (X - 2.5) * RENORM_EPS / (1.25 + RENORM_EPS) ** 2
    torch.testing.assert_close(x.grad, want, rtol=1e-2, atol=1e-7)
    [(mean, var)] = stats
    assert mean.item() == pytest.approx(2.5) and var.item() == pytest.approx(1.25)
    assert norm.running_mean.item() == 0.0 and norm.steps.item() == 0  # the forward writes nothing
    norm.track(mean, var)
    assert norm.running_mean.item() == pytest.approx(0.025)  # 0.99 x 0 + 0.01 x 2.5
    assert norm.running_var.item() == pytest.approx(0.99 + 0.0125)
    assert norm.steps.item() == 1


def test_batch_renorm_after_its_warm_up_normalises_with_the_running_statistics():
    """With r and d unclipped, (x - mu_B) / sigma_B * r + d = (x - mu) / sigma: the running
    statistics' normalisation (Ioffe 2017), still with the batch statistics' gradient."""
    norm = EnsembleBatchRenorm(1, 1, warmup=0)
    with torch.no_grad():
        norm.running_mean.fill_(2.0)
        norm.running_var.fill_(2.0)
        norm.weight.fill_(3.0)
        norm.bias.fill_(-1.0)
    x = X.clone().requires_grad_(True)
    y = norm(x, [])
    sigma = math.sqrt(2.0 + RENORM_EPS)
    torch.testing.assert_close(y.detach().flatten(), 3.0 * (X.flatten() - 2.0) / sigma - 1.0)
    torch.testing.assert_close(norm(X).flatten(), y.detach().flatten())  # evaluation mode: the same numbers
    # the gradient goes through the batch statistics: d sum(y) / dx = 0 (shifting every x shifts mu_B)
    y.sum().backward()
    torch.testing.assert_close(x.grad, torch.zeros_like(x), atol=1e-5, rtol=0)


def test_batch_renorm_clips_r_and_d():
    norm = EnsembleBatchRenorm(1, 1, warmup=0)
    with torch.no_grad():
        norm.running_mean.fill_(-100.0)  # d = (2.5 + 100) / 10 -> clipped to 5
        norm.running_var.fill_(100.0 - RENORM_EPS)  # sigma 10: r = sqrt(1.251) / 10 -> clipped to 1/3
    y = norm(X, [])
    z = (X.flatten() - 2.5) / math.sqrt(1.25 + RENORM_EPS)
    torch.testing.assert_close(y.flatten(), z / 3.0 + 5.0)


def test_the_joint_loss_normalises_both_halves_together_and_bootstraps_from_the_next_half():
    """A one-member scalar critic with no hidden layer: Q(x) = w . BRN(x) + b, x = [s, a]. Its joint
    loss, computed by hand with NumPy: batch statistics over the 2B rows of [(s, a); (s', a')]."""
    torch.manual_seed(0)
    critic = ScalarCritic(2, 1, (), members=1, batch_renorm=True, renorm_warmup=10)
    obs, act = torch.randn(3, 2), torch.rand(3, 1) * 2 - 1
    next_obs, next_act = torch.randn(3, 2) + 1.0, torch.rand(3, 1) * 2 - 1
    reward, done, gamma = torch.tensor([1.0, -0.5, 2.0]), torch.tensor([0.0, 1.0, 0.0]), 0.9
    bonus = torch.tensor([0.1, 0.2, 0.3])
    loss, metrics, stats = critic.joint_loss(obs, act, next_obs, next_act, reward, done, gamma, None, bonus)

    x = np.concatenate([np.c_[obs, act], np.c_[next_obs, next_act]]).astype(np.float64)  # (6, 3)
    xn = (x - x.mean(0)) / np.sqrt(x.var(0) + RENORM_EPS)
    w = critic.net.layers[0].weight.detach().numpy()[0, :, 0].astype(np.float64)
    b = float(critic.net.layers[0].bias.detach()[0, 0, 0])
    q = xn @ w + b
    y = reward.numpy() + gamma * (1 - done.numpy()) * (q[3:] + bonus.numpy())
    want = 0.5 * np.mean((q[:3] - y) ** 2)
    assert loss.item() == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(stats[0][0].flatten().numpy(), x.mean(0), rtol=1e-5, atol=1e-6)
    # stop-gradient on the target: d loss / d b = mean(q_cur - y), as for a fixed y
    loss.backward()
    assert critic.net.layers[0].bias.grad.item() == pytest.approx(np.mean(q[:3] - y), rel=1e-4)


@pytest.mark.parametrize("name", ["sac", "sac_ce"])
def test_a_crossq_agent_has_no_target_network_and_its_pure_update_matches_eager(name):
    eager, fn = pair(name, compile=False, crossq=True, renorm_warmup=2)
    assert eager.critic_target is None and eager.critic.net.norms is None  # BatchRenorm instead of LayerNorm
    assert not any(k.startswith("critic_target.") for k in eager.state_dict())
    assert "critic.net.renorms.0.running_var" in eager.state_dict()  # saved with checkpoints
    torch.manual_seed(123)
    m_eager = [eager.update(batch(seed=i)) for i in range(4)]
    torch.manual_seed(123)
    m_fn = [fn.update(batch(seed=i)) for i in range(4)]
    assert_same(eager, fn, m_eager, m_fn, atol=1e-5)
    for a in (eager, fn):
        renorm = a.critic.net.renorms[1]
        assert renorm.steps.item() == 4 and renorm.running_mean.abs().max() > 0  # one training pass per update
        torch.testing.assert_close(renorm.running_var, fn.critic.net.renorms[1].running_var)


@pytest.mark.slow
def test_a_compiled_crossq_update_matches_eager():
    eager, fn = pair("sac_ce", compile=True, crossq=True, renorm_warmup=2)
    torch.manual_seed(123)
    m_eager = [eager.update(batch(seed=i)) for i in range(4)]
    torch.manual_seed(123)
    m_fn = [fn.update(batch(seed=i)) for i in range(4)]
    assert_same(eager, fn, m_eager, m_fn, atol=5e-5)  # BatchRenorm's 1/sigma_B magnifies kernel rounding


def test_a_crossq_population_update_matches_each_agents_own():
    cfg = qbins.make_config("sac", "Pendulum-v1", hidden=(16,), crossq=True, renorm_warmup=1)
    agents, singles = assert_population_matches_singles(cfg, batch)
    for a, s in zip(agents, singles):
        torch.testing.assert_close(a.critic.net.renorms[1].running_var, s.critic.net.renorms[1].running_var)


def test_the_actor_and_acting_see_the_running_statistics():
    """Outside the critic's training pass (the actor's loss, Q accuracy) BatchRenorm uses its running
    statistics: a single state-action gets a finite Q, the same as inside a batch."""
    agent = build_agent(qbins.make_config("sac", "Pendulum-v1", hidden=(16,), crossq=True), 3, 1)
    agent.update(batch(seed=0))
    obs, act = torch.randn(5, 3), torch.rand(5, 1)
    q_all = agent.critic.q_value(obs, act)
    q_one = agent.critic.q_value(obs[:1], act[:1])
    assert torch.isfinite(q_one).all()
    torch.testing.assert_close(q_one, q_all[:1])


def test_crossq_is_refused_or_ignored_clearly():
    with pytest.raises(QbinsError, match=r"renorm_warmup=-1 is invalid: must be >= 0"):
        qbins.make_config("sac", "Pendulum-v1", crossq=True, renorm_warmup=-1)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        qbins.make_config("td3", "Pendulum-v1", crossq=True)
    assert any(issubclass(w.category, QbinsWarning) and "crossq=True is ignored by td3" in str(w.message) for w in seen)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        qbins.make_config("sac", "Pendulum-v1", crossq=True, tau=0.01)
    assert any("tau=0.01 is ignored by sac" in str(w.message) for w in seen)


def test_a_crossq_run_trains_saves_and_loads(tmp_path):
    sets = dict(hidden=(16,), warmup_steps=200, eval_every=300, eval_episodes=1, test_episodes=1, crossq=True)
    run = qbins.train("sac_ce", "Pendulum-v1", steps=600, out=tmp_path / "r", progress=False, compile=False, **sets)
    assert math.isfinite(run.summary["eval_return_mean"])
    loaded = qbins.load(tmp_path / "r")
    assert loaded.config.crossq and loaded.agent.critic_target is None
    torch.testing.assert_close(
        loaded.agent.critic.net.renorms[0].running_mean, run.agent.critic.net.renorms[0].running_mean
    )


@pytest.mark.parametrize("pure", [False, True])
def test_crossq_under_bf16_keeps_float32_statistics(pure):
    """Under bf16 autocast the hidden activations are bfloat16: BatchRenorm's statistics are taken in
    float32 and the running ones stay float32."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # where bf16 would be slower, build_agent warns and falls back
        agent = build_agent(qbins.make_config("sac_ce", "Pendulum-v1", hidden=(16,), crossq=True), 3, 1)
    agent.precision = "bf16"  # forced: the autocast path whatever this CPU prefers
    if pure:
        agent.enable_compile(compile=False)
    for i in range(2):
        assert torch.isfinite(agent.update(batch(seed=i))["critic_loss"])
    for norm in agent.critic.net.renorms:
        assert norm.running_mean.dtype == torch.float32 and norm.steps.item() == 2
