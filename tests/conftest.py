import os
import tempfile
import warnings

import pytest
import torch

import qbins


@pytest.fixture
def tiny():
    """Overrides for a fast training run on Pendulum (small nets, short warm-up)."""
    return dict(
        steps=400,
        warmup_steps=100,
        batch_size=32,
        hidden=(32, 32),
        eval_every=200,
        eval_episodes=1,
        test_episodes=2,
        buffer_size=1000,
    )


def pytest_configure(config):
    # tests write only to temporary directories: compiled updates are cached there, not in ~/.cache/qbins
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchinductor_qbins_tests"))
    # compile=auto decides from the fixed rule in tests, not from what earlier tests measured
    os.environ.setdefault("QBINS_COMPILE_COSTS", "")
    torch.set_num_threads(1)  # tests share 2 cores with each other and with background jobs
    warnings.filterwarnings("ignore", message=".*precision lowered.*")


@pytest.fixture
def train_tiny(tiny):
    def run(agent="ce", env="Pendulum-v1", out=None, **kw):
        return qbins.train(agent, env, out=out, **{**tiny, **kw})

    return run
