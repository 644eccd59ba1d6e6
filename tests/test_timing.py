"""The timing study: its grid, its one-worker rule, what it records, and how the report finds it."""

import collections
import json
import os

import pytest

from qbins.analysis.load import load_study
from qbins.envs import PAPER_TASKS
from qbins.errors import QbinsError
from qbins.evaluation import machine_load
from qbins.study import expand, run_study
from qbins.study.grid import TIMING_LEARN_STEPS, TIMING_WARMUP
from qbins.training import LoopState, load_summary
from qbins.training.recording import sample_load
from tests.helpers import TINY_RUN


def test_timing_grid_is_the_papers_methods_on_its_tasks_for_fixed_learning_steps():
    specs = expand("timing")
    labels = collections.Counter((s.env, s.label) for s in specs)
    paper = [(e, a) for e in PAPER_TASKS for a in ("ce", "kl", "sac", "ctd4")]
    losses = [("Pendulum-v1", "ce_wasserstein"), ("Pendulum-v1", "ce_hellinger")]
    assert set(labels) == set(paper + losses) and set(labels.values()) == {3}  # seeds 1-3 each
    for s in specs:
        cfg = s.config()
        assert cfg.steps - cfg.warmup_steps == TIMING_LEARN_STEPS and cfg.warmup_steps == TIMING_WARMUP
        assert (cfg.episodes, cfg.eval_every, cfg.test_episodes, cfg.q_episodes) == (0, 0, 0, 0)
        assert cfg.compile is True and cfg.threads == 1
    # the user's flags replace its settings; a preset (another budget) does not mix with it
    assert {s.config().steps for s in expand("timing", steps=1_500)} == {1_500}
    with pytest.raises(QbinsError, match="--preset paper is not allowed with --study timing"):
        expand("timing", preset="paper")


def test_timing_study_runs_one_run_at_a_time(tmp_path):
    specs = expand("timing", envs=["Pendulum-v1"], agents=["ce"], seeds=[1], sets=TINY_RUN)
    for kw, bad in ((dict(workers=2), "--workers 2"), (dict(population=2), "--population 2")):
        with pytest.raises(QbinsError, match=f"one run at a time on an otherwise idle machine: {bad} is not allowed"):
            run_study(specs, tmp_path / "t", progress=False, study="timing", **kw)
    assert not (tmp_path / "t").exists()  # refused before anything is written


def test_a_timing_study_says_so_and_its_runs_record_the_machines_load(tmp_path):
    specs = expand("timing", envs=["Pendulum-v1"], agents=["ce"], seeds=[1], sets={**TINY_RUN, "compile": False})
    specs = [s for s in specs if s.label == "ce"]
    assert run_study(specs, tmp_path / "t", progress=False, study="timing").failed == []
    study = load_study(tmp_path / "t")
    assert study.studies == ("timing",)
    run = study.runs.iloc[0]
    assert run.load_samples >= 1 and run.cpu_count >= 1 and run.load_avg >= 0
    assert run.runnable_avg >= 1  # the run itself is runnable when it samples (Linux /proc/loadavg)
    # a second invocation of another study in the same directory keeps both names
    run_study(specs, tmp_path / "t", progress=False)
    assert json.loads((tmp_path / "t" / "study.json").read_text())["studies"] == ["timing", "main"]


def test_load_samples_average_over_the_run():
    state = LoopState()
    assert load_summary(state)["load_avg"] is None  # nothing sampled: no number
    for _ in range(3):
        sample_load(state)
    got = load_summary(state)
    load, runnable = machine_load()
    assert got["load_samples"] == 3 and got["load_avg"] >= 0
    if runnable is not None:
        assert got["runnable_avg"] >= 1


def test_compiled_updates_are_cached_in_a_documented_directory(monkeypatch, tmp_path):
    from qbins import fastpath

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert fastpath.inductor_cache_dir() == tmp_path / "cache" / "qbins" / "inductor"
    assert fastpath.decide_compile(False, "cpu", 50_000)[0] is False
    assert "TORCHINDUCTOR_CACHE_DIR" not in os.environ  # an eager run changes nothing
    assert fastpath.decide_compile(True, "cpu", 10)[0] is True
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "cache" / "qbins" / "inductor")
    assert (tmp_path / "cache" / "qbins" / "inductor").is_dir()
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))  # the user's own wins
    fastpath.decide_compile(True, "cpu", 10)
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "mine")


def test_a_populations_episode_time_is_divided_once_on_the_way_to_the_claims(monkeypatch):
    """make_report derives the per-run measures, then its claims() did again: S squared."""
    from pathlib import Path

    import pandas as pd
    import pytest

    from qbins.analysis import report
    from qbins.analysis.load import Study
    from qbins.analysis.tables import add_derived

    runs = pd.DataFrame(
        dict(
            env=["E"],
            label=["ce"],
            seed=[1],
            population_size=[2],
            learn_steps_per_s=[50.0],
            train_time_per_episode_s=[3.388],
        )
    )
    metrics = pd.DataFrame(columns=["env", "label", "seed", "split", "step", "episode", "metric", "value"])
    study = add_derived(Study(Path("."), runs, pd.DataFrame(), metrics, pd.DataFrame()))
    assert study.runs.train_time_per_episode_s.iloc[0] == pytest.approx(1.694)
    assert study.runs.s_per_step.iloc[0] == pytest.approx(0.01)
    seen = {}
    monkeypatch.setattr(report.claims_mod, "evaluate", lambda s, **kw: seen.setdefault("runs", s.runs))
    report.claims(study)  # as make_report calls it, on the derived study
    assert seen["runs"].train_time_per_episode_s.iloc[0] == pytest.approx(1.694)
    assert seen["runs"].s_per_step.iloc[0] == pytest.approx(0.01)
