"""Other people's learning curves (the MuJoCo anchors) and qbins's runs beside them.

``qbins/references/mujoco-published.csv`` (package data) (one row per source, algorithm, task, seed, evaluation
step) and its provenance ``mujoco-published.json`` (repository, path, commit, seeds, protocol per
curve set) are built by ``scripts/published_anchors.py`` from the SimbaV2 and TD3 repositories.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from qbins.analysis import stats
from qbins.analysis.aggregate import (  # noqa: F401 (normalise, aggregates: also read from here)
    AGGREGATE_MIN_SEEDS,
    aggregates,
    normalise,
    performance_profile,
    probability_of_improvement,
    runs_text,
    score_matrices,
)
from qbins.analysis.render import figure_link  # noqa: F401 (also read from here)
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


def at_step(table: pd.DataFrame, step: int) -> pd.DataFrame:
    """Per (source, algorithm, task, seed) the evaluation nearest to ``step`` (SimbaV2's SAC evaluates
    every 16,666 steps: its 100k point is step 99,996), with the step it used."""
    t = table.assign(gap=(table.step - step).abs())
    idx = t.groupby(["source", "algorithm", "task", "seed"]).gap.idxmin()
    return t.loc[idx].drop(columns="gap").reset_index(drop=True)


def summary(values) -> dict[str, float]:
    """Mean, IQM, the bootstrap 95% CI of the mean (from 3 seeds), and the number of seeds."""
    v = np.asarray(values, float)
    lo, hi = stats.bootstrap_ci(v) if v.size >= stats.MIN_SEEDS_FOR_CI else (float("nan"), float("nan"))
    return {"mean": float(v.mean()), "iqm": float(stats.iqm(v)), "ci_lo": lo, "ci_hi": hi, "seeds": int(v.size)}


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
            "task": runs.env.str.split("-").str[0],
            "env": runs.env,
            "label": runs.label,
            "seed": runs.seed,
            "value": runs.eval_return_mean,
            "at": runs.total_steps,
            "steps": runs.total_steps,
            "ms_per_step": 1000.0 / runs.learn_steps_per_s,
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


def _ci_text(lo: float, hi: float) -> str:
    """A 95% CI in return units, or "-" where there are too few seeds for one."""
    return f"[{lo:,.0f}, {hi:,.0f}]" if np.isfinite(lo) else "-"


def _fmt(row) -> str:
    ci = _ci_text(row.ci_lo, row.ci_hi)
    return f"| {row.task} | {row.algorithm} | {row.step:,} | {row.mean:,.0f} | {row.iqm:,.0f} | {ci} | {row.seeds} |"


def _aggregate_lines(ours: pd.DataFrame, meta: dict, reference: dict[str, float], figure, markdown=None) -> list[str]:
    """rliable's aggregates of the agents that ran every task, normalised to random = 0 and the
    published SAC at 1M = 1, P(ce_plus > sac / td3), the recipe screening's selection and verdict
    where the study holds them, and the performance profile figure."""
    random = meta["random"]["scores"]
    scores = normalise(ours, random, reference)
    # a (agent, task) cell with fewer seeds stays out: its bootstrap would be degenerate (one run) and
    # it must not cut the others' matrices; the aggregate's tasks are those the kept cells cover, and
    # an agent then missing one of them is left out and named
    per = scores.groupby(["label", "task"]).seed.nunique()
    enough = per[per >= AGGREGATE_MIN_SEEDS].index
    mats, tasks, _ = score_matrices(scores[pd.MultiIndex.from_frame(scores[["label", "task"]]).isin(enough)])
    if not mats:
        return [f"Not yet: no agent has {AGGREGATE_MIN_SEEDS} or more runs on every task of the study."] + (
            selection(scores)[0]
        )
    agg = aggregates(mats)
    fewest = per.unstack(fill_value=0).reindex(columns=tasks, fill_value=0).min(axis=1)
    few = [lab for lab in dict.fromkeys(scores.label) if lab not in mats]
    left_out = (
        f" Left out until they have {AGGREGATE_MIN_SEEDS} seeds on every task: "
        + ", ".join(f"{lab} (fewest {fewest[lab]})" for lab in few)
        + "."
        if few
        else ""
    )
    missing = sorted(set(scores.task) - set(tasks))
    if missing:
        left_out += f" Left out until an agent has {AGGREGATE_MIN_SEEDS} seeds there: {', '.join(missing)}."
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
    if chosen is not None:
        lines += verdict_lines(ours, mats, chosen)
    for other in ("sac", "td3"):
        if "ce_plus" in mats and other in mats:
            p, lo, hi = probability_of_improvement(mats["ce_plus"], mats[other])
            lines.append(f"\nP(ce_plus > {other}) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f}, rliable).")
    if figure is not None:
        path = performance_profile(mats, figure, title=f"MuJoCo at {int(ours['at'].max()):,} steps")
        lines += ["", f"![performance profiles]({figure_link(path, markdown)})"]
    return lines


SELECTION_TIE = 0.01  # IQMs closer than this are a tie, won by the variant with fewer ingredients


def recipe_candidates() -> dict[str, int]:
    """The recipe screening's candidates (the ``sac_ce`` variants of ``qbins.study.grid``), in the
    ladder's order, each with its number of ingredients (its settings, the initial temperature not
    counted: it is a setting of the scaling, docs/mujoco.md's amendment)."""
    from qbins.study.grid import RECIPE_VARIANTS

    return {lab: len(set(sets) - {"init_alpha"}) for lab, (agent, sets) in RECIPE_VARIANTS.items() if agent == "sac_ce"}


def select_variant(iqm: dict[str, float], ingredients: dict[str, int], tie: float = SELECTION_TIE) -> str:
    """The selection rule fixed before the screening (docs/mujoco.md): the highest IQM of normalised
    scores wins; every variant less than ``tie`` below it ties with it, and among the tied the one
    with the fewest ingredients wins (the earlier in ``ingredients``' order where counts are equal)."""
    best = max(iqm[lab] for lab in ingredients)
    tied = [lab for lab in ingredients if best - iqm[lab] < tie]
    return min(tied, key=lambda lab: ingredients[lab])  # min keeps the first of equal counts


SCREENING_TASKS = ("Hopper", "Walker2d")  # the recipe screening's tasks and seeds (docs/mujoco.md)
SCREENING_SEEDS = (1, 2, 3)


def selection(scores: pd.DataFrame, candidates: dict[str, int] | None = None) -> tuple[list[str], str | None]:
    """The screening's selection rule on normalised ``scores`` (task, label, seed, value): Markdown
    lines and the chosen label. Only the screening's tasks and seeds count, so the verdict's further
    runs of the chosen variant never move the choice; a study without candidates gets ``([], None)``,
    and one where a candidate that ran lacks a screening seed on a screening task gets a "Not yet"
    line naming it and ``None``, unless no scores of its missing runs can change the choice (its
    highest reachable IQM, ``reachable_iqm``, at least the tie margin below the best complete
    candidate's): the choice is then made and the line says so."""
    candidates = recipe_candidates() if candidates is None else candidates
    ran = {lab: n for lab, n in candidates.items() if lab in set(scores.label)}
    if not ran:
        return [], None
    lines = ["", "### Selection (the recipe screening's rule)", ""]
    s = scores[scores.label.isin(ran) & scores.task.isin(SCREENING_TASKS) & scores.seed.isin(SCREENING_SEEDS)]
    have = s.groupby(["label", "task"]).seed.nunique()
    waiting = [lab for lab in ran if any(have.get((lab, t), 0) < len(SCREENING_SEEDS) for t in SCREENING_TASKS)]
    complete = {lab: n for lab, n in ran.items() if lab not in waiting}
    where = f"seeds {SCREENING_SEEDS[0]}-{SCREENING_SEEDS[-1]} on {' and '.join(SCREENING_TASKS)}"
    not_yet = ([*lines, f"Not yet: waiting for {where} of {', '.join(waiting)}."], None)
    if not complete:
        return not_yet
    mats, _, _ = score_matrices(s[s.label.isin(complete)])
    rows = aggregates(mats).set_index("algorithm")
    iqm = {lab: float(rows.loc[lab, "iqm"]) for lab in complete}
    best = max(iqm.values())
    reach = {lab: reachable_iqm(s.value[s.label == lab].to_numpy()) for lab in waiting}
    if any(best - r < SELECTION_TIE for r in reach.values()):
        return not_yet  # a missing run could still make this candidate the best or tie it
    chosen = select_variant(iqm, complete)
    early = (
        [
            "",
            f"Decided before {', '.join(waiting)} finished the screening: the highest IQM each can reach, "
            f"whatever its missing runs score, is {', '.join(f'{reach[lab]:.3f}' for lab in waiting)}, at "
            f"least {SELECTION_TIE} below {best:.3f}.",
        ]
        if waiting
        else []
    )
    return [
        *lines,
        f"Over {' and '.join(SCREENING_TASKS)}, seeds {', '.join(map(str, SCREENING_SEEDS))} (normalised as above):",
        "",
        "| variant | ingredients | IQM | 95% CI |",
        "|---|---|---|---|",
        *(
            f"| {lab} | {n} | {rows.loc[lab, 'iqm']:.3f} | [{rows.loc[lab, 'iqm_lo']:.3f}, "
            f"{rows.loc[lab, 'iqm_hi']:.3f}] |"
            for lab, n in complete.items()
        ),
        "",
        f"Chosen: {chosen} (the highest IQM; IQMs within {SELECTION_TIE} of it tie, won by fewer ingredients).",
        *early,
    ], chosen


def reachable_iqm(present: np.ndarray, runs: int = len(SCREENING_TASKS) * len(SCREENING_SEEDS)) -> float:
    """The highest IQM (rliable's: the 25% trimmed mean of all runs' scores) that a candidate with
    the normalised scores ``present`` can reach once it has ``runs`` runs: its missing runs scoring
    without bound, so infinite where a missing run would sit in the untrimmed middle."""
    return stats.iqm(np.concatenate([present, np.full(runs - len(present), np.inf)]))


def matched_control(chosen: str, variants: dict | None = None) -> tuple[str | None, dict]:
    """The label of ``chosen``'s matched control among the recipe variants (``sac`` with
    ``matched_sets`` of its settings), None where the grid has none; and those settings."""
    from qbins.study.grid import RECIPE_VARIANTS, matched_sets

    variants = RECIPE_VARIANTS if variants is None else variants
    want = matched_sets(variants[chosen][1])
    found = [lab for lab, (agent, sets) in variants.items() if agent == "sac" and dict(sets) == want]
    return (found[0] if found else None), want


def _cell(v) -> str:
    s = summary(v)
    return f"{s['mean']:,.0f} / {s['iqm']:,.0f} / {_ci_text(s['ci_lo'], s['ci_hi'])} ({s['seeds']})"


def _welch_cell(a, b) -> str:
    t = stats.welch_test(a, b)
    return f"p = {t['p']:.3f}, d = {t['effect']:+.2f}" if not t["reason"] else t["reason"]


def verdict_lines(ours: pd.DataFrame, mats: dict[str, np.ndarray], chosen: str, baseline: str = "sac") -> list[str]:
    """Markdown: the chosen variant against its matched control, per task (final returns: mean / IQM /
    95% CI (seeds), Welch's test; ``baseline``, qbins's ``sac`` where a joined study holds it, beside
    them) and aggregated (``mats``: the normalised matrices of the aggregate above): P(chosen >
    control) and P(chosen > baseline) with rliable's 95% CIs."""
    control, want = matched_control(chosen)
    lines = ["", f"### Verdict: {chosen} against its matched control", ""]
    if control is None:
        shown = ", ".join(f"{k}={v}" for k, v in want.items()) or "no settings"
        return [*lines, f"Not yet: the recipe grid has no matched control for {chosen} (sac with {shown})."]
    others = [control] + ([baseline] if baseline != control and baseline in set(ours.label) else [])
    rows = []
    for task, g in ours.groupby("task"):
        a, *bs = (g[g.label == lab].value.to_numpy() for lab in (chosen, *others))
        if a.size and bs[0].size:
            rows.append(
                f"| {task} | {_cell(a)} | "
                + " | ".join(f"{_cell(b)} | {_welch_cell(a, b)}" if b.size else "- | -" for b in bs)
                + " |"
            )
    if not rows:
        return [*lines, f"Not yet: no task has runs of both {chosen} and {control}."]
    lines += [
        "Final return: mean / IQM / 95% CI of the mean (seeds); Welch's t-test p and Cohen's d.",
        "",
        f"| task | {chosen} | {control} (matched) | Welch | " + "".join(f"{b} | Welch | " for b in others[1:]).rstrip(),
        "|---|---|" + "---|---|" * len(others),
        *rows,
        "",
    ]
    for other in others:
        if chosen in mats and other in mats:
            p, lo, hi = probability_of_improvement(mats[chosen], mats[other])
            lines.append(f"P({chosen} > {other}) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f}, rliable, the aggregate's tasks).")
        else:
            need = f"each needs {AGGREGATE_MIN_SEEDS} seeds on every task of the aggregate"
            lines.append(f"P({chosen} > {other}): not yet ({need}).")
    return lines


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
    normalised aggregates (rliable) where every task has runs, and the cost per step; ``figure``: where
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
    table = side_by_side(ours, published[published.task.isin(ours.task)], step)
    sac_1m = at_step(published[(published.source == "SimbaV2") & (published.algorithm == "SAC")], 1_000_000)
    reference = sac_1m.groupby("task").value.mean().to_dict()
    cost = ours.groupby(["label", "cpu"]).ms_per_step.mean().reset_index()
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
            *_aggregate_lines(ours, meta, reference, figure, markdown),
            "",
            "### Cost",
            "",
            "| agent | CPU | ms per learning step (mean over runs) |",
            "|---|---|---|",
            *(f"| {r.label} | {r.cpu} | {r.ms_per_step:.1f} |" for r in cost.itertuples()),
            "",
        ]
    )
