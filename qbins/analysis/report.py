"""``qbins report``: the paper's figures and tables from a study, statistics, a verdict per claim.

Reads only the study's files (results.csv, each run's config.json and metrics.csv). Writes
report.md, a self-contained report.html (figures embedded), figures/ (PNG and SVG) and tables/
(CSV).
"""

from __future__ import annotations

import os
import platform
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from qbins import io
from qbins.analysis import claims as claims_mod
from qbins.analysis import timing
from qbins.analysis.aggregate import AGGREGATE_MIN_SEEDS
from qbins.analysis.figures import colours, task_figures
from qbins.analysis.load import Study, load_study
from qbins.analysis.render import Block, figure_link, to_html, to_markdown  # noqa: F401  (re-exported)
from qbins.analysis.tables import (  # noqa: F401  (re-exported: the report's tables)
    BASELINES,
    CLASSIFIERS,
    HYPER,
    add_derived,
    final_returns,
    seed_accounting,
    solved_table,
    table2,
    table3,
    tests_table,
    time_per_step,
)
from qbins.evaluation import cpu_model


def claims(study: Study, also: tuple[Study, ...] = ()) -> pd.DataFrame:
    """Every quantitative claim of the paper (``qbins.analysis.claims.CLAIMS``) with our verdict; a
    claim ``study`` cannot measure is judged on the first study of ``also`` that can."""
    return claims_mod.evaluate(add_derived(study), scale=_scale, others=tuple(add_derived(s) for s in also))


# --- claims -----------------------------------------------------------------------------------
def _steps_text(steps) -> str:
    steps = sorted({int(x) for x in steps})
    if len(steps) <= 3:
        return "/".join(f"{s:,}" for s in steps)
    return f"{steps[0]:,}-{steps[-1]:,}"


def _scale(study: Study, envs=None) -> str:
    r = study.runs if envs is None else study.runs[study.runs.env.isin(envs)]
    if r.empty:
        return "-"
    per = r.groupby(["env", "label"]).seed.nunique()  # seeds per (task, agent)
    seeds = (f"{per.min()}" if per.min() == per.max() else f"{per.min()}-{per.max()}") + " seeds"
    if per.min() != per.max():  # each agent's seeds per task, its fewest to its most
        each = per.groupby(level="label").agg(["min", "max"])
        seeds += " (" + ", ".join(f"{k} {a}" + (f"-{b}" if b != a else "") for k, (a, b) in each.iterrows()) + ")"
    c = study.configs if envs is None else study.configs[study.configs.env.isin(envs)]
    eps = sorted({int(e) for e in c.get("episodes", pd.Series(dtype=float)).fillna(0)} - {0})
    if eps:
        budget = f"{'/'.join(map(str, eps))} episodes ({_steps_text(r.total_steps)} steps)"
    else:
        budget = f"{_steps_text(r.total_steps)} steps"
    return f"{r.env.nunique()} task(s), {seeds}, {budget}"


# --- the report -------------------------------------------------------------------------------
def _versions() -> str:
    import gymnasium
    import torch

    import qbins

    return (
        f"qbins {qbins.__version__}, torch {torch.__version__}, gymnasium {gymnasium.__version__}, "
        f"numpy {np.__version__}, pandas {pd.__version__}, Python {sys.version.split()[0]}"
    )


def _budget_text(study: Study) -> str:
    """How long the runs trained: the paper's N-episode reading or RL Zoo's step budgets."""
    c = study.configs
    eps = sorted(set(c.get("episodes", pd.Series([0])).fillna(0).astype(int)))
    base = (
        "Budget. Algorithm 1 of the paper loops over N training episodes and its figures run 0-100 on the "
        "x-axis: qbins reads N = 100 training episodes per task (the `paper` preset), with RL Zoo's step budgets "
        "(20k / 50k / 500k / 500k steps) as the other reading (the `zoo` preset). "
    )
    if eps and eps != [0]:
        steps = "; ".join(f"{env} {_steps_text(g.total_steps)}" for env, g in study.runs.groupby("env", sort=False))
        return base + f"These runs: {', '.join(map(str, eps))} training episodes each (env steps taken: {steps})."
    return base + f"These runs: step budgets of {'/'.join(f'{int(x):,}' for x in sorted(set(c.steps)))} steps."


def _settings_text(study: Study) -> str:
    """The speed settings the runs trained with, counted over runs (from summaries, else configs)."""
    r, c = study.runs, study.configs  # one row per finished run each, in the same order (load_study)
    parts = []
    for what, col, cfg_col in (
        ("compiled update", "compiled", "compile"),
        ("torch threads per process", "torch_threads", "threads"),
        ("population size", "population_size", None),
        ("precision", "precision_used", "precision"),
        ("device", None, "device"),
    ):
        vals = r[col] if col in r else pd.Series([np.nan] * len(r), index=r.index)
        if cfg_col is not None and cfg_col in c:
            vals = vals.where(vals.notna(), pd.Series(c[cfg_col].to_numpy(), index=r.index))
        vals = vals.map(lambda v: f"{v:g}" if isinstance(v, float) and np.isfinite(v) else v)
        counts = vals.astype(object).where(vals.notna(), "not recorded").astype(str).value_counts()
        parts.append(f"{what}: " + ", ".join(f"{k} ({n} runs)" for k, n in counts.items()))
    return "Speed settings (from the runs' summaries and configs): " + "; ".join(parts) + "."


def _machines_text(study: Study, extra: tuple[Study, ...] = ()) -> str:
    """The CPUs the runs were timed on, counted, and how times are compared."""

    def counts(st: Study) -> str:
        c = timing.machine(st.runs).value_counts()
        return ", ".join(f"{k} ({n} runs)" for k, n in c.items())

    text = f"CPUs the runs trained on (from their summaries): {counts(study)}"
    text += "".join(f"; in {s.path}: {counts(s)}" for s in extra)
    return text + (
        ". A time is compared only between runs timed on one CPU: per task, the CPU most of the two agents' "
        "runs share; runs timed on another are left out of that comparison (the claims' notes say so)."
    )


def group_ce_kl(table: pd.DataFrame) -> pd.DataFrame:
    """The claims table with each KL claim that reads as a CE claim with the same measurement and
    verdict folded into it ("CE/KL needs ..."): the two have identical gradients and KL is judged on
    ce's runs, so the pair is one finding. The note that says so is stated once, not per row."""
    t = table.copy()
    t["note"] = t.note.map(lambda n: "; ".join(x for x in str(n).split("; ") if x and x != claims_mod.KL_NOTE))
    by_text = {row.claim: i for i, row in t.iterrows()}
    drop = []
    for i, row in t.iterrows():
        twin = re.sub(r"\bKL\b", "CE", row.claim)
        j = by_text.get(twin)
        if twin == row.claim or j is None:
            continue
        ce = t.loc[j]
        if (ce.measured, ce.verdict) == (row.measured, row.verdict):
            t.loc[j, "claim"] = re.sub(r"^CE\b", "CE/KL", ce.claim)
            drop.append(i)
    return t.drop(index=drop).reset_index(drop=True)


SUMMARY_COLUMNS = ["claim", "verdict", "measured"]


def _tables(study: Study, extra: tuple[Study, ...]) -> dict[str, pd.DataFrame]:
    return {
        "table2_hyperparameters": table2(study),
        "table3_comparison": table3(study),
        "final_return": final_returns(study),
        "statistical_tests": tests_table(study),
        "claims": claims(study, extra),
        "seed_accounting": seed_accounting(study),
        "time_per_step": time_per_step(study),
        "solved": solved_table(study),
    }


def _summary_blocks(study: Study, tables: dict[str, pd.DataFrame], title: str) -> list[Block]:
    """One screen first: what the study is, and per claim (CE and KL as one) its verdict and number."""
    grouped = group_ce_kl(tables["claims"])
    counts = grouped.verdict.value_counts()
    tally = ", ".join(f"{n} {v}" for v, n in counts.items())
    return [
        Block("h1", title),
        Block(
            "p",
            f"Study: {study.path}. {len(study.runs)} finished runs, {len(study.failed)} failed. "
            f"Scale: {_scale(study)}. Every number below is computed from the study's files.",
        ),
        Block("h2", "Summary: the paper's claims and our verdicts"),
        Block(
            "p",
            f"{len(grouped)} claims: {tally}. CE and KL have identical gradients (tested), so KL's claims are "
            "judged on ce's runs and a CE/KL row is one finding. Verdicts hold at the scale stated; 'not "
            "measurable at this scale' means the study lacks the tasks, agents, seeds or learning the claim "
            f"needs. {claims_mod.RANGE_RULE[0].upper()}{claims_mod.RANGE_RULE[1:]}. The full table with what "
            "each claim measures and why follows the figures.",
        ),
        Block("table", grouped[SUMMARY_COLUMNS]),
    ]


def _result_blocks(tables: dict[str, pd.DataFrame]) -> list[Block]:
    return [
        Block("h2", "Final return per task (deterministic policy, test episodes)"),
        Block("table", tables["final_return"], "mean, sd, IQM and 95% percentile-bootstrap CI over seeds"),
        Block("h2", "Training time per step and per episode"),
        Block(
            "table",
            tables["time_per_step"],
            "ms per training step after the warm-up (evaluation and compilation excluded) and s per learning "
            "episode, means over the seeds timed on each CPU, with the ratio to SAC's runs on the same task and "
            "CPU; shown as context: the time claims are judged on a timing study (like conditions, an idle "
            "machine) and per step, since episode length depends on the policy on every task but Pendulum",
        ),
        Block("h2", "Table 3: comparison"),
        Block("table", tables["table3_comparison"], "means over seeds"),
        Block("h2", "Statistical tests of final return"),
        Block(
            "table",
            tables["statistical_tests"],
            "paired t-test (seed k with seed k; effect size d_z) and Welch's t-test (Cohen's d)",
        ),
    ]


def _aggregate_blocks(study: Study, figdir: Path) -> list[Block]:
    """rliable over the study's tasks: IQM and optimality gap of normalised final returns, the
    probability that qbins's recommended agent and the paper's ce improve on the baselines, and the
    performance profiles."""
    from qbins.analysis import aggregate

    per = study.runs.groupby(["label", "env"]).seed.nunique().groupby("label").min()
    labels = tuple(per[per >= AGGREGATE_MIN_SEEDS].index)
    scores, rule = aggregate.paper_task_scores(study, labels)
    mats, tasks, runs = aggregate.score_matrices(scores)
    if len(tasks) < 2 or runs < 2 or len(mats) < 2:
        return []
    pairs = [(a, b) for a in ("ce_plus", "ce") for b in ("sac", "ctd4", "td3") if a in mats and b in mats]
    probs = [(a, b, *aggregate.probability_of_improvement(mats[a], mats[b])) for a, b in pairs]
    path = aggregate.performance_profile(mats, figdir / "aggregate_performance_profile.png", title="all tasks")
    text = (
        f"{rule}. Tasks: {', '.join(tasks)}; the agents with at least {AGGREGATE_MIN_SEEDS} seeds on every "
        f"task, each with as many seeds on every task as on its task with the fewest (the lowest seed "
        f"numbers; rliable's stratified bootstrap needs as many runs per task): {aggregate.runs_text(mats)}, "
        "2,000 bootstrap replications. "
        + " ".join(f"P({a} > {b}) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f})." for a, b, p, lo, hi in probs)
    )
    return [
        Block("h2", "Aggregates over the tasks (rliable)"),
        Block("p", text),
        Block("table", _aggregate_frame(aggregate.aggregates(mats))),
        Block("figure", path, "performance profiles: the fraction of runs above each normalised score"),
    ]


def _aggregate_frame(agg: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "agent": agg.algorithm,
            "IQM": agg.iqm.round(3),
            "IQM 95% CI": [f"[{a:.3f}, {b:.3f}]" for a, b in zip(agg.iqm_lo, agg.iqm_hi)],
            "optimality gap": agg.optimality_gap.round(3),
            "gap 95% CI": [f"[{a:.3f}, {b:.3f}]" for a, b in zip(agg.gap_lo, agg.gap_hi)],
        }
    )


def _figure_blocks(study: Study, figdir: Path) -> list[Block]:
    palette = colours(list(dict.fromkeys(study.runs.label)))
    blocks = []
    for env in dict.fromkeys(study.runs.env):
        blocks.append(Block("h2", f"Figures: {env}"))
        for kind, paths in task_figures(env, study.metrics, study.runs, figdir, palette).items():
            blocks.append(Block("figure", paths[0], f"{env}: {kind.replace('_', ' ')}"))
    return blocks


def _detail_blocks(study: Study, tables: dict[str, pd.DataFrame]) -> list[Block]:
    blocks = [
        Block("h2", "Claims in full: what each measures, the scale it was judged at, and why"),
        Block("table", group_ce_kl(tables["claims"])),
        Block("h2", "Table 2: hyperparameters used (read from the runs' configs)"),
        Block("table", tables["table2_hyperparameters"]),
    ]
    if len(tables["solved"]):
        blocks += [
            Block("h2", "Which agents solve the tasks"),
            Block(
                "table",
                tables["solved"],
                "Gymnasium's thresholds (MountainCarContinuous 90, LunarLander 200, BipedalWalker 300); on "
                "MountainCar a return near 0 means the car never reached the flag (it learned to save action cost)",
            ),
        ]
    blocks += [
        Block("h2", "Seeds per task and agent: finished, failed, diverged"),
        Block(
            "table",
            tables["seed_accounting"],
            "every run the study asked for; no statistic above drops a seed silently: failed and diverged "
            "seeds have no final return and are counted here",
        ),
    ]
    if len(study.failed):
        cols = [c for c in ("run", "failure", "error") if c in study.failed.columns]
        blocks += [Block("h2", "Failed runs"), Block("table", study.failed[cols])]
    return blocks


def _provenance_blocks(study: Study, extra: tuple[Study, ...], out: Path) -> list[Block]:
    cmd = "qbins report " + str(study.path) + "".join(f" --also {s.path}" for s in extra)
    return [
        Block("h2", "How this was run"),
        Block(
            "p",
            f"Versions: {_versions()}. Report made on: {platform.platform()}, {cpu_model()}, "
            f"{os.cpu_count()} cores. Report command: {cmd} --out {out}.",
        ),
        Block("p", _budget_text(study)),
        Block("p", _settings_text(study)),
        Block("p", _machines_text(study, extra)),
        Block("p", "Study runs: see study.json in the study directory (one entry per run, with overrides)."),
    ]


def _write(blocks: list[Block], out: Path, figdir: Path, title: str, markdown_copy) -> Path:
    md = to_markdown(blocks, out)
    (out / "report.md").write_text(md)
    if markdown_copy is not None:
        copy = Path(markdown_copy)
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_text(md.replace("](figures/", f"]({figure_link(figdir, copy)}/"))
    (out / "report.html").write_text(to_html(blocks, title))
    return out / "report.md"


def make_report(
    study_dir: str | Path,
    out: str | Path,
    markdown_copy: str | Path | None = None,
    title: str = "qbins reproduction report: Kim 2025, classification critics",
    also: tuple[str | Path, ...] = (),
) -> Path:
    """Write the report of ``study_dir`` to ``out``; returns the path of report.md.

    ``markdown_copy``: also write the Markdown there, with figure links relative to it
    (how ``docs/reproduction.md`` is made). ``also``: further study directories; a claim that
    ``study_dir`` cannot measure is judged on the first of them that can (the time claims on a timing
    study, ``qbins study --study timing``); their runs appear nowhere else. Layout: a one-screen summary
    of the verdicts, the results, the figures, then the claims in full and the provenance.
    """
    study = add_derived(load_study(study_dir))
    extra = tuple(add_derived(load_study(p)) for p in also)
    out = Path(out)
    figdir, tabdir = out / "figures", out / "tables"
    tabdir.mkdir(parents=True, exist_ok=True)
    tables = _tables(study, extra)
    for name, df in tables.items():
        io.write_csv(tabdir / f"{name}.csv", df)
    blocks = _summary_blocks(study, tables, title) + _result_blocks(tables) + _aggregate_blocks(study, figdir)
    blocks += _figure_blocks(study, figdir)
    blocks += _detail_blocks(study, tables) + _provenance_blocks(study, extra, out)
    return _write(blocks, out, figdir, title, markdown_copy)
