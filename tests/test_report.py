"""Report: statistics against SciPy, claims on a fabricated study, figures, smoke report."""

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from qbins.analysis import report, stats
from qbins.analysis.claims import CLAIMS, NM, best
from qbins.analysis.load import load_study
from qbins.analysis.report import claims, group_ce_kl, make_report
from qbins.config import resolve
from qbins.study import expand, run_study
from tests.helpers import TINY_RUN

A = np.array([1.0, 2.0, 3.5, 4.0, 6.0, 7.5])
B = np.array([0.5, 2.5, 2.0, 3.0, 4.0, 5.0])


def test_paired_and_welch_against_scipy():
    p = stats.paired_test(A, B)
    ref = sps.ttest_rel(A, B)
    assert np.isclose(p["t"], ref.statistic) and np.isclose(p["p"], ref.pvalue) and p["n"] == 6
    assert np.isclose(p["effect"], (A - B).mean() / (A - B).std(ddof=1))
    w = stats.welch_test(A, B)
    ref = sps.ttest_ind(A, B, equal_var=False)
    assert np.isclose(w["t"], ref.statistic) and np.isclose(w["p"], ref.pvalue)
    assert np.isclose(w["effect"], (A.mean() - B.mean()) / np.sqrt((A.var(ddof=1) + B.var(ddof=1)) / 2))


def test_iqm_ci_and_significance_rules():
    assert np.isclose(stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]), np.mean([3, 4, 5, 6]))
    lo, hi = stats.bootstrap_ci(A)
    assert lo < A.mean() < hi
    assert stats.significant({"n": 4, "p": 1e-9}) is None  # too few seeds to call
    assert stats.significant({"n": 6, "p": 0.01}) is True
    assert stats.significant({"n": 6, "p": 0.2}) is False


def fabricate(root, labels, seeds=range(1, 7), episodes=100, total_steps=20_000, studies=("main",)):
    """A study directory written by hand: ce is 70% faster per episode than sac, with known params;
    by default at the paper's budget (100 episodes), so that claims about learning are judged; a
    ``studies`` with "timing" makes it a timing study (its time claims are judged)."""
    rng = np.random.default_rng(0)
    facts = {
        "ce": dict(t=0.3, params=147_252, ret=-150.0, sps=250.0, qsd=0.1),
        "kl": dict(t=0.3, params=147_252, ret=-150.0, sps=250.0, qsd=0.1),
        "sac": dict(t=1.0, params=202_000, ret=-300.0, sps=100.0, qsd=10.0),
        "ctd4": dict(t=1.1, params=471_047, ret=-400.0, sps=80.0, qsd=5.0),
        "ce_plus": dict(t=0.5, params=230_503, ret=-100.0, sps=150.0, qsd=0.1),
    }
    rows = []
    for lab in labels:
        for s in seeds:
            d = root / "Pendulum-v1" / lab / f"seed_{s}"
            d.mkdir(parents=True)
            (d / "config.json").write_text(json.dumps(resolve(lab, "Pendulum-v1", {"seed": s}).to_dict()))
            f = facts[lab]
            ret = f["ret"] + rng.normal(0, 5)
            if lab == "kl":
                ret = rows[[r["label"] for r in rows].index("ce") + s - 1]["eval_return_mean"]
            m = [("train", 200 * e, e, f["t"] * e, "critic_loss", 1.0 + rng.normal()) for e in range(1, 6)]
            m += [("train", 200 * e, e, f["t"] * e, "episode_time_s", f["t"]) for e in range(1, 6)]
            m += [("train", 200 * e, e, f["t"] * e, "q_mean", -100 + f["qsd"] * (-1) ** e) for e in range(1, 6)]
            m += [("eval", 1000, 5, 1.0, "return_mean", ret)]
            pd.DataFrame(m, columns=["split", "step", "episode", "wall_time_s", "metric", "value"]).to_csv(
                d / "metrics.csv", index=False
            )
            rows.append(
                dict(
                    run=f"Pendulum-v1/{lab}/seed_{s}",
                    env="Pendulum-v1",
                    label=lab,
                    agent=lab,
                    seed=s,
                    path=f"Pendulum-v1/{lab}/seed_{s}",
                    status="ok",
                    total_steps=total_steps,
                    episodes=episodes,
                    update_steps=total_steps - 1000,
                    train_time_per_episode_s=f["t"],
                    params_total=f["params"],
                    params_critic=f["params"] - 67_000,
                    eval_return_mean=ret,
                    q_mae=10.0,
                    critic_loss_volatility=1.0,
                    critic_loss_max_abs=3.0,
                    train_steps_per_s=100.0,
                    learn_steps_per_s=f["sps"],
                )
            )
    pd.DataFrame(rows).to_csv(root / "results.csv", index=False)
    (root / "study.json").write_text(json.dumps({"runs": [], "executor": "local", "studies": list(studies)}))


def test_claims_on_a_synthetic_study_with_known_answers(tmp_path):
    fabricate(tmp_path, ["ce", "kl", "sac", "ctd4"], studies=("main", "timing"))
    c = claims(load_study(tmp_path)).set_index("claim")
    row = c.loc["CE needs 40-60% less training time than SAC (per episode)"]
    assert row.measured == "Pendulum-v1: 70.0% less" and row.verdict == "larger than claimed"  # not in 40-60
    step = c.loc["CE needs 40-60% less training time than SAC (per step)"]  # 1/250 vs 1/100 s per step
    assert step.measured == "Pendulum-v1: 60.0% less" and step.verdict == "reproduced"
    ctd4 = c.loc["CE needs 40-60% less training time than CTD4 (per step)"]  # 1/250 vs 1/80: 68% less
    assert ctd4.measured == "Pendulum-v1: 68.0% less" and ctd4.verdict == "larger than claimed"
    params = c.loc["CE has 75-77% fewer parameters than CTD4"]
    assert params.measured.startswith("Pendulum-v1: 68.7% fewer") and params.verdict == "smaller than claimed"
    same = c.loc["CE and KL behave differently (reported as two methods)"]
    assert same.verdict == "not reproduced"
    sig = c.loc["CE final return significantly above SAC (paired t-test, every task)"]
    assert sig.verdict == "reproduced"  # 6 seeds, -150 vs -300 with sd 5
    raw = c.loc["CE has >95% lower loss volatility than SAC (raw critic loss)"]
    assert raw.verdict == "not comparable"
    qvol = c.loc["CE has >95% lower volatility than SAC (in value units)"]  # q_mean swings 0.2 vs 20 per episode
    assert qvol.measured == "Pendulum-v1: 99.0% lower" and qvol.verdict == "reproduced"
    assert "ce's runs" in c.loc["KL has >98% lower volatility than SAC (in value units)"].note
    assert c.loc["Every method solves MountainCarContinuous (return >= 90)"].verdict == "not measurable at this scale"
    lunar = "KL (the proposed method) has the highest final return on LunarLander"
    assert c.loc[lunar].verdict == "not measurable at this scale"
    machine = "not comparable (machine-dependent)"  # absolute seconds: shown, never judged
    assert c.loc["SAC takes 0.8-1.2 s per training episode"].verdict == machine
    assert c.loc["CE takes 0.33-0.7 s per training episode"].measured == "Pendulum-v1: 0.3"
    assert c.loc["CE has about 11,000-13,000 parameters"].measured == "Pendulum-v1: 147,252"
    spike = c.loc["Pendulum loss spikes: SAC up to ~7,000"]  # fabricated max |critic loss| 3.0 vs ~7,000
    assert spike.measured == "Pendulum-v1: 3" and spike.verdict == "not reproduced"


def test_too_few_seeds_are_not_called(tmp_path):
    fabricate(tmp_path, ["ce", "sac"], seeds=range(1, 4))
    c = claims(load_study(tmp_path)).set_index("claim")
    verdict = c.loc["CE final return significantly above SAC (paired t-test, every task)"].verdict
    assert verdict == "not measurable at this scale"
    assert c.scale.iloc[0].startswith("1 task(s), 3 seeds, ")


def test_scale_gives_the_range_of_seeds_when_agents_differ(tmp_path):
    fabricate(tmp_path / "a", ["ce"], seeds=range(1, 6))
    fabricate(tmp_path / "b", ["sac"], seeds=range(1, 3))
    (tmp_path / "a" / "Pendulum-v1" / "ce").rename(tmp_path / "b" / "Pendulum-v1" / "ce")
    results = pd.concat([pd.read_csv(tmp_path / d / "results.csv") for d in ("a", "b")])
    results.to_csv(tmp_path / "b" / "results.csv", index=False)
    study = load_study(tmp_path / "b")
    scale = claims(study).scale.iloc[0]
    assert scale.startswith("1 task(s), 2-5 seeds (ce 5, sac 2), "), scale
    # an agent with more seeds on one task shows its range, not only the tasks where it has fewer
    other = study.runs[study.runs.label == "ce"].head(3).assign(env="LunarLanderContinuous-v3")
    study.runs = pd.concat([study.runs, other], ignore_index=True)
    assert report._scale(study).startswith("2 task(s), 2-5 seeds (ce 3-5, sac 2), "), report._scale(study)


def test_markdown_escapes_a_pipe_inside_a_cell(tmp_path):
    from qbins.analysis.report import Block, to_markdown

    df = pd.DataFrame({"claim": ["max |loss| is small"], "verdict": ["reproduced"]})
    row = to_markdown([Block("table", df)], tmp_path).splitlines()[2]
    assert row == "| max \\|loss\\| is small | reproduced |"


def test_report_files_on_a_fabricated_study(tmp_path):
    fabricate(tmp_path / "s", ["ce", "sac", "ctd4"])
    md = make_report(tmp_path / "s", tmp_path / "r")
    text = md.read_text()
    assert "Table 2" in text
    # one screen first: the verdicts before any figure, the claims in full after the figures
    summary, first_figure, full = (text.index(x) for x in ("Summary: the paper's claims", "![", "Claims in full"))
    assert summary < first_figure < full
    # KL is judged on ce's runs: a KL claim that reads as a CE claim with the same result is one CE/KL row
    assert "| CE/KL needs 40-60% less training time than SAC (per step) |" in text
    assert "| KL needs" not in text and "| KL has about" not in text
    assert "judged on ce's runs: KL and CE have identical gradients (tested)" not in text  # said once, not per row
    # the fabricated summaries record no speed settings: the configs' values are counted instead
    assert "precision: fp32 (18 runs); device: cpu (18 runs)" in text
    assert "population size: not recorded (18 runs)" in text
    figs = list((tmp_path / "r" / "figures").glob("*"))
    kinds = {"losses", "learning_curve", "final_return", "train_time", "summary"}
    for kind in kinds:
        for ext in ("png", "svg"):
            f = tmp_path / "r" / "figures" / f"Pendulum-v1_{kind}.{ext}"
            assert f in figs and f.stat().st_size > 1000
    for t in [
        "table2_hyperparameters",
        "table3_comparison",
        "final_return",
        "statistical_tests",
        "claims",
        "time_per_step",
        "seed_accounting",
    ]:
        assert len(pd.read_csv(tmp_path / "r" / "tables" / f"{t}.csv")) > 0
    html = (tmp_path / "r" / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(kinds)
    table = pd.read_csv(tmp_path / "r" / "tables" / "claims.csv")  # every claim, KL's rows too
    assert table.claim.str.startswith("KL needs").sum() == 4
    verdicts = group_ce_kl(table).verdict.value_counts()
    # only the verdict column is coloured (a note that starts with "reproduced when ..." is not), in the
    # summary and in the full table
    assert html.count("class='reproduced'") == 2 * verdicts.get("reproduced", 0) > 0
    assert html.count("class='not-reproduced'") == 2 * verdicts.get("not reproduced", 0) > 0


def test_a_regenerated_report_is_the_same_files(tmp_path):
    """Figures carry no timestamp and no random element ids: regenerating a report from the same runs
    rewrites the same bytes (a committed report's diff shows only what the data changed)."""
    fabricate(tmp_path / "s", ["ce", "sac"])
    make_report(tmp_path / "s", tmp_path / "r1")
    make_report(tmp_path / "s", tmp_path / "r2")
    figures = sorted(p.name for p in (tmp_path / "r1" / "figures").iterdir())
    assert figures and figures == sorted(p.name for p in (tmp_path / "r2" / "figures").iterdir())
    for f in figures:
        assert (tmp_path / "r1" / "figures" / f).read_bytes() == (tmp_path / "r2" / "figures" / f).read_bytes(), f
    html = [(tmp_path / r / "report.html").read_text().replace(str(tmp_path / r), "OUT") for r in ("r1", "r2")]
    assert html[0] == html[1]  # the same but for the report command's --out, which it names


def test_the_markdown_copy_links_figures_that_exist_from_its_own_folder(tmp_path):
    """`--markdown docs/page.md` beside `--out docs/page/`: every image link of the copy resolves from
    the copy's folder (a page in another folder links up and across)."""
    fabricate(tmp_path / "s", ["ce", "sac"])
    for copy in (tmp_path / "docs" / "page.md", tmp_path / "other" / "deep" / "page.md"):
        make_report(tmp_path / "s", tmp_path / "docs" / "page", markdown_copy=copy)
        links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", copy.read_text())
        assert links, copy
        for link in links:
            assert not Path(link).is_absolute() and (copy.parent / link).is_file(), link


def test_report_on_real_study_runs(tmp_path):
    sets = {**TINY_RUN, "eval_every": 125, "eval_episodes": 1}
    specs = expand(envs=["Pendulum-v1"], agents=["ce", "kl", "sac"], seeds=(1, 2), sets=sets)
    run_study(specs, tmp_path / "s", workers=2, progress=False)
    make_report(tmp_path / "s", tmp_path / "r")
    c = pd.read_csv(tmp_path / "r" / "tables" / "claims.csv")
    assert "CE needs 40-60% less training time than SAC (per step)" in set(c.claim)
    assert (tmp_path / "r" / "figures" / "Pendulum-v1_learning_curve.png").stat().st_size > 1000


def test_report_errors(tmp_path):
    from qbins.errors import QbinsError

    with pytest.raises(QbinsError, match="no results.csv"):
        load_study(tmp_path)


@pytest.mark.skipif(not __import__("shutil").which("chromium"), reason="Debian's chromium is not installed")
def test_html_renders_in_headless_chromium_with_every_image(tmp_path):
    import subprocess

    fabricate(tmp_path / "s", ["ce", "sac"])
    make_report(tmp_path / "s", tmp_path / "r")
    html = tmp_path / "r" / "report.html"
    js = (
        "<script>window.onload=()=>{const i=[...document.images];document.title="
        "i.length+':'+i.filter(x=>x.complete&&x.naturalWidth>0).length}</script>"
    )
    probe = tmp_path / "probe.html"
    probe.write_text(html.read_text().replace("</body>", js + "</body>"))
    p = subprocess.run(
        [
            "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--dump-dom",
            f"file://{probe}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    title = p.stdout.split("<title>")[1].split("</title>")[0]
    assert title == "5:5", title  # every embedded figure decoded and shown


def test_mountaincar_solved_rule_and_new_claims_are_data():
    from types import SimpleNamespace

    from qbins.analysis.claims import Claim, evaluate

    runs = pd.DataFrame(
        {
            "env": ["MountainCarContinuous-v0"] * 4,
            "label": ["ce", "ce", "sac", "sac"],
            "seed": [1, 2, 1, 2],
            "eval_return_mean": [93.0, 95.0, -0.02, 92.0],
            "episodes": 100,  # the paper's budget: claims about learning are judged
        }
    )
    study = SimpleNamespace(runs=runs)
    c = evaluate(study).set_index("claim")
    row = c.loc["Every method solves MountainCarContinuous (return >= 90)"]
    assert row.verdict == "not reproduced" and "sac: 1/2 seeds >= 90" in row.measured and "ce: 2/2" in row.measured
    mine = Claim(
        "CE solves MountainCar",
        "ours",
        "final return",
        "solves",
        dict(env="MountainCarContinuous-v0", threshold=90.0, labels=("ce",)),
    )
    assert evaluate(SimpleNamespace(runs=runs[runs.label == "ce"]), [mine]).verdict.tolist() == ["reproduced"]
    # agents beyond the paper's methods are shown but do not decide; a missing paper method leaves it open
    extra = pd.concat([runs[runs.label == "ce"], runs[runs.label == "ce"].assign(label="td3", eval_return_mean=0.0)])
    row = evaluate(SimpleNamespace(runs=extra)).set_index("claim").loc[row.name]
    assert row.verdict == "not measurable at this scale" and "td3: 0/2" in row.measured and "sac, ctd4" in row.note
    solved = pd.concat([extra, *(runs[runs.label == "ce"].assign(label=x) for x in ("sac", "ctd4"))])
    assert evaluate(SimpleNamespace(runs=solved)).set_index("claim").loc[row.name].verdict == "reproduced"


def test_learning_curve_drops_steps_that_fewer_than_half_the_seeds_reached():
    from qbins.analysis.figures import _mean_ci

    df = pd.DataFrame(
        {"seed": [1, 2, 3, 4, 1, 2, 3, 1], "step": [5, 5, 5, 5, 10, 10, 10, 15], "value": [1, 2, 3, 4, 2, 4, 6, 100.0]}
    )
    c = _mean_ci(df, "step", min_share=0.5)
    assert list(c.index) == [5, 10]  # step 15: one seed of four
    assert c.loc[10, "mean"] == 4.0 and c.loc[10, "n"] == 3
    half = 4.302652729911275 * 2.0 / np.sqrt(3)  # t(0.975, 2 dof) * sd / sqrt(n)
    assert np.isclose(c.loc[10, "lo"], 4.0 - half) and np.isclose(c.loc[10, "hi"], 4.0 + half)
    assert list(_mean_ci(df, "step").index) == [5, 10, 15]


def test_best_rule_tests_the_claimed_winner_against_the_best():
    from types import SimpleNamespace

    from qbins.analysis.claims import Claim, evaluate

    sac, ctd4 = [10.0, 12.0, 11.0, 13.0, 14.0], [0.0, 1.0, 2.0, 3.0, 4.0]  # d = 10, 11, 9, 10, 10
    runs = pd.DataFrame(
        {"env": "BipedalWalker-v3", "label": ["sac"] * 5 + ["ctd4"] * 5, "seed": [*range(1, 6)] * 2, "episodes": 100}
    ).assign(eval_return_mean=sac + ctd4)
    claim = Claim("CTD4 is best", "t", "m", "best", dict(env="BipedalWalker-v3", winners=("ctd4",)))
    row = evaluate(SimpleNamespace(runs=runs), [claim]).iloc[0]
    # mean(d) = 10, sd(d) = sqrt(0.5): t = 10 / (sqrt(0.5) / sqrt(5)) = 31.62
    assert row.verdict == "not reproduced" and row.measured.startswith("best of the paper's methods: sac (12.0)")
    assert row.note.startswith("sac vs ctd4, paired: t=31.62, p=") and row.note.endswith("(significant at 0.05)")
    won = runs.assign(eval_return_mean=ctd4 + sac)
    assert evaluate(SimpleNamespace(runs=won), [claim]).iloc[0].tolist()[-2:] == ["reproduced", ""]
    # kl's two seeds beside ce's five do not make a CTD4 claim unmeasurable (kl is judged on ce's runs)
    ce = runs[runs.label == "ctd4"].assign(label="ce")  # 0-4, below ctd4's 10-14
    kl = ce[ce.seed <= 2].assign(label="kl", eval_return_mean=99.0)
    row = evaluate(SimpleNamespace(runs=pd.concat([won, ce, kl])), [claim]).iloc[0]
    assert row.verdict == "reproduced" and "kl" not in row.measured
    alone = evaluate(SimpleNamespace(runs=pd.concat([won, kl])), [claim]).iloc[0]  # no ce: kl's 2 seeds count
    assert alone.verdict == "not measurable at this scale"


def test_table2_fills_keys_older_runs_lack_and_blanks_categorical_fields_of_other_critics(tmp_path):
    from qbins.analysis.report import table2

    fabricate(tmp_path, ["ce", "sac"], seeds=range(1, 3))
    for s in (1, 2):  # a run made before qbins had the `loss` and `target` keys
        f = tmp_path / "Pendulum-v1" / "ce" / f"seed_{s}" / "config.json"
        cfg = json.loads(f.read_text())
        del cfg["loss"], cfg["target"]
        f.write_text(json.dumps(cfg))
    t = table2(load_study(tmp_path)).set_index("label")
    assert t.loc["ce", ["num_atoms", "loss", "target", "episodes"]].tolist() == [51, "ce", "c51", 0]
    assert t.loc["sac", ["num_atoms", "loss", "target"]].tolist() == ["-", "-", "-"]


def test_times_are_compared_only_between_runs_timed_in_like_conditions():
    from types import SimpleNamespace

    from qbins.analysis.claims import Claim, evaluate, timing_group

    claim = Claim("A is 50% cheaper", "t", "m", "reduction", dict(metric="s_per_step", a="ce", b="sac", lo=40.0))
    # ce: 3 runs on X at 1 s/step, 2 on Y at 100 s/step; sac: 3 runs on X at 2 s/step
    runs = pd.DataFrame(
        {
            "env": "Pendulum-v1",
            "label": ["ce"] * 5 + ["sac"] * 3,
            "seed": [1, 2, 3, 4, 5, 1, 2, 3],
            "cpu": ["X", "X", "X", "Y", "Y", "X", "X", "X"],
            "cpu_flags": "avx2",
            "compiled": True,
            "torch_threads": 1,
            "precision_used": "fp32",
            "population_size": 1,
            "qbins_version": "0.1.0+abc",
            "torch_version": "2.13.0+cpu",
            "device": "cpu",
            "load_avg": 1.1,
            "update_steps": 3000,
            "s_per_step": [1.0, 1.0, 1.0, 100.0, 100.0, 2.0, 2.0, 2.0],
        }
    )
    timing = lambda r: SimpleNamespace(runs=r, studies=("timing",))  # noqa: E731
    want = "X [avx2], cpu, compiled, 1 thread(s), fp32, population 1, torch 2.13.0+cpu, qbins 0.1.0+abc, quiet"
    assert timing_group(runs).iloc[0] == want
    # another device or another torch is another group
    other = runs.assign(device=["cuda:0"] + ["cpu"] * 7, torch_version=["2.13.0+cpu"] * 7 + ["2.14.1"])
    groups = timing_group(other)
    assert groups.nunique() == 4 and "cuda:0" in groups.iloc[0] and "torch 2.14.1" in groups.iloc[7]
    row = evaluate(timing(runs), [claim]).iloc[0]
    assert row.measured == "Pendulum-v1: 50.0% less" and row.verdict == "reproduced"
    assert row.note.startswith("Pendulum-v1: 2 run(s) timed in other conditions than the compared ones (X [avx2]")
    # one CPU model, unlike conditions: ce's fast runs eager on 2 threads, sac compiled on 1: never compared
    unlike = runs[runs.cpu == "X"].assign(compiled=[False] * 3 + [True] * 3, torch_threads=[2] * 3 + [1] * 3)
    row = evaluate(timing(unlike), [claim]).iloc[0]
    assert row.verdict == "not measurable at this scale" and row.measured == "-"
    assert row.note == "Pendulum-v1: no runs of ce and sac timed in like conditions (not compared)"
    # like conditions but the machine was busy (a load average of 2 with one thread): never compared
    busy = runs[runs.cpu == "X"].assign(load_avg=[1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    row = evaluate(timing(busy), [claim]).iloc[0]
    assert row.verdict == "not measurable at this scale"
    assert (
        row.note
        == "Pendulum-v1: no runs of ce and sac timed in like conditions (3 timed on a busy machine; not compared)"
    )
    # a grid (not a timing study): its times are context, the verdict waits for a timing study
    row = evaluate(SimpleNamespace(runs=runs), [claim]).iloc[0]
    assert row.verdict == "not measurable at this scale" and row.measured == "Pendulum-v1: 50.0% less"
    assert row.note.startswith("time claims are judged on a timing study (`qbins study --study timing`")
    apart = runs.assign(cpu=["Y"] * 5 + [np.nan] * 3)
    # returns and parameter counts are not times: every run counts
    params = Claim("fewer", "t", "m", "reduction", dict(metric="params", a="ce", b="sac", lo=0.0, unit="fewer"))
    row = evaluate(SimpleNamespace(runs=apart.assign(params=[1.0] * 5 + [4.0] * 3)), [params]).iloc[0]
    assert row.measured == "Pendulum-v1: 75.0% fewer" and row.note == ""


def test_a_claim_the_study_cannot_measure_is_judged_on_an_also_study(tmp_path, capsys):
    from qbins.cli import main

    fabricate(tmp_path / "main", ["ce", "sac"])
    fabricate(tmp_path / "losses", ["ce", "sac"], studies=("timing",))  # sac's rows stand in for a loss variant
    r = pd.read_csv(tmp_path / "losses" / "results.csv")
    r.loc[r.label == "sac", "label"] = "ce_hellinger"
    r.loc[r.label == "ce_hellinger", "learn_steps_per_s"] = 250.0 / 1.2  # 20% more time per step than ce
    for d in (tmp_path / "losses" / "Pendulum-v1").glob("sac"):
        d.rename(d.parent / "ce_hellinger")
    r["path"] = r.path.str.replace("/sac/", "/ce_hellinger/")
    r.to_csv(tmp_path / "losses" / "results.csv", index=False)
    hel = "Hellinger adds ~20% training time over CE/KL"
    alone = claims(load_study(tmp_path / "main")).set_index("claim").loc[hel]
    assert alone.verdict == "not measurable at this scale"
    both = claims(load_study(tmp_path / "main"), (load_study(tmp_path / "losses"),)).set_index("claim")
    assert both.loc[hel].measured == "Pendulum-v1: +20.0%" and both.loc[hel].verdict == "reproduced"
    assert both.loc[hel].note.startswith(f"measured in the study {tmp_path / 'losses'}")
    # claims the main study measures stay its own; its times (no timing study has sac) are context only
    step = "CE needs 40-60% less training time than SAC (per step)"
    assert both.loc[step].measured == "Pendulum-v1: 60.0% less" and both.loc[step].verdict == NM
    args = ["report", str(tmp_path / "main"), "--also", str(tmp_path / "losses"), "--out", str(tmp_path / "r")]
    assert main(args) == 0
    table = pd.read_csv(tmp_path / "r" / "tables" / "claims.csv").set_index("claim")
    assert table.loc[hel].verdict == "reproduced"
    assert f"--also {tmp_path / 'losses'}" in (tmp_path / "r" / "report.md").read_text()
    assert main(["report", str(tmp_path / "main"), "--also", str(tmp_path / "nowhere")]) == 2
    assert f"study directory {str(tmp_path / 'nowhere')!r} does not exist" in capsys.readouterr().err


def test_signed_rank_test_against_scipy_and_the_equal_rule():
    from types import SimpleNamespace

    from qbins.analysis.claims import Claim, evaluate

    a, b = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), np.array([0.0, 2.5, 1.0, 1.0, 0.0, 6.0])
    t = stats.signed_rank_test(a, b)  # d = 1, -0.5, 2, 3, 5, 0: zero dropped, ranks 2, 1, 3, 4, 5
    ref = sps.wilcoxon([1.0, -0.5, 2.0, 3.0, 5.0])
    assert t["n"] == 6 and np.isclose(t["p"], ref.pvalue) and np.isclose(t["t"], ref.statistic)
    assert np.isclose(t["effect"], (14 - 1) / 15)
    assert stats.signed_rank_test(a, a)["reason"] == "identical values in every pair"
    claim = Claim("differ", "t", "m", "equal", dict(a="ce", b="kl"))
    runs = pd.DataFrame({"env": "E", "label": ["ce"] * 6 + ["kl"] * 6, "seed": [*range(1, 7)] * 2, "episodes": 100})
    # float drift: one large and five small differences of both signs are not a difference of methods
    drift = runs.assign(eval_return_mean=[*a, *(a + [11.4, -0.3, 0.4, -0.7, -0.9, 1.6])])
    row = evaluate(SimpleNamespace(runs=drift), [claim]).iloc[0]
    assert row.verdict == "not reproduced" and row.measured.startswith("max |return(ce) - return(kl)| over 6")
    same = runs.assign(eval_return_mean=[*a, *a])
    assert evaluate(SimpleNamespace(runs=same), [claim]).iloc[0].verdict == "not reproduced"
    apart = runs.assign(eval_return_mean=[*a, *(a + 50 + np.arange(6))])  # kl always higher
    assert evaluate(SimpleNamespace(runs=apart), [claim]).iloc[0].verdict == "reproduced"  # exact p = 2/64
    few = runs[runs.seed <= 3].assign(eval_return_mean=[*a[:3], *(a[:3] + 50)])
    assert evaluate(SimpleNamespace(runs=few), [claim]).iloc[0].verdict == "not measurable at this scale"


def test_range_claims_need_their_ci_inside_the_range():
    from qbins.analysis.claims import range_verdict

    assert range_verdict(61.5, 62.8, 40, 60) == "larger than claimed"  # a 62% measurement against 40-60%
    assert range_verdict(45.0, 58.0, 40, 60) == "reproduced"  # the CI inside the range
    assert range_verdict(40.0, 60.0, 40, 60) == "reproduced"  # on its edges
    # a CI that overlaps the range but reaches past it says which side, and a wider CI never passes
    assert range_verdict(55.0, 62.0, 40, 60) == "inconclusive (the CI reaches above the range)"
    assert range_verdict(35.0, 50.0, 40, 60) == "inconclusive (the CI reaches below the range)"
    assert range_verdict(-66.2, 77.2, 40, 60) == "inconclusive (the CI reaches below and above the range)"
    assert range_verdict(30.0, 38.0, 40, 60) == "smaller than claimed"
    assert range_verdict(-5.0, 10.0, 40, 60) == "not reproduced"  # the other direction is possible
    assert range_verdict(59.99999, 60.00001, 40, 60) == "reproduced"  # judged at the shown 0.1%


def test_percent_phrasing_never_says_negative_less():
    from qbins.analysis.claims import change_text

    assert change_text(1 + 1665.2 / 100, "less") == "17.7x more"  # was "-1665.2% less"
    assert change_text(1.043, "lower") == "4.3% higher"  # was "-4.3% lower"
    assert change_text(1.991, "lower") == "99.1% higher"
    assert change_text(0.378, "less") == "62.2% less"


def test_best_on_task_is_decided_among_the_papers_methods(tmp_path):
    fabricate(tmp_path, ["ce", "sac", "ctd4", "ce_plus"])  # ce_plus (-100) beats ce (-150): not the paper's
    c = claims(load_study(tmp_path)).set_index("claim")

    winner = best(load_study(tmp_path), "Pendulum-v1", ("kl",))
    assert winner[1] == "reproduced" and winner[0].startswith("best of the paper's methods: ce")
    assert "not the paper's: ce_plus -10" in winner[0]
    best_rows = [cl.text for cl in CLAIMS if cl.rule == "best"]
    # the study holds Pendulum only: the claims about the best agent on other tasks are not judged
    assert best_rows and all(c.loc[name].verdict == "not measurable at this scale" for name in best_rows)


def test_best_on_task_without_the_claimed_winner_is_not_measurable(tmp_path):
    fabricate(tmp_path, ["sac", "ctd4"])  # the paper's winner (kl, judged on ce) never ran
    verdict = best(load_study(tmp_path), "Pendulum-v1", ("kl",))
    assert verdict[1] == "not measurable at this scale" and "kl did not run on Pendulum-v1" in verdict[3]


def test_a_smoke_scale_study_judges_no_claim_about_learning(tmp_path):
    fabricate(tmp_path, ["ce", "kl", "sac", "ctd4"], seeds=range(1, 3), episodes=10, total_steps=2_000)
    c = claims(load_study(tmp_path)).set_index("claim")
    nm = "not measurable at this scale"
    for claim in (
        "KL has ~10% lower Q-value MAE on Pendulum than the best baseline",
        "CE has >95% lower volatility than SAC (in value units)",
        "CE needs 40-60% less training time than CTD4 (per step)",
        "CE needs 40-60% less training time than SAC (per episode)",
        "CE final return significantly above SAC (paired t-test, every task)",
        "Pendulum loss spikes: SAC up to ~7,000",
    ):
        assert c.loc[claim].verdict == nm, claim
    assert c.loc["CE has 75-77% fewer parameters than CTD4"].verdict == "smaller than claimed"  # needs no learning
    assert c.loc["SAC takes 0.8-1.2 s per training episode"].verdict == "not comparable (machine-dependent)"


def test_minimum_detectable_effect_against_a_hand_computation():
    # G*Power 3.1, t tests, matched pairs, two-tailed, alpha 0.05, power 0.8, n = 30: d_z = 0.5292
    assert abs(stats.paired_mde(30, 0.05) - 0.5292) < 1e-3
    for n, alpha in ((5, 0.01), (10, 0.05), (30, 0.01)):
        d = stats.paired_mde(n, alpha)
        crit = sps.t.ppf(1 - alpha / 2, n - 1)
        power = sps.nct.sf(crit, n - 1, d * np.sqrt(n)) + sps.nct.cdf(-crit, n - 1, d * np.sqrt(n))
        assert abs(power - 0.8) < 1e-6
    mean, lo, hi = stats.paired_effect_ci(A, B)
    half = sps.t.ppf(0.975, 5) * (A - B).std(ddof=1) / np.sqrt(6)
    assert np.isclose(mean, (A - B).mean()) and np.isclose(hi - mean, half) and np.isclose(mean - lo, half)


def test_a_range_claim_over_tasks_takes_the_tasks_common_direction():
    from types import SimpleNamespace

    from qbins.analysis.claims import Claim, evaluate

    claim = Claim(
        "40-60% cheaper", "t", "m", "reduction", dict(metric="cost", a="ce", b="sac", lo=40.0, hi=60.0), scale={}
    )

    def study(ce_costs):  # sac costs 1.0 on every task; ce's cost c gives a reduction of 100 (1 - c)
        rows = [dict(env=e, label="ce", seed=1, cost=c) for e, c in ce_costs.items()]
        rows += [dict(env=e, label="sac", seed=1, cost=1.0) for e in ce_costs]
        return SimpleNamespace(runs=pd.DataFrame(rows))

    assert evaluate(study({"A": 0.5, "B": 0.3}), [claim]).verdict[0] == "larger than claimed"  # 50%, 70%
    assert evaluate(study({"A": 0.5, "B": 0.7}), [claim]).verdict[0] == "smaller than claimed"  # 50%, 30%
    assert evaluate(study({"A": 0.3, "B": 0.7}), [claim]).verdict[0] == "not reproduced"  # 70%, 30%
    assert evaluate(study({"A": 0.5, "B": 0.45}), [claim]).verdict[0] == "reproduced"


def test_a_significant_result_the_other_way_round_is_said_and_power_is_the_designs(tmp_path):
    from qbins.analysis.claims import significant

    fabricate(tmp_path, ["ce", "sac", "ce_plus"])  # sac (-300) is well below ce (-150) on all 6 seeds
    study = load_study(tmp_path)
    _, verdict, _, note = significant(study, "sac", "ce", "Pendulum-v1")  # the claim: sac above ce
    assert verdict == "not reproduced"
    assert "significant in the opposite direction: ce ahead of sac" in note and "underpowered" not in note
    _, verdict, _, note = significant(study, "ce", "sac", "Pendulum-v1")
    assert verdict == "reproduced" and "opposite" not in note


def test_q_mae_claim_is_judged_among_the_papers_baselines_with_a_ci():
    from types import SimpleNamespace

    from qbins.analysis.claims import q_mae_vs_best

    def study(ce, sac, td3):
        rows = [
            dict(label=lab, env="Pendulum-v1", seed=i, q_mae=v)
            for lab, vs in (("ce", ce), ("sac", sac), ("td3", td3))
            for i, v in enumerate(vs)
        ]
        return SimpleNamespace(runs=pd.DataFrame(rows))

    # ce ~10% below sac, tightly: reproduced; td3's lower MAE is not a paper baseline and does not count
    text, verdict, _, note = q_mae_vs_best(
        study([9.0, 9.1, 8.9], [10.0, 10.1, 9.9], [1.0, 1.0, 1.0]), "kl", "Pendulum-v1", ("sac", "ctd4"), 7.5, 12.5
    )
    assert verdict == "reproduced" and "best of the paper's baselines, sac 10.0" in text and "95% CI" in text
    # a 5% reduction is not "~10%" when its CI sits below the range
    _, verdict, _, _ = q_mae_vs_best(
        study([9.5, 9.5, 9.5], [10.0, 10.0, 10.0], [1.0] * 3), "ce", "Pendulum-v1", ("sac",), 7.5, 12.5
    )
    assert verdict == "smaller than claimed"
    _, verdict, _, _ = q_mae_vs_best(
        study([9.5, 9.6, 9.4], [10.0, 10.1, 9.9], [1.0] * 3), "ce", "Pendulum-v1", ("sac",), 7.5, 12.5
    )
    assert verdict != "reproduced"
    # a wide CI never passes
    _, verdict, _, _ = q_mae_vs_best(
        study([2.0, 9.0, 16.0], [10.0, 10.0, 10.0], [1.0] * 3), "ce", "Pendulum-v1", ("sac",), 7.5, 12.5
    )
    assert verdict.startswith("inconclusive")
