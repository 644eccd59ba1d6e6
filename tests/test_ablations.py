"""The mechanism ablations of the MuJoCo recipe (docs/mujoco.md, "Why it helps"): each label must do
the one thing it names and nothing of the unablated agent's.

- ``sac_ce_scaled_obs_gamma_mse``: the categorical network regressed (MSE on its expected value to
  the scalar target clamped into the support), its gradient reaching every logit;
- ``sac_ln_scaled_obs_gamma_neutral``: the matched MSE control with a near-flat first Q;
- ``sac_ce_scaled_obs_gamma_two_hot`` / ``_c51``: the chosen agent with another target kind.
"""

import math
import warnings

import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.config import resolve
from qbins.critics import CategoricalCritic, ScalarCritic
from qbins.study.grid import RECIPE_ABLATIONS, RECIPE_VARIANTS, STUDIES
from tests.test_agents import batch
from tests.test_compiled import assert_same, pair, run

CHOSEN, CONTROL = "sac_ce_scaled_obs_gamma", "sac_ln_scaled_obs_gamma"


def _three_atom_critic(loss: str, bias=(0.0, 0.0, math.log(2.0))) -> CategoricalCritic:
    """A one-member critic on atoms (-1, 0, 1) whose output is the fixed logits ``bias``
    (output weights zero): p = (1/4, 1/4, 1/2), E[Z] = 0.25."""
    c = CategoricalCritic(2, 1, (4,), -1.0, 1.0, 3, loss=loss, target="hl_gauss")
    with torch.no_grad():
        c.net.layers[-1].weight.zero_()
        c.net.layers[-1].bias.copy_(torch.tensor(bias).view(1, 1, 3))
    return c


def test_mse_loss_is_half_the_squared_error_of_the_expected_value_by_hand():
    c = _three_atom_critic("mse")
    obs, act = torch.zeros(2, 2), torch.zeros(2, 1)
    loss, metrics = c.loss(obs, act, torch.tensor([1.25, -0.75]))  # errors -1 and +1
    assert loss.item() == pytest.approx(0.5)  # 0.5 * mean(1, 1)
    assert metrics["q_mean"].item() == pytest.approx(0.25) and metrics["target_q_mean"].item() == pytest.approx(0.25)
    loss, _ = c.loss(obs[:1], act[:1], torch.tensor([1.25]))
    loss.backward()
    # dL/dl_k = (E - y) p_k (z_k - E) = -p_k (z_k - 0.25): every logit gets its share
    want = torch.tensor([0.25 * 1.25, 0.25 * 0.25, -0.5 * 0.75])
    assert torch.allclose(c.net.layers[-1].bias.grad.view(3), want, atol=1e-6)


def test_ce_loss_of_the_same_critic_differs_from_mse():
    """The unablated loss on the same logits is the cross-entropy, not the regression."""
    c = _three_atom_critic("ce")
    target = torch.tensor([[0.0, 0.0, 1.0]])
    loss, _ = c.loss(torch.zeros(1, 2), torch.zeros(1, 1), target)
    assert loss.item() == pytest.approx(-math.log(0.5))


def test_mse_target_is_the_scalar_td_target_clamped_into_the_support():
    c = _three_atom_critic("mse")  # next E[Z'] = 0.25 under any input
    obs, act = torch.zeros(3, 2), torch.zeros(3, 1)
    reward, done = torch.tensor([0.1, 5.0, -5.0]), torch.zeros(3)
    y = c.target(obs, act, reward, done, 0.8)
    assert y.shape == (3,)
    assert torch.allclose(y, torch.tensor([0.1 + 0.8 * 0.25, 1.0, -1.0]))
    y = c.target(obs, act, reward, torch.ones(3), 0.8, next_bonus=torch.full((3,), 0.5))
    assert torch.allclose(y, torch.tensor([0.1, 1.0, -1.0]))  # terminal: the bonus does not enter


def test_mse_ablation_label_differs_from_the_chosen_agent_in_the_loss_alone():
    agent, sets = RECIPE_ABLATIONS[f"{CHOSEN}_mse"]
    cfg = resolve(agent, "Hopper-v4", sets)
    chosen = resolve(RECIPE_VARIANTS[CHOSEN][0], "Hopper-v4", RECIPE_VARIANTS[CHOSEN][1])
    assert cfg.loss == "mse" and chosen.loss == "ce"
    assert cfg.replace(loss="ce") == chosen
    built, ref = build_agent(cfg, 11, 3), build_agent(chosen, 11, 3)
    assert type(built.critic) is CategoricalCritic and built.critic.atoms.numel() == 101
    assert built.params_critic() == ref.params_critic()


def test_mse_ablation_gradient_reaches_all_101_logits_and_starts_neutral():
    agent, sets = RECIPE_ABLATIONS[f"{CHOSEN}_mse"]
    cfg = resolve(agent, "Hopper-v4", {**sets, "hidden": (32, 32)})
    torch.manual_seed(0)
    a = build_agent(cfg, 3, 1)
    q = a.critic.q_value(torch.randn(256, 3), torch.rand(256, 1) * 2 - 1)
    assert q.std().item() < 1e-3  # the neutral start is kept
    b = batch(seed=0)
    loss, _ = a.critic.loss(b.obs, b.act, torch.randn(b.obs.shape[0]).clamp(-5, 5))
    loss.backward()
    g = a.critic.net.layers[-1].weight.grad  # (E, H, K)
    assert (g.abs().sum((0, 1)) > 0).all() and g.shape[-1] == 101


def test_scalar_neutral_start_by_hand():
    torch.manual_seed(0)
    c = ScalarCritic(3, 1, (8,), members=2)
    w = c.net.layers[-1].weight.clone()
    c.init_neutral(2.5)
    assert torch.equal(c.net.layers[-1].weight, w * 0.01)
    assert torch.equal(c.net.layers[-1].bias, torch.full_like(c.net.layers[-1].bias, 2.5))
    c.init_neutral()
    assert torch.equal(c.net.layers[-1].bias, torch.zeros_like(c.net.layers[-1].bias))


def _q_spread_over_actions(label: str) -> float:
    agent, sets = {**RECIPE_VARIANTS, **RECIPE_ABLATIONS}[label]
    torch.manual_seed(0)
    a = build_agent(resolve(agent, "Hopper-v4", sets), 11, 3)
    obs = torch.randn(1, 11).expand(1024, 11)
    with torch.no_grad():
        return a.critic.q_value(obs, torch.rand(1024, 3) * 2 - 1).std().item()


def test_neutral_control_starts_flat_over_actions_where_the_control_does_not():
    agent, sets = RECIPE_ABLATIONS["sac_ln_scaled_obs_gamma_neutral"]
    assert agent == "sac" and dict(sets) == {**RECIPE_VARIANTS[CONTROL][1], "critic_init": "neutral"}
    flat, control = _q_spread_over_actions("sac_ln_scaled_obs_gamma_neutral"), _q_spread_over_actions(CONTROL)
    assert control > 0.05 and flat < 0.02 * control


def test_target_kind_labels_change_the_target_alone():
    chosen = resolve(RECIPE_VARIANTS[CHOSEN][0], "Hopper-v4", RECIPE_VARIANTS[CHOSEN][1])
    for kind in ("two_hot", "c51"):
        agent, sets = RECIPE_ABLATIONS[f"{CHOSEN}_{kind}"]
        cfg = resolve(agent, "Hopper-v4", sets)
        assert cfg.target == kind and cfg.replace(target="hl_gauss") == chosen


def test_ablations_run_from_the_recipe_study_and_are_not_screening_candidates():
    from qbins.analysis.recipe import matched_control, recipe_candidates

    labels = [lab for lab, _, _ in STUDIES["recipe"]((), "Hopper-v4")]
    assert set(RECIPE_ABLATIONS) <= set(labels)
    assert not set(RECIPE_ABLATIONS) & set(recipe_candidates())
    # the committed controls keep their settings: the neutral start is not a matched setting
    assert matched_control(CHOSEN)[0] == CONTROL
    assert "critic_init" not in RECIPE_VARIANTS[CONTROL][1]


def test_neutral_start_is_read_by_scalar_critics_and_not_by_the_gaussian_one():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        qbins.make_config("sac", "Pendulum-v1", critic_init="neutral")
        qbins.make_config("td3", "Pendulum-v1", critic_init="neutral")
    with pytest.warns(UserWarning, match="critic_init"):
        qbins.make_config("ctd4", "Pendulum-v1", critic_init="neutral")


def test_mse_compiled_update_matches_eager():
    eager, fn = pair("sac_ce", compile=False, loss="mse")
    assert_same(eager, fn, run(eager), run(fn), atol=1e-6)


@pytest.mark.parametrize("env", ["Hopper-v4", "HalfCheetah-v5", "Pendulum-v1", "LunarLanderContinuous-v3"])
def test_the_recipe_agent_is_sac_ce_with_the_recipe(env):
    """``sac_ce_recipe`` resolves to the chosen variant's config (its agent name aside) on tasks with
    and without a hand-set support, and user settings still override it."""
    named = resolve("sac_ce_recipe", env)
    chosen = resolve(*RECIPE_VARIANTS[CHOSEN][:1], env, RECIPE_VARIANTS[CHOSEN][1])
    assert named.replace(agent="sac_ce") == chosen
    assert named.support == "scaled" and named.num_atoms == 101 and named.obs_norm and named.init_alpha == 0.01
    assert resolve("sac_ce_recipe", env, {"gamma": 0.9}).gamma == 0.9
    assert resolve("sac_ce", env).replace(agent="sac_ce_recipe") != named  # sac_ce keeps its own meaning


def test_the_recipe_plan_reads_the_ablations_as_their_rule_was_written():
    """The study's plan (docs/studies/mujoco-recipe/plan.toml) is the ablations' rule: from the pooled
    outcomes of P(C > M), P(C > N), P(N > M), P(S > M) and P(C > S), the conclusions that hold are
    those the rule written before the runs gives, case by case."""
    from pathlib import Path

    from qbins.analysis.plan import load_plan
    from qbins.analysis.recipe import standing
    from qbins.analysis.verdict import conclusion_holds

    assert (standing(0.55, 0.9), standing(0.1, 0.45), standing(0.4, 0.6)) == ("above", "below", "level")
    plan = load_plan(Path(__file__).resolve().parents[1] / "docs" / "studies" / "mujoco-recipe")
    rule = [
        c
        for c in plan.conclusions
        if c.id in {"loss-helps", "loss-and-network", "network-not-loss", "start-helps", "start-explains"}
    ]
    assert len(rule) == 5

    def holding(**pooled):
        base = {"gap": "above", "loss": "level", "network": "level", "start": "level", "start-gap": "above"}
        got = {**base, **{k.replace("_", "-"): v for k, v in pooled.items()}}
        return {c.id for c in rule if conclusion_holds(c, lambda cid, part: got[cid])}

    assert holding(gap="level", loss="above", start="above") == set()  # no gap: nothing explains it
    assert holding() == set()  # inconclusive
    assert holding(loss="above") == {"loss-helps"}
    assert holding(network="above") == {"network-not-loss"}
    assert holding(network="above", loss="below") == set()  # N ahead of C: not this reading
    assert holding(loss="above", network="above") == {"loss-helps", "loss-and-network"}
    assert holding(start="above") == {"start-helps"}
    assert holding(start="above", start_gap="level") == {"start-helps", "start-explains"}
    assert holding(loss="above", start="above") == {"loss-helps", "start-helps"}


def test_mse_loss_sums_the_members_batch_means():
    """Two members: each member's 0.5 mean squared error over the batch, summed over members."""
    c = CategoricalCritic(2, 1, (4,), -1.0, 1.0, 3, loss="mse", target="hl_gauss", members=2)
    with torch.no_grad():
        c.net.layers[-1].weight.zero_()
        c.net.layers[-1].bias.copy_(torch.tensor([[[0.0, 0.0, math.log(2.0)]], [[0.0, 0.0, 0.0]]]))
    # member 0: E = 0.25; member 1: E = 0; targets 1.25 and 0.25
    loss, _ = c.loss(torch.zeros(2, 2), torch.zeros(2, 1), torch.tensor([1.25, 0.25]))
    want = 0.5 * (1.0**2 + 0.0**2) / 2 + 0.5 * (1.25**2 + 0.25**2) / 2
    assert loss.item() == pytest.approx(want)


def test_the_scalar_neutral_start_is_centred_at_critic_init_value():
    a = build_agent(
        resolve("sac", "Pendulum-v1", {"critic_init": "neutral", "critic_init_value": 2.5, "hidden": (8,)}), 3, 1
    )
    assert torch.equal(a.critic.net.layers[-1].bias, torch.full_like(a.critic.net.layers[-1].bias, 2.5))
    assert torch.equal(a.critic_target.net.layers[-1].bias, a.critic.net.layers[-1].bias)
