"""The rules that judge the paper's claims (the claims themselves are data: ``paper_claims.CLAIMS``).

A rule is a small function ``(study, **params) -> (measured text, verdict, tasks, note)``; a new
claim, task or agent adds a record to ``paper_claims``, not code. Verdicts: "reproduced", "not reproduced", "not
comparable" (the measure mixes units) or "not measurable at this scale" (the study lacks the
tasks, agents or seeds the claim needs). KL's claims are judged on ``ce``'s runs (the two have the
same gradients, tested); the CE-vs-KL claim itself uses both.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from qbins.analysis import stats
from qbins.analysis.paper_claims import (  # noqa: F401 (CLAIMS, Claim, SOLVED: also read from here)
    CLAIMS,
    LEARN_STEPS_FOR_TIME,
    PAPER_EPISODES,
    PAPER_METHODS,
    SOLVED,
    TIME_METRICS,
    Claim,
)
from qbins.analysis.timing import BUSY_LOAD, machine, machine_state, timing_group  # noqa: F401 (also read here)

NM = "not measurable at this scale"
LARGER, SMALLER = "larger than claimed", "smaller than claimed"
MACHINE = "not comparable (machine-dependent)"
INCONCLUSIVE = "inconclusive"
RANGE_RULE = (
    "a range claim is reproduced when the 95% CI over seeds of the measured value lies inside the claimed range; "
    "a CI that overlaps the range but reaches past it is 'inconclusive' (the verdict says which side); entirely "
    "beyond it in the claimed direction: 'larger than claimed'; entirely short of it but in the claimed direction: "
    "'smaller than claimed'; otherwise (short of it, reaching the other direction) 'not reproduced'"
)
KL_NOTE = "judged on ce's runs: KL and CE have identical gradients (tested)"


def at_paper_budget(run: pd.Series) -> bool:
    """A run trained at least the paper's budget: 100 episodes, or its task preset's full step budget."""
    from qbins.config import PRESETS

    steps = PRESETS.get(run.env, {}).get("steps", 20_000)
    return bool(run.get("episodes", 0) >= PAPER_EPISODES or run.get("total_steps", 0) >= steps)


def scale_problem(study, claim: Claim, envs: list[str] | None) -> str:
    """Why ``study`` is below the scale ``claim`` needs on ``envs`` ('' when it is not)."""
    needs = claim.needs
    r = study.runs if not envs else study.runs[study.runs.env.isin(envs)]
    p = claim.params
    labels = [p[k] for k in ("a", "b") if k in p] + list(p.get("winners", ())) + list(p.get("baselines", ()))
    if claim.rule in ("best", "solves"):
        labels += list(p.get("labels", PAPER_METHODS))
    labels = {_label(study, lab)[0] for lab in labels}
    r = r[r.label.isin(labels)] if labels else r
    if r.empty or not needs:
        return ""
    if needs.get("timing") and "timing" not in getattr(study, "studies", ()):
        return (
            "time claims are judged on a timing study (`qbins study --study timing`: one worker, nothing else "
            "running, one sitting); this study's times are context"
        )
    seeds = int(r.groupby(["env", "label"]).seed.nunique().min())
    if seeds < needs.get("seeds", 0):
        return f"needs >= {needs['seeds']} seeds per agent (has {seeds})"
    if needs.get("learned") and not all(at_paper_budget(row) for _, row in r.iterrows()):
        return f"needs agents that learned: every run at the paper's budget ({PAPER_EPISODES} episodes)"
    if "learn_steps" in needs and "update_steps" in r:
        learn = int(r.update_steps.fillna(0).min())
        if learn < needs["learn_steps"]:
            return f"needs >= {needs['learn_steps']:,} learning steps per run to time (has {learn:,})"
    return ""


def _label(study, label: str) -> tuple[str, str]:
    """KL is judged on ce's runs when the study has ce (kl runs only a few seeds to show the equality)."""
    if label == "kl" and (study.runs.label == "ce").any():
        return "ce", KL_NOTE
    return label, ""


def _runs(study, label: str, env: str | None = None) -> pd.DataFrame:
    r = study.runs[study.runs.label == label]
    return r[r.env == env] if env is not None else r


def _mean(study, col: str, label: str, env: str | None = None) -> float:
    r = _runs(study, label, env)
    return float(r[col].mean()) if len(r) and col in r else float("nan")


def _envs(study, *labels) -> list[str]:
    return [e for e in dict.fromkeys(study.runs.env) if all(len(_runs(study, lab, e)) for lab in labels)]


def _pair_runs(study, metric: str, a: str, b: str, env: str) -> tuple[pd.Series, pd.Series, str]:
    """The values of ``metric`` for a's and b's runs on ``env`` that may be compared. Times: only runs
    timed in like conditions (``timing_group``), never on a busy machine: the shared group with the
    most runs; the note says how many runs were left out and why."""
    ra, rb = _runs(study, a, env), _runs(study, b, env)
    if metric not in TIME_METRICS:
        return ra[metric], rb[metric], ""
    ga, gb = timing_group(ra), timing_group(rb)
    busy = int((machine_state(ra) == "busy").sum() + (machine_state(rb) == "busy").sum())
    shared = {g for g in set(ga) & set(gb) if not g.endswith(", busy")}
    if not shared:
        why = f"{busy} timed on a busy machine; " if busy else ""
        note = f"{env}: no runs of {a} and {b} timed in like conditions ({why}not compared)"
        return ra[metric].iloc[:0], rb[metric].iloc[:0], note
    group = max(sorted(shared), key=lambda g: int((ga == g).sum() + (gb == g).sum()))
    left = int((ga != group).sum() + (gb != group).sum())
    note = ""
    if left:
        why = f", {busy} of them on a busy machine" if busy else ""
        note = f"{env}: {left} run(s) timed in other conditions than the compared ones ({group}) left out{why}"
    return ra[ga == group][metric], rb[gb == group][metric], note


def change_text(ratio: float, unit: str = "less") -> str:
    """mean_a / mean_b as a reader says it: '62.2% less', '4.3% more', '17.7x more' (never '-1665% less')."""
    opposite = {"less": "more", "fewer": "more", "lower": "higher"}.get(unit, "more")
    if not np.isfinite(ratio):
        return "n/a"
    if ratio <= 1:
        return f"{100 * (1 - ratio):.1f}% {unit}"
    return f"{ratio:.1f}x {opposite}" if ratio >= 2 else f"{100 * (ratio - 1):.1f}% {opposite}"


def range_verdict(lo_ci: float, hi_ci: float, lo: float, hi: float) -> str:
    """RANGE_RULE on a reduction in percent (positive: the claimed direction) with its CI [lo_ci, hi_ci],
    judged at the 0.1% the report shows (60.000001% is 60.0%)."""
    lo_ci, hi_ci = round(lo_ci, 1), round(hi_ci, 1)
    if hi_ci < lo:
        return SMALLER if lo_ci > 0 else "not reproduced"
    if lo_ci > hi:
        return LARGER
    below, above = lo_ci < lo, hi_ci > hi
    if below or above:
        side = "below and above" if below and above else "below" if below else "above"
        return f"{INCONCLUSIVE} (the CI reaches {side} the range)"
    return "reproduced"


def _pair(study, metric: str, a: str, b: str, env: str) -> tuple[float, float, str]:
    """Means of ``metric`` for a and b on ``env`` over the runs ``_pair_runs`` lets be compared
    (nan when no CPU is shared)."""
    va, vb, note = _pair_runs(study, metric, a, b, env)
    return float(va.mean()) if len(va) else float("nan"), float(vb.mean()) if len(vb) else float("nan"), note


def _pairs(study, metric: str, a: str, b: str) -> tuple[dict[str, tuple[float, float]], list[str], list[str]]:
    """``_pair`` on every task where a and b both ran: {env: (mean_a, mean_b)} of the compared
    tasks, every task where both ran, and the notes."""
    envs, vals, notes = _envs(study, a, b), {}, []
    for e in envs:
        va, vb, note = _pair(study, metric, a, b, e)
        notes += [note] if note else []
        if np.isfinite(va) and np.isfinite(vb):
            vals[e] = (va, vb)
    return vals, envs, notes


# --- rules ------------------------------------------------------------------------------------
def reduction(study, metric: str, a: str, b: str, lo: float, hi: float = 100.0, unit: str = "less"):
    """100 (1 - mean_a / mean_b) per task where both ran, with a bootstrap 95% CI over seeds, judged
    by RANGE_RULE against [lo, hi] (a one-sided claim such as '>95% less' has hi = 100). The claim's
    verdict is the tasks' common verdict; where they differ: 'larger' ('smaller') than claimed when
    some task is past (short of) the range and none falls on the other side, 'inconclusive' when every
    task is reproduced or inconclusive, else 'not reproduced'. Times are compared per
    task between runs timed on one CPU (``_pair_runs``)."""
    a, note = _label(study, a)
    if metric not in study.runs:
        return "-", NM, _envs(study, a, b), note
    envs, parts, verdicts, notes = _envs(study, a, b), [], [], []
    for e in envs:
        va, vb, n = _pair_runs(study, metric, a, b, e)
        notes += [n] if n else []
        va, vb = va.dropna(), vb.dropna()
        if not len(va) or not len(vb):
            continue
        ratio, r_lo, r_hi = stats.ratio_ci(va, vb)
        c_lo, c_hi = 100 * (1 - r_hi), 100 * (1 - r_lo)
        verdicts.append(range_verdict(c_lo, c_hi, lo, hi))
        ci = "" if r_lo == r_hi else f" (95% CI {change_text(r_hi, unit)} to {change_text(r_lo, unit)})"
        parts.append(f"{e}: {change_text(ratio, unit)}{ci}")
    note = "; ".join(x for x in (note, *notes) if x)
    if not verdicts:
        return "-", NM, envs, note
    kinds = set(verdicts)
    beyond = {"reproduced", LARGER, f"{INCONCLUSIVE} (the CI reaches above the range)"}
    short = {"reproduced", SMALLER, f"{INCONCLUSIVE} (the CI reaches below the range)"}
    if len(kinds) == 1:
        verdict = verdicts[0]
    elif LARGER in kinds and kinds <= beyond:  # past the range somewhere, never short of it
        verdict = LARGER
    elif SMALLER in kinds and kinds <= short:
        verdict = SMALLER
    elif all(k == "reproduced" or k.startswith(INCONCLUSIVE) for k in kinds):
        verdict = INCONCLUSIVE
    else:
        verdict = "not reproduced"
    if len(kinds) > 1:
        note = "; ".join(x for x in (f"tasks differ: {', '.join(verdicts)}", note) if x)
    return "; ".join(parts), verdict, envs, note


def increase(study, metric: str, a: str, b: str, claimed: float):
    """100 (mean_a / mean_b - 1) per task; reproduced when within +-50% of the ``claimed`` increase.
    Times are compared per task between runs timed on one CPU (``_pair``)."""
    need = f"needs runs labelled {a} and {b} (qbins study --study losses)"
    if metric not in study.runs:
        return "-", NM, _envs(study, a, b), need
    means, envs, notes = _pairs(study, metric, a, b)
    if not means:
        return "-", NM, envs, "; ".join(notes) or need
    vals = {e: 100 * (va / vb - 1) for e, (va, vb) in means.items()}
    ok = all(0.5 * claimed <= v <= 1.5 * claimed for v in vals.values())
    text = "; ".join(f"{e}: {v:+.1f}%" for e, v in vals.items())
    notes.insert(0, "reproduced when within +-50% of the claimed increase")
    return text, "reproduced" if ok else "not reproduced", envs, "; ".join(notes)


def not_comparable(study, metric: str, a: str, b: str, why: str):
    """The paper's measure mixes units: show the number, make no verdict on it."""
    text, _, envs, note = reduction(study, metric, a, b, 0.0)
    return text, ("not comparable" if text != "-" else NM), envs, "; ".join(x for x in (why, note) if x)


def absolute(study, metric: str, a: str, lo: float, hi: float, note: str = "", env: str | None = None):
    """Mean of ``metric`` per task (or on ``env`` alone); reproduced when every value is in [lo, hi]."""
    a, knote = _label(study, a)
    envs = [e for e in _envs(study, a) if env is None or e == env]
    if not envs or metric not in study.runs:
        return "-", NM, envs, note
    vals = {e: _mean(study, metric, a, e) for e in envs}
    ok = all(lo <= v <= hi for v in vals.values())
    text = "; ".join(f"{e}: {v:,.0f}" if abs(v) >= 100 else f"{e}: {v:.3g}" for e, v in vals.items())
    verdict = MACHINE if metric in TIME_METRICS else ("reproduced" if ok else "not reproduced")
    return text, verdict, envs, "; ".join(x for x in (note, knote) if x)


def best(study, env: str, winners: tuple[str, ...], min_seeds: int = stats.MIN_SEEDS_FOR_SIGNIFICANCE):
    """The claimed ``winners`` have the highest mean final return on ``env``; when they do not, the best
    is tested against the best claimed winner (paired t-test over seeds). kl stands aside wherever ce
    ran (it is judged on ce's runs), so its few seeds block no call."""
    shown = study.runs[study.runs.env == env]
    if (shown.label == "ce").any():
        shown = shown[shown.label != "kl"]
    r = shown[shown.label.isin(PAPER_METHODS)]  # the paper's methods decide; qbins's own agents are shown
    if r.empty or r.groupby("label").seed.nunique().min() < min_seeds:
        return "-", NM, [env], f"needs {env} with >= {min_seeds} seeds per agent"
    win = {w for w in winners} | ({"ce"} if "kl" in winners else set())
    if not win & set(r.label):  # the claimed winner never ran here: nothing to judge it on
        return "-", NM, [env], f"{' / '.join(winners)} did not run on {env}"
    means = r.groupby("label").eval_return_mean.mean()
    others = shown[~shown.label.isin(PAPER_METHODS)].groupby("label").eval_return_mean.mean()
    top = str(means.idxmax())
    notes = [KL_NOTE] if "kl" in winners else []
    claimed = [w for w in means.index if w in win]
    if top not in win and claimed:  # how far behind is the claimed winner: paired t-test over seeds
        w = max(claimed, key=lambda x: means[x])
        ga, gb = (r[r.label == x].set_index("seed").eval_return_mean for x in (top, w))
        common = ga.index.intersection(gb.index)
        t = stats.paired_test(ga.loc[common], gb.loc[common])
        gap = f"t={t['t']:.2f}, p={t['p']:.3g}, n={t['n']}" if not t["reason"] else str(t["reason"])
        call = stats.verdict_text(t)
        sig = {"yes": "significant", "no": "not significant"}.get(call, call)
        notes.insert(0, f"{top} vs {w}, paired: {gap} ({sig} at 0.05)")
    beside = f" (not the paper's: {', '.join(f'{k} {v:.1f}' for k, v in others.items())})" if len(others) else ""
    return (
        f"best of the paper's methods: {top} ({means.max():.1f}); "
        + ", ".join(f"{k} {v:.1f}" for k, v in means.items())
        + beside,
        "reproduced" if top in win else "not reproduced",
        [env],
        "; ".join(notes),
    )


def significant(study, a: str, b: str, env: str | None = None, alpha: float = 0.05, better: bool = True):
    """Paired t-test over seeds of final return, on ``env`` (or every task where both ran)."""
    a, note = _label(study, a)
    envs = [env] if env else _envs(study, a, b)
    parts, calls = [], []
    for e in envs:
        ga, gb = _runs(study, a, e).set_index("seed"), _runs(study, b, e).set_index("seed")
        common = ga.index.intersection(gb.index)
        if not len(common):
            continue
        xa, xb = ga.loc[common].eval_return_mean, gb.loc[common].eval_return_mean
        t = stats.paired_test(xa, xb)
        call = stats.verdict_text(t, alpha)
        calls.append((call, t))
        diff, d_lo, d_hi = stats.paired_effect_ci(xa, xb)
        mde = stats.paired_mde(len(common), alpha)
        sd = float(np.std(np.asarray(xa, float) - np.asarray(xb, float), ddof=1)) if len(common) > 1 else float("nan")
        parts.append(
            f"{e}: t={t['t']:.2f}, p={t['p']:.3g}, n={t['n']}; mean difference {diff:+.1f} (95% CI {d_lo:+.1f} to "
            f"{d_hi:+.1f}), d_z={t['effect']:.2f}; smallest detectable at power 0.8, alpha {alpha:g}: d_z {mde:.2f} "
            f"(~{mde * sd:.1f} return)"
        )
        if call == "yes" and (t["t"] > 0) != better:  # significant, the other way round
            ahead, behind = (b, a) if better else (a, b)
            why = f"{e}: significant in the opposite direction: {ahead} ahead of {behind} (p={t['p']:.3g})"
            note = "; ".join(x for x in (note, why) if x)
        elif call == "no":  # the design's power, never a reading of the observed effect
            why = (
                f"{e}: not significant; the design ({t['n']} paired seeds, alpha {alpha:g}) detects d_z >= {mde:.2f} "
                "with power 0.8, so a smaller effect either way is not ruled out"
            )
            note = "; ".join(x for x in (note, why) if x)
    if not calls or any(c.startswith("not called") for c, _ in calls):
        return "; ".join(parts) or "-", NM, envs, note
    ok = all(c == "yes" and (t["t"] > 0) == better for c, t in calls)
    return "; ".join(parts), "reproduced" if ok else "not reproduced", envs, note


def q_mae_vs_best(study, a: str, env: str, baselines: tuple[str, ...], lo: float, hi: float):
    """``a``'s Q-value MAE against the best (lowest-MAE) of the paper's ``baselines`` on ``env``: the
    reduction 100 (1 - MAE_a / MAE_best) with a bootstrap 95% CI over seeds, judged by RANGE_RULE
    against the claimed [lo, hi]."""
    a, note = _label(study, a)
    have = [b for b in baselines if len(_runs(study, b, env))]
    if not len(_runs(study, a, env)) or not have:
        return "-", NM, [env], note
    best = min(have, key=lambda b: _mean(study, "q_mae", b, env))
    va, vb = (_runs(study, x, env).q_mae.dropna() for x in (a, best))
    if not len(va) or not len(vb):
        return "-", NM, [env], note
    ratio, r_lo, r_hi = stats.ratio_ci(va, vb)
    verdict = range_verdict(100 * (1 - r_hi), 100 * (1 - r_lo), lo, hi)
    ci = "" if r_lo == r_hi else f" (95% CI {change_text(r_hi, 'lower')} to {change_text(r_lo, 'lower')})"
    means = f"{a} {va.mean():.1f} vs the best of the paper's baselines, {best} {vb.mean():.1f}"
    text = f"{change_text(ratio, 'lower')}{ci} ({means})"
    return text, verdict, [env], note


def equal(study, a: str, b: str, alpha: float = 0.05):
    """Do two agents give different final returns, run for run (same task, same seed)? Wilcoxon
    signed-rank test over every paired run, pooled over tasks (rank-based, so return scales mix);
    reproduced when significant at ``alpha``. A maximum difference alone is no evidence: runs with the
    same gradients still drift apart through float rounding (more on long tasks and across CPUs)."""
    ra, rb = (study.runs[study.runs.label == x].set_index(["env", "seed"]).eval_return_mean for x in (a, b))
    common = ra.index.intersection(rb.index)
    if not len(common):
        return "-", NM, None, ""
    diff = float((ra.loc[common] - rb.loc[common]).abs().max())
    t = stats.signed_rank_test(ra.loc[common], rb.loc[common])
    call = stats.verdict_text(t, alpha)
    test = f"signed-rank p={t['p']:.3g}, r={t['effect']:.2f}" if not t["reason"] else str(t["reason"])
    if call == "yes":
        verdict = "reproduced"
    elif call == "no" or t["reason"].startswith("identical"):  # identical in every pair: plainly no difference
        verdict = "not reproduced"
    else:
        verdict = NM
    return (
        f"max |return({a}) - return({b})| over {len(common)} paired runs: {diff:.3g}; {test}",
        verdict,
        sorted({e for e, _ in common}),
        "identical gradients (tested): the same seed trains the same up to float rounding, which long runs "
        "and different CPUs amplify",
    )


def solves(study, env: str, threshold: float, labels: tuple[str, ...] = ("ce", "kl", "sac", "ctd4")):
    """Every one of ``labels`` (the paper's methods) reaches ``threshold`` on ``env`` on every seed.

    Every agent that ran on ``env`` is shown; one of ``labels`` that fails on a seed refutes the
    claim even while others have not run yet; otherwise a missing one leaves it unmeasurable."""
    r = study.runs[study.runs.env == env]
    need = list(dict.fromkeys(_label(study, lab)[0] for lab in labels))
    missing = [lab for lab in need if lab not in set(r.label)]
    if r.empty:
        return "-", NM, [env], f"no runs on {env} yet"
    per = r.groupby("label").eval_return_mean
    frac = per.apply(lambda x: int((x >= threshold).sum())).astype(int)
    n = per.count()
    text = "; ".join(
        f"{lab}: {frac[lab]}/{n[lab]} seeds >= {threshold:g} (mean {per.mean()[lab]:.1f})" for lab in n.index
    )
    judged = [lab for lab in need if lab in n.index]
    notes = [f"judged on {', '.join(judged)}" + (" (kl on ce's runs)" if "kl" in labels and "ce" in judged else "")]
    if any(frac[lab] < n[lab] for lab in judged):
        return text, "not reproduced", [env], "; ".join(notes)
    if missing:
        return text, NM, [env], f"no runs on {env} yet for {', '.join(missing)}"
    return text, "reproduced", [env], "; ".join(notes)


RULES: dict[str, Callable[..., tuple]] = {
    "reduction": reduction,
    "increase": increase,
    "not_comparable": not_comparable,
    "absolute": absolute,
    "best": best,
    "significant": significant,
    "q_mae_vs_best": q_mae_vs_best,
    "equal": equal,
    "solves": solves,
}


def evaluate(
    study,
    claims: list[Claim] = CLAIMS,
    scale: Callable[[Any, list[str] | None], str] | None = None,
    others: tuple = (),
):
    """The claims table: claim, source, what it measures, measured value, scale, verdict, note.

    ``others``: further studies (e.g. one made on another machine for the loss-cost claims); a claim
    that ``study`` cannot measure is judged on the first of them that can, and its note says which."""
    rows = []
    for c in claims:
        measured, verdict, envs, note = RULES[c.rule](study, **c.params)
        if verdict not in (NM, "not comparable", MACHINE) and (problem := scale_problem(study, c, envs)):
            verdict, note = NM, "; ".join(x for x in (problem, note) if x)
        judged_on = study
        for other in others if verdict == NM else ():
            got = RULES[c.rule](other, **c.params)
            if got[1] not in (NM, "not comparable", MACHINE) and scale_problem(other, c, got[2]):
                continue
            if got[1] != NM:
                (measured, verdict, envs, note), judged_on = got, other
                note = "; ".join(x for x in (f"measured in the study {other.path}", note) if x)
                break
        rows.append(
            {
                "claim": c.text,
                "source": c.source,
                "measures": c.measures,
                "measured": measured,
                "scale": scale(judged_on, envs) if scale else "",
                "verdict": verdict,
                "note": note,
            }
        )
    return pd.DataFrame(rows)
