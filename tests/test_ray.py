"""The Ray executor on a local 2-CPU Ray instance (slow: Ray takes a while to start)."""

import pandas as pd
import pytest

from qbins.study import expand, run_study
from tests.helpers import TINY_RUN

ray = pytest.importorskip("ray")


@pytest.mark.slow
def test_ray_executor_runs_grid(tmp_path):
    sets = TINY_RUN
    specs = expand(envs=["Pendulum-v1"], agents=["ce", "sac"], seeds=(1, 2), sets=sets)
    result = run_study(specs, tmp_path, executor="ray", workers=2, progress=False)
    assert result.failed == []
    index = pd.read_csv(tmp_path / "results.csv")
    assert len(index) == 4 and set(index.status) == {"ok"}
    assert all((s.path(tmp_path) / "summary.json").is_file() for s in specs)


@pytest.mark.slow
def test_ray_executor_runs_populations(tmp_path):
    """One Ray task per population: 3 seeds in populations of 2 and 1, each run in its own directory."""
    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1, 2, 3), sets=TINY_RUN)
    result = run_study(specs, tmp_path, executor="ray", workers=2, population=2, progress=False)
    assert result.failed == []
    index = pd.read_csv(tmp_path / "results.csv")
    assert sorted(index.seed) == [1, 2, 3] and sorted(index.population_size) == [1, 2, 2]
