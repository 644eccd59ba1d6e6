"""Population training: S seeds of one config in one process (``qbins.training.train_population``).

Properties: a population of one is the single run, bit for bit; seed k's results do not depend
on which seeds share its population; resume works per population; a failing seed stops alone;
the study writes a population's runs exactly as single runs.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest
import torch

import qbins
import tests.faulty_envs  # noqa: F401  (registers the faulty envs)
from qbins.errors import QbinsError
from qbins.study import expand, run_study
from qbins.training import DivergedError, train, train_population
from tests.helpers import assert_population_matches_singles
from tests.test_agents import batch

TINY = dict(
    steps=600,
    warmup_steps=200,
    hidden=(32, 32),
    batch_size=32,
    eval_every=300,
    eval_episodes=1,
    test_episodes=2,
    q_episodes=1,
    threads=1,
    compile=False,
)


def cfg(agent="ce", seed=1, env="Pendulum-v1", **kw):
    return qbins.make_config(agent, env, seed=seed, **{**TINY, **kw})


def rows(path):
    """metrics.csv without its wall-clock columns and time metrics (timings differ run to run)."""
    d = pd.read_csv(path / "metrics.csv").drop(columns="wall_time_s")
    return d[~d.metric.str.endswith("time_s")].reset_index(drop=True)


def params(path):
    return torch.load(path / "checkpoint.pt", weights_only=True)["state_dict"]


def assert_same_run(a, b):
    pd.testing.assert_frame_equal(rows(a), rows(b))
    pa, pb = params(a), params(b)
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)


def test_population_of_one_is_the_single_run(tmp_path):
    summary, _ = train(cfg(), tmp_path / "single", progress=False)
    [(pop_summary, _)] = train_population([cfg()], [tmp_path / "pop"], progress=False)
    assert_same_run(tmp_path / "single", tmp_path / "pop")
    assert set(summary) == set(pop_summary) and pop_summary["population_size"] == 1
    same = ("eval_return_mean", "q_mae", "update_steps", "total_steps", "episodes")
    assert all(summary[k] == pop_summary[k] for k in same)


@pytest.mark.parametrize("agent", ["ce", "td3", "sac"])
def test_seed_results_do_not_depend_on_the_other_seeds(tmp_path, agent):
    """Seed 1 beside seed 2 (first) and beside seed 3 (second): the same run, bit for bit."""
    a = train_population([cfg(agent, 1), cfg(agent, 2)], [tmp_path / "a1", tmp_path / "a2"], progress=False)
    b = train_population([cfg(agent, 3), cfg(agent, 1)], [tmp_path / "b3", tmp_path / "b1"], progress=False)
    assert_same_run(tmp_path / "a1", tmp_path / "b1")
    assert a[0][0]["eval_return_mean"] == b[1][0]["eval_return_mean"]
    assert a[1][0]["eval_return_mean"] != a[0][0]["eval_return_mean"]  # and the seeds do differ
    assert a[0][0]["population_size"] == 2 and a[0][0]["update_steps"] == 400


def test_population_run_directory_is_a_single_runs(tmp_path):
    train(cfg(seed=2), tmp_path / "single", progress=False)
    train_population([cfg(seed=1), cfg(seed=2)], [tmp_path / "p1", tmp_path / "p2"], progress=False)
    files = {p.name for p in (tmp_path / "single").iterdir()}
    assert {p.name for p in (tmp_path / "p2").iterdir()} == files
    single = json.loads((tmp_path / "single" / "summary.json").read_text())
    pop = json.loads((tmp_path / "p2" / "summary.json").read_text())
    assert set(single) == set(pop)
    # a seed's checkpoint holds its own tensors, not the whole population's stack
    size = (tmp_path / "p2" / "checkpoint.pt").stat().st_size
    assert size < 1.2 * (tmp_path / "single" / "checkpoint.pt").stat().st_size
    run = qbins.load(tmp_path / "p2")
    assert run.evaluate(episodes=2, seed=1_000_002).shape == (2,)


@pytest.mark.parametrize("name", ["ce", "sac", "ctd4"])
def test_one_population_update_matches_each_agents_own(name):
    """The vmapped update of 3 agents equals each agent's own functional update on its own inputs
    (up to the rounding of differently shaped matmul kernels)."""
    agents, singles = assert_population_matches_singles(cfg(name), batch, seeds=(1, 2, 3))
    for a, s in zip(agents, singles):
        assert a.n_updates == 3
        # each agent's optimiser state is a view of its slice of the population's (what checkpoints save)
        for key, value in a.critic_opt.state_dict()["state"].items():
            twin = s.critic_opt.state_dict()["state"][key]
            assert torch.allclose(value["exp_avg_sq"], twin["exp_avg_sq"], atol=1e-8) and value["step"] == twin["step"]


def _interrupt_at(monkeypatch, step: int):
    """Make the training loop stop (as Ctrl-C would, unsaved since the last checkpoint) at ``step``;
    returns the real update step, to put back."""
    import qbins.training.loop as loop

    real = loop._update_step

    def interrupt(active, members, population):
        if active[0].state.step == step:
            raise KeyboardInterrupt
        real(active, members, population)

    monkeypatch.setattr(loop, "_update_step", interrupt)
    return real


def test_population_resumes_bit_identical(tmp_path, monkeypatch):
    """Interrupted after its step-400 checkpoint, the population resumes and ends as if never stopped."""
    import qbins.training.loop as loop

    cfgs = [cfg(seed=1, checkpoint_every=200), cfg(seed=2, checkpoint_every=200)]
    train_population(cfgs, [tmp_path / "u1", tmp_path / "u2"], progress=False)
    real = _interrupt_at(monkeypatch, 450)
    with pytest.raises(KeyboardInterrupt):
        train_population(cfgs, [tmp_path / "r1", tmp_path / "r2"], progress=False)
    assert (tmp_path / "r1" / "resume.pt").is_file() and not (tmp_path / "r1" / "summary.json").exists()
    monkeypatch.setattr(loop, "_update_step", real)
    train_population(cfgs, [tmp_path / "r1", tmp_path / "r2"], progress=False, resume=True)
    assert_same_run(tmp_path / "u1", tmp_path / "r1")
    assert_same_run(tmp_path / "u2", tmp_path / "r2")


def test_a_diverging_seed_stops_alone(tmp_path):
    env = "tests.faulty_envs:NaNRewardPendulum-v0"  # seed 2's training env returns NaN from step 150
    out = train_population([cfg(seed=1, env=env), cfg(seed=2, env=env)], [tmp_path / "s1", tmp_path / "s2"])
    assert isinstance(out[1][0], DivergedError) and "non-finite reward" in str(out[1][0])
    assert isinstance(out[0][0], dict) and (tmp_path / "s1" / "summary.json").is_file()
    assert not (tmp_path / "s2" / "summary.json").exists()


def test_population_configs_must_differ_only_in_seed(tmp_path):
    with pytest.raises(QbinsError, match="differ only in seed: critic_lr"):
        train_population([cfg(seed=1), cfg(seed=2, critic_lr=1e-3)])
    with pytest.raises(QbinsError, match="seeds must differ"):
        train_population([cfg(seed=1), cfg(seed=1)])


def test_study_with_populations_writes_and_resumes_runs(tmp_path):
    sets = {k: v for k, v in TINY.items() if k != "threads"}
    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1, 2, 3), sets=sets)
    res = run_study(specs, tmp_path / "st", workers=1, population=2, progress=False)
    assert not res.failed and len(res.rows) == 3
    table = pd.read_csv(tmp_path / "st" / "results.csv")
    assert sorted(table.seed) == [1, 2, 3] and set(table.population_size) == {1, 2}
    again = run_study(specs, tmp_path / "st", workers=1, population=2, progress=False)  # all finished: skipped
    assert [r["status"] for r in again.rows] == ["ok"] * 3


def test_bad_population_size_is_one_line(tmp_path):
    with pytest.raises(QbinsError, match="--population 0 is invalid"):
        run_study(expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1,)), tmp_path, population=0)


def test_report_charges_a_population_seed_its_share_of_the_wall_time():
    from pathlib import Path

    from qbins.analysis.load import Study
    from qbins.analysis.report import add_derived

    runs = pd.DataFrame(
        dict(env="E", label=["ce", "ce"], seed=[1, 2], learn_steps_per_s=[100.0, 25.0], population_size=[1, 4])
    )
    metrics = pd.DataFrame(columns=["env", "label", "seed", "split", "metric", "value", "episode"])
    out = add_derived(Study(Path("."), runs, pd.DataFrame(), metrics, pd.DataFrame())).runs
    assert out.s_per_step.tolist() == [0.01, 0.01]  # 25 steps/s for each of 4 seeds = 100 seed-steps/s


def _actor_steps(agent) -> int:
    return int(max(float(s["step"]) for s in agent.actor_opt.state.values()))


@pytest.mark.parametrize("agent", ["td3", "ctd4", "ce_plus"])
@pytest.mark.parametrize("fault", ["diverges", "episode_budget"])
def test_a_seed_that_stops_first_never_decides_the_others_actor_updates(tmp_path, agent, fault):
    # seed 2 stops first and sits first in the population: at step 150 (NaN reward), or at its
    # 2-episode budget at step 100 (its episodes last 50 steps, the others' 200)
    if fault == "diverges":
        env, kw = "tests.faulty_envs:NaNRewardPendulum-v0", dict(steps=350)
    else:
        env, kw = "tests.faulty_envs:ShortPendulum-v0", dict(steps=400, episodes=2)
    kw.update(warmup_steps=50, eval_every=0)
    if agent == "ce_plus":  # a custom task: give the support Pendulum's, as its preset does
        kw.update(v_min=-1000.0, v_max=0.0)
    mixed = train_population([cfg(agent, 2, env, **kw), cfg(agent, 1, env, **kw)], [tmp_path / "a2", tmp_path / "a1"])
    healthy = train_population([cfg(agent, 3, env, **kw), cfg(agent, 1, env, **kw)], [tmp_path / "b3", tmp_path / "b1"])
    (_, survivor), (_, beside_healthy) = mixed[1], healthy[1]
    n = kw["steps"] - kw["warmup_steps"]
    assert survivor.n_updates == n and _actor_steps(survivor) == n // survivor.cfg.policy_delay
    assert _actor_steps(beside_healthy) == n // beside_healthy.cfg.policy_delay
    assert isinstance(mixed[0][0], DivergedError) if fault == "diverges" else mixed[0][0]["episodes"] == 2
    assert_same_run(tmp_path / "a1", tmp_path / "b1")


def test_a_population_layout_never_leaves_a_worker_idle():
    from qbins.study.runner import group_populations

    def sizes(agents, population, workers, seeds=8):
        specs = expand(envs=["Pendulum-v1"], agents=agents, seeds=tuple(range(1, seeds + 1)), sets=TINY)
        groups = group_populations(specs, population, workers)
        assert sorted(s.name for g in groups for s in g) == sorted(s.name for s in specs)  # every run, once
        assert all(len({(s.env, s.label) for s in g}) == 1 for g in groups)  # one (task, agent) each
        return sorted(len(g) for g in groups)

    assert sizes(["ce"], 8, 1) == [8]
    assert sizes(["ce"], 8, 2) == [4, 4]  # one population per core, not one population of 8 beside an idle core
    assert sizes(["ce"], 3, 2) == [2, 2, 2, 2]  # one size for all (3 + 3 + 2 would make seeds 7-8 differ)
    assert sizes(["ce"], 4, 2, seeds=30) == [3] * 10
    assert sizes(["ce"], 4, 2, seeds=7) == [3, 4]  # no size from 2 to 4 divides 7: as even as it can be
    assert sizes(["ce"], 8, 16) == [1] * 8  # more cores than seeds: single-seed runs
    assert sizes(["ce", "sac"], 8, 2) == [8, 8]  # two populations already fill two cores


def test_unequal_populations_are_named():
    from qbins.study.runner import group_populations, unequal_populations

    ce = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=tuple(range(1, 8)), sets=TINY)
    sac = expand(envs=["Pendulum-v1"], agents=["sac"], seeds=(1, 2, 3, 4), sets=TINY)
    [line] = unequal_populations(group_populations(ce + sac, 4, 2))  # ce: 4 + 3; sac: 4
    assert line.startswith("Pendulum-v1/ce: populations of 4, 3 seeds (a seed's numbers depend on its population")


def test_a_population_with_ragged_episodes_checkpoints_on_time_and_resumes_bit_identical(tmp_path, monkeypatch):
    """Seed 2's episodes last 50 steps, seed 1's 200: the population checkpoints every 70 steps
    mid-episode (it used to wait for a step where both episodes end, 200 here), and resumes exactly."""
    import qbins.training.loop as loop

    env = "tests.faulty_envs:ShortPendulum-v0"
    cfgs = [cfg(seed=s, env=env, steps=400, checkpoint_every=70) for s in (1, 2)]
    train_population(cfgs, [tmp_path / "u1", tmp_path / "u2"], progress=False)
    real, at = loop._update_step, []
    real_save = loop.save_resume

    def watch(out, cfg, state, *a, **kw):
        at.append(state.step)
        real_save(out, cfg, state, *a, **kw)

    def interrupt(active, members, population):
        if active[0].state.step == 250:
            raise KeyboardInterrupt
        real(active, members, population)

    monkeypatch.setattr(loop, "save_resume", watch)
    monkeypatch.setattr(loop, "_update_step", interrupt)
    with pytest.raises(KeyboardInterrupt):
        train_population(cfgs, [tmp_path / "r1", tmp_path / "r2"], progress=False)
    assert at == [70, 70, 140, 140, 210, 210]
    monkeypatch.setattr(loop, "_update_step", real)
    train_population(cfgs, [tmp_path / "r1", tmp_path / "r2"], progress=False, resume=True)
    assert_same_run(tmp_path / "u1", tmp_path / "r1")
    assert_same_run(tmp_path / "u2", tmp_path / "r2")


def test_a_rerun_keeps_the_populations_its_unfinished_seeds_started_in(tmp_path):
    from qbins.study.runner import POPULATION_FILE, group_populations

    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=tuple(range(5, 9)), sets=TINY)
    assert sorted(len(g) for g in group_populations(specs, 4, 2)) == [2, 2]  # the layout rule alone: regrouped
    for s in specs:
        (s.path(tmp_path)).mkdir(parents=True)
        (s.path(tmp_path) / POPULATION_FILE).write_text(json.dumps({"seeds": [5, 6, 7, 8]}))
    assert [[s.seed for s in g] for g in group_populations(specs, 4, 2, tmp_path)] == [[5, 6, 7, 8]]
    assert [[s.seed for s in g] for g in group_populations(specs, 1, 2, tmp_path)] == [[5, 6, 7, 8]]
    two = specs[:2]  # a population of 2 is not split into singletons for two workers
    for s in two:
        (s.path(tmp_path) / POPULATION_FILE).write_text(json.dumps({"seeds": [5, 6]}))
    assert [[s.seed for s in g] for g in group_populations(two, 2, 2, tmp_path)] == [[5, 6]]


def test_an_interrupted_study_population_resumes_as_it_ran(tmp_path, monkeypatch):
    """Seeds 1-2 trained as one population, interrupted at step 450, rerun with two workers (which
    alone would make them two single-seed runs): each seed ends as in the uninterrupted study."""
    import qbins.training.loop as loop
    from qbins.study.executors import run_population

    sets = dict(TINY, checkpoint_every=200)
    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1, 2), sets=sets)
    whole = run_study(specs, tmp_path / "u", workers=1, population=2, progress=False)
    assert not whole.failed
    real = _interrupt_at(monkeypatch, 450)
    with pytest.raises(KeyboardInterrupt):
        run_population(specs, str(tmp_path / "r"))
    monkeypatch.setattr(loop, "_update_step", real)
    again = run_study(specs, tmp_path / "r", workers=2, population=2, progress=False)
    assert not again.failed and all(r.get("resumed") for r in again.rows)
    for s in specs:
        assert_same_run(s.path(tmp_path / "u"), s.path(tmp_path / "r"))


def test_population_groups_keep_tasks_and_labels_apart_and_sizes_even():
    from qbins.study.runner import group_populations

    ce = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1, 2), sets=TINY)
    sac = expand(envs=["Pendulum-v1"], agents=["sac"], seeds=(1, 2, 3), sets=TINY)
    groups = group_populations(ce + sac, 3)  # one worker by default
    assert sorted((g[0].label, len(g)) for g in groups) == [("ce", 2), ("sac", 3)]
    assert all(len({s.label for s in g}) == 1 for g in groups)
    many = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=tuple(range(1, 15)), sets=TINY)
    # 14 seeds in populations of at most 5: no size from 3 to 5 divides 14, and 2 is below half the largest
    assert sorted(len(g) for g in group_populations(many, 5)) == [4, 5, 5]
    assert [len(g) for g in group_populations(many[:8], 8)] == [8]  # one worker: nothing to fill, one population


def test_a_rerun_keeps_each_recorded_population_apart(tmp_path):
    from qbins.study.runner import POPULATION_FILE, group_populations

    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(5, 6, 7, 8), sets=TINY)
    for s in specs:
        s.path(tmp_path).mkdir(parents=True)
        seeds = [5, 6] if s.seed < 7 else [7, 8]
        (s.path(tmp_path) / POPULATION_FILE).write_text(json.dumps({"seeds": seeds}))
    got = sorted([s.seed for s in g] for g in group_populations(specs, 4, 1, tmp_path))
    assert got == [[5, 6], [7, 8]]
