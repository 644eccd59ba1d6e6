"""Hand-computed cases of the scalar-target encodings (two-hot, HL-Gauss) and the extra losses."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm, wasserstein_distance

from qbins.functional.categorical import cross_entropy, hellinger, hl_gauss, kl_divergence, two_hot, wasserstein

Z5 = torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0], dtype=torch.float64)  # dz = 1


def th(v, z=Z5):
    return two_hot(torch.tensor([v], dtype=z.dtype), z)[0]


def test_two_hot_on_an_atom_puts_all_mass_there():
    assert th(2.0).tolist() == [0, 0, 1, 0, 0]


def test_two_hot_halfway_splits_evenly():
    assert th(2.5).tolist() == [0, 0, 0.5, 0.5, 0]
    assert torch.allclose(th(0.25), torch.tensor([0.75, 0.25, 0, 0, 0], dtype=torch.float64))


def test_two_hot_at_and_beyond_both_ends():
    assert th(0.0).tolist() == [1, 0, 0, 0, 0] and th(-7.0).tolist() == [1, 0, 0, 0, 0]
    assert th(4.0).tolist() == [0, 0, 0, 0, 1] and th(99.0).tolist() == [0, 0, 0, 0, 1]


def test_two_hot_float32_end_atom_exact():
    z = torch.linspace(-1000.0, 0.0, 51)
    out = two_hot(z[-1:].clone(), z)[0]
    assert out[-1] == 1 and out[:-1].sum() == 0


def test_two_hot_mean_is_the_value():
    z = torch.linspace(-10, 10, 21, dtype=torch.float64)
    v = torch.linspace(-10, 10, 97, dtype=torch.float64)
    assert torch.allclose(two_hot(v, z) @ z, v)


def test_hl_gauss_against_the_normal_cdf_by_hand():
    sigma = 0.75
    y = 1.3
    edges = np.array([-0.5, 0.5, 1.5, 2.5, 3.5, 4.5])
    p = np.diff(norm.cdf((edges - y) / sigma))
    p /= p.sum()
    out = hl_gauss(torch.tensor([y], dtype=torch.float64), Z5, sigma)[0].numpy()
    np.testing.assert_allclose(out, p, rtol=1e-12)
    assert out.sum() == pytest.approx(1.0)


def test_hl_gauss_small_sigma_is_one_bin():
    out = hl_gauss(torch.tensor([2.1, 3.0], dtype=torch.float64), Z5, 1e-3)
    assert torch.allclose(out, torch.tensor([[0, 0, 1, 0, 0], [0, 0, 0, 1, 0]], dtype=torch.float64), atol=1e-12)


def test_hl_gauss_clamps_beyond_the_ends():
    lo = hl_gauss(torch.tensor([-50.0], dtype=torch.float64), Z5, 0.75)
    assert torch.allclose(lo, hl_gauss(torch.tensor([0.0], dtype=torch.float64), Z5, 0.75))
    hi = hl_gauss(torch.tensor([50.0], dtype=torch.float64), Z5, 0.75)
    assert hi[0].argmax() == 4 and hi.sum() == pytest.approx(1.0)


def test_hl_gauss_mean_is_the_value_well_inside():
    z = torch.linspace(-100, 100, 101, dtype=torch.float64)  # dz = 2
    v = torch.linspace(-80, 80, 41, dtype=torch.float64)
    out = hl_gauss(v, z, 0.75 * 2)
    assert torch.allclose(out @ z, v, atol=1e-6)


def _logits(p):
    return torch.log(torch.as_tensor(p, dtype=torch.float64))


def test_hellinger_against_the_formula():
    p, q = np.array([0.1, 0.2, 0.7, 0.0]), np.array([0.25, 0.25, 0.25, 0.25])
    direct = 1 - np.sum(np.sqrt(p * q))
    out = hellinger(_logits(q)[None], torch.tensor(p)[None])
    assert out.item() == pytest.approx(direct, rel=1e-12)
    same = hellinger(_logits(q)[None], torch.tensor(q)[None])
    assert same.item() == pytest.approx(0.0, abs=1e-12)


def test_hellinger_gradient_is_finite_where_the_target_is_zero():
    logits = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[1.0, 0, 0, 0, 0]] * 3, dtype=torch.float64)
    hellinger(logits, target).sum().backward()
    assert torch.isfinite(logits.grad).all()


@pytest.mark.parametrize("seed", range(5))
def test_wasserstein_against_scipy(seed):
    rng = np.random.default_rng(seed)
    z = np.linspace(-3.0, 5.0, 9)
    p, q = rng.dirichlet(np.ones(9)), rng.dirichlet(np.ones(9))
    ref = wasserstein_distance(z, z, u_weights=q, v_weights=p)
    out = wasserstein(_logits(q)[None], torch.tensor(p)[None], torch.tensor(z))
    assert out.item() == pytest.approx(ref, rel=1e-10)


def test_wasserstein_of_two_point_masses_is_their_distance():
    z = torch.linspace(0, 10, 11, dtype=torch.float64)
    p = torch.zeros(1, 11, dtype=torch.float64)
    p[0, 2] = 1
    q = torch.full((1, 11), 1e-30, dtype=torch.float64)
    q[0, 7] = 1
    assert wasserstein(torch.log(q), p, z).item() == pytest.approx(5.0, rel=1e-9)


def test_losses_are_zero_at_the_target_and_positive_elsewhere():
    q = torch.softmax(torch.randn(4, 6, dtype=torch.float64), -1)
    z = torch.linspace(0, 5, 6, dtype=torch.float64)
    for loss in (hellinger, lambda lg, t: wasserstein(lg, t, z)):
        assert torch.allclose(loss(torch.log(q), q), torch.zeros(4, dtype=torch.float64), atol=1e-12)
        other = torch.softmax(torch.randn(4, 6, dtype=torch.float64), -1)
        assert (loss(torch.log(q), other) > 0).all()
    assert math.isfinite(cross_entropy(torch.log(q), q).sum().item())


def test_two_hot_on_a_support_whose_bins_are_not_one_wide():
    """dz = 0.5: the value's position in bins is (v - z_0) / dz (a support with dz = 1 cannot tell / from *)."""
    z = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0], dtype=torch.float64)
    out = two_hot(torch.tensor([0.25, -0.875], dtype=torch.float64), z)
    want = torch.tensor([[0, 0, 0.5, 0.5, 0], [0.75, 0.25, 0, 0, 0]], dtype=torch.float64)
    assert torch.allclose(out, want)


def test_every_loss_gives_one_value_per_sample_by_hand():
    """A batch of two different samples: each loss is per sample, over the atoms only."""
    logits = torch.tensor([[0.0, 0.0], [0.0, math.log(3.0)]], dtype=torch.float64)  # q = [1/2, 1/2], [1/4, 3/4]
    target = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    z = torch.tensor([0.0, 2.0], dtype=torch.float64)  # dz = 2
    ce = torch.tensor([math.log(2.0), -math.log(0.75)], dtype=torch.float64)
    assert torch.allclose(cross_entropy(logits, target), ce)
    assert torch.allclose(kl_divergence(logits, target), ce)  # one-hot targets: no entropy
    assert torch.allclose(hellinger(logits, target), torch.tensor([1 - math.sqrt(0.5), 1 - math.sqrt(0.75)]).double())
    # W1 = dz * |CDF_q - CDF_target| at the first atom: 2 * |0.5 - 1|, 2 * |0.25 - 0|
    assert torch.allclose(wasserstein(logits, target, z), torch.tensor([1.0, 0.5], dtype=torch.float64))


@pytest.mark.parametrize("name", ["cross_entropy", "kl_divergence", "hellinger", "wasserstein", "expectation"])
def test_an_ensembles_logits_give_each_member_its_own_values(name):
    """The critics pass (E, B, K) logits, E members against one (B, K) target (critics.py: ``_loss``,
    ``q_value``): each member's (B,) row must be that member's own 2-D result, the softmax and the sum
    over the atoms only. mutmut's ``dim=-1`` -> ``dim=+1`` survived every 2-D test (axis 1 is the last
    axis there) while in 3-D it is the batch axis."""
    from qbins.functional import categorical as cat

    torch.manual_seed(0)
    z = cat.support(-2.0, 2.0, 5).double()
    logits = torch.randn(2, 3, 5, dtype=torch.float64)  # (E, B, K), E, B, K all different
    target = torch.softmax(torch.randn(3, 5, dtype=torch.float64), -1)  # (B, K)
    if name == "expectation":
        both = cat.expectation(logits, z)
        by_hand = [[sum(math.exp(v) * zk for v, zk in zip(row, z.tolist())) / sum(math.exp(v) for v in row)
                    for row in member.tolist()] for member in logits]  # fmt: skip
        assert both.shape == (2, 3) and torch.allclose(both, torch.tensor(by_hand, dtype=torch.float64))
        return
    fn = getattr(cat, name)
    extra = (z,) if name == "wasserstein" else ()
    both = fn(logits, target, *extra)  # (E, B)
    assert both.shape == (2, 3)
    for e in range(2):
        assert torch.allclose(both[e], fn(logits[e], target, *extra))
    assert not torch.allclose(both[0], both[1])  # the members' logits differ, so do their losses
