"""Published MuJoCo curves (provenance, nearest evaluation step) and rliable's aggregates by hand."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from qbins.analysis import published
from qbins.analysis.aggregate import runs_text
from qbins.errors import QbinsError
from qbins.study import expand


def test_the_committed_reference_table_has_its_provenance():
    table, prov = published.load_published()
    assert {p["algorithm"] for p in prov} == {
        "SAC", "SimbaV2 (UTD 2)", "SimbaV2 (UTD 1)", "CrossQ", "MR.Q", "TD3", "FlashSAC", "DR.Q", "XQC (UTD 2)"
    }  # fmt: skip
    for p in prov:
        assert p["repository"].startswith("https://github.com/") and len(p["commit"]) == 40 and p["seeds"] >= 5
    five = ("Ant", "HalfCheetah", "Hopper", "Humanoid", "Walker2d")
    at = published.at_step(table[table.algorithm == "SAC"], 100_000)
    assert set(at.step) == {99_996}  # SimbaV2 evaluates SAC every 16,666 steps
    assert at.groupby("task").seed.nunique().to_dict() == {t: 10 for t in five}
    # the one-update-per-step agents, each at its evaluation nearest 100k (the UTD study's, DR.Q's ids normalised)
    for algorithm, step, seeds in (
        ("CrossQ", 100_000, 10), ("MR.Q", 100_000, 10), ("SimbaV2 (UTD 1)", 100_000, 5), ("FlashSAC", 100_000, 5),
        ("DR.Q", 100_000, 10),
    ):  # fmt: skip
        at = published.at_step(table[table.algorithm == algorithm], 100_000)
        assert set(at.step) == {step} and set(at.env) == {f"{t}-v4" for t in five}, algorithm
        assert set(at.groupby("task").seed.nunique()) == {seeds}, algorithm
    # the values the UTD-1 comparison quotes, as the repositories' own files give them
    means = published.at_step(table, 100_000).groupby(["algorithm", "task"]).value.mean()
    assert round(means["FlashSAC", "HalfCheetah"]) == 9_815 and round(means["DR.Q", "Walker2d"]) == 4_151
    assert round(means["FlashSAC", "Humanoid"]) == 6_138 and round(means["DR.Q", "Humanoid"]) == 1_102
    # XQC at two updates per step, every 50k steps: its own file's 100k and 1M means
    at = published.at_step(table[table.algorithm == "XQC (UTD 2)"], 100_000)
    assert set(at.step) == {100_000} and set(at.groupby("task").seed.nunique()) == {10}
    assert round(means["XQC (UTD 2)", "Ant"]) == 3_018 and round(means["XQC (UTD 2)", "Humanoid"]) == 3_265
    m1 = published.at_step(table[table.algorithm == "XQC (UTD 2)"], 1_000_000).groupby("task").value.mean()
    assert round(m1["Humanoid"]) == 11_461 and round(m1["Ant"]) == 7_612


def _write(tmp_path, prov):
    rows = pd.DataFrame(
        dict(source="S", algorithm="A", task="Hopper", env="Hopper-v4", seed=[0, 1], step=100_000, value=[1.0, 3.0])
    )
    rows.to_csv(tmp_path / "mujoco-published.csv", index=False)
    (tmp_path / "mujoco-published.json").write_text(json.dumps({"curves": prov}))


def test_the_loader_refuses_curves_without_provenance(tmp_path):
    full = dict(source="S", algorithm="A", repository="https://github.com/x/y", path="p", commit="a" * 40)
    full.update(seeds=2, protocol="every 5k steps")
    _write(tmp_path, [full])
    assert len(published.load_published(tmp_path)[0]) == 2
    for field in ("repository", "commit", "protocol", "seeds"):
        _write(tmp_path, [{k: v for k, v in full.items() if k != field}])
        with pytest.raises(QbinsError, match=f"lack provenance fields \\['{field}'\\]"):
            published.load_published(tmp_path)
    _write(tmp_path, [{**full, "commit": "abc"}])
    with pytest.raises(QbinsError, match="no full commit"):
        published.load_published(tmp_path)
    _write(tmp_path, [{**full, "algorithm": "B"}])
    with pytest.raises(QbinsError, match="curves without provenance"):
        published.load_published(tmp_path)


def test_rliable_aggregates_equal_a_hand_computation():
    # 4 runs x 2 tasks of normalised scores
    x = np.array([[0.2, 1.4], [0.6, 0.9], [1.0, 0.1], [0.4, 0.7]])
    y = np.array([[0.1, 0.5], [0.3, 0.6], [0.5, 0.2], [0.2, 0.8]])
    agg = published.aggregates({"x": x, "y": y}, reps=200).set_index("algorithm")
    flat = np.sort(x.ravel())  # 8 scores: IQM = mean of the middle 4 (trimmed 25% each side)
    assert np.isclose(agg.loc["x", "iqm"], flat[2:6].mean())
    assert np.isclose(agg.loc["x", "optimality_gap"], np.mean(1 - np.minimum(x, 1.0)))
    assert agg.loc["x", "iqm_lo"] <= agg.loc["x", "iqm"] <= agg.loc["x", "iqm_hi"]
    p, lo, hi = published.probability_of_improvement(x, y, reps=200)
    by_task = [np.mean([(a > b) + 0.5 * (a == b) for a in x[:, t] for b in y[:, t]]) for t in range(2)]
    assert np.isclose(p, np.mean(by_task)) and lo <= p <= hi


def test_bootstrap_cis_are_the_same_at_every_call_and_leave_numpys_stream_alone():
    # rliable 1.2 draws its bootstrap indices from NumPy's global stream: unseeded, a report's CIs
    # changed from one regeneration to the next
    x = np.array([[0.2, 1.4], [0.6, 0.9], [1.0, 0.1], [0.4, 0.7], [0.3, 0.5]])
    y = np.array([[0.1, 0.5], [0.3, 0.6], [0.5, 0.2], [0.2, 0.8], [0.9, 0.4]])
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = published.probability_of_improvement(x, y, reps=200), published.aggregates({"x": x}, reps=200)
    assert (np.random.get_state()[1] == before).all()
    np.random.rand(7)  # another global state: the same CIs
    second = published.probability_of_improvement(x, y, reps=200), published.aggregates({"x": x}, reps=200)
    assert first[0] == second[0] and first[1].equals(second[1])
    assert published.probability_of_improvement(x, y, reps=200, seed=1) != first[0]  # the seed is used


def test_normalise_maps_random_to_0_and_the_reference_to_1():
    s = pd.DataFrame(dict(task=["Hopper", "Hopper"], value=[18.0, 3018.0]))
    n = published.normalise(s, {"Hopper": 18.0}, {"Hopper": 3018.0})
    assert n.value.tolist() == [0.0, 1.0]
    with pytest.raises(QbinsError, match="no random or reference score for tasks \\['Hopper'\\]"):
        published.normalise(s, {}, {"Hopper": 1.0})


def test_score_matrices_keep_each_agent_that_ran_every_task_at_its_own_seeds():
    from qbins.analysis.aggregate import score_matrices

    rows = [("A", "ce", s, float(s)) for s in (1, 2, 3)] + [("B", "ce", s, 10.0 + s) for s in (1, 2)]
    rows += [("A", "sac", s, -float(s)) for s in (1, 2, 3)] + [("B", "sac", s, -10.0 - s) for s in (3, 1, 2)]
    rows += [("A", "td3", 1, 0.0)]  # td3 never ran task B: left out
    scores = pd.DataFrame(rows, columns=["task", "label", "seed", "value"])
    mats, tasks, runs = score_matrices(scores)
    assert tasks == ["A", "B"] and runs == 2 and set(mats) == {"ce", "sac"}
    assert mats["ce"].tolist() == [[1.0, 11.0], [2.0, 12.0]]  # (runs, tasks), lowest seeds first
    assert mats["sac"].tolist() == [[-1.0, -11.0], [-2.0, -12.0], [-3.0, -13.0]]  # its own 3 seeds
    assert runs_text(mats) == "seeds per task: ce 2, sac 3"
    assert runs_text({"ce": mats["ce"], "x": mats["ce"]}) == "2 seeds per task"


def test_probability_of_improvement_between_agents_with_different_seed_counts():
    """P(X > Y) per task = the share of (x, y) pairs with x > y, ties half; averaged over tasks.
    Task 1: x 3, 4, 5 against y 1, 4: (1 + 0 + 1 + 0.5 + 1 + 1) / 6 = 0.75; task 2: x 0, 0, 0
    against y 1, 2: 0. Mean 0.375."""
    x = np.array([[3.0, 0.0], [4.0, 0.0], [5.0, 0.0]])  # (3 runs, 2 tasks)
    y = np.array([[1.0, 1.0], [4.0, 2.0]])  # (2 runs, 2 tasks)
    p, lo, hi = published.probability_of_improvement(x, y, reps=200)
    assert p == pytest.approx(0.375) and 0.0 <= lo <= p <= hi <= 1.0


def test_the_array_probability_of_improvement_is_rliables_bit_for_bit():
    """qbins's vectorised P(X > Y) replaces rliable's per-task SciPy calls inside rliable's bootstrap:
    it must give rliable's number exactly, with ties, equal columns and NaN scores among the cases."""
    from rliable import metrics

    from qbins.analysis.aggregate import improvement_probability

    rng = np.random.default_rng(3)
    for case in range(400):
        n, m, tasks = rng.integers(1, 9, size=3)
        x = rng.integers(0, 3, (n, tasks)).astype(float) if case % 2 else rng.normal(size=(n, tasks))
        y = x.copy() if case % 5 == 0 else rng.integers(0, 3, (m, tasks)).astype(float)
        if case % 7 == 0:
            x[0, -1] = np.nan
        want, got = metrics.probability_of_improvement(x, y), improvement_probability(x, y)
        assert got == want or (np.isnan(got) and np.isnan(want)), (x, y)


def test_paper_task_scores_put_random_play_at_0_and_the_best_agent_at_1(tmp_path):
    from types import SimpleNamespace

    from qbins.analysis.aggregate import paper_task_scores, performance_profile, score_matrices

    runs = pd.DataFrame(
        dict(env="T", label=["a", "a", "b", "b"], seed=[1, 2, 1, 2], eval_return_mean=[10.0, 30.0, 0.0, -10.0])
    )
    # warm-up episodes (ended at steps <= 100) returned -20 and -40 on average -30; a later one does not count
    metrics = pd.DataFrame(
        dict(env="T", split="train", metric="return", step=[50, 100, 300], value=[-20.0, -40.0, 99.0])
    )
    study = SimpleNamespace(runs=runs, metrics=metrics, configs=pd.DataFrame(dict(env=["T"], warmup_steps=[100])))
    scores, rule = paper_task_scores(study)
    assert rule.startswith(
        "Scores normalised per task: 0 is the mean return of the study's random warm-up episodes (T -30.0)"
    )
    # best mean: a's (10 + 30) / 2 = 20 -> 1; random -30 -> 0
    assert np.allclose(scores.sort_values(["label", "seed"]).value, [0.8, 1.2, 0.6, 0.4])
    mats, _, _ = score_matrices(scores)
    png = performance_profile(mats, tmp_path / "profile.png", reps=50)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000


def test_a_task_no_agent_separates_from_random_play_is_left_out_of_the_aggregates_and_named():
    from types import SimpleNamespace

    from qbins.analysis.aggregate import paper_task_scores, separation_p

    # task L: agent a is far above random play; task N (as BipedalWalker in the paper study): both
    # agents within random play's spread, a "best agent" 24 points up that is noise
    runs = pd.DataFrame(
        dict(
            env=["L"] * 4 + ["N"] * 4,
            label=["a", "a", "b", "b"] * 2,
            seed=[1, 2] * 4,
            eval_return_mean=[200.0, 220.0, 0.0, 10.0, -96.0, -104.0, -120.0, -110.0],
        )
    )
    metrics = pd.DataFrame(
        dict(
            env=["L"] * 3 + ["N"] * 3,
            split="train",
            metric="return",
            step=[10, 20, 30] * 2,
            value=[-10.0, 0.0, 10.0, -90.0, -130.0, -140.0],
        )
    )
    configs = pd.DataFrame(dict(env=["L", "N"], warmup_steps=[100, 100]))
    scores, rule = paper_task_scores(SimpleNamespace(runs=runs, metrics=metrics, configs=configs))
    assert set(scores.task) == {"L"}
    p_n = separation_p(np.array([-96.0, -104.0]), np.array([-90.0, -130.0, -140.0]))
    assert 0.05 < p_n < 1
    assert rule.endswith(
        f"Left out: N, where no agent's final returns are above random play's (one-sided Welch test, "
        f"p < 0.05; N best p = {p_n:.2f})"
    )
    assert separation_p(np.array([5.0, 5.0]), np.array([1.0, 1.0])) == 0.0
    assert separation_p(np.array([5.0]), np.array([1.0, 2.0])) == 1.0


def _study_from_committed(
    tmp_path,
    runs: dict[str, list[int]],
    only: dict[str, str | tuple[str, ...]] | None = None,
    source: str = "mujoco-100k",
):
    """A study directory holding the committed MuJoCo runs of ``{label: seeds}`` (every task, or for a
    label in ``only`` the env or envs it names) of the committed study ``source``."""
    import shutil

    src = Path(__file__).resolve().parents[1] / "docs" / "studies" / source
    study = tmp_path / "study"
    study.mkdir()
    table = pd.read_csv(src / "results.csv")
    wanted = np.zeros(len(table), bool)
    for label, seeds in runs.items():
        envs = (only or {}).get(label)
        on = table.env.isin([envs] if isinstance(envs, str) else envs).to_numpy() if envs is not None else True
        wanted |= (table.label == label).to_numpy() & table.seed.isin(seeds).to_numpy() & on
    keep = table[(table.status == "ok").to_numpy() & wanted]
    keep.to_csv(study / "results.csv", index=False)
    for p in keep.path:
        (study / p).mkdir(parents=True)
        for f in ("config.json", "metrics.csv", "summary.json"):
            shutil.copy(src / p / f, study / p / f)
    return study, keep


def test_compare_links_its_figure_relative_to_the_page(tmp_path):
    """`qbins compare --markdown DIR/page.md --figure DIR/figs/p.png`: the page's image link resolves
    from the page's folder (it linked by the bare file name, a broken link whenever the two differ)."""
    from qbins.cli import main

    study, keep = _study_from_committed(tmp_path, {"ce_plus": [1, 2, 3]})
    assert sorted(keep.env) == sorted(["HalfCheetah-v4", "Hopper-v4", "Walker2d-v4"] * 3)
    page, figure = tmp_path / "docs" / "page.md", tmp_path / "docs" / "figs" / "p.png"
    assert main(["compare", str(study), "--markdown", str(page), "--figure", str(figure)]) == 0
    [link] = [line for line in page.read_text().splitlines() if line.startswith("![")]
    assert link == "![performance profiles](figs/p.png)" and (page.parent / "figs" / "p.png").is_file()
    assert published.figure_link(figure, None) == "p.png"
    assert published.figure_link(tmp_path / "a" / "f.png", tmp_path / "b" / "page.md") == "../a/f.png"


def test_an_agent_with_too_few_seeds_is_left_out_of_the_aggregates_not_the_others(tmp_path):
    """One seed of ``ce`` on every task once cut every agent to one run and dropped the probability
    of improvement and the figure; it is left out (and named) and the others keep theirs."""
    from qbins.cli import main

    study, keep = _study_from_committed(tmp_path, {"ce_plus": [1, 2, 3], "sac": [1, 2, 3], "ce": [1]})
    assert (keep.label == "ce").sum() == 3
    page = tmp_path / "page.md"
    assert main(["compare", str(study), "--markdown", str(page), "--figure", str(tmp_path / "p.png")]) == 0
    text = page.read_text()
    aggregates = text[text.index("### Aggregates") :]
    assert "Left out until they have 3 seeds on every task: ce (fewest 1)." in aggregates
    assert "3 seeds per task." in aggregates and "| ce |" not in aggregates.split("### Cost")[0]
    assert "| ce_plus |" in aggregates and "| sac |" in aggregates
    assert "P(ce_plus > sac) = " in aggregates and "![performance profiles](p.png)" in aggregates


def test_an_aggregate_never_rests_on_too_few_seeds_or_a_subset_of_the_tasks(tmp_path):
    """Agents with one seed once made the aggregate: ``ce`` (one seed on every task) was left out, the
    tasks shrank to those the rest covered and ``sac``'s single HalfCheetah run was aggregated alone,
    with a CI of one point (the recipe screening's first runs). Cells with fewer than 3 seeds stay
    out; an agent then missing a task is named with its fewest seeds (0 where it never ran)."""
    from qbins.analysis.published import mujoco_report

    study, _ = _study_from_committed(tmp_path, {"ce": [1], "sac": [1]}, only={"sac": "HalfCheetah-v4"})
    text = mujoco_report(study)
    assert "Not yet: no agent has 3 or more runs on every task of the study." in text
    assert "| sac |" not in text.split("### Cost")[0]
    (tmp_path / "b").mkdir()
    study, _ = _study_from_committed(tmp_path / "b", {"ce_plus": [1, 2, 3], "sac": [1]}, only={"sac": "HalfCheetah-v4"})
    aggregates = mujoco_report(study).split("### Aggregates")[1].split("### Cost")[0]
    assert "Tasks: HalfCheetah, Hopper, Walker2d; 3 seeds per task." in aggregates
    assert "Left out until they have 3 seeds on every task: sac (fewest 0)." in aggregates
    assert "| ce_plus |" in aggregates and "| sac |" not in aggregates


def test_a_study_of_an_untuned_task_alone_has_no_aggregate_and_its_published_points(tmp_path):
    """Two Ant seeds make no aggregate (3 are needed); the published 100k points stand beside them (the
    reading itself is the study's plan's: ``qbins verdict``)."""
    from qbins.analysis.published import mujoco_report

    C, M = "sac_ce_scaled_obs_gamma", "sac_ln_scaled_obs_gamma"
    only = {C: "Ant-v4", M: "Ant-v4"}
    study, keep = _study_from_committed(tmp_path, {C: [1, 2], M: [1, 2]}, only, source="mujoco-recipe")
    assert len(keep) == 4
    text = mujoco_report(study)
    assert "Not yet: no agent has 3 or more runs on every task of the study." in text
    assert "| Ant | qbins sac_ce_scaled_obs_gamma | 100,000 | 1,895 |" in text
    assert "| Ant | DR.Q (DR.Q) |" in text and "## Verdict" not in text  # no plan in this directory


def test_the_untuned_tasks_stay_out_of_the_aggregate_unless_the_study_has_nothing_else(tmp_path):
    """Ant in the aggregate cut every agent that never ran it (ce_plus, td3, the ablations) out of it;
    it is read by its own rule instead, and aggregated only in a study of untuned tasks alone."""
    from qbins.analysis.published import mujoco_report

    C, M = "sac_ce_scaled_obs_gamma", "sac_ln_scaled_obs_gamma"
    (tmp_path / "a").mkdir()
    four = ("Ant-v4", "HalfCheetah-v4", "Hopper-v4", "Walker2d-v4")  # the tasks these seeds first ran on
    study, keep = _study_from_committed(
        tmp_path / "a", {C: [1, 2, 3], M: [1, 2, 3]}, {C: four, M: four}, source="mujoco-recipe"
    )
    assert sorted(set(keep.env)) == ["Ant-v4", "HalfCheetah-v4", "Hopper-v4", "Walker2d-v4"]
    aggregates = mujoco_report(study).split("### Aggregates")[1].split("### Selection")[0]
    assert "Tasks: HalfCheetah, Hopper, Walker2d; 3 seeds per task." in aggregates
    assert "Not aggregated: Ant, read by the study's plan (its held-out comparisons)." in aggregates
    (tmp_path / "b").mkdir()
    only = {C: "Ant-v4", M: "Ant-v4"}
    study, _ = _study_from_committed(tmp_path / "b", {C: [1, 2, 3], M: [1, 2, 3]}, only, source="mujoco-recipe")
    aggregates = mujoco_report(study).split("### Aggregates")[1].split("### Selection")[0]
    assert "Tasks: Ant; 3 seeds per task." in aggregates and "Not aggregated" not in aggregates


def test_the_cost_table_gives_each_labels_step_cost_and_run_wall_time(tmp_path):
    """Per label and CPU: the mean ms per learning step and the median [min, max] wall time of a run,
    both read from the runs' summaries."""
    from qbins.analysis.published import mujoco_report

    study, keep = _study_from_committed(tmp_path, {"td3": [1, 2, 3]})
    summaries = [json.loads((study / p / "summary.json").read_text()) for p in keep.path]
    ms = np.mean([1000.0 / s["learn_steps_per_s"] for s in summaries])
    wall = np.array([s["wall_time_s"] for s in summaries]) / 60.0
    assert len(summaries) == 9 and {s["cpu"] for s in summaries} == {"AMD EPYC"}
    row = f"| td3 | AMD EPYC | {ms:.1f} | {np.median(wall):.0f} [{wall.min():.0f}, {wall.max():.0f}] (100,000) |"
    assert row in mujoco_report(study).split("### Cost")[1]


def test_the_performance_profile_legend_names_each_agents_line():
    """The legend pairs each agent's name with its own line's colour (it labelled the first artists in
    order: the first agent's line and then its band, so the second agent got the first one's colour)."""
    import matplotlib.pyplot as plt

    from qbins.analysis.aggregate import profile_figure

    rng = np.random.default_rng(0)
    mats = {"ce_plus": rng.uniform(0, 1, (3, 2)), "sac": rng.uniform(0, 1, (3, 2)), "td3": rng.uniform(0, 1, (3, 2))}
    fig = profile_figure(mats, reps=50)
    ax = fig.axes[0]
    colour = {line.get_label(): line.get_color() for line in ax.get_lines()}
    legend = ax.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == list(mats)
    assert [h.get_color() for h in legend.legend_handles] == [colour[k] for k in mats]
    assert len(set(colour[k] for k in mats)) == 3
    plt.close(fig)


def _script(name: str):
    """scripts/NAME.py as a module (the scripts are not part of the package)."""
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_the_sb3_reference_trains_and_tests_as_the_mujoco_study_does():
    """scripts/sb3_reference.py's settings are the `mujoco` study's sac run's (its preset, 10 evaluation
    episodes, a 10-episode test), so the outside SAC is scored like qbins's `sac`."""
    script = _script("sb3_reference")
    s = script.settings("HalfCheetah-v4", 100_000, 10_000)
    (run,) = expand(preset="mujoco", envs=["HalfCheetah-v4"], agents=["sac"], seeds=[1])
    cfg = run.config()
    assert (s["eval_episodes"], s["test_episodes"]) == (cfg.eval_episodes, cfg.test_episodes) == (10, 10)
    for key in ("steps", "warmup_steps", "eval_every", "batch_size", "gamma", "tau", "actor_lr"):
        assert s[key] == getattr(cfg, key), key
    assert (s["lr"], s["hidden"]) == (cfg.critic_lr, list(cfg.hidden))


def test_the_published_curves_are_package_data():
    from importlib.resources import files

    from qbins.analysis.published import DEFAULT_DIR, load_published

    here = files("qbins") / "references"
    assert (here / "mujoco-published.csv").is_file() and (here / "mujoco-published.json").is_file()
    assert DEFAULT_DIR.parent.name == "qbins"  # inside the package, not the source checkout's docs/
    table, prov = load_published()
    assert len(table) > 1000 and prov


@pytest.mark.slow
def test_compare_works_from_a_wheel(tmp_path):
    """Built as a wheel (a non-editable install), qbins still finds the published curves."""
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(root), "--no-deps", "-q", "-w", str(tmp_path)], check=True
    )
    [wheel] = tmp_path.glob("qbins-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "qbins/references/mujoco-published.csv" in names and "qbins/references/mujoco-published.json" in names
    zipfile.ZipFile(wheel).extractall(tmp_path / "site")
    code = (
        "from qbins.analysis.published import DEFAULT_DIR, load_published\n"
        "t, p = load_published()\nprint(str(DEFAULT_DIR), len(t))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"},
    ).stdout.split()
    assert out[0].startswith(str(tmp_path / "site")) and int(out[1]) > 1000


def test_the_screening_selection_rule_by_hand():
    """docs/mujoco.md's rule: the highest IQM wins, a variant less than 0.01 below it ties, and the
    tied variant with fewer ingredients wins (the earlier one where counts are equal)."""
    from qbins.analysis.recipe import recipe_candidates, select_variant

    ladder = {"a": 0, "b": 1, "c": 2}
    assert select_variant({"a": 0.5, "b": 0.6, "c": 0.595}, ladder) == "b"  # c ties with b, b is cheaper
    assert select_variant({"a": 0.595, "b": 0.6, "c": 0.3}, ladder) == "a"  # a ties with the best
    assert select_variant({"a": 0.589, "b": 0.6, "c": 0.3}, ladder) == "b"  # 0.011 below: no tie
    assert select_variant({"a": 0.2, "b": 0.3, "c": 0.9}, ladder) == "c"
    assert select_variant({"x": 0.6, "y": 0.6}, {"x": 1, "y": 1}) == "x"
    assert select_variant({"x": 0.6, "y": 0.6}, {"y": 1, "x": 1}) == "y"
    assert recipe_candidates() == {
        "sac_ce": 0,
        "sac_ce_scaled": 1,
        "sac_ce_scaled_a": 1,
        "sac_ce_scaled_obs": 2,
        "sac_ce_scaled_obs_gamma": 3,
    }


def _scores(cells: dict[tuple[str, str], list[float]], first_seed: int = 1) -> pd.DataFrame:
    """Long normalised scores from ``{(label, task): [value per seed]}`` (seeds from ``first_seed``)."""
    rows = [
        dict(label=lab, task=task, seed=first_seed + i, value=v)
        for (lab, task), vals in cells.items()
        for i, v in enumerate(vals)
    ]
    return pd.DataFrame(rows)


def test_the_selection_reads_only_the_screenings_tasks_and_seeds():
    """The rule is fixed on seeds 1-3 of Hopper and Walker2d: the verdict's later runs of the chosen
    variant (seeds 4-10, HalfCheetah) and the controls must not move it."""
    from qbins.analysis.recipe import selection

    ladder = {"sac_ce": 0, "sac_ce_scaled_a": 1}
    screen = {
        ("sac_ce", "Hopper"): [0.50, 0.40, 0.45],
        ("sac_ce", "Walker2d"): [0.30, 0.35, 0.40],
        ("sac_ce_scaled_a", "Hopper"): [0.60, 0.70, 0.65],
        ("sac_ce_scaled_a", "Walker2d"): [0.55, 0.50, 0.60],
        ("sac_matched", "Hopper"): [2.0, 2.0, 2.0],  # a control is no candidate, however high
        ("sac_matched", "Walker2d"): [2.0, 2.0, 2.0],
    }
    lines, chosen = selection(_scores(screen), ladder)
    assert chosen == "sac_ce_scaled_a" and lines[-1].startswith("Chosen: sac_ce_scaled_a (")
    flat = np.sort(screen[("sac_ce_scaled_a", "Hopper")] + screen[("sac_ce_scaled_a", "Walker2d")])
    iqm = flat[1:5].mean()  # 6 runs: rliable's IQM trims 25% each side, the middle 4 by hand here
    assert f"| sac_ce_scaled_a | 1 | {iqm:.3f} | [" in "\n".join(lines)
    later = pd.concat(
        [
            _scores(screen),
            _scores({("sac_ce", "Hopper"): [5.0] * 7, ("sac_ce", "Walker2d"): [5.0] * 7}, first_seed=4),
            _scores({("sac_ce", "HalfCheetah"): [5.0] * 5, ("sac_ce_scaled_a", "HalfCheetah"): [0.0] * 5}),
        ]
    )
    assert selection(later, ladder) == (lines, chosen)
    # the leader's seed 3 missing on one task: the rule waits, naming who
    short = _scores(screen)
    short = short[~((short.label == "sac_ce_scaled_a") & (short.task == "Walker2d") & (short.seed == 3))]
    lines, chosen = selection(short, ladder)
    assert chosen is None and lines[-1] == "Not yet: waiting for seeds 1-3 on Hopper and Walker2d of sac_ce_scaled_a."
    # seeds 4-5 do not stand in for a missing seed 3
    more = _scores({("sac_ce_scaled_a", "Walker2d"): [0.6, 0.6]}, first_seed=4)
    assert selection(pd.concat([short, more]), ladder)[1] is None
    assert selection(_scores({("ce_plus", "Hopper"): [0.1, 0.2, 0.3]}), ladder) == ([], None)


def test_the_reachable_iqm_by_hand():
    """Missing runs scoring without bound: trimmed away while they are no more than the 25% cut."""
    from qbins.analysis.recipe import reachable_iqm

    assert reachable_iqm(np.array([0.5, 0.1, 0.3, 0.2, 0.4])) == pytest.approx((0.2 + 0.3 + 0.4 + 0.5) / 4)
    assert reachable_iqm(np.array([0.5, 0.1, 0.3, 0.2, 0.4, 0.9])) == pytest.approx((0.2 + 0.3 + 0.4 + 0.5) / 4)
    assert reachable_iqm(np.array([0.5, 0.1, 0.3, 0.2])) == np.inf  # two missing: one sits in the middle


def test_the_selection_is_made_early_only_when_no_missing_run_can_change_it():
    """A candidate without all six screening runs stops the rule unless even unbounded scores for its
    missing runs leave it at least the tie margin below the best complete candidate."""
    from qbins.analysis.recipe import selection

    ladder = {"sac_ce": 0, "sac_ce_scaled_a": 1, "sac_ce_scaled_obs": 2}
    screen = {
        ("sac_ce_scaled_obs", "Hopper"): [0.80, 0.90, 0.85],  # IQM 0.85: mean of 0.80, 0.85, 0.85, 0.90
        ("sac_ce_scaled_obs", "Walker2d"): [0.75, 0.85, 0.95],
        ("sac_ce", "Hopper"): [0.10, 0.20, 0.30],  # Walker2d seed 3 missing: reach 0.30
        ("sac_ce", "Walker2d"): [0.40, 0.30],
    }
    lines, chosen = selection(_scores(screen), ladder)
    assert chosen == "sac_ce_scaled_obs"
    assert lines[-1] == (
        "Decided before sac_ce finished the screening: the highest IQM each can reach, whatever its "
        "missing runs score, is 0.300, at least 0.01 below 0.850."
    )
    assert "| sac_ce_scaled_obs | 2 | 0.850 | [" in "\n".join(lines) and "| sac_ce |" not in "\n".join(lines)
    # within the tie margin, the cheaper one would win the tie: wait
    near = {**screen, ("sac_ce", "Hopper"): [0.8401, 0.20, 0.8401], ("sac_ce", "Walker2d"): [0.8401, 0.8401]}
    lines, chosen = selection(_scores(near), ladder)  # reach 0.8401, 0.0099 below 0.85
    assert chosen is None and lines[-1].endswith("of sac_ce.")
    # just past the margin decides; two runs missing can always win
    exact = {**screen, ("sac_ce", "Hopper"): [0.8399, 0.20, 0.8399], ("sac_ce", "Walker2d"): [0.8399, 0.8399]}
    assert selection(_scores(exact), ladder)[1] == "sac_ce_scaled_obs"
    two = {**screen, ("sac_ce", "Walker2d"): [0.0]}
    assert selection(_scores(two), ladder)[1] is None
    # the leader waiting: never decided, whatever the others
    lead = {**screen, ("sac_ce", "Walker2d"): [0.4, 0.3, 0.2], ("sac_ce_scaled_obs", "Walker2d"): [0.75, 0.85]}
    assert selection(_scores(lead), ladder)[1] is None


@pytest.mark.parametrize("env", ["Hopper-v4", "Pendulum-v1"])
def test_each_candidate_has_its_matched_control_in_the_grid(env):
    """The matched control is sac with everything of the candidate but its categorical critic: resolved
    on a task, the two configs agree on every key that is not the categorical critic's own, LayerNorm
    (sac_ce's actor has it too) and the initial temperature included; the scaling becomes the same
    reward scale. The first control screened, ``sac_matched``, lacks the LayerNorm and matches none."""
    from qbins.analysis.recipe import matched_control, recipe_candidates
    from qbins.config import Config, resolve
    from qbins.registry import CATEGORICAL_KEYS, INIT_KEYS
    from qbins.study.grid import RECIPE_VARIANTS, matched_sets

    assert matched_sets(dict(support="scaled", obs_norm=True, gamma="auto", init_alpha=1.0)) == dict(
        layer_norm=True, obs_norm=True, gamma="auto", init_alpha=1.0, reward_scale="auto"
    )
    assert matched_sets(dict(support="auto", obs_norm=True)) == dict(layer_norm=True, obs_norm=True)
    assert matched_sets({}, agent="sac_ce", control="sac_ce") == {}  # nothing to add to itself
    full = dict(layer_norm=True, obs_norm=True, gamma="auto", reward_scale="auto")
    assert matched_control("sac_ce_scaled_obs_gamma") == ("sac_ln_scaled_obs_gamma", full)
    assert matched_control("sac_ce") == ("sac_ln", dict(layer_norm=True))
    assert "sac_matched" not in {matched_control(lab)[0] for lab in recipe_candidates()}
    # v_min: the support's lowest atom, which a scalar critic reads only as lower_bound=vmin (off in both)
    # the neutral start is the critic's own (its scalar form is an ablation label of its own)
    skip = CATEGORICAL_KEYS | INIT_KEYS | {"agent", "reward_scale", "v_min"}
    keys = [f.name for f in fields(Config) if f.name not in skip]
    for lab in recipe_candidates():
        control, want = matched_control(lab)
        assert RECIPE_VARIANTS[control] == ("sac", want) and control == "sac_ln" + lab[len("sac_ce") :]
        cat, ctl = resolve("sac_ce", env, RECIPE_VARIANTS[lab][1]), resolve("sac", env, want)
        assert {k: getattr(ctl, k) for k in keys} == {k: getattr(cat, k) for k in keys}, lab
        assert (ctl.reward_scale == "auto") == (cat.support == "scaled") and ctl.lower_bound == "none", lab
    variants = {"x": ("sac_ce", dict(support="scaled", gamma="auto")), "y": ("sac", dict(reward_scale="auto"))}
    assert matched_control("x", variants) == (None, dict(layer_norm=True, gamma="auto", reward_scale="auto"))


def test_the_verdict_against_the_matched_control_and_sac_by_hand():
    from scipy import stats as sps

    from qbins.analysis.published import probability_of_improvement
    from qbins.analysis.recipe import verdict_lines

    rng = np.random.default_rng(0)
    tasks = ("HalfCheetah", "Hopper", "Walker2d")
    cat, ctl = "sac_ce_scaled_obs_gamma", "sac_ln_scaled_obs_gamma"
    runs = ((cat, 3000.0, 5), (ctl, 2000.0, 5), ("sac", 1000.0, 4), ("sac_matched", 9000.0, 5))
    raw = {(lab, t): list(rng.normal(loc, 100.0, n)) for lab, loc, n in runs for t in tasks}
    ours = _scores(raw)
    mats = {lab: np.stack([np.asarray(raw[(lab, t)]) / 3000 for t in tasks], axis=1) for lab, _, _ in runs}
    text = "\n".join(verdict_lines(ours, mats, cat))
    assert f"| task | {cat} | {ctl} (matched) | Welch | sac | Welch |" in text and "sac_matched" not in text
    a, b, c = (np.asarray(raw[(lab, "Hopper")]) for lab in (cat, ctl, "sac"))
    p_ab, p_ac = sps.ttest_ind(a, b, equal_var=False).pvalue, sps.ttest_ind(a, c, equal_var=False).pvalue
    d_ab = (a.mean() - b.mean()) / np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2)
    row = next(line for line in text.splitlines() if line.startswith("| Hopper |"))
    assert f"| {a.mean():,.0f} / " in row and f"(5) | {b.mean():,.0f} / " in row and f"(4) | p = {p_ac:.3f}" in row
    assert f"p = {p_ab:.3f}, d = {d_ab:+.2f}" in row
    for other in (ctl, "sac"):
        p, lo, hi = probability_of_improvement(mats[cat], mats[other])
        assert f"P({cat} > {other}) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f}" in text
    # without sac's study joined: the control only; without the aggregate: P waits
    text = "\n".join(verdict_lines(ours[ours.label != "sac"], {}, cat))
    assert "| sac |" not in text and "Welch | sac" not in text
    assert f"P({cat} > {ctl}): not yet" in text and "> sac)" not in text
    assert (
        verdict_lines(ours[ours.label != ctl], mats, cat)[-1] == f"Not yet: no task has runs of both {cat} and {ctl}."
    )


def test_compare_also_joins_another_study_and_refuses_a_label_in_both(tmp_path, capsys):
    from qbins.cli import main

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    one, _ = _study_from_committed(tmp_path / "a", {"ce_plus": [1, 2, 3]})
    two, _ = _study_from_committed(tmp_path / "b", {"sac": [1, 2, 3]})
    page = tmp_path / "page.md"
    assert main(["compare", str(one), "--also", str(two), "--markdown", str(page)]) == 0
    text = page.read_text()
    assert "| Hopper | qbins sac |" in text and "| Hopper | qbins ce_plus |" in text and "P(ce_plus > sac) = " in text
    with pytest.raises(QbinsError, match=r"--also .*: labels \['ce_plus'\] are in two studies"):
        published.mujoco_report(one, also=(one,))
    assert main(["compare", str(one), "--also", str(tmp_path / "nowhere")]) != 0
    assert capsys.readouterr().err.strip().endswith(f"study directory {str(tmp_path / 'nowhere')!r} does not exist")


def test_the_recipe_tables_script_prints_each_seed_in_its_column():
    """scripts/recipe_tables.py (docs/mujoco.md's screening tables): seeds in order, a dash for a run
    not made, failed runs and seeds past 3 left out, ms per learning step = 1000 / learn steps per s."""
    script = _script("recipe_tables")
    rows = [  # env, label, seed, status, return, q_mae, learn steps per s
        ("Hopper-v4", "sac_ce", 3, "ok", 853.4, 28.71, 32.0),
        ("Hopper-v4", "sac_ce", 1, "ok", 1926.2, 33.64, 25.0),
        ("Hopper-v4", "sac_ce", 2, "failed", 5.0, 1.0, 1.0),
        ("Hopper-v4", "sac_ce", 4, "ok", 9999.0, 1.0, 1.0),
        ("Walker2d-v4", "sac_ln_scaled_obs", 2, "ok", 300.0, 7.0, 50.0),
    ]
    cols = ["env", "label", "seed", "status", "eval_return_mean", "q_mae", "learn_steps_per_s"]
    text = script.tables(pd.DataFrame(rows, columns=cols))
    assert "| `sac_ce` (`support=auto`) | 1,926 / - / 853 | 33.6 / - / 28.7 | 40.0 / - / 31.2 |" in text
    assert "| `sac_ln_scaled_obs` (the matched MSE control of `sac_ce_scaled_obs`) | - / 300 / - | - / 7.0 / - " in text
    assert "9,999" not in text and text.count("`sac_ce` (") == 1  # no Walker2d row for sac_ce
    assert "(2 runs of the first-planned labels; 3 in all.)" in text


def test_the_recipe_tables_script_prints_the_verdict_seeds_in_their_columns():
    """scripts/recipe_tables.py --verdict: seeds 1-10 in order per task and label, a dash for a run
    not made, failed runs and other labels left out."""
    script = _script("recipe_tables")
    rows = [  # env, label, seed, status, return
        ("HalfCheetah-v4", "a", 10, "ok", 7001.4),
        ("HalfCheetah-v4", "a", 2, "ok", 6373.3),
        ("HalfCheetah-v4", "a", 3, "failed", 5.0),
        ("HalfCheetah-v4", "b", 1, "ok", 6595.0),
        ("Hopper-v4", "c", 1, "ok", 1.0),
    ]
    results = pd.DataFrame(rows, columns=["env", "label", "seed", "status", "eval_return_mean"])
    text = script.verdict_table(results, "a", "b")
    lines = text.splitlines()
    assert lines[0] == "| task | label | final return, seed 1 / 2 / 3 / 4 / 5 / 6 / 7 / 8 / 9 / 10 |"
    assert "| HalfCheetah-v4 | `a` | - / 6,373 / - / - / - / - / - / - / - / 7,001 |" in lines
    assert "| HalfCheetah-v4 | `b` | 6,595 / - / - / - / - / - / - / - / - / - |" in lines
    assert "| Walker2d-v4 | `b` | " + " / ".join(["-"] * 10) + " |" in lines
    assert len(lines) == 2 + 6 and "`c`" not in text


def test_the_recipe_tables_script_puts_the_label_beside_the_paper_agents_on_the_same_seeds():
    """scripts/recipe_tables.py --paper: per task the label's final returns, then each paper agent's on
    the label's seeds only (a later seed of theirs left out), Welch's test against the label; the
    aggregate normalises random warm-up play to 0 and the best agent to 1 and gives P(label > agent)."""
    from qbins.analysis.load import Study

    script = _script("recipe_tables")

    def study(rows):
        runs = pd.DataFrame(rows, columns=["env", "label", "seed", "eval_return_mean"])
        envs = sorted(set(runs.env))
        configs = pd.DataFrame(dict(env=envs, warmup_steps=100))
        # warm-up episodes of random play around -100 on both tasks
        metrics = pd.DataFrame(
            [(e, "train", "return", st, v) for e in envs for st, v in ((50, -90.0), (100, -110.0), (60, -100.0))],
            columns=["env", "split", "metric", "step", "value"],
        )
        return Study(Path("."), runs, configs, metrics, pd.DataFrame())

    ours = study([(t, "x", s, v + 10 * s) for t in ("A", "B") for s, v in ((1, 90.0), (2, 80.0), (3, 100.0))])
    theirs = study(
        [(t, "sac", s, 10.0 * s) for t in ("A", "B") for s in (1, 2, 3)]
        + [("A", "sac", 4, 1e6), ("B", "sac", 4, 1e6)]
        + [(t, "ce_plus", s, 50.0 + s) for t in ("A", "B") for s in (1, 2, 3)]
    )
    text = script.paper_lines(ours, theirs, "x")
    lines = text.splitlines()
    # x: 100, 100, 130 -> mean 110; sac on seeds 1-3: 10, 20, 30 -> mean 20 (seed 4's 1e6 left out)
    assert any(ln.startswith("| A | `x` | 110 / ") and ln.endswith("(3) | |") for ln in lines)
    sac_a = next(ln for ln in lines if ln.startswith("| A | `sac` | 20 / 20 / "))
    assert "(3) | p = " in sac_a and "d = +" in sac_a
    assert not any("`ctd4`" in ln for ln in lines)  # an agent the other study lacks is not shown
    assert "(A -100.0, B -100.0)" in text  # random play, the mean of the warm-up episodes
    assert "P(x > sac) = 1.00" in text and "P(x > ce_plus) = 1.00" in text
    assert text.count("| A | `x` |") == 1
