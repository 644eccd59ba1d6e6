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


@pytest.mark.slow
def test_a_two_node_cluster_without_a_shared_disk_loses_nothing(tmp_path):
    """A real local cluster: a head without CPUs and a worker node that does not see the study
    directory (``QBINS_RAY_SHARED=0``, its own temp directory). Every run's files reach the driver's
    directory; the worker node killed mid-study and a fresh one added, the study still finishes every
    run; rerun, it trains nothing again; the results equal a one-machine study's, bit for bit."""
    import shutil
    import tempfile
    import threading
    import time
    from pathlib import Path

    from ray.cluster_utils import Cluster

    from qbins.study.executors import RAY_SHARED_ENV, RAY_TOKEN_FILE
    from tests.helpers import assert_same_run

    specs = expand(envs=["Pendulum-v1"], agents=["ce", "sac"], seeds=(1, 2), sets={**TINY_RUN, "steps": 800})
    local = run_study(specs, tmp_path / "local", workers=2, progress=False)
    assert local.failed == []
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    ray.init(address=cluster.address, log_to_driver=False)  # the driver on the head, before any worker node
    node_args = dict(num_cpus=2, env_vars={RAY_SHARED_ENV: "0"})
    short = Path(tempfile.mkdtemp(prefix="qr", dir="/tmp"))  # Ray's socket paths must stay under 108 bytes
    worker = cluster.add_node(temp_dir=str(short / "a"), **node_args)
    out, box = tmp_path / "cluster", {}
    try:
        study = threading.Thread(
            target=lambda: box.setdefault(
                "r", run_study(specs, out, executor="ray", address=cluster.address, progress=False)
            )
        )
        study.start()
        deadline = time.monotonic() + 300
        while not any(out.rglob("summary.json")) and time.monotonic() < deadline:
            time.sleep(0.2)
        cluster.remove_node(worker)  # mid-study: its unfinished runs are retried elsewhere, from the start
        cluster.add_node(temp_dir=str(short / "b"), **node_args)
        study.join(timeout=600)
        assert box["r"].failed == []
        for s in specs:  # the files came back to the driver: the node trained in a folder of its own
            assert all((s.path(out) / f).is_file() for f in ("config.json", "metrics.csv", "summary.json"))
            assert not (s.path(out) / "tb").exists()
        assert not (out / RAY_TOKEN_FILE).exists()
        before = {s.name: (s.path(out) / "summary.json").read_bytes() for s in specs}
        again = run_study(specs, out, executor="ray", address=cluster.address, progress=False)
        assert again.failed == [] and {s.name: (s.path(out) / "summary.json").read_bytes() for s in specs} == before
    finally:
        ray.shutdown()
        cluster.shutdown()
        shutil.rmtree(short, ignore_errors=True)
    for s in specs:
        assert_same_run(s.path(tmp_path / "local"), s.path(out), skip=("resumed", "cpu", "torch_threads"))
