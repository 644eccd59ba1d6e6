"""Weights & Biases logging (``wandb=PROJECT``): the scalars TensorBoard gets, the config and the
summary; a study's runs as one group. A stand-in module checks what qbins hands W&B; the real
library runs in its offline mode (no network) where the extra is installed."""

import sys
import types

import pandas as pd
import pytest

import qbins
from qbins import io
from qbins.config import Config
from qbins.errors import QbinsError
from qbins.study import expand
from qbins.study.executors import run_population

TINY = dict(warmup_steps=100, batch_size=16, hidden=(16, 16), test_episodes=2, q_episodes=1, eval_every=200, threads=1)


class FakeRun:
    def __init__(self, **kwargs):
        self.kwargs, self.logged, self.summary, self.finished = kwargs, [], {}, []
        self.id = kwargs.get("id") or f"run{len(FakeWandb.runs)}"

    def log(self, data, step):
        self.logged.append((step, dict(data)))

    def finish(self, exit_code=0):
        self.finished.append(exit_code)


class FakeWandb(types.ModuleType):
    runs: list[FakeRun] = []

    def __init__(self):
        super().__init__("wandb")
        FakeWandb.runs = []
        self.Settings = lambda **kw: kw

    def init(self, **kwargs):
        run = FakeRun(**kwargs)
        FakeWandb.runs.append(run)
        return run


@pytest.fixture
def fake_wandb(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", FakeWandb())
    return FakeWandb


def test_a_run_logs_the_metrics_config_and_summary_to_wandb(tmp_path, fake_wandb):
    out = tmp_path / "r"
    run = qbins.train("ce", "Pendulum-v1", steps=400, out=out, progress=False, wandb="my-project", **TINY)
    [wb] = fake_wandb.runs
    kw = wb.kwargs
    assert kw["project"] == "my-project" and kw["name"] == "ce/Pendulum-v1/seed1" and kw["group"] is None
    assert kw["config"] == run.config.to_dict() == io.read_json(out / "config.json") and kw["dir"] == str(out)
    assert kw["id"] is None and kw["reinit"] == "create_new"
    logged = {(split_metric, step): v for step, d in wb.logged for split_metric, v in d.items()}
    rows = pd.read_csv(out / "metrics.csv")
    want = {(f"{r.split}/{r.metric}", r.step): r.value for r in rows.itertuples() if r.split != "test"}
    assert logged.keys() == want.keys() and all(logged[k] == pytest.approx(v) for k, v in want.items())
    assert {"train/return", "train/critic_loss", "eval/return_mean"} <= {k for k, _ in logged}
    steps = [s for s, _ in wb.logged]
    assert steps == sorted(steps)  # W&B drops a step lower than one already logged
    as_json = {k: None if isinstance(v, float) and v != v else v for k, v in wb.summary.items()}  # NaN: null
    assert as_json == io.read_json(out / "summary.json") and wb.finished == [0]


def test_a_resumed_run_continues_its_wandb_run(tmp_path, fake_wandb, monkeypatch):
    import qbins.training.loop as loop

    out, real = tmp_path / "r", loop._update_step

    def die(active, members, population):  # killed after the step-200 checkpoint
        if active[0].state.step == 250:
            raise KeyboardInterrupt
        real(active, members, population)

    monkeypatch.setattr(loop, "_update_step", die)
    sets = {**TINY, "checkpoint_every": 100}
    with pytest.raises(KeyboardInterrupt):
        qbins.train("sac", "Pendulum-v1", steps=400, out=out, progress=False, wandb="p", **sets)
    monkeypatch.setattr(loop, "_update_step", real)
    qbins.resume(out)
    first, second = fake_wandb.runs
    assert second.kwargs["id"] == first.id and second.kwargs["resume"] == "allow" and second.finished == [0]


def test_a_study_logs_each_run_as_its_own_wandb_run_in_one_group(tmp_path, fake_wandb):
    specs = expand(envs=["Pendulum-v1"], agents=["ce", "sac"], seeds=(1,), sets={**TINY, "steps": 300, "wandb": "p"})
    out = tmp_path / "my-study"
    for spec in specs:
        [result] = run_population([spec], str(out))
        assert result["status"] == "ok", result
    groups = {r.kwargs["group"] for r in fake_wandb.runs}
    names = sorted(r.kwargs["name"] for r in fake_wandb.runs)
    assert groups == {"my-study"} and names == ["Pendulum-v1/ce/seed_1", "Pendulum-v1/sac/seed_1"]


def test_wandb_without_the_extra_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    with pytest.raises(QbinsError, match=r'needs Weights & Biases: pip install -e "\.\[wandb\]"'):
        qbins.train("ce", "Pendulum-v1", steps=300, out=tmp_path / "r", progress=False, wandb="p", **TINY)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("name", ["a/b", "x:y", "what?"])
def test_a_wandb_project_name_w_and_b_refuses_is_refused(name):
    with pytest.raises(QbinsError, match=r"wandb=.* is invalid: a W&B project name cannot contain"):
        Config(wandb=name)


@pytest.mark.slow  # needs the wandb extra (CI's slow phase installs it)
def test_the_real_wandb_in_offline_mode_writes_the_run(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "r"
    qbins.train("ce", "Pendulum-v1", steps=400, out=out, progress=False, wandb="qbins-test", **TINY)
    [log] = list((out / "wandb").glob("offline-run-*/run-*.wandb"))
    data = log.read_bytes()
    for key in (b"train/return", b"train/critic_loss", b"eval/return_mean", b"eval_return_mean", b"ce/Pendulum-v1"):
        assert key in data, key
