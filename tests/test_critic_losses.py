"""The scalar and Gaussian critics on hand-computed cases: their losses and the metrics the loop
records, the Gaussian heads' sigma floor, the fused Q-value the actor maximises, and the defaults
and LayerNorm switch each critic and actor is built with (from the agents' configs too)."""

from __future__ import annotations

import math

import pytest
import torch

from qbins.actors import DeterministicActor, SquashedGaussianActor
from qbins.agents import build_agent
from qbins.config import resolve
from qbins.critics import CategoricalCritic, GaussianCritic, ScalarCritic
from qbins.errors import QbinsError


def _constant_members(net, outputs) -> None:
    """Member j of an EnsembleMLP outputs ``outputs[j]`` whatever its input (all weights zero)."""
    with torch.no_grad():
        for layer in net.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        for j, value in enumerate(outputs):
            net.layers[-1].bias[j, 0, 0] = value


def _inv_softplus(s: float) -> float:
    return math.log(math.expm1(s))


OBS, ACT = torch.zeros(2, 3), torch.zeros(2, 1)


def test_scalar_critic_loss_and_metrics_by_hand():
    critic = ScalarCritic(3, 1, (4,))
    _constant_members(critic.net, [0.8, 0.3])  # Q_1 = 0.8, Q_2 = 0.3
    loss, metrics = critic.loss(OBS, ACT, torch.tensor([1.0, 0.0]))
    # member 1: mean(0.2^2, 0.8^2) = 0.34; member 2: mean(0.7^2, 0.3^2) = 0.29; 0.5 * (0.34 + 0.29)
    assert loss.item() == pytest.approx(0.315, abs=1e-6)
    assert set(metrics) == {"q_mean", "target_q_mean"}
    assert metrics["q_mean"].item() == pytest.approx(0.55) and metrics["target_q_mean"].item() == pytest.approx(0.5)


def _gaussian(fusion: str) -> GaussianCritic:
    critic = GaussianCritic(3, 1, (4,), fusion=fusion)
    # mu heads 1, 2, 0.5; sigma heads softplus(.) + 1e-6 = 1, 2, 0.5 (+1e-6)
    _constant_members(critic.net, [1.0, 2.0, 0.5, *(_inv_softplus(s) for s in (1.0, 2.0, 0.5))])
    return critic


# sequential fusion of (1, 1), (2, 2), (0.5, 0.5): K_1 = 1 / 5, mu = 1.2; then with var 0.8 (kalman) or
# 0.8 + 0.2 * 4 + 1e-6 (interpolated): K_2 = 0.8 / 1.05 or 1.6 / 1.85
FUSED = {"kalman": (0.666667, 0.436437), "interpolated": (0.594595, 0.657598)}


@pytest.mark.parametrize("fusion", ["kalman", "interpolated"])
def test_gaussian_critic_q_value_is_the_fused_mean(fusion):
    critic = _gaussian(fusion)
    torch.testing.assert_close(critic.q_value(OBS, ACT), torch.full((2,), FUSED[fusion][0]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("fusion", ["kalman", "interpolated"])
def test_gaussian_critic_loss_and_metrics_by_hand(fusion):
    critic = _gaussian(fusion)
    target = (torch.tensor([0.0, 1.0]), torch.tensor([1.0, 2.0]))
    loss, metrics = critic.loss(OBS, ACT, target)
    # sum over members of the batch mean of KL(N(mu_j, s_j) || N(mu_t, s_t)), e.g. KL(N(2, 2) || N(0, 1))
    # = log(1 / 2) + (4 + 4) / 2 - 1/2 = 2.80685: (0.5 + 0.31815) / 2 + (2.80685 + 0.125) / 2 + (0.44315 + 0.94879) / 2
    assert loss.item() == pytest.approx(2.570969, abs=1e-5)
    assert set(metrics) == {"q_mean", "target_q_mean", "fused_sigma"}
    assert metrics["q_mean"].item() == pytest.approx(3.5 / 3, abs=1e-6)
    assert metrics["target_q_mean"].item() == pytest.approx(0.5)
    assert metrics["fused_sigma"].item() == pytest.approx(FUSED[fusion][1], abs=1e-5)


def test_gaussian_sigma_has_a_floor_of_1e_minus_6():
    critic = GaussianCritic(3, 1, (4,), members=1)
    _constant_members(critic.net, [0.0, -200.0])  # softplus(-200) underflows to 0
    _, sigma = critic(OBS, ACT)
    torch.testing.assert_close(sigma, torch.full((1, 2), 1e-6), rtol=1e-3, atol=0)


def test_critic_and_actor_defaults():
    assert ScalarCritic(3, 1, (4,)).net.members == 2  # twin
    gaussian = GaussianCritic(3, 1, (4,))
    assert gaussian.n == 3 and gaussian.net.members == 6 and gaussian.fusion == "interpolated"
    actors = (DeterministicActor(3, 1, (4,)), SquashedGaussianActor(3, 1, (4,)))
    for module in (ScalarCritic(3, 1, (4,)), gaussian, *actors):
        assert not any("LayerNorm" in type(m).__name__ for m in module.modules())


@pytest.mark.parametrize("name", ["td3", "sac", "ctd4", "ce"])
def test_layer_norm_reaches_every_network(name):
    agent = build_agent(resolve(name, "Pendulum-v1", {"hidden": (4,), "layer_norm": True}), 3, 1)
    for net in (agent.actor, agent.critic):
        assert any("LayerNorm" in type(m).__name__ for m in net.modules()), type(net).__name__


@pytest.mark.parametrize(
    "loss, want",
    [
        ("ce", -math.log(0.1)),  # -sum t log q, q = (0.1, 0.1, 0.1, 0.1, 0.6)
        ("kl", math.log(5.0)),  # sum t log(t / q) = 2 * 0.5 * log(0.5 / 0.1)
        ("hellinger", 1.0 - 2.0 * math.sqrt(0.05)),  # 1 - sum sqrt(t q)
        ("wasserstein", 1.25),  # dz 0.5 * |CDF_q - CDF_t| = 0.5 * (0.4 + 0.8 + 0.7 + 0.6)
    ],
)
def test_each_categorical_loss_name_reaches_its_own_loss(loss, want):
    critic = CategoricalCritic(3, 1, (4,), -1.0, 1.0, 5, loss=loss, members=2)
    _constant_members(critic.net, [0.0, 0.0])
    with torch.no_grad():  # logits (0, 0, 0, 0, log 6) on the atoms -1, -0.5, 0, 0.5, 1
        critic.net.layers[-1].bias[:, 0, 4] = math.log(6.0)
    target = torch.tensor([[0.5, 0.5, 0.0, 0.0, 0.0]]).expand(2, 5)
    got, metrics = critic.loss(OBS, ACT, target)
    assert got.item() == pytest.approx(2 * want, abs=1e-6)  # summed over the 2 members of each one's batch mean
    assert metrics["q_mean"].item() == pytest.approx(0.5, abs=1e-6)  # (-1 - 0.5 + 0 + 0.5 + 6) / 10 per sample
    assert metrics["target_q_mean"].item() == pytest.approx(-0.75)
    assert metrics["edge_mass"].item() == pytest.approx(0.7)


def test_scalar_critic_actor_value_is_the_first_member_by_default():
    critic = ScalarCritic(3, 1, (4,))
    _constant_members(critic.net, [0.8, 0.3])
    torch.testing.assert_close(critic.q_value(OBS, ACT), torch.full((2,), 0.8))
    critic = ScalarCritic(3, 1, (4,), actor_reduce="min")
    _constant_members(critic.net, [0.8, 0.3])
    torch.testing.assert_close(critic.q_value(OBS, ACT), torch.full((2,), 0.3))


def test_sac_actor_sample_and_log_prob_by_hand():
    """u = mu + sigma eps, a = tanh(u), log pi = sum_i [log N(u_i; mu_i, sigma_i) - log(1 - tanh(u_i)^2)]."""
    actor = SquashedGaussianActor(3, 2, (4,))
    mu, sigma, eps = (0.2, -0.1), (0.5, 2.0), (1.0, -0.5)
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
        actor.mu.bias.copy_(torch.tensor(mu))
        actor.log_std.bias.copy_(torch.tensor(sigma).log())
    a, log_prob = actor.sample(torch.zeros(1, 3), torch.tensor([eps]))
    u = [m + s * e for m, s, e in zip(mu, sigma, eps)]  # 0.7, -1.1
    want = sum(
        -0.5 * ((ui - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi) - math.log(1 - math.tanh(ui) ** 2)
        for ui, m, s in zip(u, mu, sigma)
    )
    torch.testing.assert_close(a, torch.tensor([[math.tanh(u[0]), math.tanh(u[1])]]))
    assert log_prob.shape == (1,) and log_prob.item() == pytest.approx(want, abs=1e-5)


def test_sac_actor_layers():
    """A trunk of every hidden layer, each Linear -> (LayerNorm) -> ReLU, then the mu and log sigma heads."""
    actor = SquashedGaussianActor(3, 2, (8, 6, 4), layer_norm=True)
    linears = [m for m in actor.trunk.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 8), (8, 6), (6, 4)]
    kinds = [type(m).__name__ for m in actor.trunk.modules() if not isinstance(m, torch.nn.Sequential)]
    assert kinds == ["Linear", "LayerNorm", "ReLU"] * 3
    assert (
        (actor.mu.in_features, actor.mu.out_features)
        == (actor.log_std.in_features, actor.log_std.out_features)
        == (4, 2)
    )


def _categorical(members=2, twin_reduce="min", **kw) -> CategoricalCritic:
    return CategoricalCritic(3, 1, (4,), -1.0, 1.0, 5, members=members, twin_reduce=twin_reduce, **kw)


@pytest.mark.parametrize("reduce, want", [("min", 0.0), ("mean", 0.25)])
def test_twin_categorical_q_value_reduces_the_members(reduce, want):
    critic = _categorical(twin_reduce=reduce)
    _constant_members(critic.net, [0.0, 0.0])
    with torch.no_grad():  # member 0: (1, 1, 1, 1, 6) / 10 on -1 .. 1, Q = 0.5; member 1 uniform, Q = 0
        critic.net.layers[-1].bias[0, 0, 4] = math.log(6.0)
    torch.testing.assert_close(critic.q_value(OBS, ACT), torch.full((2,), want))


def test_categorical_loss_sums_members_of_batch_means_and_reports_edge_mass():
    critic = _categorical()
    _constant_members(critic.net, [0.0, 0.0])
    with torch.no_grad():  # both members (3, 1, 1, 1, 1) / 7: Q = (-3 - 0.5 + 0.5 + 1) / 7
        critic.net.layers[-1].bias[:, 0, 0] = math.log(3.0)
    obs, act = torch.zeros(3, 3), torch.zeros(3, 1)  # a batch of 3 beside 2 members
    target = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0]]).expand(3, 5)
    loss, metrics = critic.loss(obs, act, target)
    assert loss.item() == pytest.approx(2 * math.log(7.0), abs=1e-5)  # CE -log(1/7) per sample
    assert metrics["q_mean"].item() == pytest.approx(-2 / 7, abs=1e-6)
    assert metrics["edge_mass"].item() == pytest.approx(4 / 7, abs=1e-6)  # first atom 3/7 + last 1/7
    assert metrics["target_q_mean"].item() == pytest.approx(1.0)


def test_categorical_critic_defaults_and_members():
    critic = CategoricalCritic(3, 1, (4,), -1.0, 1.0, 5)
    assert (critic.members, critic.net.members, critic.twin_reduce) == (1, 1, "min")
    assert (critic.loss_name, critic.target_kind, critic.sigma_ratio) == ("ce", "c51", 0.75)
    assert not any("LayerNorm" in type(m).__name__ for m in critic.modules())
    with pytest.raises(QbinsError, match=r"^n_critics=3 is invalid for a categorical critic: allowed 1, 2$"):
        CategoricalCritic(3, 1, (4,), -1.0, 1.0, 5, members=3)


def test_categorical_agents_take_sigma_and_the_neutral_start_from_the_config():
    torch.manual_seed(0)
    sets = {"hidden": (4,), "v_min": -10.0, "v_max": 10.0, "num_atoms": 21, "target": "hl_gauss", "hl_gauss_sigma": 1.5}
    neutral = build_agent(
        resolve("ce", "Pendulum-v1", {**sets, "critic_init": "neutral", "critic_init_value": 3.0}), 3, 1
    )
    assert neutral.critic.sigma_ratio == 1.5
    obs, act = torch.randn(64, 3), torch.rand(64, 1) * 2 - 1
    q = neutral.critic.q_value(obs, act)
    assert (q - 3.0).abs().max().item() < 0.1  # a near-constant first prediction at critic_init_value
    default = build_agent(resolve("ce", "Pendulum-v1", {**sets, "critic_init": "default"}), 3, 1)
    assert (default.critic.q_value(obs, act) - 3.0).abs().min().item() > 1.0  # an untouched output layer


def test_agents_build_their_categorical_critic_from_the_config():
    sets = {"hidden": (4,), "loss": "hellinger", "target": "two_hot", "n_critics": 2, "twin_reduce": "mean"}
    critic = build_agent(resolve("ce", "Pendulum-v1", sets), 3, 1).critic
    assert (critic.loss_name, critic.target_kind, critic.members, critic.twin_reduce) == (
        "hellinger",
        "two_hot",
        2,
        "mean",
    )
