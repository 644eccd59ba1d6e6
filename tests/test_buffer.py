import numpy as np
import torch

from qbins.buffer import ReplayBuffer, discounted_return_to_go


def test_discounted_return_to_go_by_hand():
    g = discounted_return_to_go(np.array([1.0, 2.0, 3.0]), 0.5)
    assert np.allclose(g, [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])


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
