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


# Why the chosen variant helps (docs/mujoco.md, "Why it helps"): the rule written before the runs.
ABLATION_TASKS = ("Hopper", "Walker2d")
ABLATION_SEEDS = (4, 5, 6, 7, 8)  # no run that chose the recipe
ABLATION_LABELS = {  # role -> label
    "C": "sac_ce_scaled_obs_gamma",
    "M": "sac_ln_scaled_obs_gamma",
    "N": "sac_ce_scaled_obs_gamma_mse",
    "S": "sac_ln_scaled_obs_gamma_neutral",
}
# the verdict on seeds that took no part in the screening (HalfCheetah was not screened)
FRESH_SEEDS = {"HalfCheetah": tuple(range(1, 11)), "Hopper": tuple(range(4, 11)), "Walker2d": tuple(range(4, 11))}


def standing(lo: float, hi: float) -> str:
    """A probability of improvement's 95% CI against a coin toss: above, below or level with 0.5."""
    return "above" if lo > 0.5 else "below" if hi < 0.5 else "level"


def read_ablation(p: dict[str, tuple[float, float, float]]) -> str:
    """The reading rule on P(X > Y) with CIs, keyed "C>M", "C>N", "N>M", "S>M", "C>S" (C the chosen
    agent, M its matched control, N the same network with MSE, S the control with a neutral start)."""
    at = {k: standing(lo, hi) for k, (_, lo, hi) in p.items()}
    if at["C>M"] != "above":
        return "no gap on fresh seeds: P(C > M) is not above 0.5, so no reading below is an explanation"
    found = []
    if at["C>N"] == "above" and at["N>M"] == "above":
        found.append("the loss and the network with its start each explain part of the gap")
    elif at["C>N"] == "above":
        found.append("the loss helps")
    elif at["N>M"] == "above" and at["C>N"] == "level":
        found.append("the network and its start help, not the loss")
    if at["S>M"] == "above":
        found.append("the start explains the gap" if at["C>S"] == "level" else "the start helps")
    return "; ".join(found) if found else "inconclusive"


def ablation_lines(ours: pd.DataFrame, scores: pd.DataFrame) -> list[str]:
    """Markdown: the mechanism ablations read by their rule, on ``ABLATION_SEEDS`` of
    ``ABLATION_TASKS`` only (``ours``: final returns; ``scores``: the same normalised); "not yet"
    until every role has all its runs."""
    roles = dict(ABLATION_LABELS)
    keep = lambda d: d[d.task.isin(ABLATION_TASKS) & d.seed.isin(ABLATION_SEEDS)]  # noqa: E731
    ours, scores = keep(ours), keep(scores)
    lines = ["", "### Why it helps: the mechanism ablations (seeds 4-8, Hopper and Walker2d)", ""]
    have = {r: len(scores[scores.label == lab]) for r, lab in roles.items()}
    need = len(ABLATION_TASKS) * len(ABLATION_SEEDS)
    lines += [
        "| role | label | runs | " + " | ".join(ABLATION_TASKS) + " |",
        "|---|---|---|" + "---|" * len(ABLATION_TASKS),
    ]
    for r, lab in roles.items():
        runs = [task_returns(ours, t, lab) for t in ABLATION_TASKS]
        cells = [returns_cell(v) if v.size else "-" for v in runs]
        lines.append(f"| {r} | `{lab}` | {have[r]} of {need} | " + " | ".join(cells) + " |")
    missing = [f"{r} ({have[r]} of {need})" for r in roles if have[r] < need]
    if missing:
        return [*lines, "", f"Not yet read (the rule needs every run): {', '.join(missing)}."]
    mats, _, _ = score_matrices(scores[scores.label.isin(roles.values())])
    pairs = ("C>M", "C>N", "N>M", "S>M", "C>S")
    p = {k: probability_of_improvement(mats[roles[k[0]]], mats[roles[k[2]]]) for k in pairs}
    agg = aggregates({lab: mats[lab] for lab in roles.values()})
    lines += ["", "| P(X > Y) | value | 95% CI | against 0.5 |", "|---|---|---|---|"]
    lines += [
        f"| P({k[0]} > {k[2]}) | {v:.2f} | {lo:.2f}-{hi:.2f} | {standing(lo, hi)} |" for k, (v, lo, hi) in p.items()
    ]
    lines += ["", *aggregate_table_lines(agg), ""]
    for t in ABLATION_TASKS:
        v = {r: task_returns(ours, t, lab) for r, lab in roles.items()}
        tests = "; ".join(f"{a} vs {b} {welch_cell(v[a], v[b])}" for a, b in ("CN", "NM", "SM", "CM"))
        lines.append(f"{t}, Welch: {tests}.")
    return [*lines, "", f"**Reading (the rule): {read_ablation(p)}.**"]


def aggregate_table_lines(agg: pd.DataFrame) -> list[str]:
    """IQM and optimality gap with their CIs, one row per label."""
    out = ["| label | IQM | 95% CI | optimality gap | 95% CI |", "|---|---|---|---|---|"]
    for r in agg.itertuples():
        out.append(
            f"| `{r.algorithm}` | {r.iqm:.3f} | [{r.iqm_lo:.3f}, {r.iqm_hi:.3f}] | {r.optimality_gap:.3f} | "
            f"[{r.gap_lo:.3f}, {r.gap_hi:.3f}] |"
        )
    return out


def fresh_verdict_lines(ours: pd.DataFrame, scores: pd.DataFrame, chosen: str = ABLATION_LABELS["C"]) -> list[str]:
    """Markdown: the chosen variant against its matched control on seeds that took no part in the
    screening (``FRESH_SEEDS``), per task (Welch) and aggregated (P(chosen > control))."""
    control = ABLATION_LABELS["M"]
    fresh = lambda d: d[[s in FRESH_SEEDS.get(t, ()) for t, s in zip(d.task, d.seed)]]  # noqa: E731
    ours, scores = fresh(ours), fresh(scores)
    lines = ["", f"### The verdict on fresh seeds: {chosen} against {control}", ""]
    rows = []
    for task in FRESH_SEEDS:
        a, b = (task_returns(ours, task, lab) for lab in (chosen, control))
        if a.size and b.size:
            seeds = f"{min(FRESH_SEEDS[task])}-{max(FRESH_SEEDS[task])}"
            rows.append(f"| {task} ({seeds}) | {returns_cell(a)} | {returns_cell(b)} | {welch_cell(a, b)} |")
    if not rows:
        return [*lines, "Not yet: no fresh seed of both."]
    lines += [f"| task (fresh seeds) | {chosen} | {control} | Welch |", "|---|---|---|---|", *rows, ""]
    per = scores[scores.label.isin((chosen, control))].groupby(["label", "task"]).seed.nunique()
    if len(per) == 2 * len(FRESH_SEEDS) and per.min() >= AGGREGATE_MIN_SEEDS:
        mats, _, _ = score_matrices(scores[scores.label.isin((chosen, control))])
        v, lo, hi = probability_of_improvement(mats[chosen], mats[control])
        lines.append(f"P({chosen} > {control}) on fresh seeds = {v:.2f} (95% CI {lo:.2f}-{hi:.2f}, rliable).")
    else:
        lines.append(f"P({chosen} > {control}) on fresh seeds: not yet ({AGGREGATE_MIN_SEEDS} seeds on every task).")
    return lines


# The tasks nobody tuned on (docs/mujoco.md, "Reading rule of the untuned tasks"): written before the runs.
UNTUNED_TASKS = ("Ant", "Humanoid")
UNTUNED_SEEDS = (1, 2, 3, 4, 5)
UNTUNED_OTHERS = (ABLATION_LABELS["M"], "sac")  # the matched control, then qbins's sac (its own study)


def untuned_reading(a, b, alpha: float = 0.05) -> str:
    """The untuned tasks' rule for one pair: "ahead" / "behind" at Welch p < ``alpha`` by the sign
    of the mean difference, "level" otherwise, with the p (to 3 decimals, "p < 0.001" below it);
    "not yet" until both have every seed of ``UNTUNED_SEEDS``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if min(a.size, b.size) < len(UNTUNED_SEEDS):
        return f"not yet ({a.size} and {b.size} of {len(UNTUNED_SEEDS)} seeds)"
    t = stats.welch_test(a, b)
    if t["reason"]:
        return f"not called ({t['reason']})"
    word = "level" if t["p"] >= alpha else ("ahead" if a.mean() > b.mean() else "behind")
    return f"{word} (" + ("p < 0.001" if t["p"] < 0.001 else f"p = {t['p']:.3f}") + ")"


def untuned_lines(ours: pd.DataFrame, published: dict[str, list[tuple[str, float]]] | None = None) -> list[str]:
    """Markdown: the untuned tasks read by their rule on ``UNTUNED_SEEDS`` (``ours``: final returns
    with columns task, label, seed, value): per task the recipe C, its matched control M and ``sac``
    (mean [95% CI] (seeds)), C against each by ``untuned_reading``, and ``published`` (per task,
    (name, mean at 100k) pairs) beside them, never deciding. Empty when C has no run there."""
    chosen = ABLATION_LABELS["C"]
    ours = ours[ours.task.isin(UNTUNED_TASKS) & ours.seed.isin(UNTUNED_SEEDS)]
    tasks = [t for t in UNTUNED_TASKS if not ours[(ours.task == t) & (ours.label == chosen)].empty]
    if not tasks:
        return []
    labels = (chosen, *UNTUNED_OTHERS)
    lines = ["", "### The tasks nobody tuned on (seeds 1-5)", ""]
    lines += [
        "| task | " + " | ".join(f"`{lab}`" for lab in labels) + " | "
        + " | ".join(f"C vs `{lab}`" for lab in UNTUNED_OTHERS) + " | published at 100k |",
        "|---|" + "---|" * (len(labels) + len(UNTUNED_OTHERS) + 1),
    ]  # fmt: skip
    for task in tasks:
        v = {lab: task_returns(ours, task, lab) for lab in labels}
        pub = ", ".join(f"{name} {m:,.0f}" for name, m in (published or {}).get(task, [])) or "-"
        lines.append(
            f"| {task} | " + " | ".join(mean_ci_cell(v[lab]) for lab in labels) + " | "
            + " | ".join(untuned_reading(v[chosen], v[lab]) for lab in UNTUNED_OTHERS) + f" | {pub} |"
        )  # fmt: skip
    return lines
