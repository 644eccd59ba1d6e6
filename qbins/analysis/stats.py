"""Statistics across seeds: IQM, bootstrap CI, paired and Welch t-tests with effect sizes."""

from __future__ import annotations

import numpy as np
from scipy import stats

MIN_SEEDS_FOR_SIGNIFICANCE = 5


def iqm(x) -> float:
    """Interquartile mean (Agarwal et al. 2021): mean of the middle 50% (scipy's trim_mean 0.25)."""
    x = np.asarray(x, dtype=float)
    return float(stats.trim_mean(x, 0.25)) if x.size else float("nan")


def bootstrap_ci(x, statistic=np.mean, level: float = 0.95, seed: int = 0, n: int = 2000) -> tuple[float, float]:
    """Percentile bootstrap CI of ``statistic`` over seeds: (nan, nan) for fewer than 2 values or
    any NaN value (a CI of one seed says nothing); a zero-width interval when all values are equal."""
    x = np.asarray(x, dtype=float)
    if x.size < 2 or not np.all(np.isfinite(x)):
        return float("nan"), float("nan")
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    res = stats.bootstrap(
        (x,),
        statistic,
        confidence_level=level,
        n_resamples=n,
        method="percentile",
        random_state=np.random.default_rng(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


MIN_SEEDS_FOR_CI = 3  # the tables show a bootstrap CI of the mean from 3 seeds (of 2 it says next to nothing)


def describe(x) -> dict[str, float]:
    """n, mean, std, IQM and the bootstrap 95% CI of the mean (NaN below ``MIN_SEEDS_FOR_CI`` seeds)."""
    x = np.asarray(x, dtype=float)
    lo, hi = bootstrap_ci(x) if x.size >= MIN_SEEDS_FOR_CI else (float("nan"), float("nan"))
    return {
        "n": int(x.size),
        "mean": float(x.mean()) if x.size else float("nan"),
        "std": float(x.std(ddof=1)) if x.size > 1 else float("nan"),
        "iqm": iqm(x),
        "ci_low": lo,
        "ci_high": hi,
    }


def _untestable(n: int, reason: str) -> dict[str, float | str]:
    return {"n": n, "t": float("nan"), "p": float("nan"), "effect": float("nan"), "reason": reason}


def paired_test(a, b) -> dict[str, float | str]:
    """Paired t-test over seeds (seed k of A with seed k of B); effect size d_z = mean(diff)/sd(diff).

    ``reason`` says why there is no p-value ('' when there is one). A constant non-zero
    difference gives p = 0 and infinite t and d_z, as SciPy does; all-zero differences give none."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = a - b
    if not np.all(np.isfinite(d)):
        return _untestable(int(d.size), f"{int((~np.isfinite(d)).sum())} seed(s) with a non-finite return")
    if d.size < 2:
        return _untestable(int(d.size), "fewer than 2 paired seeds")
    if np.all(d == d[0]):
        if d[0] == 0:
            return _untestable(int(d.size), "identical returns on every seed")
        inf = float(np.sign(d[0])) * float("inf")
        return {"n": int(d.size), "t": inf, "p": 0.0, "effect": inf, "reason": ""}
    t, p = stats.ttest_rel(a, b)
    return {"n": int(d.size), "t": float(t), "p": float(p), "effect": float(d.mean() / d.std(ddof=1)), "reason": ""}


def signed_rank_test(a, b) -> dict[str, float | str]:
    """Wilcoxon signed-rank test of paired values (zero differences dropped, Wilcoxon's convention);
    effect size: the matched-pairs rank-biserial correlation (W+ - W-) / (W+ + W-). Rank-based, so
    pairs from tasks of different return scales can be pooled. ``n`` counts every pair."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = a - b
    if not np.all(np.isfinite(d)):
        return _untestable(int(d.size), f"{int((~np.isfinite(d)).sum())} pair(s) with a non-finite value")
    nz = d[d != 0]
    if nz.size == 0:
        return _untestable(int(d.size), "identical values in every pair")
    ranks = stats.rankdata(np.abs(nz))
    w_plus, w_minus = float(ranks[nz > 0].sum()), float(ranks[nz < 0].sum())
    res = stats.wilcoxon(nz)
    effect = (w_plus - w_minus) / (w_plus + w_minus)
    return {"n": int(d.size), "t": float(res.statistic), "p": float(res.pvalue), "effect": effect, "reason": ""}


def welch_test(a, b) -> dict[str, float | str]:
    """Welch's t-test; effect size Cohen's d with the pooled (average-variance) sd."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(min(a.size, b.size))
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return _untestable(n, "a seed with a non-finite return")
    if a.size < 2 or b.size < 2:
        return _untestable(n, "fewer than 2 seeds per agent")
    sd = np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2)
    if sd == 0:
        return _untestable(n, "no variation over seeds")
    t, p = stats.ttest_ind(a, b, equal_var=False)
    return {"n": n, "t": float(t), "p": float(p), "effect": float((a.mean() - b.mean()) / sd), "reason": ""}


def verdict_text(test: dict, alpha: float = 0.05) -> str:
    """'yes' / 'no' at ``alpha``, or 'not called (<the real reason>)'."""
    if test.get("reason"):
        return f"not called ({test['reason']})"
    if test["n"] < MIN_SEEDS_FOR_SIGNIFICANCE:
        return f"not called (< {MIN_SEEDS_FOR_SIGNIFICANCE} seeds)"
    return "yes" if test["p"] < alpha else "no"


def significant(test: dict[str, float], alpha: float = 0.05) -> bool | None:
    """True/False at ``alpha``; None when there are too few seeds to call it."""
    if test["n"] < MIN_SEEDS_FOR_SIGNIFICANCE or not np.isfinite(test["p"]):
        return None
    return bool(test["p"] < alpha)


def paired_mde(n: int, alpha: float = 0.05, power: float = 0.8) -> float:
    """Minimum detectable effect of a two-sided paired t-test over ``n`` pairs, in d_z units
    (mean difference / sd of the differences): the d_z at which the test rejects with probability
    ``power`` at level ``alpha``. Power(d) = P(|T| > t_crit) with T ~ noncentral t(n - 1, d sqrt(n))
    (Cohen 1988, ch. 2); solved for d."""
    from scipy.optimize import brentq

    if n < 2:
        return float("nan")
    df = n - 1
    crit = stats.t.ppf(1 - alpha / 2, df)

    def gap(d: float) -> float:
        nc = d * np.sqrt(n)
        p = stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc)
        return (1.0 if not np.isfinite(p) else p) - power  # far in the tail SciPy's nct gives nan: power 1

    return float(brentq(gap, 1e-9, 50.0))


def paired_effect_ci(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """Mean paired difference a - b with its t confidence interval: (mean, lo, hi)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    if d.size < 2:
        return float(d.mean()) if d.size else float("nan"), float("nan"), float("nan")
    half = stats.t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


def ratio_ci(a, b, level: float = 0.95, n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """mean(a) / mean(b) with a percentile bootstrap CI, a's and b's runs resampled independently
    (unpaired: two agents' runs). (ratio, lo, hi); one run per side gives a point (lo = hi)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    r = float(a.mean() / b.mean())
    if a.size < 2 and b.size < 2:
        return r, r, r
    rng = np.random.default_rng(seed)
    ra = a[rng.integers(0, a.size, (n_boot, a.size))].mean(1)
    rb = b[rng.integers(0, b.size, (n_boot, b.size))].mean(1)
    lo, hi = np.percentile(ra / rb, [50 * (1 - level), 50 * (1 + level)])
    return r, float(lo), float(hi)
