"""The Ray executor on a local 2-CPU Ray instance (slow: Ray takes a while to start)."""

import pandas as pd
import pytest

from qbins.study import expand, run_study

ray = pytest.importorskip("ray")


@pytest.mark.slow
def test_ray_executor_runs_grid(tmp_path):
    sets = dict(
        steps=250,
        warmup_steps=100,
        batch_size=16,
        hidden=(16, 16),
        test_episodes=1,
        q_episodes=1,
        eval_every=0,
        buffer_size=500,
    )
    specs = expand(envs=["Pendulum-v1"], agents=["ce", "sac"], seeds=(1, 2), sets=sets)
    result = run_study(specs, tmp_path, executor="ray", workers=2, progress=False)
    assert result.failed == []
    index = pd.read_csv(tmp_path / "results.csv")
    assert len(index) == 4 and set(index.status) == {"ok"}
    assert all((s.path(tmp_path) / "summary.json").is_file() for s in specs)
