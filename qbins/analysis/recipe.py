"""The MuJoCo recipe screening's selection rule (docs/mujoco.md, written before the screening ran)
and the verdict of the chosen variant against its matched MSE control: the candidates and their
ingredient counts, the rule with its tie margin, the early decision when no missing run can change
the choice, the verdict's Markdown, and the mechanism ablations' reading. The cheap ingredients'
screening and its verdict are in ``qbins.analysis.ingredients``."""

from __future__ import annotations

import numpy as np
import pandas as pd

from qbins.analysis import stats
from qbins.analysis.aggregate import AGGREGATE_MIN_SEEDS, aggregates, probability_of_improvement, score_matrices
from qbins.analysis.render import ci_text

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


def returns_cell(v) -> str:
    """Final returns as "mean / IQM / 95% CI of the mean (seeds)"."""
    s = stats.describe(v)
    return f"{s['mean']:,.0f} / {s['iqm']:,.0f} / {ci_text(s['ci_low'], s['ci_high'])} ({s['n']})"


def task_returns(ours: pd.DataFrame, task: str, label: str) -> np.ndarray:
    """One label's final returns on one task, a value per seed (``ours``: columns task, label, value)."""
    return ours[(ours.task == task) & (ours.label == label)].value.to_numpy()


def mean_ci_cell(v) -> str:
    """Final returns as "mean [95% CI of the mean] (seeds)"; "-" for none."""
    if not len(v):
        return "-"
    d = stats.describe(v)
    return f"{d['mean']:,.0f} {ci_text(d['ci_low'], d['ci_high'])} ({d['n']})"


def welch_cell(a, b) -> str:
    """Welch's t-test of ``a`` against ``b`` as "p = ..., d = ..." (Cohen's d of a minus b), or why it cannot run."""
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
                f"| {task} | {returns_cell(a)} | "
                + " | ".join(f"{returns_cell(b)} | {welch_cell(a, b)}" if b.size else "- | -" for b in bs)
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


# The recipe study's roles (its plan, docs/studies/mujoco-recipe/plan.toml, reads them by name).
ABLATION_LABELS = {  # role -> label
    "C": "sac_ce_scaled_obs_gamma",
    "M": "sac_ln_scaled_obs_gamma",
    "N": "sac_ce_scaled_obs_gamma_mse",
    "S": "sac_ln_scaled_obs_gamma_neutral",
}


def standing(lo: float, hi: float) -> str:
    """A probability of improvement's 95% CI against a coin toss: above, below or level with 0.5."""
    return "above" if lo > 0.5 else "below" if hi < 0.5 else "level"


# The tasks nobody tuned on: read by the study's plan (its "held-out" comparisons), never aggregated
# with the tasks the recipe was chosen on.
UNTUNED_TASKS = ("Ant", "Humanoid")
