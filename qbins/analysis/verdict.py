"""The one engine that reads a study by its plan (``qbins verdict DIR``).

For each comparison of the plan it takes exactly the seeds the plan's role declares on each task,
names the runs still missing, and gives per task the means with their 95% bootstrap CI and Welch's
t-test, and over the tasks the probability of improvement P(X > Y) (Agarwal et al. 2021) with its
95% stratified-bootstrap CI and each label's IQM of normalised scores. Each outcome gets the word
the plan gives it; nothing is read before every declared run is in. Runs on seeds no role declares
are counted apart and never pooled.

Per-task outcome: "ahead" when Welch's p < alpha and X's mean is higher, "behind" when p < alpha
the other way, "level" otherwise. Pooled outcome: "above" when the CI's lower end exceeds 0.5,
"below" when its upper end is under 0.5, "level" otherwise. Where every task has the same number of
seeds per label the pooled figures are rliable's (its stratified bootstrap, 2,000 resamples, seed
0); where tasks have different numbers of seeds (rliable needs one matrix per label), the same
statistic is bootstrapped by resampling each label's runs within each task (stratified by task),
2,000 resamples, seed 0, percentile CI.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qbins.analysis import stats
from qbins.analysis.plan import Comparison, Plan, load_plan
from qbins.envs import task_name
from qbins.errors import QbinsError

REPS = 2000
VERSION_KEYS = ("torch", "gymnasium", "mujoco")  # a difference in their major.minor is flagged


def load_returns(plan: Plan) -> tuple[pd.DataFrame, list[str]]:
    """Every finished run of the plan's studies at ``plan.step`` (columns task, env, label, seed, value,
    study, versions): a run that trained exactly ``step`` steps counts with its final test, a longer
    one with its periodic evaluation nearest ``step``; one that never reached it is left out and
    named. A label in two studies raises QbinsError."""
    frames, left = [], []
    for study in plan.studies:
        if not study.is_dir():
            raise QbinsError(f"{str(study)!r}, a study of the plan {plan.path}, does not exist")
        if not (study / "results.csv").is_file():  # a study whose runs have not started: every reading "not yet"
            continue
        table = pd.read_csv(study / "results.csv", float_precision="round_trip")
        ok = table[table.status == "ok"]
        rows = []
        for r in ok.itertuples():
            run = f"{r.env}/{r.label}/seed_{r.seed}"
            value = float(r.eval_return_mean)
            if plan.step is not None and r.total_steps < plan.step:
                left.append(f"{run} (trained {int(r.total_steps):,} steps)")
                continue
            elif plan.step is not None and r.total_steps > plan.step:
                value = _eval_near(study / r.path / "metrics.csv", plan.step)
                if value is None:
                    left.append(f"{run} (no evaluation to read at {plan.step:,})")
                    continue
            rows.append(
                {
                    "task": task_name(r.env),
                    "env": r.env,
                    "label": r.label,
                    "seed": int(r.seed),
                    "value": value,
                    "study": study.name,
                    "versions": _versions(r),
                }
            )
        frames.append(pd.DataFrame(rows, columns=["task", "env", "label", "seed", "value", "study", "versions"]))
    columns = ["task", "env", "label", "seed", "value", "study", "versions"]
    out = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)
    twice = out.groupby("label").study.nunique()
    if (twice > 1).any():
        raise QbinsError(f"labels {sorted(twice[twice > 1].index)} are in two studies of the plan; each must be in one")
    return out, left


def _eval_near(metrics: Path, step: int) -> float | None:
    m = pd.read_csv(metrics)
    e = m[(m.split == "eval") & (m.metric == "return_mean")]
    return None if e.empty else float(e.loc[(e.step - step).abs().idxmin()].value)


def _versions(row) -> str:
    """major.minor of ``VERSION_KEYS`` as one string; "unrecorded" where the run has no record."""
    rec = getattr(row, "versions", None)
    if not isinstance(rec, str):
        return "unrecorded"
    try:
        v = json.loads(rec)
    except ValueError:
        return "unrecorded"
    return ", ".join(f"{k} {'.'.join(str(v.get(k) or '-').split('+')[0].split('.')[:2])}" for k in VERSION_KEYS)


def normaliser(plan: Plan):
    """Per-task (random, reference) for the plan's ``normalise``: None when it is "none"."""
    if plan.normalise == "none":
        return None
    from qbins.analysis.published import DEFAULT_DIR, load_published, published_sac

    published, _ = load_published()
    meta = json.loads((DEFAULT_DIR / "mujoco-published.json").read_text())
    return meta["random"]["scores"], published_sac(published, 1_000_000).to_dict()


def _scores(v: np.ndarray, task: str, norm) -> np.ndarray:
    if norm is None:
        return v
    lo, hi = norm[0].get(task), norm[1].get(task)
    if lo is None or hi is None:
        raise QbinsError(f"no random or reference score for task {task!r} to normalise by")
    return (v - lo) / (hi - lo)


def _seeds_text(seeds) -> str:
    """1-5 / 1-3, 7 / -: runs of consecutive seeds."""
    seeds = sorted(seeds)
    if not seeds:
        return "-"
    parts, start = [], seeds[0]
    for a, b in zip(seeds, seeds[1:] + [None]):
        if b != a + 1:
            parts.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    return ", ".join(parts)


def task_word(a: np.ndarray, b: np.ndarray, alpha: float, test: str = "welch") -> tuple[str, dict]:
    """The per-task outcome (ahead / behind / level) by Welch's or the paired t-test (``a``, ``b``
    in seed order, the same seeds), and the test."""
    t = stats.welch_test(a, b) if test == "welch" else stats.paired_test(a, b)
    if t["reason"]:
        return "level", t
    return ("level" if t["p"] >= alpha else ("ahead" if a.mean() > b.mean() else "behind")), t


def pooled_word(lo: float, hi: float) -> str:
    """above / below / level: where the CI of P(X > Y) lies against 0.5."""
    return "above" if lo > 0.5 else ("below" if hi < 0.5 else "level")


def _ragged_bootstrap(xs: list[np.ndarray], fn, reps: int = REPS, seed: int = 0) -> tuple[float, float, float]:
    """Point and percentile 95% CI of ``fn(per-task arrays)`` resampling each array within its task."""
    rng = np.random.default_rng(seed)
    point = fn(xs)
    draws = [fn([x[rng.integers(0, x.size, x.size)] for x in xs]) for _ in range(reps)]
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return float(point), float(lo), float(hi)


def probability(x: list[np.ndarray], y: list[np.ndarray]) -> tuple[float, float, float]:
    """P(X > Y) over tasks (per task the fraction of run pairs with x > y, ties one half; averaged)
    with its 95% CI: rliable's where every task has one count per label, else ``_ragged_bootstrap``."""
    from qbins.analysis.aggregate import improvement_probability, probability_of_improvement

    if len({v.size for v in x}) == 1 and len({v.size for v in y}) == 1:
        return probability_of_improvement(np.stack(x, axis=1), np.stack(y, axis=1))  # (runs, tasks)
    nx = [v.size for v in x]

    def fn(both):
        return float(
            np.mean([improvement_probability(a[:, None], b[:, None]) for a, b in zip(both[: len(nx)], both[len(nx) :])])
        )

    return _ragged_bootstrap([*x, *y], fn)


def pooled_iqm(x: list[np.ndarray]) -> tuple[float, float, float]:
    """IQM of the normalised scores over tasks with its 95% CI (rliable's where the counts match)."""
    if len({v.size for v in x}) == 1:
        from qbins.analysis.aggregate import aggregates

        r = aggregates({"x": np.stack(x, axis=1)}).iloc[0]
        return float(r.iqm), float(r.iqm_lo), float(r.iqm_hi)
    return _ragged_bootstrap(x, lambda xs: stats.iqm(np.concatenate(xs)))


def read_comparison(plan: Plan, cmp: Comparison, returns: pd.DataFrame, norm=None) -> dict[str, Any]:
    """One comparison on its declared seeds: per task the runs used and missing, means, Welch's test
    and the outcome; pooled P(X > Y) and IQMs once every task is complete; the versions it mixes."""
    x, y = plan.label(cmp.x), plan.label(cmp.y)
    tasks, vx, vy, versions = [], [], [], []
    for task in cmp.tasks:
        declared = plan.seeds[cmp.seeds][task]
        row: dict[str, Any] = {"task": task, "seeds": list(declared), "missing": []}
        vals = {}
        for side, lab in (("x", x), ("y", y)):
            g = returns[(returns.task == task) & (returns.label == lab) & returns.seed.isin(declared)].sort_values(
                "seed"
            )
            vals[side] = g.value.to_numpy(float)
            versions += list(g.versions)
            row[side] = {"label": lab, "seeds": [int(s) for s in g.seed]}
            gone = sorted(set(declared) - set(g.seed))
            if gone:
                row["missing"].append(f"{lab} seeds {_seeds_text(gone)}")
            if vals[side].size:
                d = stats.describe(vals[side])
                row[side].update(mean=d["mean"], ci=[d["ci_low"], d["ci_high"]])
        if row["missing"]:
            row["outcome"] = None
            row["word"] = "not yet (missing: " + "; ".join(row["missing"]) + ")"
        else:
            outcome, t = task_word(vals["x"], vals["y"], cmp.alpha, cmp.test)
            row.update(outcome=outcome, word=cmp.words[outcome], p=None if t["reason"] else t["p"], d=t.get("effect"))
            if t["reason"]:
                row["word"] += f" ({t['reason']})"
            vx.append(_scores(vals["x"], task, norm))
            vy.append(_scores(vals["y"], task, norm))
        tasks.append(row)
    out: dict[str, Any] = {**asdict(cmp), "x_label": x, "y_label": y, "tasks": tasks, "pooled": None}
    complete = all(r["outcome"] is not None for r in tasks)
    if cmp.pooled and complete and len(tasks) > 1:
        p, lo, hi = probability(vx, vy)
        outcome = pooled_word(lo, hi)
        out["pooled"] = {
            "p": p, "ci": [lo, hi], "outcome": outcome, "word": cmp.pooled_words[outcome],
            "iqm_x": pooled_iqm(vx), "iqm_y": pooled_iqm(vy),
            "normalised": plan.normalise,
            "seeds": {r["task"]: r["seeds"] for r in tasks},
        }  # fmt: skip
    elif cmp.pooled and len(tasks) > 1:
        out["pooled"] = {"outcome": None, "word": "not yet (a task is incomplete)"}
    kinds = sorted(set(versions))
    out["versions"] = kinds
    out["mixed_versions"] = len(kinds) > 1 or "unrecorded" in kinds
    return out


def read_table(plan: Plan, table, returns: pd.DataFrame) -> dict[str, Any]:
    """Each label's final returns per task on the table's declared seeds (mean, CI, seeds, missing)."""
    rows = []
    for task in table.tasks:
        declared = plan.seeds[table.seeds][task]
        cells = []
        for name in table.labels:
            lab = plan.label(name)
            g = returns[(returns.task == task) & (returns.label == lab) & returns.seed.isin(declared)]
            cell: dict[str, Any] = {"label": lab, "seeds": sorted(int(s) for s in g.seed)}
            cell["missing"] = sorted(set(declared) - set(cell["seeds"]))
            if len(g):
                d = stats.describe(g.value.to_numpy(float))
                cell.update(mean=d["mean"], ci=[d["ci_low"], d["ci_high"]])
            cells.append(cell)
        rows.append({"task": task, "seeds": list(declared), "cells": cells})
    return {"id": table.id, "seeds": table.seeds, "labels": [plan.label(x) for x in table.labels], "tasks": rows}


def table_markdown(t: dict[str, Any], beside: dict[str, list[list]]) -> list[str]:
    """A table as Markdown: one row per task, a column per label (a cell missing seeds says which),
    then the published algorithms at the plan's step (their means over seeds)."""
    algs = list(dict.fromkeys(a for pts in beside.values() for a, _, _ in pts))
    head = "| task | seeds | " + " | ".join(f"`{lab}`" for lab in t["labels"]) + "".join(f" | {a}" for a in algs) + " |"
    lines = [head, "|---|---|" + "---|" * (len(t["labels"]) + len(algs))]
    for row in t["tasks"]:
        cells = []
        for c in row["cells"]:
            text = _mean_text(c)
            if c["missing"]:
                text += f" (missing seeds {_seeds_text(c['missing'])})" if "mean" in c else " (not run)"
            cells.append(text)
        pub = {a: m for a, m, _ in beside.get(row["task"], [])}
        cells += [f"{pub[a]:,.0f}" if a in pub else "-" for a in algs]
        lines.append(f"| {row['task']} | {_seeds_text(row['seeds'])} | " + " | ".join(cells) + " |")
    return lines


def outcome_of(result: dict[str, Any], part: str) -> str | None:
    if part == "pooled":
        return (result["pooled"] or {}).get("outcome")
    return next((r["outcome"] for r in result["tasks"] if r["task"] == part), None)


def conclusion_holds(c, outcome) -> bool | None:
    """Whether conclusion ``c`` holds, given ``outcome(comparison id, "pooled" or a task)`` (None
    while that outcome is not yet read): None while any outcome it needs is missing."""
    got = [outcome(cid, part) for cid, part, _ in c.when]
    return None if any(g is None for g in got) else all(g == w for g, (_, _, w) in zip(got, c.when))


def verdict(path: str | Path) -> dict[str, Any]:
    """The plan's every comparison and conclusion on the runs now in its studies (JSON-able)."""
    plan = load_plan(path)
    returns, left = load_returns(plan)
    norm = normaliser(plan)
    results = [read_comparison(plan, c, returns, norm) for c in plan.comparisons]
    by_id = {r["id"]: r for r in results}
    conclusions = [
        {"id": c.id, "text": c.text, "holds": conclusion_holds(c, lambda cid, part: outcome_of(by_id[cid], part))}
        for c in plan.conclusions
    ]
    tables = [read_table(plan, t, returns) for t in plan.tables]
    outside = returns[[s not in plan.declared(t) for t, s in zip(returns.task, returns.seed)]]
    return {
        "plan": str(plan.path),
        "name": plan.name,
        "what": plan.what,
        "step": plan.step,
        "comparisons": results,
        "conclusions": conclusions,
        "tables": tables,
        "outside_plan": sorted(f"{r.env}/{r.label}/seed_{r.seed}" for r in outside.itertuples()),
        "left_out": left,
        "beside": _beside(plan, sorted({t for c in [*plan.comparisons, *plan.tables] for t in c.tasks})),
    }


def _beside(plan: Plan, tasks: list[str]) -> dict[str, list[list]]:
    """Per task, the published algorithms the plan places beside (mean over seeds at their evaluation
    nearest ``plan.step``, seeds): "ALG (SOURCE)" where two sources give one algorithm's curves."""
    if not plan.beside or plan.step is None:
        return {}
    from qbins.analysis.aggregate import at_step
    from qbins.analysis.published import load_published

    published = pd.concat([load_published(name=name)[0] for name in plan.references], ignore_index=True)
    near = at_step(published[published.algorithm.isin(plan.beside)], plan.step)
    out: dict[str, list[list]] = {}
    for task in tasks:
        g = near[near.task == task]
        out[task] = []
        for alg in plan.beside:
            for source, h in g[g.algorithm == alg].groupby("source", sort=True):
                name = alg if g[g.algorithm == alg].source.nunique() == 1 else f"{alg} ({source})"
                out[task].append([name, float(h.value.mean()), int(h.seed.nunique())])
    return out


def _p_text(p: float | None) -> str:
    if p is None:
        return "-"
    return f"p = {p:.3f}" if p >= 0.001 else f"p = {p:.1e}"


def _mean_text(side: dict) -> str:
    if "mean" not in side:
        return "-"
    lo, hi = side["ci"]
    ci = f" [{lo:,.0f}, {hi:,.0f}]" if np.isfinite(lo) else ""
    return f"{side['mean']:,.0f}{ci}"


def comparison_markdown(r: dict[str, Any]) -> list[str]:
    """One comparison as Markdown: a heading, its per-task table and its pooled line."""
    lines = [
        f"**{r['id']}**: `{r['x_label']}` against `{r['y_label']}`, seeds `{r['seeds']}`"
        + (f" ({r['note']})" if r["note"] else "")
        + "."
    ]
    test = "Welch" if r["test"] == "welch" else "paired t"
    lines += [
        "",
        f"| task | seeds | `{r['x_label']}` | `{r['y_label']}` | {test} | reading |",
        "|---|---|---|---|---|---|",
    ]
    for t in r["tasks"]:
        lines.append(
            f"| {t['task']} | {_seeds_text(t['seeds'])} | {_mean_text(t['x'])} ({len(t['x']['seeds'])}) | "
            f"{_mean_text(t['y'])} ({len(t['y']['seeds'])}) | {_p_text(t.get('p'))} | {t['word']} |"
        )
    pooled = r["pooled"]
    if pooled and pooled["outcome"] is not None:
        seeds = "; ".join(f"{task} {_seeds_text(s)}" for task, s in pooled["seeds"].items())
        ix, iy = pooled["iqm_x"], pooled["iqm_y"]
        lines += [
            "",
            f"Pooled over {seeds}: P(`{r['x_label']}` > `{r['y_label']}`) = {pooled['p']:.2f} "
            f"(95% CI {pooled['ci'][0]:.2f}-{pooled['ci'][1]:.2f}): **{pooled['word']}**."
            + (
                f" IQM of normalised scores: {ix[0]:.3f} [{ix[1]:.3f}, {ix[2]:.3f}] against "
                f"{iy[0]:.3f} [{iy[1]:.3f}, {iy[2]:.3f}]."
                if pooled["normalised"] != "none"
                else ""
            ),
        ]
    elif pooled:
        lines += ["", f"Pooled: {pooled['word']}."]
    if r["mixed_versions"]:
        lines += [
            "",
            "Versions (torch, gymnasium, mujoco) of its runs differ or are unrecorded: "
            + "; ".join(r["versions"])
            + ".",
        ]
    return lines


def conclusions_markdown(result: dict[str, Any]) -> list[str]:
    """The plan's conclusions, each with whether it holds on the outcomes now ("not yet" while an
    outcome it needs is missing)."""
    state = {True: "holds", False: "does not hold", None: "not yet"}
    return [f"- {c['id']}: {c['text']}: **{state[c['holds']]}**" for c in result["conclusions"]]


def part_markdown(result: dict[str, Any], pid: str) -> list[str]:
    """One comparison's or one table's Markdown, by its id; ``conclusions``: the plan's conclusions."""
    if pid == "conclusions":
        return conclusions_markdown(result)
    for c in result["comparisons"]:
        if c["id"] == pid:
            return comparison_markdown(c)
    for t in result["tables"]:
        if t["id"] == pid:
            return table_markdown(t, result["beside"])
    known = ", ".join([c["id"] for c in result["comparisons"]] + [t["id"] for t in result["tables"]])
    raise QbinsError(f"no comparison or table {pid!r} in {result['plan']}: it has {known}")


def verdict_markdown(result: dict[str, Any], only: str | None = None) -> str:
    """The verdict as Markdown; ``only``: one comparison's block (its id)."""
    comps = result["comparisons"]
    if only is not None:
        return "\n".join(part_markdown(result, only)) + "\n"
    at = "each run's final test" if result["step"] is None else f"{result['step']:,} steps"
    lines = [f"## Verdict of `{result['name']}` at {at}", ""]
    if result["what"]:
        lines += [result["what"], ""]
    for t in result["tables"]:
        lines += [f"**{t['id']}** (seeds `{t['seeds']}`):", "", *table_markdown(t, result["beside"]), ""]
    for c in comps:
        lines += [*comparison_markdown(c), ""]
    if result["conclusions"]:
        lines += ["Conclusions (the plan's, on the outcomes above):", "", *conclusions_markdown(result), ""]
    if result["beside"]:
        per_task = [
            f"{task}: " + ", ".join(f"{a} {m:,.0f} ({n} seeds)" for a, m, n in pts)
            for task, pts in result["beside"].items()
            if pts
        ]
        lines += ["Published, beside (never deciding): " + "; ".join(per_task) + ".", ""]
    if result["outside_plan"]:
        lines += [f"Runs on seeds no role declares (shown apart, never read): {len(result['outside_plan'])}.", ""]
    if result["left_out"]:
        lines += [f"Left out (never reached step {result['step']:,}): {'; '.join(result['left_out'])}.", ""]
    return "\n".join(lines).rstrip() + "\n"
