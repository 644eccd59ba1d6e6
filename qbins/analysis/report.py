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
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qbins import io
from qbins.agents import AGENTS
from qbins.analysis import claims as claims_mod
from qbins.analysis import stats
from qbins.analysis.figures import colours, task_figures
from qbins.analysis.load import Study, load_study
from qbins.evaluation import cpu_model, volatility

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


def _cell(v: Any) -> str:
    """A Markdown table cell: a '|' in the text (e.g. "max |loss|") would end the cell, so it is escaped."""
    return _fmt(v).replace("|", "\\|").replace("\n", " ")


def to_markdown(blocks: list[Block], base: Path) -> str:
    lines = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            lines += ["#" * int(b.kind[1]) + " " + b.content, ""]
        elif b.kind == "p":
            lines += [b.content, ""]
        elif b.kind == "table":
            df: pd.DataFrame = b.content
            lines.append("| " + " | ".join(_cell(c) for c in df.columns) + " |")
            lines.append("|" + "---|" * len(df.columns))
            lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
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
                for col, v in zip(df.columns, row, strict=True):
                    cls = " class='num'" if isinstance(v, int | float | np.number) else ""
                    if col == "verdict" and v in ("reproduced", "not reproduced"):
                        cls = f" class='{v.replace(' ', '-')}'"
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
def add_derived(study: Study) -> Study:
    """Per-run measures the report judges claims on: seconds per training step (after the warm-up,
    evaluation and compilation excluded; a population's S seeds share its wall clock, so a seed's
    step costs 1/S of the population's, and so does its episode) and the volatility of the per-episode
    mean Q estimate."""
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
    return study


def claims(study: Study, also: tuple[Study, ...] = ()) -> pd.DataFrame:
    """Every quantitative claim of the paper (``qbins.analysis.claims.CLAIMS``) with our verdict; a
    claim ``study`` cannot measure is judged on the first study of ``also`` that can."""
    return claims_mod.evaluate(add_derived(study), scale=_scale, others=tuple(add_derived(s) for s in also))


def time_per_step(study: Study) -> pd.DataFrame:
    """Milliseconds per training step and per learning episode, per task, agent and the CPU the runs
    were timed on, with each agent's ratio to SAC's runs on the same task and CPU."""
    r = study.runs.assign(cpu=claims_mod._machine(study.runs))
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
    r = study.runs
    cols = {
        "critic_loss_volatility": "critic loss volatility",
        "critic_loss_max_abs": "max |critic loss|",
        "actor_loss_volatility": "actor loss volatility",
        "train_time_per_episode_s": "s per episode",
        "train_steps_per_s": "steps/s",
        "params_total": "parameters",
        "q_mae": "Q MAE",
        "q_bias": "Q bias",
        "q_edge_mass": "edge-atom mass",
        "q_volatility": "mean-Q volatility",
        "s_per_step": "s per step",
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
def _steps_text(steps) -> str:
    steps = sorted({int(x) for x in steps})
    if len(steps) <= 3:
        return "/".join(f"{s:,}" for s in steps)
    return f"{steps[0]:,}-{steps[-1]:,}"


def _scale(study: Study, envs=None) -> str:
    r = study.runs if envs is None else study.runs[study.runs.env.isin(envs)]
    if r.empty:
        return "-"
    per = r.groupby(["env", "label"]).seed.nunique()  # seeds per (task, agent)
    seeds = (f"{per.min()}" if per.min() == per.max() else f"{per.min()}-{per.max()}") + " seeds"
    if per.min() != per.max():  # name the agents with fewer seeds than the most
        few = per[per < per.max()].groupby(level="label").agg(["min", "max"])
        seeds += " (" + ", ".join(f"{k} {a}" + (f"-{b}" if b != a else "") for k, (a, b) in few.iterrows()) + ")"
    c = study.configs if envs is None else study.configs[study.configs.env.isin(envs)]
    eps = sorted({int(e) for e in c.get("episodes", pd.Series(dtype=float)).fillna(0)} - {0})
    if eps:
        budget = f"{'/'.join(map(str, eps))} episodes ({_steps_text(r.total_steps)} steps)"
    else:
        budget = f"{_steps_text(r.total_steps)} steps"
    return f"{r.env.nunique()} task(s), {seeds}, {budget}"


# --- the report -------------------------------------------------------------------------------
def _versions() -> str:
    import gymnasium
    import torch

    import qbins

    return (
        f"qbins {qbins.__version__}, torch {torch.__version__}, gymnasium {gymnasium.__version__}, "
        f"numpy {np.__version__}, pandas {pd.__version__}, Python {sys.version.split()[0]}"
    )


def _budget_text(study: Study) -> str:
    """How long the runs trained: the paper's N-episode reading or RL Zoo's step budgets."""
    c = study.configs
    eps = sorted(set(c.get("episodes", pd.Series([0])).fillna(0).astype(int)))
    base = (
        "Budget. Algorithm 1 of the paper loops over N training episodes and its figures run 0-100 on the "
        "x-axis: qbins reads N = 100 training episodes per task (the `paper` preset), with RL Zoo's step budgets "
        "(20k / 50k / 500k / 500k steps) as the other reading (the `zoo` preset). "
    )
    if eps and eps != [0]:
        steps = "; ".join(f"{env} {_steps_text(g.total_steps)}" for env, g in study.runs.groupby("env", sort=False))
        return base + f"These runs: {', '.join(map(str, eps))} training episodes each (env steps taken: {steps})."
    return base + f"These runs: step budgets of {'/'.join(f'{int(x):,}' for x in sorted(set(c.steps)))} steps."


def _settings_text(study: Study) -> str:
    """The speed settings the runs trained with, counted over runs (from summaries, else configs)."""
    r, c = study.runs, study.configs  # one row per finished run each, in the same order (load_study)
    parts = []
    for what, col, cfg_col in (
        ("compiled update", "compiled", "compile"),
        ("torch threads per process", "torch_threads", "threads"),
        ("population size", "population_size", None),
        ("precision", "precision_used", "precision"),
        ("device", None, "device"),
    ):
        vals = r[col] if col in r else pd.Series([np.nan] * len(r), index=r.index)
        if cfg_col is not None and cfg_col in c:
            vals = vals.where(vals.notna(), pd.Series(c[cfg_col].to_numpy(), index=r.index))
        vals = vals.map(lambda v: f"{v:g}" if isinstance(v, float) and np.isfinite(v) else v)
        counts = vals.astype(object).where(vals.notna(), "not recorded").astype(str).value_counts()
        parts.append(f"{what}: " + ", ".join(f"{k} ({n} runs)" for k, n in counts.items()))
    return "Speed settings (from the runs' summaries and configs): " + "; ".join(parts) + "."


def _machines_text(study: Study, extra: tuple[Study, ...] = ()) -> str:
    """The CPUs the runs were timed on, counted, and how times are compared."""

    def counts(st: Study) -> str:
        c = claims_mod._machine(st.runs).value_counts()
        return ", ".join(f"{k} ({n} runs)" for k, n in c.items())

    text = f"CPUs the runs trained on (from their summaries): {counts(study)}"
    text += "".join(f"; in {s.path}: {counts(s)}" for s in extra)
    return text + (
        ". A time is compared only between runs timed on one CPU: per task, the CPU most of the two agents' "
        "runs share; runs timed on another are left out of that comparison (the claims' notes say so)."
    )


def group_ce_kl(table: pd.DataFrame) -> pd.DataFrame:
    """The claims table with each KL claim that reads as a CE claim with the same measurement and
    verdict folded into it ("CE/KL needs ..."): the two have identical gradients and KL is judged on
    ce's runs, so the pair is one finding. The note that says so is stated once, not per row."""
    t = table.copy()
    t["note"] = t.note.map(lambda n: "; ".join(x for x in str(n).split("; ") if x and x != claims_mod.KL_NOTE))
    by_text = {row.claim: i for i, row in t.iterrows()}
    drop = []
    for i, row in t.iterrows():
        twin = re.sub(r"\bKL\b", "CE", row.claim)
        j = by_text.get(twin)
        if twin == row.claim or j is None:
            continue
        ce = t.loc[j]
        if (ce.measured, ce.verdict) == (row.measured, row.verdict):
            t.loc[j, "claim"] = re.sub(r"^CE\b", "CE/KL", ce.claim)
            drop.append(i)
    return t.drop(index=drop).reset_index(drop=True)


SUMMARY_COLUMNS = ["claim", "verdict", "measured"]


def _tables(study: Study, extra: tuple[Study, ...]) -> dict[str, pd.DataFrame]:
    return {
        "table2_hyperparameters": table2(study),
        "table3_comparison": table3(study),
        "final_return": final_returns(study),
        "statistical_tests": tests_table(study),
        "claims": claims(study, extra),
        "seed_accounting": seed_accounting(study),
        "time_per_step": time_per_step(study),
        "solved": solved_table(study),
    }


def _summary_blocks(study: Study, tables: dict[str, pd.DataFrame], title: str) -> list[Block]:
    """One screen first: what the study is, and per claim (CE and KL as one) its verdict and number."""
    grouped = group_ce_kl(tables["claims"])
    counts = grouped.verdict.value_counts()
    tally = ", ".join(f"{n} {v}" for v, n in counts.items())
    return [
        Block("h1", title),
        Block(
            "p",
            f"Study: {study.path}. {len(study.runs)} finished runs, {len(study.failed)} failed. "
            f"Scale: {_scale(study)}. Every number below is computed from the study's files.",
        ),
        Block("h2", "Summary: the paper's claims and our verdicts"),
        Block(
            "p",
            f"{len(grouped)} claims: {tally}. CE and KL have identical gradients (tested), so KL's claims are "
            "judged on ce's runs and a CE/KL row is one finding. Verdicts hold at the scale stated; 'not "
            "measurable at this scale' means the study lacks the tasks, agents, seeds or learning the claim "
            f"needs. {claims_mod.RANGE_RULE[0].upper()}{claims_mod.RANGE_RULE[1:]}. The full table with what "
            "each claim measures and why follows the figures.",
        ),
        Block("table", grouped[SUMMARY_COLUMNS]),
    ]


def _result_blocks(tables: dict[str, pd.DataFrame]) -> list[Block]:
    return [
        Block("h2", "Final return per task (deterministic policy, test episodes)"),
        Block("table", tables["final_return"], "mean, sd, IQM and 95% percentile-bootstrap CI over seeds"),
        Block("h2", "Training time per step and per episode"),
        Block(
            "table",
            tables["time_per_step"],
            "ms per training step after the warm-up (evaluation and compilation excluded) and s per learning "
            "episode, means over the seeds timed on each CPU, with the ratio to SAC's runs on the same task and "
            "CPU; shown as context: the time claims are judged on a timing study (like conditions, an idle "
            "machine) and per step, since episode length depends on the policy on every task but Pendulum",
        ),
        Block("h2", "Table 3: comparison"),
        Block("table", tables["table3_comparison"], "means over seeds"),
        Block("h2", "Statistical tests of final return"),
        Block(
            "table",
            tables["statistical_tests"],
            "paired t-test (seed k with seed k; effect size d_z) and Welch's t-test (Cohen's d)",
        ),
    ]


def _figure_blocks(study: Study, figdir: Path) -> list[Block]:
    palette = colours(list(dict.fromkeys(study.runs.label)))
    blocks = []
    for env in dict.fromkeys(study.runs.env):
        blocks.append(Block("h2", f"Figures: {env}"))
        for kind, paths in task_figures(env, study.metrics, study.runs, figdir, palette).items():
            blocks.append(Block("figure", paths[0], f"{env}: {kind.replace('_', ' ')}"))
    return blocks


def _detail_blocks(study: Study, tables: dict[str, pd.DataFrame]) -> list[Block]:
    blocks = [
        Block("h2", "Claims in full: what each measures, the scale it was judged at, and why"),
        Block("table", group_ce_kl(tables["claims"])),
        Block("h2", "Table 2: hyperparameters used (read from the runs' configs)"),
        Block("table", tables["table2_hyperparameters"]),
    ]
    if len(tables["solved"]):
        blocks += [
            Block("h2", "Which agents solve the tasks"),
            Block(
                "table",
                tables["solved"],
                "Gymnasium's thresholds (MountainCarContinuous 90, LunarLander 200, BipedalWalker 300); on "
                "MountainCar a return near 0 means the car never reached the flag (it learned to save action cost)",
            ),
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
    return blocks


def _provenance_blocks(study: Study, extra: tuple[Study, ...], out: Path) -> list[Block]:
    cmd = "qbins report " + str(study.path) + "".join(f" --also {s.path}" for s in extra)
    return [
        Block("h2", "How this was run"),
        Block(
            "p",
            f"Versions: {_versions()}. Report made on: {platform.platform()}, {cpu_model()}, "
            f"{os.cpu_count()} cores. Report command: {cmd} --out {out}.",
        ),
        Block("p", _budget_text(study)),
        Block("p", _settings_text(study)),
        Block("p", _machines_text(study, extra)),
        Block("p", "Study runs: see study.json in the study directory (one entry per run, with overrides)."),
    ]


def _write(blocks: list[Block], out: Path, figdir: Path, title: str, markdown_copy) -> Path:
    md = to_markdown(blocks, out)
    (out / "report.md").write_text(md)
    if markdown_copy is not None:
        copy = Path(markdown_copy)
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_text(md.replace("](figures/", f"]({os.path.relpath(figdir, copy.parent)}/"))
    (out / "report.html").write_text(to_html(blocks, title))
    return out / "report.md"


def make_report(
    study_dir: str | Path,
    out: str | Path,
    markdown_copy: str | Path | None = None,
    title: str = "qbins reproduction report: Kim 2025, classification critics",
    also: tuple[str | Path, ...] = (),
) -> Path:
    """Write the report of ``study_dir`` to ``out``; returns the path of report.md.

    ``markdown_copy``: also write the Markdown there, with figure links relative to it
    (how ``docs/reproduction.md`` is made). ``also``: further study directories; a claim that
    ``study_dir`` cannot measure is judged on the first of them that can (the time claims on a timing
    study, ``qbins study --study timing``); their runs appear nowhere else. Layout: a one-screen summary
    of the verdicts, the results, the figures, then the claims in full and the provenance.
    """
    study = add_derived(load_study(study_dir))
    extra = tuple(add_derived(load_study(p)) for p in also)
    out = Path(out)
    figdir, tabdir = out / "figures", out / "tables"
    tabdir.mkdir(parents=True, exist_ok=True)
    tables = _tables(study, extra)
    for name, df in tables.items():
        io.write_csv(tabdir / f"{name}.csv", df)
    blocks = _summary_blocks(study, tables, title) + _result_blocks(tables) + _figure_blocks(study, figdir)
    blocks += _detail_blocks(study, tables) + _provenance_blocks(study, extra, out)
    return _write(blocks, out, figdir, title, markdown_copy)
