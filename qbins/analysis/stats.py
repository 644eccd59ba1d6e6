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
    """Percentile bootstrap CI of ``statistic`` over seeds (nan for fewer than 2 values)."""
    x = np.asarray(x, dtype=float)
    if x.size < 2 or np.all(x == x[0]):
        v = float(x[0]) if x.size else float("nan")
        return (v, v) if x.size else (float("nan"), float("nan"))
    res = stats.bootstrap(
        (x,),
        statistic,
        confidence_level=level,
        n_resamples=n,
        method="percentile",
        random_state=np.random.default_rng(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def describe(x) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    lo, hi = bootstrap_ci(x)
    return {
        "n": int(x.size),
        "mean": float(x.mean()) if x.size else float("nan"),
        "std": float(x.std(ddof=1)) if x.size > 1 else float("nan"),
        "iqm": iqm(x),
        "ci_low": lo,
        "ci_high": hi,
    }


def paired_test(a, b) -> dict[str, float]:
    """Paired t-test over seeds (seed k of A with seed k of B); effect size d_z = mean(diff)/sd(diff)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = a - b
    if d.size < 2 or np.allclose(d, d[0]):
        return {"n": int(d.size), "t": float("nan"), "p": float("nan"), "effect": float("nan")}
    t, p = stats.ttest_rel(a, b)
    return {"n": int(d.size), "t": float(t), "p": float(p), "effect": float(d.mean() / d.std(ddof=1))}


def welch_test(a, b) -> dict[str, float]:
    """Welch's t-test; effect size Cohen's d with the pooled (average-variance) sd."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2:
        return {"n": int(min(a.size, b.size)), "t": float("nan"), "p": float("nan"), "effect": float("nan")}
    sd = np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2)
    if sd == 0:
        return {"n": int(min(a.size, b.size)), "t": float("nan"), "p": float("nan"), "effect": float("nan")}
    t, p = stats.ttest_ind(a, b, equal_var=False)
    return {"n": int(min(a.size, b.size)), "t": float(t), "p": float(p), "effect": float((a.mean() - b.mean()) / sd)}


def significant(test: dict[str, float], alpha: float = 0.05) -> bool | None:
    """True/False at ``alpha``; None when there are too few seeds to call it."""
    if test["n"] < MIN_SEEDS_FOR_SIGNIFICANCE or not np.isfinite(test["p"]):
        return None
    return bool(test["p"] < alpha)
