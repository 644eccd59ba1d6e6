"""Hand-computed cases and properties of qbins.functional.categorical."""

import pytest
import torch

from qbins.functional.categorical import cross_entropy, expectation, kl_divergence, project, support

Z5 = torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0])  # v_min 0, v_max 4, dz 1


def proj(p, r, d=0.0, gamma=1.0, z=Z5, bound=None):
    p = torch.tensor([p], dtype=z.dtype)
    lb = None if bound is None else torch.tensor([bound], dtype=z.dtype)
    return project(p, torch.tensor([r], dtype=z.dtype), torch.tensor([d]), gamma, z, lb)[0]


def test_support_refuses_fewer_than_two_atoms():
    with pytest.raises(ValueError, match="num_atoms=1 is invalid: need at least 2 atoms"):
        support(0.0, 1.0, 1)


def test_support_matches_algorithm_1():
    z = support(-1000.0, 0.0, 51)
    assert z.shape == (51,)
    assert z[0] == -1000.0 and z[-1] == 0.0
    assert torch.allclose(z[1] - z[0], torch.tensor(20.0))
    with pytest.raises(ValueError, match="v_min"):
        support(1.0, 1.0, 51)


def test_identity_r0_gamma1():
    p = [0.1, 0.2, 0.3, 0.25, 0.15]
    assert torch.allclose(proj(p, 0.0), torch.tensor(p))


def test_shift_by_exactly_one_atom_clamps_top():
    # Tz = z + 1 = [1, 2, 3, 4, 5] -> clamped to [1, 2, 3, 4, 4]
    out = proj([0.1, 0.2, 0.3, 0.2, 0.2], 1.0)
    assert torch.allclose(out, torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4]))


def test_terminal_lands_exactly_on_atom_keeps_all_mass():
    out = proj([0.1, 0.2, 0.3, 0.2, 0.2], 2.0, d=1.0)
    assert torch.equal(out, torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))


def test_terminal_between_atoms_splits_linearly():
    out = proj([0.2] * 5, 2.25, d=1.0)
    assert torch.allclose(out, torch.tensor([0.0, 0.0, 0.75, 0.25, 0.0]))


@pytest.mark.parametrize("r,atom", [(-10.0, 0), (10.0, 4)])
def test_clamps_at_both_ends(r, atom):
    out = proj([0.2] * 5, r, d=1.0)
    expected = torch.zeros(5)
    expected[atom] = 1.0
    assert torch.equal(out, expected)


def test_gamma_half_contracts_toward_zero():
    # Tz = 0.5 z = [0, .5, 1, 1.5, 2]: atom0 .2 + .1, atom1 .1 + .2 + .1, atom2 .1 + .2
    out = proj([0.2] * 5, 0.0, gamma=0.5)
    assert torch.allclose(out, torch.tensor([0.3, 0.4, 0.3, 0.0, 0.0]))


def test_lower_bound_applied_before_projection():
    # Tz = max(z, 2.5) = [2.5, 2.5, 2.5, 3, 4]
    out = proj([0.2] * 5, 0.0, bound=2.5)
    assert torch.allclose(out, torch.tensor([0.0, 0.0, 0.3, 0.5, 0.2]))
    # -inf means no bound
    assert torch.allclose(proj([0.2] * 5, 0.0, bound=-float("inf")), torch.full((5,), 0.2))


def _naive_project(p, r, d, gamma, z, lb):
    """Per-sample, per-atom reference loop (the textbook C51 projection with the l == u fix)."""
    b_, k = p.shape
    out = torch.zeros_like(p)
    dz = (z[-1] - z[0]) / (k - 1)
    for b in range(b_):
        for i in range(k):
            tz = r[b] + gamma * z[i] * (1 - d[b])
            tz = max(tz, lb[b])
            tz = min(max(tz, z[0]), z[-1])
            pos = (tz - z[0]) / dz
            lo, hi = int(torch.floor(pos)), int(torch.ceil(pos))
            if lo == hi:
                out[b, lo] += p[b, i]
            else:
                out[b, lo] += p[b, i] * (hi - pos)
                out[b, hi] += p[b, i] * (pos - lo)
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_random_inputs_conserve_mass_and_match_reference(dtype):
    g = torch.Generator().manual_seed(0)
    b, k = 64, 51
    z = support(-1000.0, 0.0, k, dtype=dtype)
    p = torch.softmax(torch.randn(b, k, generator=g, dtype=dtype) * 3, -1)
    r = -20 * torch.rand(b, generator=g, dtype=dtype)
    r[:8] = -torch.arange(8, dtype=dtype) * 20.0  # rewards that land exactly on atoms
    d = (torch.rand(b, generator=g) < 0.3).to(dtype)
    lb = torch.where(
        torch.rand(b, generator=g) < 0.5,
        -600 * torch.rand(b, generator=g, dtype=dtype),
        torch.full((b,), -float("inf"), dtype=dtype),
    )
    out = project(p, r, d, 0.99, z, lb)
    assert out.dtype == dtype and out.shape == (b, k)
    assert (out >= 0).all()
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(out.sum(-1), torch.ones(b, dtype=dtype), atol=tol)
    assert torch.allclose(out, _naive_project(p, r, d, 0.99, z, lb), atol=tol)


def test_projection_preserves_expected_value_inside_support():
    # Linear interpolation keeps the mean of the shifted distribution when nothing is clamped.
    z = support(-10.0, 10.0, 21, dtype=torch.float64)
    p = torch.softmax(torch.randn(16, 21, dtype=torch.float64), -1)
    r = torch.rand(16, dtype=torch.float64) * 0.5
    out = project(p, r, torch.zeros(16), 0.5, z)
    assert torch.allclose(out @ z, r + 0.5 * (p @ z))


def test_losses_from_log_softmax():
    logits = torch.tensor([[1.0, 2.0, 3.0]])
    target = torch.tensor([[0.0, 0.5, 0.5]])
    log_q = torch.log_softmax(logits, -1)
    ce = -(0.5 * log_q[0, 1] + 0.5 * log_q[0, 2])
    assert torch.allclose(cross_entropy(logits, target), ce.reshape(1))
    kl = 0.5 * (torch.log(torch.tensor(0.5)) - log_q[0, 1]) + 0.5 * (torch.log(torch.tensor(0.5)) - log_q[0, 2])
    assert torch.allclose(kl_divergence(logits, target), kl.reshape(1))  # 0 log 0 = 0 at the first atom
    # CE = KL + H(target)
    assert torch.allclose(cross_entropy(logits, target) - kl_divergence(logits, target), torch.log(torch.tensor([2.0])))
    # huge logits stay finite (log_softmax, not log(softmax))
    assert torch.isfinite(cross_entropy(torch.tensor([[0.0, 1000.0, -1000.0]]), target)).all()


def test_expectation():
    assert torch.allclose(expectation(torch.zeros(2, 5), Z5), torch.tensor([2.0, 2.0]))
