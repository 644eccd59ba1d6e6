"""n-step returns (``n_step``): the buffer's n-step batch on a hand-built trajectory, the SAC target
with its intermediate entropy bonuses, the categorical projection with a per-sample discount, and
the eager and pure updates agreeing."""

import math

import pytest
import torch

import qbins
from qbins.agents import build_agent
from qbins.buffer import Batch, ReplayBuffer
from qbins.errors import QbinsError
from qbins.functional import categorical as cat

G = 0.9


def _trajectory(capacity=16, n_step=3):
    """Transitions 0-3: an episode that terminates; 4-5: one truncated by its time limit; 6-7: one
    still running. Transition t has obs t, reward 10 t + 1 (so sums are readable), next_obs t + 0.5."""
    buf = ReplayBuffer(capacity, 1, 1, G, n_step=n_step)
    for t in range(8):
        buf.add([t], [0.0], 10 * t + 1, [t + 0.5], terminated=t == 3)
        if t == 3:
            buf.end_episode(terminated=True)
        if t == 5:
            buf.end_episode(terminated=False)
    return buf


def test_the_n_step_batch_of_a_hand_built_trajectory():
    b = _trajectory()._n_step(torch.tensor([0, 1, 2, 3, 4, 5, 6, 7]))
    r = [10 * t + 1 for t in range(8)]
    # steps in each return: 3, 3, 2 (the episode terminates at 3), 1, 2 (truncated at 5), 1, 2 (7 is the latest), 1
    m = [3, 3, 2, 1, 2, 1, 2, 1]
    want_reward = [r[0] + G * r[1] + G**2 * r[2], r[1] + G * r[2] + G**2 * r[3], r[2] + G * r[3], r[3],
                   r[4] + G * r[5], r[5], r[6] + G * r[7], r[7]]  # fmt: skip
    assert torch.allclose(b.reward, torch.tensor(want_reward), rtol=1e-6)
    last = [2, 3, 3, 3, 5, 5, 7, 7]
    assert b.next_obs.squeeze(1).tolist() == [t + 0.5 for t in last]
    assert b.terminated.tolist() == [0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    assert torch.allclose(b.discount, torch.tensor([G**k for k in m]), rtol=1e-6)
    assert b.obs.squeeze(1).tolist() == list(range(8)) and torch.isinf(b.return_to_go[4:]).all()
    assert b.mid_obs.shape == (8, 2, 1) and b.mid_obs[0].squeeze(1).tolist() == [1.0, 2.0]
    want_w = [[G, G**2], [G, G**2], [G, 0], [0, 0], [G, 0], [0, 0], [G, 0], [0, 0]]
    assert torch.allclose(b.mid_weight, torch.tensor(want_w), rtol=1e-6)


def test_the_lower_bound_stays_the_return_to_go_of_the_sampled_transition():
    b = _trajectory()._n_step(torch.tensor([0, 2]))
    r = [1, 11, 21, 31]
    assert torch.allclose(b.return_to_go, torch.tensor([r[0] + G * r[1] + G**2 * r[2] + G**3 * r[3], r[2] + G * r[3]]))


def test_n_step_returns_follow_the_ring_across_its_end_and_stop_at_the_newest_transition():
    buf = ReplayBuffer(5, 1, 1, G, n_step=3)
    for t in range(7):  # slots 0, 1 are overwritten by transitions 5, 6; slot 1 (transition 6) is the latest
        buf.add([t], [0.0], 1.0, [t + 0.5], terminated=False)
    b = buf._n_step(torch.tensor([4, 0, 1]))  # transitions 4, 5, 6
    assert b.next_obs.squeeze(1).tolist() == [6.5, 6.5, 6.5]
    assert torch.allclose(b.reward, torch.tensor([1 + G + G**2, 1 + G, 1.0]))
    assert b.mid_obs[0].squeeze(1).tolist() == [5.0, 6.0]


def test_an_overwritten_episode_end_no_longer_stops_a_return():
    buf = ReplayBuffer(3, 1, 1, G, n_step=2)
    buf.add([0], [0.0], 1.0, [0.5], terminated=False)
    buf.end_episode(terminated=False)  # slot 0 ends an episode ...
    for t in range(1, 4):  # ... until transition 3 overwrites it, in the middle of the next episode
        buf.add([t], [0.0], 1.0, [t + 0.5], terminated=False)
    buf.add([4], [0.0], 1.0, [4.5], terminated=False)  # slot 1; slot 0 (transition 3) goes on to it
    assert buf._n_step(torch.tensor([0])).next_obs.item() == 4.5


def test_one_step_sampling_is_unchanged_and_the_buffer_state_keeps_the_episode_ends():
    buf = _trajectory(n_step=1)
    b = buf.sample(4, torch.Generator().manual_seed(0))
    assert b.discount is None and b.mid_obs is None and b.mid_weight is None
    copy = ReplayBuffer(16, 1, 1, G, n_step=3)
    copy.load_state_dict(buf.state_dict())
    assert torch.equal(copy.episode_end, buf.episode_end) and copy.episode_end[[3, 5]].all()
    assert copy.episode_end.sum() == 2


def test_a_per_sample_discount_projects_each_row_as_its_own_gamma_would():
    torch.manual_seed(0)
    support = torch.linspace(-10, 10, 21)
    probs = torch.softmax(torch.randn(3, 21), -1)
    r, d = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([0.0, 0.0, 1.0])
    gammas = torch.tensor([0.9, 0.729, 0.81])
    got = cat.project(probs, r, d, gammas, support)
    for i in range(3):
        want = cat.project(probs[i : i + 1], r[i : i + 1], d[i : i + 1], gammas[i].item(), support)
        assert torch.allclose(got[i], want[0], atol=1e-6)


def _n_step_batch(seed=0, n=3, b=6):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, 3, generator=g),
        act=torch.rand(b, 1, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, 3, generator=g),
        terminated=torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0, 0.0])[:b],
        return_to_go=torch.full((b,), -math.inf),
        discount=torch.tensor([G**3, G**2, G, G**3, G, G**2])[:b],
        mid_obs=torch.randn(b, n - 1, 3, generator=g),
        mid_weight=torch.tensor([[G, G**2], [G, 0], [0, 0], [G, G**2], [0, 0], [G, 0]])[:b],
    )


def test_the_sac_n_step_target_unrolls_the_soft_bellman_equation():
    """y = R - alpha sum_k w_k log pi(a_k|s_k) + gamma^m (1 - d) (min_j Q'(s_m, a') - alpha log pi(a'|s_m))."""
    torch.manual_seed(0)
    agent = build_agent(qbins.make_config("sac", "Pendulum-v1", hidden=(16,), n_step=3, compile=False), 3, 1)
    batch, alpha = _n_step_batch(), torch.tensor(0.3)
    eps_next, eps_mid = torch.randn(6, 1), torch.randn(6, 2, 1)
    y = agent._target(batch, alpha, eps_next, eps_mid)
    with torch.no_grad():
        a_next, lp_next = agent.actor.sample(batch.next_obs, eps_next)
        q_next = agent.critic_target(batch.next_obs, a_next).min(0).values
        bonus = torch.zeros(6)
        for i in range(6):
            for k in range(2):
                _, lp = agent.actor.sample(batch.mid_obs[i, k : k + 1], eps_mid[i, k : k + 1])
                bonus[i] += batch.mid_weight[i, k] * -alpha * lp[0]
        want = batch.reward + bonus + batch.discount * (1 - batch.terminated) * (q_next - alpha * lp_next)
    assert torch.allclose(y, want, atol=1e-5)
    assert not torch.allclose(bonus, torch.zeros(6))  # the entropy bonuses count


@pytest.mark.parametrize("name", ["td3", "ce", "ctd4"])
def test_the_deterministic_agents_bootstrap_with_gamma_to_the_m(name):
    torch.manual_seed(0)
    agent = build_agent(qbins.make_config(name, "Pendulum-v1", hidden=(16,), n_step=3, gamma=G, compile=False), 3, 1)
    batch = _n_step_batch()
    noise = torch.zeros_like(batch.act)
    one_step = batch._replace(discount=None, mid_obs=None, mid_weight=None)
    y, y1 = agent._target(batch, noise), agent._target(one_step, noise)
    y, y1 = (y[0], y1[0]) if isinstance(y, tuple) else (y, y1)
    if y.dim() == 2:  # a categorical target: compare expected values
        y, y1 = (y * agent.critic.atoms).sum(-1), (y1 * agent.critic.atoms).sum(-1)
    r = batch.reward
    scaled = (y - r) / (y1 - r).where((y1 - r).abs() > 1e-6, torch.ones(6))  # gamma^m / gamma where not done
    live = batch.terminated == 0
    if name == "ce":  # the projection clamps into the support: check it moved only
        assert not torch.allclose(y[live], y1[live])
    else:
        assert torch.allclose(scaled[live], batch.discount[live] / G, rtol=1e-4)


@pytest.mark.parametrize("name", ["sac", "td3", "sac_ce"])
def test_eager_and_pure_n_step_updates_agree(name):
    from tests.test_compiled import assert_same, pair

    eager, fn = pair(name, compile=False, n_step=3)
    torch.manual_seed(123)
    m_eager = [eager.update(_n_step_batch(seed=i)) for i in range(3)]
    torch.manual_seed(123)
    m_fn = [fn.update(_n_step_batch(seed=i)) for i in range(3)]
    assert_same(eager, fn, m_eager, m_fn, atol=1e-6)


@pytest.mark.parametrize("name", ["sac", "ce"])
def test_a_population_n_step_update_matches_each_agents_own(name):
    """The vmapped update of 2 seeds on n-step batches (and, for sac, intermediate-state noise)
    equals each seed's own functional update."""
    from qbins.config import resolve
    from tests.helpers import assert_population_matches_singles

    cfg = resolve(name, "Pendulum-v1", {"hidden": (8,), "n_step": 3, "gamma": G, "v_min": -5.0, "v_max": 5.0})
    assert_population_matches_singles(cfg, _n_step_batch, updates=2)


def test_n_step_must_be_a_positive_integer():
    with pytest.raises(QbinsError, match=r"n_step=0 is invalid: must be a positive integer"):
        qbins.make_config("sac", "Pendulum-v1", n_step=0)


def test_a_run_with_n_step_trains_and_records_it(tmp_path):
    sets = dict(hidden=(16,), warmup_steps=200, eval_every=300, eval_episodes=1, test_episodes=1, n_step=3)
    run = qbins.train("sac", "Pendulum-v1", steps=600, out=tmp_path / "r", progress=False, **sets)
    assert run.config.n_step == 3 and qbins.load(tmp_path / "r").config.n_step == 3
    assert math.isfinite(run.summary["eval_return_mean"])


@pytest.mark.slow  # two compilations (about a minute)
@pytest.mark.parametrize("name", ["sac", "sac_ce"])
def test_compiled_and_eager_n_step_updates_agree(name):
    """torch.compile'd n-step updates (4, on batches with intermediate states) give the eager
    update's parameters to compiled-kernel rounding, as the 1-step updates do (1e-5)."""
    from tests.test_compiled import assert_same, pair

    eager, fn = pair(name, compile=True, n_step=3)
    torch.manual_seed(123)
    m_eager = [eager.update(_n_step_batch(seed=i)) for i in range(4)]
    torch.manual_seed(123)
    m_fn = [fn.update(_n_step_batch(seed=i)) for i in range(4)]
    assert_same(eager, fn, m_eager, m_fn, atol=1e-5)
