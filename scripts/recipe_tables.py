"""Print the recipe screening's per-seed tables (docs/mujoco.md, "Screening status") as markdown.

Reads a study's results.csv (default docs/studies/mujoco-recipe): for each task and label, the final
10-episode test return, the Q MAE and the ms per learning step of the screening's seeds (1-3); a dash is a run not yet
made. With --verdict CHOSEN CONTROL: the verdict's per-seed final returns of the two labels on
HalfCheetah-v4, Hopper-v4 and Walker2d-v4, seeds 1-10, instead. With --paper LABEL AGAINST_DIR: the
recipe's LABEL run on the paper's tasks (the study at STUDY_DIR) beside the agents of AGAINST_DIR (the
paper-preset study) on the same seeds, per task and aggregated with rliable, instead.
Usage: python scripts/recipe_tables.py [STUDY_DIR] [--verdict CHOSEN CONTROL | --paper LABEL AGAINST_DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from qbins.analysis.recipe import SCREENING_SEEDS as SEEDS
from qbins.analysis.recipe import SCREENING_TASKS

TASKS = tuple(f"{task}-v4" for task in SCREENING_TASKS)
LABELS = {
    "sac_ce": "`sac_ce` (`support=auto`)",
    "sac_ce_scaled": "`sac_ce_scaled` (initial temperature 1)",
    "sac_ce_scaled_a": "`sac_ce_scaled_a` (initial temperature 0.01)",
    "sac_ce_scaled_obs": "`sac_ce_scaled_obs`",
    "sac_ce_scaled_obs_gamma": "`sac_ce_scaled_obs_gamma` (gamma 0.995)",
    "sac_matched": "`sac_matched` (`sac` with reward scaling, `obs_norm`, gamma 0.995, initial "
    "temperature 0.01; no LayerNorm)",
    "ce_plus_recipe": "`ce_plus_recipe` (`ce_plus`, TD3's actor, with `support=scaled`, `obs_norm`, gamma 0.995)",
}


def _describe(label: str) -> str:
    if label in LABELS:
        return LABELS[label]
    if label.startswith("sac_ln"):
        return f"`{label}` (the matched MSE control of `sac_ce{label[len('sac_ln') :]}`)"
    return f"`{label}`"


def _cells(runs: pd.DataFrame, column: str, fmt: str, seeds=SEEDS) -> str:
    by_seed = dict(zip(runs["seed"], runs[column], strict=True))
    return " / ".join(format(by_seed[s], fmt) if s in by_seed else "-" for s in seeds)


VERDICT_TASKS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4")
VERDICT_SEEDS = tuple(range(1, 11))


def verdict_table(results: pd.DataFrame, chosen: str, control: str) -> str:
    """The verdict's final returns per task and seed (1-10, a dash for a run not yet made): the
    chosen variant and its matched control, one row each per task."""
    ok = results[(results["status"] == "ok") & results["seed"].isin(VERDICT_SEEDS)]
    out = ["| task | label | final return, seed " + " / ".join(map(str, VERDICT_SEEDS)) + " |", "|---|---|---|"]
    for task in VERDICT_TASKS:
        for label in (chosen, control):
            runs = ok[(ok["env"] == task) & (ok["label"] == label)]
            out.append(f"| {task} | `{label}` | {_cells(runs, 'eval_return_mean', ',.0f', VERDICT_SEEDS)} |")
    return "\n".join(out)


def tables(results: pd.DataFrame) -> str:
    ok = results[(results["status"] == "ok") & results["seed"].isin(SEEDS)].copy()
    ok["ms_per_learn_step"] = 1000.0 / ok["learn_steps_per_s"]
    labels = [label for label in LABELS if label in set(ok["label"])]
    labels += sorted(set(ok["label"]) - set(labels))
    out = []
    for task in TASKS:
        out.append(
            f"| variant ({task}) | final return, seed 1 / 2 / 3 | Q MAE, seed 1 / 2 / 3 "
            "| ms per learning step, seed 1 / 2 / 3 |"
        )
        out.append("|---|---|---|---|")
        for label in labels:
            runs = ok[(ok["env"] == task) & (ok["label"] == label)]
            if runs.empty:
                continue
            out.append(
                f"| {_describe(label)} | {_cells(runs, 'eval_return_mean', ',.0f')} "
                f"| {_cells(runs, 'q_mae', '.1f')} | {_cells(runs, 'ms_per_learn_step', '.1f')} |"
            )
        out.append("")
    n = len(ok[ok["label"].isin(LABELS)])
    out.append(f"({n} runs of the first-planned labels; {len(ok)} in all.)")
    return "\n".join(out)


PAPER_AGENTS = ("ce_plus", "sac", "td3", "ctd4", "ce")  # the paper-preset study's agents shown beside LABEL


def paper_lines(study, against, label: str, agents=PAPER_AGENTS) -> str:
    """Markdown: ``label``'s final returns on each task of ``study`` (a ``qbins.analysis.load.Study``)
    beside ``agents`` of the study ``against`` on the same seeds (mean / IQM / 95% CI of the mean
    (seeds), Welch's test against ``label``), then rliable's IQM and optimality gap and P(label > agent)
    over the tasks where some agent beats random play (``paper_task_scores``' normalisation)."""
    from dataclasses import replace

    from qbins.analysis import aggregate
    from qbins.analysis.published import aggregate_table
    from qbins.analysis.recipe import returns_cell, welch_cell

    ours = study.runs[study.runs.label == label]
    seeds, tasks = set(ours.seed), list(dict.fromkeys(ours.env))
    keep = against.runs.label.isin(agents) & against.runs.seed.isin(seeds) & against.runs.env.isin(tasks)
    theirs = against.runs[keep]
    shown = [a for a in agents if a in set(theirs.label) and a != label]
    out = [
        f"Final return: mean / IQM / 95% CI of the mean (seeds {min(seeds)}-{max(seeds)} at most); Welch's "
        f"t-test against {label} (p, Cohen's d of {label} minus the agent).",
        "",
        "| task | agent | final return | Welch |",
        "|---|---|---|---|",
    ]
    for task in tasks:
        a = ours[ours.env == task].eval_return_mean.to_numpy()
        out.append(f"| {task} | `{label}` | {returns_cell(a)} | |")
        for agent in shown:
            b = theirs[(theirs.env == task) & (theirs.label == agent)].eval_return_mean.to_numpy()
            if b.size:
                out.append(f"| {task} | `{agent}` | {returns_cell(b)} | {welch_cell(a, b)} |")
    joined = replace(
        against,
        runs=pd.concat([ours, theirs], ignore_index=True),
        configs=pd.concat([study.configs, against.configs], ignore_index=True),
        metrics=pd.concat([study.metrics, against.metrics], ignore_index=True),
    )
    scores, rule = aggregate.paper_task_scores(joined, (label, *shown))
    mats, agg_tasks, runs = aggregate.score_matrices(scores)
    if label not in mats or len(agg_tasks) < 2 or runs < aggregate.AGGREGATE_MIN_SEEDS:
        need = f"{label} needs {aggregate.AGGREGATE_MIN_SEEDS} seeds on every task"
        return "\n".join([*out, "", f"Aggregates: not yet ({need})."])
    out += ["", f"{rule}. {aggregate.runs_text(mats)}.", "", *aggregate_table(aggregate.aggregates(mats)), ""]
    for agent in shown:
        if agent in mats:
            p, lo, hi = aggregate.probability_of_improvement(mats[label], mats[agent])
            out.append(f"P({label} > {agent}) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f}, rliable).")
    return "\n".join(out)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", nargs="?", default="docs/studies/mujoco-recipe", type=Path)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--verdict", nargs=2, metavar=("CHOSEN", "CONTROL"), help="the verdict's table instead")
    mode.add_argument("--paper", nargs=2, metavar=("LABEL", "AGAINST_DIR"), help="the paper tasks' tables instead")
    args = parser.parse_args()
    if args.paper:
        from qbins.analysis.load import load_study

        print(paper_lines(load_study(args.study), load_study(args.paper[1]), args.paper[0]))
    else:
        results = pd.read_csv(args.study / "results.csv")
        print(verdict_table(results, *args.verdict) if args.verdict else tables(results))
