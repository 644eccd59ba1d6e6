"""The cheap ingredients of the best one-update-per-step agents (docs/mujoco.md, "Level with the best
UTD-1 agents"): the screening's selection rule, written before its runs (each ingredient's gain over
the recipe, its cost clause, the cumulative combination), and the verdict of the chosen combination
beside the best published UTD-1 agents."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from qbins.analysis.aggregate import AGGREGATE_MIN_SEEDS, at_step, probability_of_improvement, score_matrices
from qbins.analysis.recipe import ABLATION_LABELS, mean_ci_cell, standing, task_returns, welch_cell
from qbins.errors import QbinsError
from qbins.study.grid import RECIPE_INGREDIENTS_SETS, ingredient_label

INGREDIENT_TASKS = ("HalfCheetah", "Walker2d")
INGREDIENT_SEEDS = (1, 2)
INGREDIENT_EXTRA_SEED = 3  # where a task's two seeds disagree in sign
INGREDIENT_MARGIN = 0.05  # a gain in normalised score (random 0, published SAC at 1M 1)
INGREDIENT_COST_LIMIT = 1.5  # above this multiple of the recipe's step, an ingredient must beat two updates
UPS2_LABEL = f"{ABLATION_LABELS['C']}_ups2"


INGREDIENT_COST_FILE = "ingredient_cost.json"  # in the study's folder: benchmarks/ingredient_cost.py --json


def load_ingredient_costs(study_dir) -> dict[str, float]:
    """Each screened label's learning step as a multiple of the recipe's (``ABLATION_LABELS["C"]``),
    from ``INGREDIENT_COST_FILE`` in ``study_dir``: ``{"learning_step_ms": {label: ms}, ...}`` as
    ``benchmarks/ingredient_cost.py --variants level --json`` writes it (one invocation, so the
    ratios are of one run). ``{}`` without the file: the rule's cost clause then waits."""
    path = Path(study_dir) / INGREDIENT_COST_FILE
    if not path.is_file():
        return {}
    try:
        ms = {str(lab): float(v) for lab, v in json.loads(path.read_text())["learning_step_ms"].items()}
        base = ms[ABLATION_LABELS["C"]]
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise QbinsError(
            f"{str(path)!r}: not a cost table ({type(e).__name__}: {e}); expected "
            f'{{"learning_step_ms": {{label: ms}}}} with an entry for {ABLATION_LABELS["C"]!r}'
        ) from None
    bad = {lab: v for lab, v in ms.items() if not (np.isfinite(v) and v > 0)}
    if bad:
        raise QbinsError(f"{str(path)!r}: every learning_step_ms must be a positive number of ms, got {bad}")
    return {lab: v / base for lab, v in ms.items()}


def ingredient_labels() -> list[str]:
    return [ingredient_label([name]) for name in RECIPE_INGREDIENTS_SETS]


def ingredient_gain(scores: pd.DataFrame, label: str, base: str = ABLATION_LABELS["C"]) -> tuple[dict, list[str]]:
    """``label``'s gain over ``base`` on normalised ``scores``, paired by (task, seed), under the
    screening's seed rule: seeds 1-2 of each task, and seed 3 of a task whose two gains differ in
    sign. Returns ``({task: [gains]}, missing)``, ``missing`` naming the runs the rule still needs."""
    gains: dict[str, list[float]] = {}
    missing: list[str] = []
    for task in INGREDIENT_TASKS:
        g = scores[scores.task == task]
        d = [_paired_gain(g, task, label, base, s, missing) for s in INGREDIENT_SEEDS]
        if None in d:
            continue
        if min(d) < 0 < max(d):  # the two seeds disagree: a third decides
            extra = _paired_gain(g, task, label, base, INGREDIENT_EXTRA_SEED, missing)
            if extra is None:
                continue
            d.append(extra)
        gains[task] = d
    return gains, missing


def _paired_gain(g: pd.DataFrame, task: str, label: str, base: str, seed: int, missing: list[str]) -> float | None:
    """``label``'s score minus ``base``'s at ``seed`` of one task's scores ``g``; None (and the
    absent runs added to ``missing``) where either has not run."""
    a = g[(g.label == label) & (g.seed == seed)].value
    b = g[(g.label == base) & (g.seed == seed)].value
    missing += [f"{lab} on {task} seed {seed}" for lab, v in ((label, a), (base, b)) if v.empty]
    return None if a.empty or b.empty else float(a.iloc[0] - b.iloc[0])


def read_ingredient(gains: dict[str, list[float]], cost: float | None, ups2_delta: float | None) -> tuple[float, str]:
    """The screening's rule for one ingredient: (Delta, verdict). Delta is the mean gain over every
    (task, seed) pair; it helps at Delta > 0.05 with a positive mean gain on each task; costing more
    than 1.5x the recipe's learning step (``cost``, a ratio), it must also beat two updates per step."""
    delta = _mean_gain(gains)
    helps = delta > INGREDIENT_MARGIN and all(np.mean(d) > 0 for d in gains.values())
    if not helps:
        return delta, "does not help"
    if cost is None:
        return delta, "helps if its cost allows (cost per step not measured yet)"
    if cost > INGREDIENT_COST_LIMIT:
        if ups2_delta is None:
            return delta, f"helps if it beats two updates per step (it costs {cost:.2f}x; those runs are missing)"
        if delta <= ups2_delta:
            return delta, f"does not help for its cost ({cost:.2f}x; two updates per step gain {ups2_delta:+.3f})"
    return delta, "helps"


def ingredient_lines(scores: pd.DataFrame, costs: dict[str, float] | None = None) -> list[str]:
    """Markdown: the ingredient screening read by its rule (``costs``: each label's learning step as a
    multiple of the recipe's, ``load_ingredient_costs``), then the order in which the ingredients that
    help are combined and the combination's steps. Empty when no ingredient ran."""
    return ingredient_reading(scores, costs)[0]


def ingredient_reading(scores: pd.DataFrame, costs: dict[str, float] | None = None) -> tuple[list[str], str | None]:
    """``ingredient_lines`` and the label the verdict runs: the chosen combination, or None while the
    rule waits or when no ingredient helps."""
    labels = ingredient_labels()  # every ingredient of the table: the rule reads none before all have run
    if not set(labels) & set(scores.label):
        return [], None
    costs = costs or {}
    lines = ["", "### The cheap ingredients: the screening (HalfCheetah and Walker2d, seeds 1-2)", ""]
    ups2_gains, ups2_missing = ingredient_gain(scores, UPS2_LABEL)
    ups2_delta = None if ups2_missing else _mean_gain(ups2_gains)
    lines += ["| label | gains (per task, per seed) | Delta | cost | reading |", "|---|---|---|---|---|"]
    helping = {}
    waiting, pending = [], []
    for lab in labels:
        gains, missing = ingredient_gain(scores, lab)
        if missing:
            waiting += missing
            lines.append(f"| `{lab}` | not yet | | | |")
            continue
        delta, verdict = read_ingredient(gains, costs.get(lab), ups2_delta)
        lines.append(f"| `{lab}` | {_gain_cells(gains)} | {delta:+.3f} | {_cost_cell(costs, lab)} | {verdict} |")
        if verdict == "helps":
            helping[lab] = delta
        elif verdict.startswith("helps if"):  # its cost clause cannot be read yet
            pending.append(lab)
    if ups2_delta is not None:
        cells, cost = _gain_cells(ups2_gains), _cost_cell(costs, UPS2_LABEL)
        lines.append(f"| `{UPS2_LABEL}` | {cells} | {ups2_delta:+.3f} | {cost} | the reference: two updates per step |")
    if waiting or pending:
        why = [f"runs of {', '.join(dict.fromkeys(waiting))}"] if waiting else []
        why += [f"the cost clause of {', '.join(f'`{lab}`' for lab in pending)}"] if pending else []
        lines += ["", f"Not yet read: waiting for {'; '.join(why)}."]
    elif helping:
        order = sorted(helping, key=helping.get, reverse=True)
        lines += ["", f"**Combination order (the rule): {', '.join(f'`{lab}`' for lab in order)}.**"]
        names, delta, steps, next_run = combination(scores, order)
        lines += combination_lines(names, delta, steps, next_run)
        if next_run is None:
            return lines, ingredient_label(names)
    else:
        lines += ["", "**Reading (the rule): no ingredient helps; no verdict runs.**"]
    return lines, None


def _names(label: str) -> list[str]:
    """The ingredient names of a label of the chosen variant with ingredients (one, or a combination:
    ``qbins.study.grid.ingredient_label``'s inverse)."""
    rest = f"_{label[len(ABLATION_LABELS['C']) + 1 :]}_"
    names = [n for n in RECIPE_INGREDIENTS_SETS if f"_{n}_" in rest]
    if not names or ingredient_label(names) != label:
        raise ValueError(f"{label!r} is not the chosen variant with ingredients")
    return names


def _delta(scores: pd.DataFrame, label: str) -> float | None:
    """``label``'s Delta over the recipe (its mean gain over every (task, seed) pair of the screening's
    seed rule), or None while a run it needs is missing."""
    gains, missing = ingredient_gain(scores, label)
    return None if missing else _mean_gain(gains)


def _mean_gain(gains: dict[str, list[float]]) -> float:
    return float(np.mean([x for v in gains.values() for x in v]))


def _gain_cells(gains: dict[str, list[float]]) -> str:
    return "; ".join(f"{t} {', '.join(f'{x:+.3f}' for x in d)}" for t, d in gains.items())


def _cost_cell(costs: dict[str, float], label: str) -> str:
    return f"{costs[label]:.2f}x" if label in costs else "-"


def combination(scores: pd.DataFrame, order: list[str]) -> tuple[list[str], float, list[str], str | None]:
    """The screening's cumulative combination (docs/mujoco.md, rule 4) on normalised ``scores``:
    ``order`` is the labels of the ingredients that help, best first. Each next ingredient joins
    the combination kept so far; the addition stays when the combination's Delta over C grows by more
    than ``INGREDIENT_MARGIN``, and the first that does not ends it. Returns (the combination's
    ingredient names, its Delta, one Markdown line per step, the label of the run still needed to go
    on, or None once the rule has ended)."""
    kept, delta = _names(order[0]), _delta(scores, order[0])
    steps = []
    for lab in order[1:]:
        trial = ingredient_label(kept + _names(lab))
        d = _delta(scores, trial)
        if d is None:
            _, missing = ingredient_gain(scores, trial)
            steps.append(f"- `{trial}`: not yet (waiting for {', '.join(dict.fromkeys(missing))})")
            return kept, delta, steps, trial
        grown = d - delta > INGREDIENT_MARGIN
        steps.append(
            f"- `{trial}`: Delta {d:+.3f}, {d - delta:+.3f} over `{ingredient_label(kept)}`: "
            + ("kept" if grown else "not kept; the combination ends")
        )
        if not grown:
            break
        kept, delta = kept + _names(lab), d
    return kept, delta, steps, None


def combination_lines(names: list[str], delta: float, steps: list[str], waiting: str | None) -> list[str]:
    """Markdown: ``combination``'s steps, then the chosen combination with its matched MSE control
    (what the verdict runs), or the run the rule waits for."""
    label = ingredient_label(names)
    if waiting:
        return ["", *steps, "", f"The combination so far: `{label}`, Delta {delta:+.3f} (next run: `{waiting}`)."]
    control = ingredient_label(names, control=True)
    return ["", *steps, "", f"**The chosen combination (the rule): `{label}`, Delta {delta:+.3f}; the verdict runs it "
            f"and its matched MSE control `{control}` at seeds 4-8.**"]  # fmt: skip


# The verdict of the cheap ingredients (docs/mujoco.md, "Reading rule of the verdict"): the chosen
# combination on seeds the screening did not see, beside the best published one-update-per-step agents.
LEVEL_TASKS = ("HalfCheetah", "Hopper", "Walker2d")
LEVEL_SEEDS = (4, 5, 6, 7, 8)
LEVEL_FRACTION = 0.9  # of a task's best published UTD-1 mean: "level with the best"
UTD1_AGENTS = ("FlashSAC", "DR.Q", "CrossQ", "MR.Q")  # published at one update per env step


def utd1_at(published: pd.DataFrame, step: int) -> pd.DataFrame:
    """The published UTD-1 agents' (``UTD1_AGENTS``) returns per seed at the evaluation nearest ``step``."""

    return at_step(published[published.algorithm.isin(UTD1_AGENTS)], step)


def best_utd1(published: pd.DataFrame, step: int = 100_000) -> dict[str, tuple[str, float]]:
    """Per task, the published UTD-1 agent (``UTD1_AGENTS``) with the highest mean over its seeds at
    the evaluation nearest ``step``, and that mean. ``published``: the reference table (columns
    source, algorithm, task, seed, step, value)."""
    means = utd1_at(published, step).groupby(["task", "algorithm"]).value.mean().reset_index()
    best = means.loc[means.groupby("task").value.idxmax()]
    return {r.task: (r.algorithm, float(r.value)) for r in best.itertuples()}


def utd1_beside_lines(ours: pd.DataFrame, published: pd.DataFrame, labels: list[str], step: int = 100_000) -> list[str]:
    """Markdown: per task of ``LEVEL_TASKS``, each of ``labels``' final returns (``ours``, already
    kept to ``LEVEL_SEEDS``) beside every published UTD-1 agent's (``UTD1_AGENTS``) returns at its
    evaluation nearest ``step``, each "mean [95% CI] (seeds)"; a published agent without a curve on
    any of the tasks gets no column."""
    near = utd1_at(published, step)
    agents = [a for a in UTD1_AGENTS if a in set(near[near.task.isin(LEVEL_TASKS)].algorithm)]
    head = ["task", *(f"`{lab}`" for lab in labels), *agents]
    lines = ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in LEVEL_TASKS:
        cells = [mean_ci_cell(task_returns(ours, task, lab)) for lab in labels]
        cells += [mean_ci_cell(near[(near.task == task) & (near.algorithm == a)].value.to_numpy()) for a in agents]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def _level_table(ours: pd.DataFrame, best: dict[str, tuple[str, float]], shown: list[str]) -> list[str]:
    """Markdown rows: per task and label of ``shown``, the mean with its 95% CI, the task's best
    published UTD-1 mean (``best``) and the fraction of it, level at ``LEVEL_FRACTION`` or more."""
    lines = [
        "| task | label | mean [95% CI] (seeds) | best published UTD-1 | fraction | level |",
        "|---|---|---|---|---|---|",
    ]
    for task in LEVEL_TASKS:
        who, ref = best.get(task, (None, float("nan")))
        for lab in shown:
            v = task_returns(ours, task, lab)
            if not v.size:
                continue
            level = "- | - | -"
            if who:
                frac = v.mean() / ref
                level = f"{who} {ref:,.0f} | {frac:.2f} | {'yes' if frac >= LEVEL_FRACTION else 'no'}"
            lines.append(f"| {task} | `{lab}` | {mean_ci_cell(v)} | {level} |")
    return lines


def level_lines(
    ours: pd.DataFrame,
    scores: pd.DataFrame,
    best: dict[str, tuple[str, float]],
    chosen: str | None,
    published: pd.DataFrame | None = None,
) -> list[str]:
    """Markdown: the verdict's reading on ``LEVEL_SEEDS`` of ``LEVEL_TASKS`` (``ours``: final
    returns; ``scores``: the same normalised; ``best``: ``best_utd1``). The recipe C always, as the
    standing to beat; the chosen combination X (``chosen``) and its matched control where they ran:
    per task the mean with its 95% CI and its fraction of the best published UTD-1 mean (level at
    0.9 or more), Welch's test against C and against the control, and over the tasks P(X > C).
    With ``published`` (the reference table), then the same runs beside every published UTD-1 agent
    with their CIs (``utd1_beside_lines``)."""
    base = ABLATION_LABELS["C"]
    keep = lambda d: d[d.task.isin(LEVEL_TASKS) & d.seed.isin(LEVEL_SEEDS)]  # noqa: E731
    ours, scores = keep(ours), keep(scores)
    control = None
    if chosen is not None:
        control = ingredient_label(_names(chosen), control=True)
    shown = [lab for lab in (base, chosen, control) if lab is not None and lab in set(ours.label)]
    if not shown:
        return []
    lines = ["", "### Level with the best UTD-1 agents (seeds 4-8, fresh for the screening)", ""]
    lines += _level_table(ours, best, shown)
    if published is not None:
        lines += utd1_beside_lines(ours, published, shown)
    if chosen is None or chosen not in shown:
        return [*lines, "", "The combination's verdict: none (it runs once the screening above chooses a combination)."]
    for task in LEVEL_TASKS:
        v = {lab: task_returns(ours, task, lab) for lab in shown}
        tests = "; ".join(f"X vs `{lab}` {welch_cell(v[chosen], v[lab])}" for lab in shown if lab != chosen)
        lines.append(f"{task}, Welch: {tests}.")
    pair = scores[scores.label.isin((chosen, base))]
    per = pair.groupby(["label", "task"]).seed.nunique()
    if len(per) == 2 * len(LEVEL_TASKS) and per.min() >= AGGREGATE_MIN_SEEDS:
        mats, _, _ = score_matrices(pair)
        p, lo, hi = probability_of_improvement(mats[chosen], mats[base])
        verdict = (
            "above: README's what-to-pick names it"
            if standing(lo, hi) == "above"
            else (f"{standing(lo, hi)}: README names the ingredients tried and what each gave, not this agent")
        )
        lines += ["", f"**P(X > C) = {p:.2f} (95% CI {lo:.2f}-{hi:.2f}, rliable): {verdict}.**"]
    else:
        lines += ["", f"P(X > C): not yet ({AGGREGATE_MIN_SEEDS} seeds of both on every task)."]
    return lines
