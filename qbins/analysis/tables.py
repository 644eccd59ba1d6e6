"""The report's tables, each a pure function of a loaded study: derived per-run measures, time per
step, solved seeds, the paper's Tables 2 and 3, final returns, seed accounting and significance tests."""

from __future__ import annotations

import numpy as np
import pandas as pd

from qbins.agents import AGENTS
from qbins.analysis import claims as claims_mod
from qbins.analysis import stats, timing
from qbins.analysis.load import Study
from qbins.evaluation import volatility

CLASSIFIERS = ("ce", "kl", "ce_plus", "hlgauss")
BASELINES = ("sac", "td3", "ctd4")
HYPER = [
    "actor_lr",
    "critic_lr",
    "gamma",
    "batch_size",
    "v_min",
    "v_max",
    "num_atoms",
    "loss",
    "target",
    "tau",
    "buffer_size",
    "steps",
    "episodes",
    "warmup_steps",
    "hidden",
    "exploration",
    "exploration_noise",
    "policy_delay",
    "n_critics",
    "lower_bound",
    "test_episodes",
]


def add_derived(study: Study) -> Study:
    """Per-run measures the report judges claims on: seconds per training step (after the warm-up,
    evaluation and compilation excluded; a population's S seeds share its wall clock, so a seed's
    step costs 1/S of the population's, and so does its episode) and the volatility of the per-episode
    mean Q estimate. Idempotent: a study it has already seen is returned as it is (a second pass
    would divide a population's times by S again)."""
    if study.derived:
        return study
    r = study.runs.copy()
    size = r["population_size"].fillna(1) if "population_size" in r else 1
    if "learn_steps_per_s" in r:
        r["s_per_step"] = 1.0 / (r["learn_steps_per_s"] * size)
    if "train_time_per_episode_s" in r:  # summary.json keeps the population's wall clock per episode
        r["train_time_per_episode_s"] = r["train_time_per_episode_s"] / size
    q = study.metrics[(study.metrics.split == "train") & (study.metrics.metric == "q_mean")]
    vol = q.groupby(["env", "label", "seed"]).value.apply(volatility).rename("q_volatility")
    r = r.drop(columns=[c for c in ("q_volatility",) if c in r]).merge(
        vol.reset_index(), on=["env", "label", "seed"], how="left"
    )
    study.runs = r
    study.derived = True
    return study


def time_per_step(study: Study) -> pd.DataFrame:
    """Milliseconds per training step and per learning episode, per task, agent and the CPU the runs
    were timed on, with each agent's ratio to SAC's runs on the same task and CPU."""
    r = study.runs.assign(cpu=timing.machine(study.runs))
    g = r.groupby(["env", "label", "cpu"], sort=False)
    t = g[["s_per_step", "train_time_per_episode_s"]].mean().reset_index()
    t.insert(3, "runs", g.seed.count().to_numpy())
    t["ms_per_step"] = 1000 * t.pop("s_per_step")
    sac = t[t.label == "sac"].set_index(["env", "cpu"]).ms_per_step.rename("sac_ms")
    t["step_time_vs_sac"] = t.ms_per_step / t.join(sac, on=["env", "cpu"]).sac_ms
    return t.rename(columns={"train_time_per_episode_s": "s_per_episode"})


def solved_table(study: Study) -> pd.DataFrame:
    """Per task with a 'solved' threshold: seeds that reach it per agent, and the mean return."""
    rows = []
    for (env, label), g in study.runs.groupby(["env", "label"], sort=False):
        if env in claims_mod.SOLVED:
            thr = claims_mod.SOLVED[env]
            x = g.eval_return_mean.dropna()
            rows.append(
                {
                    "env": env,
                    "agent": label,
                    "threshold": thr,
                    "seeds solved": f"{int((x >= thr).sum())}/{len(x)}",
                    "mean return": float(x.mean()),
                    "min": float(x.min()),
                    "max": float(x.max()),
                }
            )
    return pd.DataFrame(rows)


def table2(study: Study) -> pd.DataFrame:
    c = study.configs.copy()
    c["hidden"] = c["hidden"].map(lambda h: "x".join(map(str, h)))
    categorical = c.agent.map(lambda a: a in AGENTS and "loss" in AGENTS[a].defaults)
    for col in ("num_atoms", "loss", "target"):  # fields only a categorical critic reads
        if col in c:
            c[col] = c[col].astype(object).where(categorical, "-")
    cols = [h for h in HYPER if h in c]
    return c.groupby(["env", "label"], sort=False)[cols].first().reset_index()


def final_returns(study: Study) -> pd.DataFrame:
    rows = []
    for (env, label), g in study.runs.groupby(["env", "label"], sort=False):
        rows.append({"env": env, "label": label, **stats.describe(g.eval_return_mean.dropna())})
    return pd.DataFrame(rows)


def table3(study: Study) -> pd.DataFrame:
    """The paper's Table 3 from our runs (means over seeds). Speed is one number, ms per learning step
    (after the warm-up, evaluation and compilation excluded, per seed of a population): the same
    definition as the time table and the claims."""
    r = study.runs
    if "s_per_step" in r:
        r = r.assign(ms_per_step=1000 * r.s_per_step)
    cols = {
        "critic_loss_volatility": "critic loss volatility",
        "critic_loss_max_abs": "max |critic loss|",
        "actor_loss_volatility": "actor loss volatility",
        "train_time_per_episode_s": "s per episode",
        "ms_per_step": "ms per learning step",
        "params_total": "parameters",
        "q_mae": "Q MAE",
        "q_bias": "Q bias",
        "q_edge_mass": "edge-atom mass",
        "q_volatility": "mean-Q volatility",
        "eval_return_mean": "final return",
    }
    cols = {k: v for k, v in cols.items() if k in r}
    t = r.groupby(["env", "label"], sort=False)[list(cols)].mean().reset_index().rename(columns=cols)
    return t


def seed_accounting(study: Study) -> pd.DataFrame:
    """Per (task, agent): runs finished, failed (raised or worker died) and diverged (non-finite values)."""
    frames = [study.runs.assign(_kind="finished")]
    if len(study.failed):
        kind = study.failed.get("failure", pd.Series("error", index=study.failed.index)).fillna("error")
        frames.append(study.failed.assign(_kind=np.where(kind == "diverged", "diverged", "failed")))
    allruns = pd.concat(frames, ignore_index=True)
    t = allruns.groupby(["env", "label", "_kind"], sort=False).seed.nunique().unstack(fill_value=0)
    for k in ("finished", "failed", "diverged"):
        if k not in t:
            t[k] = 0
    t = t[["finished", "failed", "diverged"]].reset_index().rename(columns={"label": "agent"})
    t.columns.name = None
    return t


def tests_table(study: Study) -> pd.DataFrame:
    rows = []
    r = study.runs
    for env, g in r.groupby("env", sort=False):
        for a in CLASSIFIERS:
            for b in BASELINES:
                ga, gb = g[g.label == a].set_index("seed"), g[g.label == b].set_index("seed")
                if ga.empty or gb.empty:
                    continue
                common = ga.index.intersection(gb.index)
                for name, res in [
                    ("paired t", stats.paired_test(ga.loc[common].eval_return_mean, gb.loc[common].eval_return_mean)),
                    ("Welch t", stats.welch_test(ga.eval_return_mean, gb.eval_return_mean)),
                ]:
                    rows.append(
                        {
                            "env": env,
                            "A": a,
                            "B": b,
                            "test": name,
                            "seeds": res["n"],
                            "t": res["t"],
                            "p": res["p"],
                            "effect size": res["effect"],
                            "significant (p<0.05)": stats.verdict_text(res),
                        }
                    )
    return pd.DataFrame(rows)
