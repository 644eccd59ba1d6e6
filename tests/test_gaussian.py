"""CTD4 maths: sequential Kalman fusion (both rules) and the Gaussian KL."""

import math

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from qbins.functional.gaussian import fuse, gaussian_kl


def t(*rows):
    return torch.tensor(rows, dtype=torch.float64).reshape(len(rows), 1)  # (N, B=1)


def test_kalman_two_equal_sigmas_halve_the_variance():
    mu, sigma = fuse(t(1.0, 3.0), t(2.0, 2.0), method="kalman")
    assert torch.allclose(mu, torch.tensor([2.0], dtype=torch.float64))
    assert torch.allclose(sigma.square(), torch.tensor([2.0], dtype=torch.float64))  # 4 / 2


def test_interpolated_two_equal_sigmas_keep_the_variance():
    # K = 1/2: sigma^2 = (1/2) 4 + (1/2) 4 + 1e-6
    mu, sigma = fuse(t(1.0, 3.0), t(2.0, 2.0))
    assert torch.allclose(mu, torch.tensor([2.0], dtype=torch.float64))
    assert torch.allclose(sigma.square(), torch.tensor([4.0 + 1e-6], dtype=torch.float64))


def test_sequential_three_critics_by_hand():
    mu, sigma = t(0.0, 4.0, 8.0), t(1.0, 1.0, 2.0)
    # kalman: (0,1)+(4,1) -> K=1/2, m=2, v=1/2; then +(8,4): K=1/9, m=2+6/9, v=4/9
    m, s = fuse(mu, sigma, method="kalman")
    assert math.isclose(m.item(), 2 + 6 / 9) and math.isclose(s.item() ** 2, 4 / 9)
    # interpolated: v1 = 1 + 1e-6, K2 = v1/(v1+4), m = 2 + 6 K2, v = (1-K2) v1 + 4 K2 + 1e-6
    v1 = 1.0 + 1e-6
    k2 = v1 / (v1 + 4.0)
    m, s = fuse(mu, sigma, method="interpolated")
    assert math.isclose(m.item(), 2 + 6 * k2) and math.isclose(s.item() ** 2, (1 - k2) * v1 + 4 * k2 + 1e-6)


def test_order_of_critics_matters_for_interpolated_not_for_kalman():
    mu, sigma = t(0.0, 4.0, 8.0), t(1.0, 1.0, 2.0)
    rev = (mu.flip(0), sigma.flip(0))
    mi, si = fuse(mu, sigma)
    mr, sr = fuse(*rev)
    assert not torch.allclose(mi, mr) and not torch.allclose(si, sr)
    # the pure Kalman rule is the precision-weighted product: commutative
    mk, sk = fuse(mu, sigma, method="kalman")
    mk2, sk2 = fuse(*rev, method="kalman")
    assert torch.allclose(mk, mk2) and torch.allclose(sk, sk2)
    prec = sigma.square().reciprocal()
    assert torch.allclose(mk, (prec * mu).sum(0) / prec.sum(0))


def test_fuse_batched_shapes_and_bad_method():
    mu, sigma = torch.randn(3, 7), torch.rand(3, 7) + 0.1
    m, s = fuse(mu, sigma)
    assert m.shape == (7,) and s.shape == (7,)
    with pytest.raises(ValueError, match="allowed interpolated, kalman"):
        fuse(mu, sigma, method="average")


def test_gaussian_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mp, mq = torch.randn(50, generator=g), torch.randn(50, generator=g)
    sp, sq = torch.rand(50, generator=g) + 0.05, torch.rand(50, generator=g) + 0.05
    expected = kl_divergence(Normal(mp, sp), Normal(mq, sq))
    assert torch.allclose(gaussian_kl(mp, sp, mq, sq), expected, atol=1e-5)
    assert torch.allclose(gaussian_kl(mp, sp, mp, sp), torch.zeros(50), atol=1e-6)
