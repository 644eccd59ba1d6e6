"""The linear learning-rate decay (``lr_end_scale``): the schedule on hand-computed steps, and each
update path (eager, pure, population) scaling the actor's and critics' Adam steps, never the
temperature's."""

import copy

import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.agents.compiled import PopulationUpdate
from qbins.errors import QbinsError
from qbins.training.episodes import lr_scale
from tests.test_agents import batch


def test_the_scale_is_one_at_the_first_update_the_end_scale_at_the_last_and_linear_between():
    cfg = qbins.make_config("sac", "Pendulum-v1", steps=20, warmup_steps=10, lr_end_scale=0.5)
    assert lr_scale(cfg, 5) == 1.0  # warm-up: no updates, the start value
    assert lr_scale(cfg, 11) == 1.0  # the first update
    assert lr_scale(cfg, 15) == pytest.approx(1 - 0.5 * 4 / 9)
    assert lr_scale(cfg, 20) == pytest.approx(0.5)  # the last update
    assert lr_scale(cfg, 30) == pytest.approx(0.5)  # past the budget (an extended run's schedule ends)
    assert lr_scale(cfg.replace(lr_end_scale=1.0), 15) == 1.0
    assert lr_scale(cfg.replace(lr_end_scale=0.0), 20) == 0.0


def test_the_end_scale_must_not_be_negative():
    with pytest.raises(QbinsError, match=r"lr_end_scale=-0.5 is invalid: must be >= 0"):
        qbins.make_config("sac", "Pendulum-v1", lr_end_scale=-0.5)


def _agents(name, mode, n=1):
    cfg = qbins.make_config(name, "Pendulum-v1", hidden=(16, 16), lr_end_scale=0.5)
    torch.manual_seed(0)
    first = build_agent(cfg, 3, 1)
    agents = [first] + [copy.deepcopy(first) for _ in range(n - 1)]
    if mode == "pure":
        for a in agents:
            a.enable_compile(compile=False)
    return agents


def _update(agents, mode, b):
    torch.manual_seed(7)
    if mode == "population":
        pop = PopulationUpdate(agents, compile=False)
        pop([a.update_inputs(b) for a in agents])
    else:
        for a in agents:
            torch.manual_seed(7)
            a.update(b)


def _snapshot(agent):
    return {n: p.detach().clone() for n, p in agent.named_parameters()}


@pytest.mark.parametrize("mode", ["eager", "pure", "population"])
@pytest.mark.parametrize("name", ["sac", "ce"])
def test_a_zero_scale_freezes_the_actor_and_critics_but_not_the_temperature(name, mode):
    agents = _agents(name, mode, n=2 if mode == "population" else 1)
    before = _snapshot(agents[0])
    for a in agents:
        a.set_lr_scale(0.0)
    _update(agents, mode, batch(seed=1))
    after = _snapshot(agents[0])
    for n in before:
        if n == "log_alpha":
            assert not torch.equal(before[n], after[n]), "the temperature's learning rate must not decay"
        else:
            assert torch.equal(before[n], after[n]), n


@pytest.mark.parametrize("mode", ["eager", "pure", "population"])
@pytest.mark.parametrize("name", ["sac", "ce"])
def test_the_first_critic_step_is_proportional_to_the_scale(name, mode):
    """Adam's step is linear in its learning rate for given gradients: on the first update (same
    parameters, same batch and draws) the critic moves 0.25 times as far at scale 0.25 as at 1."""
    n = 2 if mode == "population" else 1
    full, quarter = _agents(name, mode, n), _agents(name, mode, n)
    start = _snapshot(full[0])
    for agents, s in ((full, 1.0), (quarter, 0.25)):
        if mode == "population":
            pop = PopulationUpdate(agents, compile=False)
        for a in agents:
            a.set_lr_scale(s)
        torch.manual_seed(7)
        if mode == "population":
            pop([a.update_inputs(batch(seed=1)) for a in agents])
        else:
            agents[0].update(batch(seed=1))
    got_full, got_quarter = _snapshot(full[0]), _snapshot(quarter[0])
    critic = [k for k in start if k.startswith("critic.")]
    assert critic
    for k in critic:
        d_full, d_quarter = got_full[k] - start[k], got_quarter[k] - start[k]
        assert d_full.abs().max() > 0, k
        torch.testing.assert_close(d_quarter, 0.25 * d_full, rtol=1e-3, atol=1e-9)


def test_a_run_ends_with_the_end_scale(tmp_path):
    sets = dict(hidden=(16,), warmup_steps=200, eval_every=0, test_episodes=1, q_episodes=0, lr_end_scale=0.5)
    run = qbins.train("sac", "Pendulum-v1", steps=400, out=tmp_path / "r", progress=False, compile=False, **sets)
    agent = run.agent
    assert agent.lr_scale.item() == pytest.approx(0.5)
    assert agent.critic_opt.param_groups[0]["lr"] == pytest.approx(1.5e-4)
    assert agent.actor_opt.param_groups[0]["lr"] == pytest.approx(1.5e-4)
    assert agent.alpha_opt.param_groups[0]["lr"] == pytest.approx(3e-4)
    assert qbins.load(tmp_path / "r").config.lr_end_scale == 0.5


def test_a_population_run_ends_with_the_end_scale(tmp_path):
    from qbins.training import train_population

    sets = dict(hidden=(16,), warmup_steps=200, eval_every=0, test_episodes=1, q_episodes=0, lr_end_scale=0.5)
    cfgs = [qbins.make_config("sac", "Pendulum-v1", seed=s, steps=400, compile=False, **sets) for s in (1, 2)]
    out = train_population(cfgs, [tmp_path / "a", tmp_path / "b"], progress=False)
    for _, agent in out:
        assert agent.lr_scale.item() == pytest.approx(0.5)
