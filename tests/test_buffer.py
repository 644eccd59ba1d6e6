import numpy as np
import torch

from qbins.buffer import STORED, ReplayBuffer, discounted_return_to_go


def test_discounted_return_to_go_by_hand():
    g = discounted_return_to_go(np.array([1.0, 2.0, 3.0]), 0.5)
    assert np.allclose(g, [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])
    assert discounted_return_to_go(np.array([]), 0.9).shape == (0,)


def test_discounted_return_to_go_is_scipys_lfilter_bit_for_bit():
    """The loop replaced ``lfilter([1], [1, -gamma], reversed rewards)``: committed studies' lower bounds
    and automatic supports depend on its exact numbers."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(0)
    for gamma in (0.0, 0.5, 0.99, 0.995, 1.0, float(rng.random())):
        for n in (1, 2, 200, 1000):
            r = rng.normal(size=n) * 100.0
            r = r.astype(np.float32) if n % 2 else r
            want = lfilter([1.0], [1.0, -gamma], r[::-1].astype(np.float64))[::-1]
            assert np.array_equal(discounted_return_to_go(r, gamma), want), (gamma, n)


def fill(buf, rewards, terminated):
    for i, r in enumerate(rewards):
        buf.add(np.zeros(2), np.zeros(1), r, np.ones(2), terminated and i == len(rewards) - 1)
    buf.end_episode(terminated)


def test_terminated_episode_gets_return_to_go_truncated_does_not():
    buf = ReplayBuffer(10, 2, 1, gamma=0.5)
    fill(buf, [1.0, 2.0, 3.0], terminated=False)  # truncated: no bound
    fill(buf, [1.0, 2.0, 3.0], terminated=True)
    assert torch.isinf(buf.return_to_go[:3]).all()
    assert torch.allclose(buf.return_to_go[3:6], torch.tensor([2.75, 3.5, 3.0]))
    assert buf.terminated[:6].tolist() == [0, 0, 0, 0, 0, 1]
    assert torch.equal(buf.next_obs[2], torch.ones(2))  # real final observation kept on truncation


def test_return_to_go_wraps_around_the_ring():
    buf = ReplayBuffer(4, 2, 1, gamma=1.0)
    fill(buf, [0.0, 0.0], terminated=False)  # slots 0, 1
    fill(buf, [1.0, 1.0, 1.0], terminated=True)  # slots 2, 3, 0
    assert len(buf) == 4 and buf.ptr == 1
    assert buf.return_to_go.tolist() == [1.0, -float("inf"), 3.0, 2.0]


def test_sample_shapes_and_seeded():
    buf = ReplayBuffer(100, 2, 1, gamma=0.99)
    fill(buf, list(range(50)), terminated=True)
    b1 = buf.sample(8, torch.Generator().manual_seed(0))
    b2 = buf.sample(8, torch.Generator().manual_seed(0))
    assert b1.obs.shape == (8, 2) and b1.act.shape == (8, 1) and b1.reward.shape == (8,)
    assert torch.equal(b1.reward, b2.reward)


def test_cpu_writes_round_as_torch_does_and_samples_gather_the_same_rows():
    """The CPU buffer stores through NumPy views: float64 inputs round to the float32 torch would
    make, and a sample is exactly the rows its indices name."""
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(8, 3, 2, gamma=0.9)
    rows = [(rng.normal(size=3), rng.normal(size=2), float(rng.normal()), rng.normal(size=3)) for _ in range(8)]
    for obs, act, r, nxt in rows:
        buf.add(obs, act, r, nxt, False)
    for i, (obs, act, r, nxt) in enumerate(rows):
        assert torch.equal(buf.obs[i], torch.as_tensor(obs, dtype=torch.float32))
        assert torch.equal(buf.act[i], torch.as_tensor(act, dtype=torch.float32))
        assert torch.equal(buf.next_obs[i], torch.as_tensor(nxt, dtype=torch.float32))
        assert buf.reward[i] == torch.tensor(r, dtype=torch.float32)
    batch = buf.sample(16, torch.Generator().manual_seed(1))
    idx = torch.randint(0, 8, (16,), generator=torch.Generator().manual_seed(1))
    for name, got in zip(batch._fields, batch):
        if name not in STORED:  # the n-step fields: absent from a one-step buffer's batches
            assert got is None, name
            continue
        assert torch.equal(got, getattr(buf, name)[idx]) and got.is_contiguous(), name


def test_resumed_buffer_keeps_writing_through_its_views():
    buf = ReplayBuffer(4, 2, 1, gamma=1.0)
    fill(buf, [1.0, 2.0], terminated=False)
    other = ReplayBuffer(4, 2, 1, gamma=1.0)
    other.load_state_dict(buf.state_dict())
    other.add(np.full(2, 7.0), np.ones(1), 5.0, np.full(2, 8.0), True)
    assert other.obs[2].tolist() == [7.0, 7.0] and other.reward[:3].tolist() == [1.0, 2.0, 5.0]
