"""The residual critic (``critic_blocks``, Simba's blocks): the forward pass on a hand-set network, its
shapes and parameter count, and every agent training, checkpointing and updating the same in the
eager and the pure (compiled-path) update."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import qbins
from qbins.agents import build_agent
from qbins.errors import QbinsError
from qbins.nets import EnsembleMLP, count_params


def _layer_norm(x):
    mu = x.mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(((x - mu) ** 2).mean(-1, keepdim=True) + 1e-5)


def test_one_block_by_hand():
    """x (1, 2) -> embed -> x + W2 relu(W1 LN(x) + b1) + b2 -> LN -> head, with weights set by hand."""
    net = EnsembleMLP(1, 2, 1, (2,), blocks=1)
    embed, up, down, head = net.layers
    with torch.no_grad():
        embed.weight.copy_(torch.tensor([[[1.0, 0.0], [0.0, 2.0]]]))  # (E, I, O): x @ W
        embed.bias.zero_()
    assert up.weight.shape == (1, 2, 8) and down.weight.shape == (1, 8, 2) and head.weight.shape == (1, 2, 1)
    with torch.no_grad():
        up.weight.copy_(torch.arange(16.0).reshape(1, 2, 8) / 10.0 - 0.5)
        up.bias.fill_(0.1)
        down.weight.copy_(torch.linspace(-1.0, 1.0, 16).reshape(1, 8, 2))
        down.bias.fill_(-0.2)
        head.weight.copy_(torch.tensor([[[3.0], [-1.0]]]))
        head.bias.fill_(0.5)
    x = torch.tensor([[0.3, -0.7]])
    e = x @ embed.weight[0]  # (1, 2): [0.3, -1.4]
    h = F.relu(_layer_norm(e) @ up.weight[0] + up.bias[0])
    r = e + h @ down.weight[0] + down.bias[0]
    want = _layer_norm(r) @ head.weight[0] + head.bias[0]
    assert torch.allclose(net(x), want.unsqueeze(0), atol=1e-6)
    # LN of a 2-vector is +-1: the residual stream's sign decides the head's input
    assert torch.allclose(_layer_norm(e), torch.tensor([[1.0, -1.0]]), atol=1e-4)


def test_shapes_members_and_parameter_count():
    net = EnsembleMLP(2, 5, 101, (64, 64), blocks=3)
    assert net(torch.zeros(7, 5)).shape == (2, 7, 101)  # (E, B, K)
    h = 64
    per_member = (5 * h + h) + 3 * ((h * 4 * h + 4 * h) + (4 * h * h + h) + 2 * h) + 2 * h + (h * 101 + 101)
    assert count_params(net) == 2 * per_member
    assert not math.isclose(count_params(EnsembleMLP(2, 5, 101, (64, 64))), count_params(net))


def test_the_residual_critic_is_refused_with_crossq():
    with pytest.raises(QbinsError, match=r"critic_blocks=2 with crossq=true is invalid"):
        qbins.make_config("sac_ce", "Pendulum-v1", critic_blocks=2, crossq=True)
    with pytest.raises(QbinsError, match=r"critic_blocks=-1 is invalid: must be >= 0"):
        qbins.make_config("sac_ce", "Pendulum-v1", critic_blocks=-1)


@pytest.mark.parametrize("name", ["sac_ce_recipe", "sac", "td3", "ctd4"])
def test_eager_and_pure_updates_agree_with_residual_critics(name):
    from tests.test_compiled import assert_same, pair, run

    eager, fn = pair(name, compile=False, critic_blocks=2)
    assert eager.critic.net.blocks == 2
    assert_same(eager, fn, run(eager), run(fn), atol=1e-6)


def test_a_residual_run_trains_resumes_and_starts_neutral(tmp_path):
    from tests.helpers import assert_same_run
    from tests.test_extend import BASE

    sets = {**BASE, "critic_blocks": 1, "keep_resume": True}
    run = qbins.train("sac_ce_recipe", "Pendulum-v1", steps=300, out=tmp_path / "a", progress=False, **sets)
    assert np.isfinite(run.summary["eval_return_mean"]) and run.agent.critic.net.blocks == 1
    head = build_agent(qbins.make_config("sac_ce_recipe", "Pendulum-v1", critic_blocks=1), 3, 1).critic.net.layers[-1]
    cfg = qbins.make_config("sac_ce_recipe", "Pendulum-v1", critic_blocks=1, critic_init="default")
    plain = build_agent(cfg, 3, 1).critic.net.layers[-1]
    assert head.weight.abs().max() < 0.01 * plain.weight.abs().max() * 1.5  # the neutral start shrank the head
    qbins.train("sac_ce_recipe", "Pendulum-v1", steps=150, out=tmp_path / "b", progress=False, **sets)
    qbins.resume(tmp_path / "b", steps=300, progress=False)
    assert_same_run(tmp_path / "a", tmp_path / "b", skip=("extended_from_steps",))


@pytest.mark.parametrize("name", ["sac_ce_recipe", "td3"])
def test_a_population_update_with_residual_critics_matches_each_agents_own(name):
    from qbins.config import resolve
    from tests.helpers import assert_population_matches_singles
    from tests.test_agents import batch

    cfg = resolve(name, "Pendulum-v1", {"hidden": (8,), "critic_blocks": 2})
    assert_population_matches_singles(cfg, batch, updates=2)
