"""``qbins report``: the paper's figures and tables from a study, statistics, a verdict per claim.

Reads only the study's files (results.csv, each run's config.json and metrics.csv). Writes
report.md, a self-contained report.html (figures embedded), figures/ (PNG and SVG) and tables/
(CSV).
"""

from __future__ import annotations

import base64
import html
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qbins import io
from qbins.analysis import stats
from qbins.analysis.figures import colours, task_figures
from qbins.analysis.load import Study, load_study

CLASSIFIERS = ("ce", "kl")
BASELINES = ("sac", "ctd4", "td3")
HYPER = [
    "actor_lr",
    "critic_lr",
    "gamma",
    "batch_size",
    "v_min",
    "v_max",
    "num_atoms",
    "tau",
    "buffer_size",
    "steps",
    "warmup_steps",
    "hidden",
    "exploration",
    "exploration_noise",
    "policy_delay",
    "n_critics",
    "lower_bound",
    "test_episodes",
]


# --- document blocks, rendered to Markdown and HTML -------------------------------------------
@dataclass
class Block:
    kind: str  # h1, h2, h3, p, table, figure
    content: Any
    caption: str = ""


def _fmt(v: Any) -> str:
    if isinstance(v, float | np.floating):
        if not np.isfinite(v):
            return "n/a"
        return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e5 else f"{v:,.2f}".rstrip("0").rstrip(".")
    return str(v)


def to_markdown(blocks: list[Block], base: Path) -> str:
    lines = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            lines += ["#" * int(b.kind[1]) + " " + b.content, ""]
        elif b.kind == "p":
            lines += [b.content, ""]
        elif b.kind == "table":
            df: pd.DataFrame = b.content
            lines.append("| " + " | ".join(map(str, df.columns)) + " |")
            lines.append("|" + "---|" * len(df.columns))
            lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
            lines += ["", f"*{b.caption}*" if b.caption else "", ""]
        elif b.kind == "figure":
            lines += [f"![{b.caption}]({Path(b.content).relative_to(base).as_posix()})", ""]
    return "\n".join(lines)


def to_html(blocks: list[Block], title: str) -> str:
    css = (
        "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:1em 0;font-size:0.85em}td,th{border:1px solid #ccc;"
        "padding:3px 7px;text-align:left}th{background:#f3f3f3}td.num{text-align:right}"
        "img{max-width:100%;border:1px solid #eee}figcaption{color:#555;font-size:0.9em}"
        ".reproduced{color:#1a7f37;font-weight:600}.not-reproduced{color:#b42318;font-weight:600}"
    )
    out = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{css}</style></head><body>"
    ]
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            out.append(f"<{b.kind}>{html.escape(b.content)}</{b.kind}>")
        elif b.kind == "p":
            out.append(f"<p>{html.escape(b.content)}</p>")
        elif b.kind == "table":
            df = b.content
            head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
            rows = []
            for row in df.itertuples(index=False):
                cells = []
                for v in row:
                    cls = " class='num'" if isinstance(v, int | float | np.number) else ""
                    if isinstance(v, str) and v.startswith(("reproduced", "not reproduced")):
                        cls = " class='reproduced'" if v.startswith("reproduced") else " class='not-reproduced'"
                    cells.append(f"<td{cls}>{html.escape(_fmt(v))}</td>")
                rows.append("<tr>" + "".join(cells) + "</tr>")
            cap = f"<caption>{html.escape(b.caption)}</caption>" if b.caption else ""
            out.append(f"<table>{cap}<tr>{head}</tr>{''.join(rows)}</table>")
        elif b.kind == "figure":
            data = base64.b64encode(Path(b.content).read_bytes()).decode()
            out.append(
                f"<figure><img alt='{html.escape(b.caption)}' src='data:image/png;base64,{data}'>"
                f"<figcaption>{html.escape(b.caption)}</figcaption></figure>"
            )
    out.append("</body></html>")
    return "\n".join(out)


# --- tables -----------------------------------------------------------------------------------
def table2(study: Study) -> pd.DataFrame:
    c = study.configs.copy()
    c["hidden"] = c["hidden"].map(lambda h: "x".join(map(str, h)))
    cols = [h for h in HYPER if h in c]
    return c.groupby(["env", "label"], sort=False)[cols].first().reset_index()


def final_returns(study: Study) -> pd.DataFrame:
    rows = []
    for (env, label), g in study.runs.groupby(["env", "label"], sort=False):
        rows.append({"env": env, "label": label, **stats.describe(g.eval_return_mean.dropna())})
    return pd.DataFrame(rows)


def table3(study: Study) -> pd.DataFrame:
    r = study.runs
    cols = {
        "critic_loss_volatility": "critic loss volatility",
        "critic_loss_max_abs": "max |critic loss|",
        "actor_loss_volatility": "actor loss volatility",
        "train_time_per_episode_s": "s per episode",
        "train_steps_per_s": "steps/s",
        "params_total": "parameters",
        "q_mae": "Q MAE",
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


# --- claims -----------------------------------------------------------------------------------
def _scale(study: Study, envs=None) -> str:
    r = study.runs if envs is None else study.runs[study.runs.env.isin(envs)]
    if r.empty:
        return "-"
    seeds = r.groupby(["env", "label"]).seed.nunique().min()
    steps = sorted(set(r.total_steps))
    return f"{r.env.nunique()} task(s), {seeds} seeds, {'/'.join(f'{s:,}' for s in steps)} steps"


def _mean(study: Study, col: str, label: str, env: str | None = None) -> float:
    r = study.runs[study.runs.label == label]
    if env is not None:
        r = r[r.env == env]
    return float(r[col].mean()) if len(r) and col in r else float("nan")


def _reduction(study, col, a, b, env=None) -> float:
    """100 (1 - mean_a / mean_b), averaged over tasks where both ran."""
    envs = [env] if env else list(dict.fromkeys(study.runs.env))
    vals = [100 * (1 - _mean(study, col, a, e) / _mean(study, col, b, e)) for e in envs]
    vals = [v for v in vals if np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def claims(study: Study) -> pd.DataFrame:
    """Every quantitative claim of the paper, our value, its scale, and a verdict."""
    rows = []
    nm = "not measurable at this scale"

    def add(claim, source, value, verdict, envs=None, note=""):
        rows.append(
            {
                "claim": claim,
                "source": source,
                "measured": value,
                "scale": _scale(study, envs),
                "verdict": verdict,
                "note": note,
            }
        )

    def have(*labels, env=None):
        r = study.runs if env is None else study.runs[study.runs.env == env]
        return all((r.label == lab).any() for lab in labels)

    for a in CLASSIFIERS:
        for b in ("sac", "ctd4"):
            if have(a, b):
                red = _reduction(study, "train_time_per_episode_s", a, b)
                add(
                    f"{a.upper()} needs 40-60% less training time per episode than {b.upper()}",
                    "abstract, Table 3",
                    f"{red:.1f}% less",
                    "reproduced" if red >= 40 else "not reproduced",
                    note="wall time per learning episode, evaluation excluded, same machine and loop; "
                    "reproduced when >= 40% less",
                )
            else:
                add(f"{a.upper()} needs 40-60% less training time than {b.upper()}", "abstract, Table 3", "-", nm)
        if have(a, "ctd4"):
            red = _reduction(study, "params_total", a, "ctd4")
            redc = _reduction(study, "params_critic", a, "ctd4")
            add(
                f"{a.upper()} has 75-77% fewer parameters than CTD4",
                "abstract, 4.5.3",
                f"{red:.1f}% fewer (critics alone: {redc:.1f}%)",
                "reproduced" if 75 <= red <= 77 else "not reproduced",
                note="2x256 MLPs; the paper's absolute counts (~12k vs ~51-60k) do not fit 2x256 networks",
            )
        if have(a, "sac"):
            red = _reduction(study, "critic_loss_volatility", a, "sac")
            need = 95 if a == "ce" else 98
            add(
                f"{a.upper()} has >{need}% lower loss volatility than SAC",
                "Table 3, 4.5.5",
                f"{red:.1f}% lower",
                "reproduced" if red > need else "not reproduced",
                note="critic loss: cross-entropy vs MSE are on different scales, so this ratio mixes units",
            )
    # absolute numbers of Table 3: (label, metric, low, high, claim, note)
    absolute = [
        (
            lab,
            "train_time_per_episode_s",
            lo,
            hi,
            f"{lab.upper()} takes {lo}-{hi} s per training episode",
            "absolute times depend on the machine and the episode length; compare ratios",
        )
        for lab, (lo, hi) in {"sac": (0.8, 1.2), "ctd4": (0.8, 1.2), "ce": (0.33, 0.7), "kl": (0.31, 0.7)}.items()
    ]
    absolute += [
        (
            lab,
            "params_total",
            lo,
            hi,
            f"{lab.upper()} has about {lo:,}-{hi:,} parameters",
            "online actor and critics as built with the paper's 2x256 MLPs",
        )
        for lab, (lo, hi) in {
            "ce": (11_000, 13_000),
            "kl": (11_000, 13_000),
            "sac": (12_000, 14_000),
            "ctd4": (51_000, 60_000),
        }.items()
    ]
    for lab, col, lo, hi, claim, note in absolute:
        if have(lab):
            v = _mean(study, col, lab)
            add(
                claim,
                "Table 3",
                f"{v:,.2f}" if v < 100 else f"{v:,.0f}",
                "reproduced" if lo <= v <= hi else "not reproduced",
                note=note,
            )

    pend = "Pendulum-v1"
    if have("kl", "sac", "ctd4", env=pend):
        best = min(_mean(study, "q_mae", "sac", pend), _mean(study, "q_mae", "ctd4", pend))
        kl_mae = _mean(study, "q_mae", "kl", pend)
        red = 100 * (1 - kl_mae / best)
        text = f"{red:.1f}% lower" if red >= 0 else f"{-red:.0f}% higher"
        add(
            "KL has ~10% lower Q-value MAE on Pendulum than the best baseline",
            "Table 3, 4.5.4",
            f"{text} (KL {kl_mae:.1f} vs {best:.1f})",
            "reproduced" if red >= 5 else "not reproduced",
            envs=[pend],
            note="the categorical critic starts near the middle of [V_min, V_max] (-500 on Pendulum) and its mean "
            "error decays only like TD's (gamma per effective target update); scalar critics start near 0",
        )
    else:
        add("KL has ~10% lower Q-value MAE on Pendulum", "Table 3, 4.5.4", "-", nm)
    best_claims = [
        (
            "LunarLanderContinuous-v3",
            CLASSIFIERS,
            "KL (the proposed method) has the highest final return on LunarLander",
            "Table 3, 4.5.1",
        ),
        ("BipedalWalker-v3", ("ctd4",), "CTD4 is best on BipedalWalker", "Table 3"),
    ]
    for env, winners, claim, source in best_claims:
        if (study.runs.env == env).any():
            r = study.runs[study.runs.env == env].groupby("label").eval_return_mean.mean()
            add(
                claim,
                source,
                f"best: {r.idxmax()} ({r.max():.1f})",
                "reproduced" if r.idxmax() in winners else "not reproduced",
                envs=[env],
            )
        else:
            add(claim, source, "-", nm)
    if have("ce", "kl"):
        ce = study.runs[study.runs.label == "ce"].set_index(["env", "seed"]).eval_return_mean
        kl = study.runs[study.runs.label == "kl"].set_index(["env", "seed"]).eval_return_mean
        common = ce.index.intersection(kl.index)
        diff = float((ce.loc[common] - kl.loc[common]).abs().max())
        add(
            "CE and KL behave differently (reported as two methods with different results)",
            "Table 3, 4.5",
            f"max |return(CE) - return(KL)| over paired seeds: {diff:.3g}",
            "not reproduced" if diff < 1.0 else "reproduced",
            note="their gradients are identical (tested); same seed gives the same training up to float noise",
        )
    for b in ("sac", "ctd4"):
        if have(b):
            mx = _mean(study, "critic_loss_max_abs", b)
            claim = {"sac": "SAC loss spikes up to ~7,000", "ctd4": "CTD4 loss spikes up to ~10,000"}[b]
            add(
                claim,
                "Table 3",
                f"mean over runs of max |per-episode critic loss|: {mx:.3g}",
                "reproduced" if mx >= 0.5 * (7000 if b == "sac" else 10000) else "not reproduced",
            )
    tt = tests_table(study)
    for a in CLASSIFIERS:
        for b in ("sac", "ctd4"):
            t = tt[(tt.A == a) & (tt.B == b) & (tt.test == "paired t")] if len(tt) else tt
            if t.empty:
                continue
            calls = t["significant (p<0.05)"]
            better = (t.t > 0).all()
            if calls.str.startswith("not called").any():
                verdict = nm
            else:
                verdict = "reproduced" if (calls == "yes").all() and better else "not reproduced"
            add(
                f"{a.upper()} final return significantly above {b.upper()} (paired t-test)",
                "4.5.1, 5",
                "; ".join(f"{r.env}: t={r.t:.2f}, p={r.p:.3g}, n={r.seeds}" for r in t.itertuples()),
                verdict,
            )
    return pd.DataFrame(rows)


# --- the report -------------------------------------------------------------------------------
def _versions() -> str:
    import gymnasium
    import torch

    import qbins

    return (
        f"qbins {qbins.__version__}, torch {torch.__version__}, gymnasium {gymnasium.__version__}, "
        f"numpy {np.__version__}, pandas {pd.__version__}, Python {sys.version.split()[0]}"
    )


def make_report(study_dir: str | Path, out: str | Path, markdown_copy: str | Path | None = None) -> Path:
    """Write the report of ``study_dir`` to ``out``; returns the path of report.md.

    ``markdown_copy``: also write the Markdown there, with figure links relative to it
    (how ``docs/reproduction.md`` is made).
    """
    study = load_study(study_dir)
    out = Path(out)
    figdir, tabdir = out / "figures", out / "tables"
    tabdir.mkdir(parents=True, exist_ok=True)
    palette = colours(list(dict.fromkeys(study.runs.label)))
    tables = {
        "table2_hyperparameters": table2(study),
        "table3_comparison": table3(study),
        "final_return": final_returns(study),
        "statistical_tests": tests_table(study),
        "claims": claims(study),
        "seed_accounting": seed_accounting(study),
    }
    for name, df in tables.items():
        io.write_csv(tabdir / f"{name}.csv", df)

    blocks = [
        Block("h1", "qbins reproduction report: Kim 2025, classification critics"),
        Block(
            "p",
            f"Study: {study.path}. {len(study.runs)} finished runs, {len(study.failed)} failed. "
            f"Scale: {_scale(study)}. Every number below is computed from the study's files.",
        ),
    ]
    blocks += [
        Block("h2", "Claims of the paper and our verdicts"),
        Block(
            "p",
            "Verdicts hold at the scale stated; 'not measurable at this scale' means the study lacks the "
            "tasks, agents or seeds (>= 5 for any significance call) the claim needs.",
        ),
        Block("table", tables["claims"]),
    ]
    blocks += [
        Block("h2", "Final return per task (deterministic policy, test episodes)"),
        Block("table", tables["final_return"], "mean, sd, IQM and 95% percentile-bootstrap CI over seeds"),
        Block("h2", "Table 3: comparison"),
        Block("table", tables["table3_comparison"], "means over seeds"),
        Block("h2", "Statistical tests of final return"),
        Block(
            "table",
            tables["statistical_tests"],
            "paired t-test (seed k with seed k; effect size d_z) and Welch's t-test (Cohen's d)",
        ),
    ]
    for env in dict.fromkeys(study.runs.env):
        blocks.append(Block("h2", f"Figures: {env}"))
        figs = task_figures(env, study.metrics, study.runs, figdir, palette)
        for kind, paths in figs.items():
            blocks.append(Block("figure", paths[0], f"{env}: {kind.replace('_', ' ')}"))
    blocks += [
        Block("h2", "Table 2: hyperparameters used (read from the runs' configs)"),
        Block("table", tables["table2_hyperparameters"]),
    ]
    blocks += [
        Block("h2", "Seeds per task and agent: finished, failed, diverged"),
        Block(
            "table",
            tables["seed_accounting"],
            "every run the study asked for; no statistic above drops a seed silently: failed and diverged "
            "seeds have no final return and are counted here",
        ),
    ]
    if len(study.failed):
        cols = [c for c in ("run", "failure", "error") if c in study.failed.columns]
        blocks += [Block("h2", "Failed runs"), Block("table", study.failed[cols])]
    cmd = "qbins report " + str(study.path)
    blocks += [
        Block("h2", "How this was run"),
        Block(
            "p",
            f"Versions: {_versions()}. Machine: {platform.platform()}, {platform.processor() or 'cpu'}, "
            f"{os.cpu_count()} cores. Report command: {cmd} --out {out}.",
        ),
        Block("p", "Study runs: see study.json in the study directory (one entry per run, with overrides)."),
    ]

    md = to_markdown(blocks, out)
    (out / "report.md").write_text(md)
    if markdown_copy is not None:
        copy = Path(markdown_copy)
        copy.parent.mkdir(parents=True, exist_ok=True)
        rel = to_markdown(blocks, out).replace("](figures/", f"]({os.path.relpath(figdir, copy.parent)}/")
        copy.write_text(rel)
    (out / "report.html").write_text(to_html(blocks, "qbins reproduction report"))
    return out / "report.md"
