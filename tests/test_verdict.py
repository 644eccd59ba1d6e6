"""The plan-driven verdict engine (qbins.analysis.plan / verdict / docblocks) on hand-made studies."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from qbins.analysis import verdict as V
from qbins.analysis.docblocks import update
from qbins.analysis.plan import load_plan, parse_seed_spec
from qbins.cli import main
from qbins.errors import QbinsError

ROOT = Path(__file__).resolve().parents[1]

PLAN = """
name = "toy"
step = 1000
[labels]
X = "agent_x"
Y = "agent_y"
[seeds.screening]
A = "1-2"
[seeds.verdict]
A = "3-5"
B = "3-5"
[[comparison]]
id = "x-vs-y"
x = "X"
y = "Y"
seeds = "verdict"
[[conclusion]]
id = "x-better"
text = "X is better"
when = ["x-vs-y.pooled = above"]
[[conclusion]]
id = "x-better-on-b"
text = "on B X is better"
when = ["x-vs-y.B = ahead"]
"""


def make_study(folder: Path, runs: dict[tuple[str, str, int], float], plan: str = PLAN, steps: int = 1000) -> Path:
    """A study directory holding only what the engine reads: results.csv (and the plan)."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = [
        {"run": f"{t}-v0/{lab}/seed_{s}", "env": f"{t}-v0", "label": lab, "agent": lab, "seed": s,
         "path": f"{t}-v0/{lab}/seed_{s}", "status": "ok", "total_steps": steps, "eval_return_mean": v}
        for (t, lab, s), v in runs.items()
    ]  # fmt: skip
    pd.DataFrame(rows).to_csv(folder / "results.csv", index=False)
    (folder / "plan.toml").write_text(plan)
    return folder


def full(x_a, y_a, x_b, y_b) -> dict:
    runs = {}
    for task, xs, ys in (("A", x_a, y_a), ("B", x_b, y_b)):
        for s, (xv, yv) in zip((3, 4, 5), zip(xs, ys)):
            runs[(task, "agent_x", s)] = xv
            runs[(task, "agent_y", s)] = yv
    return runs


def test_seed_specs_parse_and_bad_ones_name_the_value():
    assert parse_seed_spec("4-6", "w") == (4, 5, 6)
    assert parse_seed_spec("1,3, 5-6", "w") == (1, 3, 5, 6)
    assert parse_seed_spec([2, 1, 2], "w") == (1, 2)
    assert parse_seed_spec(7, "w") == (7,)
    for bad in ("6-4", "x", "", [], [1.5], True):
        with pytest.raises(QbinsError, match="is not a seed list"):
            parse_seed_spec(bad, "seeds.v.A")


@pytest.mark.parametrize(
    "edit, message",
    [
        (('seeds = "verdict"', 'seeds = "fresh"'), "is not a role of \\[seeds\\]"),
        (('name = "toy"', 'name = "toy"\ncolour = 1'), "unknown fields \\['colour'\\]"),
        (('when = ["x-vs-y.pooled = above"]', 'when = ["x-vs-y.pooled = ahead"]'), "outcome 'ahead' is invalid"),
        (('when = ["x-vs-y.B = ahead"]', 'when = ["x-vs-y.C = ahead"]'), "neither 'pooled' nor a task"),
        (('when = ["x-vs-y.B = ahead"]', 'when = ["nope.B = ahead"]'), "is invalid: write"),
        (("step = 1000", "step = -5"), "step = -5 is invalid"),
        (('y = "Y"', 'y = "Y"\nalpha = 2'), "alpha = 2.0 is invalid"),
        (('y = "Y"', 'y = "Y"\nwords = {better = "x"}'), "unknown outcomes \\['better'\\]"),
    ],
)
def test_a_bad_plan_gets_one_line_naming_field_and_value(tmp_path, edit, message):
    (tmp_path / "plan.toml").write_text(PLAN.replace(*edit))
    with pytest.raises(QbinsError, match=message):
        load_plan(tmp_path)


def test_probability_on_hand_computed_ragged_tasks():
    # task 1: x (1, 3) over y (2): pairs 1>2 no, 3>2 yes -> 1/2; task 2: x (5) over y (1, 2, 6) -> 2/3
    p, lo, hi = V.probability([np.array([1.0, 3.0]), np.array([5.0])], [np.array([2.0]), np.array([1.0, 2.0, 6.0])])
    assert p == pytest.approx((1 / 2 + 2 / 3) / 2)
    assert 0 <= lo <= p <= hi <= 1
    # ties count one half: x = y everywhere -> 0.5 exactly, on the rliable path (equal counts) too
    same = [np.array([1.0, 2.0, 3.0])] * 2
    assert V.probability(same, same)[0] == pytest.approx(0.5)


def test_words_by_welch_and_pooled_ci(tmp_path):
    study = make_study(tmp_path / "s", full([10, 11, 12], [1, 2, 3], [20, 21, 22], [1, 2, 3]))
    r = V.verdict(study)
    c = r["comparisons"][0]
    assert [t["outcome"] for t in c["tasks"]] == ["ahead", "ahead"]
    assert c["pooled"]["p"] == 1.0 and c["pooled"]["outcome"] == "above" and c["pooled"]["word"] == "ahead"
    assert c["pooled"]["seeds"] == {"A": [3, 4, 5], "B": [3, 4, 5]}
    assert [x["holds"] for x in r["conclusions"]] == [True, True]
    # reversed: behind / below; the conclusions do not hold
    rev = V.verdict(make_study(tmp_path / "r", full([1, 2, 3], [10, 11, 12], [1, 2, 3], [20, 21, 22])))
    assert [t["word"] for t in rev["comparisons"][0]["tasks"]] == ["behind", "behind"]
    assert rev["comparisons"][0]["pooled"]["outcome"] == "below"
    assert [x["holds"] for x in rev["conclusions"]] == [False, False]
    # overlapping: Welch cannot tell them apart -> the plan's level word
    lvl = V.verdict(make_study(tmp_path / "l", full([1, 5, 9], [2, 5, 8], [3, 6, 9], [4, 5, 7])))
    assert {t["word"] for t in lvl["comparisons"][0]["tasks"]} == {"not shown"}
    assert lvl["comparisons"][0]["pooled"]["outcome"] == "level"


def test_welch_p_is_scipys_on_exactly_the_declared_seeds(tmp_path):
    from scipy import stats

    runs = full([10, 14, 12], [1, 5, 3], [20, 21, 29], [1, 9, 3])
    runs[("A", "agent_x", 1)] = -1e6  # a screening seed: never read by the verdict comparison
    runs[("A", "agent_x", 99)] = -1e6  # a seed no role declares: counted apart
    r = V.verdict(make_study(tmp_path / "s", runs))
    t = r["comparisons"][0]["tasks"][0]
    assert t["p"] == pytest.approx(stats.ttest_ind([10, 14, 12], [1, 5, 3], equal_var=False).pvalue)
    assert t["x"]["seeds"] == [3, 4, 5] and t["x"]["mean"] == pytest.approx(12.0)
    assert r["outside_plan"] == ["A-v0/agent_x/seed_99"]


def test_missing_runs_are_named_and_nothing_is_pooled(tmp_path):
    runs = full([10, 11, 12], [1, 2, 3], [20, 21, 22], [1, 2, 3])
    del runs[("B", "agent_y", 4)]
    r = V.verdict(make_study(tmp_path / "s", runs))
    c = r["comparisons"][0]
    assert c["tasks"][0]["outcome"] == "ahead"
    assert c["tasks"][1]["outcome"] is None and c["tasks"][1]["word"] == "not yet (missing: agent_y seeds 4)"
    assert c["pooled"]["outcome"] is None
    assert [x["holds"] for x in r["conclusions"]] == [None, None]
    assert "not yet (missing: agent_y seeds 4)" in V.verdict_markdown(r)


def test_runs_short_of_the_step_are_left_out(tmp_path):
    r = V.verdict(make_study(tmp_path / "s", full([1, 2, 3], [1, 2, 3], [1, 2, 3], [1, 2, 3]), steps=500))
    assert len(r["left_out"]) == 12 and "trained 500 steps" in r["left_out"][0]
    assert r["comparisons"][0]["pooled"]["outcome"] is None


def test_unrecorded_and_mixed_versions_are_flagged(tmp_path):
    study = make_study(tmp_path / "s", full([10, 11, 12], [1, 2, 3], [20, 21, 22], [1, 2, 3]))
    table = pd.read_csv(study / "results.csv")
    rec = {"torch": "2.13.0+cpu", "gymnasium": "1.4.0", "mujoco": "4.2.0"}
    table["versions"] = [json.dumps(rec)] * len(table)
    table.to_csv(study / "results.csv", index=False)
    assert V.verdict(study)["comparisons"][0]["mixed_versions"] is False
    table.loc[0, "versions"] = json.dumps({**rec, "mujoco": "3.1.6"})
    table.loc[1, "versions"] = float("nan")
    table.to_csv(study / "results.csv", index=False)
    c = V.verdict(study)["comparisons"][0]
    assert c["mixed_versions"] and "unrecorded" in c["versions"] and len(c["versions"]) == 3
    assert "differ or are unrecorded" in "\n".join(V.comparison_markdown(c))


def test_docs_blocks_write_then_check_and_a_hand_edit_fails(tmp_path, capsys):
    make_study(tmp_path / "studies" / "toy", full([10, 11, 12], [1, 2, 3], [20, 21, 22], [1, 2, 3]))
    page = tmp_path / "page.md"
    page.write_text(
        "# Results\n\n<!-- qbins:verdict studies/toy x-vs-y -->\nstale\n<!-- /qbins:verdict -->\n\n"
        "One line: <!-- qbins:verdict studies/toy x-vs-y brief -->\n<!-- /qbins:verdict -->\n"
    )
    assert main(["docs", "--check", str(page)]) == 1
    assert f"{page}:3" in capsys.readouterr().err
    assert main(["docs", "--write", str(page)]) == 0
    text = page.read_text()
    assert "| A | 3-5 | 11 [10, 12] (3) | 2 [1, 3] (3) |" in text and "pooled P = 1.00" in text
    assert main(["docs", "--check", str(page)]) == 0
    page.write_text(text.replace("pooled P = 1.00", "pooled P = 0.99"))
    assert main(["docs", "--check", str(page)]) == 1
    line = text[: text.index("x-vs-y brief")].count("\n") + 1
    assert update([page], write=False) == [f"{page}:{line} (studies/toy x-vs-y brief)"]


def test_docs_rejects_an_unclosed_block_and_an_unknown_comparison(tmp_path, capsys):
    make_study(tmp_path / "toy", full([1, 2, 3], [1, 2, 3], [1, 2, 3], [1, 2, 3]))
    page = tmp_path / "p.md"
    page.write_text("<!-- qbins:verdict toy -->\nno end\n")
    assert main(["docs", "--check", str(page)]) == 2
    assert "has no '<!-- /qbins:verdict -->'" in capsys.readouterr().err
    page.write_text("<!-- qbins:verdict toy nope -->\n<!-- /qbins:verdict -->\n")
    assert main(["docs", "--check", str(page)]) == 2
    assert "no comparison or table 'nope'" in capsys.readouterr().err


def test_verdict_cli_prints_markdown_and_json(tmp_path, capsys):
    study = make_study(tmp_path / "s", full([10, 11, 12], [1, 2, 3], [20, 21, 22], [1, 2, 3]))
    assert main(["verdict", str(study)]) == 0
    assert "x-better: X is better: **holds**" in capsys.readouterr().out
    assert main(["verdict", str(study), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["comparisons"][0]["pooled"]["outcome"] == "above"
    assert main(["verdict", str(tmp_path / "none")]) == 2


def test_study_refuses_seeds_the_plan_does_not_declare(tmp_path, capsys):
    out = tmp_path / "study"
    out.mkdir()
    (out / "plan.toml").write_text(PLAN.replace("A = ", "Pendulum = ", 1))
    args = ["study", "--preset", "smoke", "--agents", "sac", "--seeds", "7", "--out", str(out), "--dry-run"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "uses seed 7, which no role" in err and "--outside-plan" in err and "\n" not in err.strip()
    assert main([*args, "--outside-plan"]) == 0
    assert (
        main(["study", "--preset", "smoke", "--agents", "sac", "--seeds", "1-2", "--out", str(out), "--dry-run"]) == 0
    )


def test_the_repositorys_result_pages_are_what_the_engine_prints():
    """README and docs/: every verdict block equals the engine's output on the committed studies."""
    res = subprocess.run(
        [sys.executable, "-m", "qbins.cli", "docs", "--check"], cwd=ROOT, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
