"""Other people's learning curves (the MuJoCo anchors) and qbins's runs beside them.

``qbins/references/mujoco-published.csv`` (package data) (one row per source, algorithm, task, seed, evaluation
step) and its provenance ``mujoco-published.json`` (repository, path, commit, seeds, protocol per
curve set) are built by ``scripts/published_anchors.py`` from the SimbaV2 and TD3 repositories.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from qbins.analysis import stats
from qbins.analysis.aggregate import (  # noqa: F401 (normalise, aggregates, at_step: also read from here)
    AGGREGATE_MIN_SEEDS,
    aggregates,
    at_step,
    normalise,
    performance_profile,
    probability_of_improvement,
    runs_text,
    score_matrices,
)
from qbins.analysis.ingredients import best_utd1, ingredient_reading, level_lines, load_ingredient_costs
from qbins.analysis.recipe import (  # noqa: F401 (the recipe screening's rule: also read from here)
    ABLATION_LABELS,
    SCREENING_SEEDS,
    SCREENING_TASKS,
    SELECTION_TIE,
    UNTUNED_TASKS,
    matched_control,
    reachable_iqm,
    recipe_candidates,
    select_variant,
    selection,
    verdict_lines,
)
from qbins.analysis.render import ci_text, figure_link  # noqa: F401 (figure_link: also read from here)
from qbins.envs import is_dmc, task_name
from qbins.errors import QbinsError

PROVENANCE_FIELDS = ("source", "algorithm", "repository", "path", "commit", "seeds", "protocol")
COLUMNS = ("source", "algorithm", "task", "env", "seed", "step", "value")
DEFAULT_DIR = Path(__file__).resolve().parents[1] / "references"  # package data: found from any install


def load_published(folder: str | Path = DEFAULT_DIR, name: str = "mujoco-published") -> tuple[pd.DataFrame, list]:
    """The curves and their provenance; a curve set without a complete provenance, or curves of an
    algorithm that no provenance names, raise QbinsError naming what is missing."""
    folder = Path(folder)
    try:
        table = pd.read_csv(folder / f"{name}.csv")
        prov = json.loads((folder / f"{name}.json").read_text())["curves"]
    except (OSError, ValueError, KeyError) as e:
        raise QbinsError(f"cannot read the published curves in {str(folder)!r}: {e}") from None
    missing = [c for c in COLUMNS if c not in table]
    if missing:
        raise QbinsError(f"{name}.csv lacks the columns {missing}: needs {', '.join(COLUMNS)}")
    for p in prov:
        gap = [f for f in PROVENANCE_FIELDS if not str(p.get(f, "")).strip()]
        if gap:
            raise QbinsError(f"{name}.json: curves {p.get('algorithm', '?')!r} lack provenance fields {gap}")
        if len(str(p["commit"])) != 40:
            raise QbinsError(f"{name}.json: curves {p['algorithm']!r} name no full commit ({p['commit']!r})")
    named = {(p["source"], p["algorithm"]) for p in prov}
    found = set(map(tuple, table[["source", "algorithm"]].drop_duplicates().to_numpy()))
    if found - named:
        raise QbinsError(f"{name}.csv has curves without provenance: {sorted(found - named)}")
    return table, prov


def summary(values) -> dict[str, float]:
    """Mean, IQM, the bootstrap 95% CI of the mean (from 3 seeds), and the number of seeds:
    ``stats.describe`` under the table's column names."""
    d = stats.describe(values)
    return {"mean": d["mean"], "iqm": d["iqm"], "ci_lo": d["ci_low"], "ci_hi": d["ci_high"], "seeds": d["n"]}


def side_by_side(ours: pd.DataFrame, published: pd.DataFrame, step: int) -> pd.DataFrame:
    """One row per (task, algorithm): qbins's runs (``ours``: columns task, label, value) and the
    published curves at ``step``, each with mean, IQM, 95% CI and seeds."""
    rows = []
    for (task, label), g in ours.groupby(["task", "label"]):
        used = int(g["at"].median()) if "at" in g else step
        rows.append({"task": task, "algorithm": f"qbins {label}", "step": used, **summary(g.value)})
    pub = at_step(published, step)
    for (task, source, algorithm), g in pub.groupby(["task", "source", "algorithm"]):
        used = int(g.step.median())
        rows.append({"task": task, "algorithm": f"{algorithm} ({source})", "step": used, **summary(g.value)})
    return pd.DataFrame(rows).sort_values(["task", "algorithm"]).reset_index(drop=True)


def _ours(study_dir: Path, step: int | None = None) -> tuple[pd.DataFrame, list[str]]:
    """qbins's returns at ``step`` per task, label, seed, and the runs left out: a run that trained
    exactly ``step`` steps counts with its final test (the 10-episode test at the end of its budget),
    a longer one with its periodic evaluation nearest ``step`` (column ``at``: the step used), and one
    that never reached ``step`` is left out and named (``step=None``: every run at its own end)."""
    from qbins.analysis.load import load_study

    study = load_study(study_dir)
    runs = study.runs
    out = pd.DataFrame(
        {
            "task": runs.env.map(task_name),
            "env": runs.env,
            "label": runs.label,
            "seed": runs.seed,
            "value": runs.eval_return_mean,
            "at": runs.total_steps,
            "steps": runs.total_steps,
            "ms_per_step": 1000.0 / runs.learn_steps_per_s,
            "wall_min": runs.get("wall_time_s", pd.Series(float("nan"), index=runs.index)) / 60.0,
            "cpu": runs.get("cpu", pd.Series("", index=runs.index)),
        }
    )
    if step is None:
        return out, []
    short = out.steps < step
    left = [f"{r.env}/{r.label}/seed_{r.seed} (trained {r.steps:,} steps)" for r in out[short].itertuples()]
    out = out[~short].copy()
    m = study.metrics
    evals = m[(m.split == "eval") & (m.metric == "return_mean")]
    for i, r in out[out.steps > step].iterrows():
        e = evals[(evals.env == r.env) & (evals.label == r.label) & (evals.seed == r.seed)]
        if e.empty:
            left.append(f"{r.env}/{r.label}/seed_{r.seed} (no evaluation to read at {step:,})")
            out = out.drop(index=i)
            continue
        near = e.loc[(e.step - step).abs().idxmin()]
        out.loc[i, ["value", "at"]] = [float(near.value), int(near.step)]
    return out, left


def _fmt(row) -> str:
    ci = ci_text(row.ci_lo, row.ci_hi)
    return f"| {row.task} | {row.algorithm} | {row.step:,} | {row.mean:,.0f} | {row.iqm:,.0f} | {ci} | {row.seeds} |"


def _aggregate_lines(
    ours: pd.DataFrame, meta: dict, reference: dict[str, float], figure, markdown=None, costs=None, published=None
) -> list[str]:
    """rliable's aggregates of the agents that ran every task (the untuned tasks, ``UNTUNED_TASKS``,
    apart: read by ``untuned_lines``, aggregated only in a study of nothing else), normalised to random = 0 and the
    published SAC at 1M = 1, P(ce_plus > sac / td3), the recipe screening's selection and verdict
    (``costs``: the ingredient screening's step costs, ``load_ingredient_costs``) and, with the
    ``published`` curves, the recipe and the chosen combination beside the best UTD-1 agents
    where the study holds them, and the performance profile figure."""
    random = meta["random"]["scores"]
    ours = ours[ours.task.isin(random)]  # tasks without a random score (DeepMind Control's) are not aggregated
    if ours.empty:
        return ["Not aggregated: no task of the study has a random-play score to normalise by (MuJoCo's have)."]
    scores = normalise(ours, random, reference)
    # the tasks nobody tuned on are read by their own rule (untuned_lines), not aggregated with the
    # tasks the recipe was chosen on (unless the study has no other task)
    apart = sorted(set(scores.task) & set(UNTUNED_TASKS)) if set(scores.task) - set(UNTUNED_TASKS) else []
    pool = scores[~scores.task.isin(apart)]
    # a (agent, task) cell with fewer seeds stays out: its bootstrap would be degenerate (one run) and
    # it must not cut the others' matrices; the aggregate's tasks are those the kept cells cover, and
    # an agent then missing one of them is left out and named
    per = pool.groupby(["label", "task"]).seed.nunique()
    enough = per[per >= AGGREGATE_MIN_SEEDS].index
    mats, tasks, _ = score_matrices(pool[pd.MultiIndex.from_frame(pool[["label", "task"]]).isin(enough)])
    if not mats:
        return [f"Not yet: no agent has {AGGREGATE_MIN_SEEDS} or more runs on every task of the study."] + (
            selection(scores)[0]
        )
    agg = aggregates(mats)
    left_out = _left_out_text(pool, per, mats, tasks, apart)
    lines = [
        "Normalised per task: (return - random) / (published SAC at 1M - random); random = "
        + ", ".join(f"{t} {v:,.1f}" for t, v in random.items() if t in tasks)
        + f" ({meta['random']['protocol']}); published SAC at 1M = "
        + ", ".join(f"{t} {v:,.0f}" for t, v in reference.items() if t in tasks)
        + f". Tasks: {', '.join(tasks)}; {runs_text(mats)}.{left_out}",
        "",
        *aggregate_table(agg),
    ]
    chosen_lines, chosen = selection(scores)
    lines += chosen_lines
    if chosen is not None:  # the fresh-seed verdict, the ablations and the held-out tasks: the study's plan
        lines += verdict_lines(ours, mats, chosen)
    ing, chosen_x = ingredient_reading(scores, costs)
    lines += ing
    if published is not None:
        lines += level_lines(ours, scores, best_utd1(published), chosen_x, published)
    for other in ("sac", "td3"):
        if "ce_plus" in mats and other in mats:
            p, lo, hi = probability_of_improvement(mats["ce_plus"], mats[other])
            lines.append(f"\nP(ce_plus > {other}) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f}, rliable).")
    if figure is not None:
        path = performance_profile(mats, figure, title=f"MuJoCo at {int(ours['at'].max()):,} steps")
        lines += ["", f"![performance profiles]({figure_link(path, markdown)})"]
    return lines


def _left_out_text(pool: pd.DataFrame, per: pd.Series, mats: dict, tasks: list[str], apart: list[str]) -> str:
    """The aggregate's account of what it left out: the labels without ``AGGREGATE_MIN_SEEDS`` seeds
    on every one of its ``tasks`` (with their fewest), the tasks no label covers, and the untuned
    tasks read apart."""
    fewest = per.unstack(fill_value=0).reindex(columns=tasks, fill_value=0).min(axis=1)
    few = [lab for lab in dict.fromkeys(pool.label) if lab not in mats]
    text = (
        f" Left out until they have {AGGREGATE_MIN_SEEDS} seeds on every task: "
        + ", ".join(f"{lab} (fewest {fewest[lab]})" for lab in few)
        + "."
        if few
        else ""
    )
    missing = sorted(set(pool.task) - set(tasks))
    if missing:
        text += f" Left out until an agent has {AGGREGATE_MIN_SEEDS} seeds there: {', '.join(missing)}."
    if apart:
        text += f" Not aggregated: {', '.join(apart)}, read by the study's plan (its held-out comparisons)."
    return text


def published_sac(published: pd.DataFrame, step: int) -> pd.Series:
    """Per task, the published SAC's (SimbaV2's repository) mean over seeds at its evaluation nearest ``step``."""
    near = at_step(published[(published.source == "SimbaV2") & (published.algorithm == "SAC")], step)
    return near.groupby("task").value.mean()


def untuned_published(published: pd.DataFrame, step: int = 100_000) -> dict[str, list[tuple[str, float]]]:
    """Per task, the published points placed beside the untuned tasks' reading: SAC (SimbaV2's
    repository, ``published_sac``) and the best UTD-1 agent (``best_utd1``), each its mean over seeds
    at the evaluation nearest ``step``."""
    sac = published_sac(published, step)
    best = best_utd1(published, step)
    return {
        t: [("SAC", float(sac[t]))] + ([(f"best UTD-1 ({best[t][0]})", best[t][1])] if t in best else [])
        for t in sac.index
    }


def aggregate_table(agg: pd.DataFrame) -> list[str]:
    """Markdown rows of ``aggregates``' table."""
    return [
        "| agent | IQM | 95% CI | optimality gap | 95% CI |",
        "|---|---|---|---|---|",
        *(
            f"| {r.algorithm} | {r.iqm:.3f} | [{r.iqm_lo:.3f}, {r.iqm_hi:.3f}] | {r.optimality_gap:.3f} | "
            f"[{r.gap_lo:.3f}, {r.gap_hi:.3f}] |"
            for r in agg.itertuples()
        ),
    ]


def mujoco_report(
    study_dir: str | Path,
    step: int = 100_000,
    folder: str | Path = DEFAULT_DIR,
    figure: str | Path | None = None,
    markdown: str | Path | None = None,
    also: tuple[str | Path, ...] = (),
) -> str:
    """Markdown: qbins's MuJoCo runs at ``step`` beside the published SAC, TD3 and SimbaV2 curves,
    normalised aggregates (rliable) where every task has runs, and the cost (per learning step, and the
    wall time of one run as it ran: beside the study's other runs); ``figure``: where
    to write the performance profiles (PNG), linked relative to ``markdown`` (where the page will be
    written; without it, by the figure's file name). ``also``: studies whose runs join the comparison
    under their own labels (e.g. ``mujoco-100k`` for qbins's ``sac`` beside the recipe's verdict); a
    label in two of them raises QbinsError."""
    published, prov = load_published(folder)
    meta = json.loads((Path(folder) / "mujoco-published.json").read_text())
    ours, left_out = _ours(Path(study_dir), step)
    for other in also:
        theirs, theirs_left = _ours(Path(other), step)
        both = sorted(set(ours.label) & set(theirs.label))
        if both:
            raise QbinsError(f"--also {str(other)!r}: labels {both} are in two studies; each label must be in one")
        ours, left_out = pd.concat([ours, theirs], ignore_index=True), left_out + theirs_left
    if ours.empty:
        raise QbinsError(
            f"no run of {str(study_dir)!r} reached step {step:,}: pass a --step its runs reached "
            f"(left out: {'; '.join(left_out[:3])}{' ...' if len(left_out) > 3 else ''})"
        )
    if (Path(folder) / "dmc-published.csv").is_file() and ours.env.map(is_dmc).any():  # beside only
        dmc, dmc_prov = load_published(folder, "dmc-published")
        published, prov = pd.concat([published, dmc], ignore_index=True), prov + dmc_prov
    table = side_by_side(ours, published[published.task.isin(ours.task)], step)
    reference = published_sac(published, 1_000_000).to_dict()
    sources = [f"- {p['algorithm']} ({p['source']}): {p['repository']} `{p['path']}` at {p['commit'][:12]}, "
               f"{p['seeds']} seeds; {p['protocol']}" for p in prov]  # fmt: skip
    return "\n".join(
        [
            f"### Final return at {step:,} steps beside published curves",
            "",
            "| task | algorithm | step | mean | IQM | 95% CI of the mean | seeds |",
            "|---|---|---|---|---|---|---|",
            *(_fmt(r) for r in table.itertuples()),
            "",
            *([f"Left out (they never reached step {step:,}): {'; '.join(left_out)}.", ""] if left_out else []),
            "Published curves:",
            *sources,
            "",
            "### Aggregates",
            "",
            *_aggregate_lines(ours, meta, reference, figure, markdown, load_ingredient_costs(study_dir), published),
            "",
            *_cost_lines(ours),
            *_plan_lines(Path(study_dir)),
        ]
    )


def _plan_lines(study_dir: Path) -> list[str]:
    """The study's verdict by its plan (``qbins verdict``), where the study has one."""
    from qbins.analysis.plan import PLAN_FILE
    from qbins.analysis.verdict import verdict, verdict_markdown

    if not (study_dir / PLAN_FILE).is_file():
        return []
    return ["", *verdict_markdown(verdict(study_dir)).splitlines()]


def _cost_lines(ours: pd.DataFrame) -> list[str]:
    """Markdown: per label and CPU, the mean ms per learning step and the median [min, max] wall time
    of one run (as it ran, beside the study's other runs; "-" where the summaries lack it)."""
    cost = (
        ours.groupby(["label", "cpu"])
        .agg(ms_per_step=("ms_per_step", "mean"), wall=("wall_min", "median"), lo=("wall_min", "min"),
             hi=("wall_min", "max"), steps=("steps", "median"))
        .reset_index()
    )  # fmt: skip
    return [
        "### Cost",
        "",
        "| agent | CPU | ms per learning step (mean over runs) | wall time of one run, min: median [min, max] "
        "(its steps) |",
        "|---|---|---|---|",
        *(
            f"| {r.label} | {r.cpu} | {r.ms_per_step:.1f} | "
            + (f"{r.wall:.0f} [{r.lo:.0f}, {r.hi:.0f}] ({r.steps:,.0f}) |" if pd.notna(r.wall) else "- |")
            for r in cost.itertuples()
        ),
        "",
    ]
