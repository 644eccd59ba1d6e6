"""Aggregates over tasks with rliable (Agarwal et al. 2021, "Deep RL at the edge of the statistical
precipice"): per-task normalised scores, IQM and optimality gap with stratified bootstrap 95% CIs,
the probability of improvement, and performance profiles (score distributions) as a figure.

rliable does the statistics; qbins only arranges the scores as rliable wants them: one
``(runs, tasks)`` matrix per algorithm, every task of it with the same number of runs.
"""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from qbins.errors import QbinsError


@contextlib.contextmanager
def _seeded_bootstrap(seed: int):
    """rliable 1.2's stratified bootstraps draw their indices from NumPy's global stream
    (``np.random.choice``), not from the RandomState they hand ``arch``: the global stream is seeded
    here and restored after, so the same scores give the same CIs in any process. ``arch`` >= 7 warns
    at every call about the RandomState it is handed (a FutureWarning about its own API): silenced."""
    state = np.random.get_state()
    try:
        np.random.seed(seed)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", r"random_state is deprecated", FutureWarning)
            yield np.random.RandomState(seed)
    finally:
        np.random.set_state(state)


AGGREGATE_MIN_SEEDS = 3  # an agent with fewer seeds on some task would cut every agent's matrix to them


def normalise(scores: pd.DataFrame, random: dict[str, float], reference: dict[str, float]) -> pd.DataFrame:
    """Scores rescaled per task: (x - random) / (reference - random): a random policy is 0 and the
    reference is 1 (MuJoCo: the published SAC at 1M steps)."""
    out = scores.copy()
    lo, hi = out.task.map(random), out.task.map(reference)
    if lo.isna().any() or hi.isna().any():
        missing = sorted(set(out.task[lo.isna() | hi.isna()]))
        raise QbinsError(f"no random or reference score for tasks {missing}")
    out["value"] = (out.value - lo) / (hi - lo)
    return out


def at_step(table: pd.DataFrame, step: int) -> pd.DataFrame:
    """Per (source, algorithm, task, seed) the evaluation nearest to ``step`` (SimbaV2's SAC evaluates
    every 16,666 steps: its 100k point is step 99,996), with the step it used."""
    t = table.assign(gap=(table.step - step).abs())
    idx = t.groupby(["source", "algorithm", "task", "seed"]).gap.idxmin()
    return t.loc[idx].drop(columns="gap").reset_index(drop=True)


def score_matrices(scores: pd.DataFrame) -> tuple[dict[str, np.ndarray], list[str], int]:
    """``{label: (runs, tasks)}`` from long scores (task, label, seed, value) for the labels that ran
    every task; each label keeps, on every task, as many seeds as it has on its task with the fewest
    (the lowest seed numbers), as rliable's stratified bootstrap needs within one matrix. Labels may
    differ in runs (rliable bootstraps each matrix, and each side of a probability of improvement, on
    its own). Also the tasks and the fewest runs of any label."""
    tasks = sorted(set(scores.task))
    labels = [lab for lab in dict.fromkeys(scores.label) if scores[scores.label == lab].task.nunique() == len(tasks)]
    if not labels:
        return {}, tasks, 0
    per = scores[scores.label.isin(labels)].groupby(["label", "task"]).seed.nunique().groupby("label").min()
    mats = {
        lab: np.stack(
            [
                scores[(scores.label == lab) & (scores.task == t)].sort_values("seed").value.to_numpy()[: per[lab]]
                for t in tasks
            ],
            axis=1,
        )
        for lab in labels
    }  # (runs, tasks)
    return mats, tasks, int(per.min())


def runs_text(mats: dict[str, np.ndarray]) -> str:
    """How many seeds per task the matrices hold: "5 seeds per task", or per agent where they differ."""
    runs = {lab: m.shape[0] for lab, m in mats.items()}
    if len(set(runs.values())) == 1:
        return f"{next(iter(runs.values()))} seeds per task"
    return "seeds per task: " + ", ".join(f"{lab} {n}" for lab, n in runs.items())


def aggregates(normalised: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """rliable's aggregates over tasks: IQM and optimality gap with stratified bootstrap 95% CIs, from
    ``{algorithm: (runs, tasks) normalised scores}``."""
    from rliable import library as rly
    from rliable import metrics

    def fn(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_optimality_gap(x)])

    with _seeded_bootstrap(seed) as rs:
        point, ci = rly.get_interval_estimates(normalised, fn, reps=reps, random_state=rs)
    rows = []
    for alg in normalised:
        rows.append(
            {
                "algorithm": alg,
                "iqm": point[alg][0],
                "iqm_lo": ci[alg][0, 0],
                "iqm_hi": ci[alg][1, 0],
                "optimality_gap": point[alg][1],
                "gap_lo": ci[alg][0, 1],
                "gap_hi": ci[alg][1, 1],
            }
        )
    return pd.DataFrame(rows)


def improvement_probability(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement`` in one array expression, equal to it bit for
    bit: per task the Mann-Whitney U of X over Y divided by n_x n_y, i.e. the fraction of run pairs
    with x > y, ties counting one half (Agarwal et al. 2021, eq. for P(X > Y)); averaged over tasks.
    rliable calls SciPy's ``mannwhitneyu`` once per task and bootstrap sample (~2 ms each), which
    made every CI take seconds. A task with a NaN score gives NaN, as SciPy does."""
    pairs_x, pairs_y = x[:, None, :], y[None, :, :]  # (n_x, 1, T), (1, n_y, T)
    u = (pairs_x > pairs_y).sum((0, 1)) + 0.5 * (pairs_x == pairs_y).sum((0, 1))  # (T,)
    per_task = u / (x.shape[0] * y.shape[0])
    per_task = np.where(np.isnan(x).any(0) | np.isnan(y).any(0), np.nan, per_task)
    return float(np.mean(per_task))


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, reps: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """P(X > Y) averaged over tasks (rliable's definition, ``improvement_probability``), with
    rliable's stratified bootstrap 95% CI; (runs, tasks) each."""
    from rliable import library as rly

    with _seeded_bootstrap(seed) as rs:
        point, ci = rly.get_interval_estimates({"x,y": (x, y)}, improvement_probability, reps=reps, random_state=rs)
    lo, hi = np.asarray(ci["x,y"], float).ravel()
    return float(np.asarray(point["x,y"]).ravel()[0]), float(lo), float(hi)


def performance_profile(
    normalised: dict[str, np.ndarray], path: str | Path, reps: int = 2000, seed: int = 0, title: str = ""
) -> Path:
    """rliable's performance profiles (the fraction of runs whose normalised score exceeds tau, with
    stratified bootstrap 95% bands, seeded as ``_seeded_bootstrap``), plotted by rliable, saved as a
    PNG at ``path``."""
    import matplotlib.pyplot as plt

    fig = profile_figure(normalised, reps, seed, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def profile_figure(normalised: dict[str, np.ndarray], reps: int = 2000, seed: int = 0, title: str = ""):
    """The matplotlib figure of ``performance_profile``: one line per agent with its bootstrap band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    values = np.concatenate([m.ravel() for m in normalised.values()])
    taus = np.linspace(min(0.0, float(values.min())), max(1.0, float(values.max())), 101)
    with _seeded_bootstrap(seed):
        profiles, cis = rly.create_performance_profile(normalised, taus, reps=reps)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    plot_utils.plot_performance_profiles(
        profiles, taus, performance_profile_cis=cis, ax=ax, xlabel=r"normalised score $\tau$", labelsize="medium"
    )
    ax.legend(loc="upper right", frameon=False)  # rliable labels each agent's line (its bands have no label)
    if title:
        ax.set_title(title)
    return fig


def random_episodes(study) -> dict[str, np.ndarray]:
    """Per task, the returns of the study's warm-up episodes: whole episodes played by the uniformly
    random policy before any update."""
    m, c = study.metrics, study.configs
    warm = c.groupby("env").warmup_steps.min()
    ret = m[(m.split == "train") & (m.metric == "return")]
    ret = ret[ret.step <= ret.env.map(warm)]
    return {env: g.value.to_numpy(float) for env, g in ret.groupby("env")}


SEPARATED_ALPHA = 0.05  # a task enters the aggregates when some agent beats random play at this level


def separation_p(final_returns: np.ndarray, random: np.ndarray) -> float:
    """One-sided Welch p-value that an agent's final returns (one per seed) lie above random play's
    episode returns; 1.0 where either has fewer than 2 values or neither varies."""
    from scipy import stats

    a, b = np.asarray(final_returns, float), np.asarray(random, float)
    if len(a) < 2 or len(b) < 2:
        return 1.0
    if a.std() == 0 and b.std() == 0:  # no spread: the test is undefined, the order is certain
        return 0.0 if a.mean() > b.mean() else 1.0
    return float(stats.ttest_ind(a, b, equal_var=False, alternative="greater").pvalue)


def paper_task_scores(study, labels: tuple[str, ...] | None = None) -> tuple[pd.DataFrame, str]:
    """The study's final returns normalised per task: the random warm-up episodes' mean return is 0 and
    the best agent's mean final return on that task is 1; with the rule as a sentence."""
    r = study.runs
    if labels is not None:
        r = r[r.label.isin(labels)]
    scores = pd.DataFrame({"task": r.env, "label": r.label, "seed": r.seed, "value": r.eval_return_mean})
    episodes = random_episodes(study)
    random = {t: float(v.mean()) for t, v in episodes.items()}
    best = scores.groupby(["task", "label"]).value.mean().groupby("task").max().to_dict()
    # a task no agent is separated from random play on has no scale: its "best agent" is noise
    p = {
        t: min(separation_p(g.value.to_numpy(), episodes[t]) for _, g in scores[scores.task == t].groupby("label"))
        for t in best
        if t in episodes
    }
    tasks = [t for t in best if t in p and p[t] < SEPARATED_ALPHA]
    rule = (
        "Scores normalised per task: 0 is the mean return of the study's random warm-up episodes ("
        + ", ".join(f"{t} {random[t]:,.1f}" for t in tasks)
        + "), 1 the best agent's mean final return on that task ("
        + ", ".join(f"{t} {best[t]:,.1f}" for t in tasks)
        + ")"
    )
    left = [t for t in best if t not in tasks]
    if left:
        rule += (
            f". Left out: {', '.join(left)}, where no agent's final returns are above random play's "
            f"(one-sided Welch test, p < {SEPARATED_ALPHA}; "
            + ", ".join(f"{t} best p = {p[t]:.2f}" if t in p else f"{t}: no random episodes" for t in left)
            + ")"
        )
    return normalise(scores[scores.task.isin(tasks)], random, best), rule
