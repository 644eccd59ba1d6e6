"""Command line: ``qbins train | evaluate`` (more subcommands join as they are built)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

from qbins.config import count_arg, steps_arg
from qbins.errors import QbinsError


def _train(args: argparse.Namespace) -> int:
    from qbins import api
    from qbins.agents import build_agent
    from qbins.config import parse_sets
    from qbins.envs import dims, make_env

    if args.resume is not None:
        _refuse_with_resume(args)
        run = api.resume(args.resume, progress=True, steps=args.steps)
        print(summary_lines(run.summary, args.resume))
        return 0
    overrides = parse_sets(args.set)
    if args.config is not None:
        from qbins.config import load_config

        base = load_config(args.config).to_dict()
        from qbins.envs import announce_import

        announce_import(base["env"], args.config)
        args.agent, args.env = args.agent or base.pop("agent"), args.env or base.pop("env")
        base.pop("agent", None), base.pop("env", None)
        overrides = {**base, **overrides}
    args.agent, args.env = args.agent or "ce", args.env or "Pendulum-v1"
    for key in ("seed", "steps"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    if args.compile is not None:
        overrides["compile"] = args.compile
    if args.device is not None:
        overrides["device"] = args.device
    if args.no_eval:
        overrides.update(eval_every=0, test_episodes=0)
    if not args.dry_run and overrides.get("steps", 1) <= 0:
        raise QbinsError(f"--steps {overrides['steps']} is invalid: must be a positive integer")
    cfg = api.make_config(args.agent, args.env, **overrides)
    env = make_env(cfg.env)  # validates the env id and action space before anything is written
    obs_dim, act_dim = dims(env)
    env.close()
    if args.dry_run:
        agent = build_agent(cfg, obs_dim, act_dim)
        print(agent.actor)
        print(agent.critic)
        print(
            json.dumps(
                {
                    "agent": cfg.agent,
                    "env": cfg.env,
                    "params_actor": agent.params_actor(),
                    "params_critic": agent.params_critic(),
                    "params_total": agent.params_actor() + agent.params_critic(),
                },
                indent=2,
            )
        )
        return 0
    if args.out is None:
        raise QbinsError("--out is required: the run directory to write")
    run = api.train(cfg, out=args.out, progress=True, overwrite=args.force)
    print(summary_lines(run.summary, args.out))
    return 0


def _refuse_with_resume(args: argparse.Namespace) -> None:
    """``--resume`` continues a run with its own settings: every other flag but ``--steps`` would be
    ignored, so it is refused, each one named."""
    given = [f"--set {kv}" for kv in args.set or ()]
    given += [f"--{k} {getattr(args, k)}" for k in ("agent", "env", "seed", "out", "config", "device")
              if getattr(args, k) is not None]  # fmt: skip
    if args.compile is not None:
        given.append("--compile" if args.compile else "--no-compile")
    given += [f"--{flag}" for flag in ("no-eval", "dry-run", "force") if getattr(args, flag.replace("-", "_"))]
    if given:
        raise QbinsError(
            f"--resume {args.resume!r} continues the run with its own settings (its config.json): refusing "
            f"{', '.join(given)}; only --steps may change on a resume (train a new run to change the others)"
        )


def summary_lines(s: dict, out) -> str:
    """The few lines ``qbins train`` ends with: where the run is and what it measured (the rest is in
    its summary.json)."""

    def num(key: str, fmt: str) -> str:
        v = s.get(key)
        return format(v, fmt) if isinstance(v, int | float) and v == v else "n/a"

    lines = [
        f"run: {out} ({s.get('agent')} on {s.get('env')}, seed {s.get('seed')})",
        f"trained: {s.get('total_steps', 0):,} steps, {s.get('episodes', 0):,} episodes in "
        f"{num('wall_time_s', '.1f')} s ({num('learn_steps_per_s', '.1f')} learning steps/s)",
        f"test return: {num('eval_return_mean', '.1f')} +- {num('eval_return_std', '.1f')} over "
        f"{s.get('eval_episodes', 0)} episodes; Q MAE {num('q_mae', '.3g')}",
        f"summary: {Path(out) / 'summary.json'}",
    ]
    return "\n".join(lines)


def _evaluate(args: argparse.Namespace) -> int:
    from qbins import api, io

    if args.episodes <= 0:
        raise QbinsError(f"--episodes {args.episodes} is invalid: must be a positive integer")
    if args.threads <= 0:
        raise QbinsError(f"--threads {args.threads} is invalid: must be a positive integer")
    import torch

    torch.set_num_threads(args.threads)
    run = api.load(args.run_dir, env=args.env, step=args.step)
    if not run.finished:
        at, target = run.summary["total_steps"], run.summary.get("target_steps", run.config.steps)
        print(
            f"qbins: {args.run_dir} is unfinished: evaluating its policy at step {at:,} of {target:,} "
            "(its resume.pt; qbins train --resume RUN_DIR continues it)",
            file=sys.stderr,
        )
    returns = run.evaluate(args.episodes, seed=args.seed)
    result = {
        "run_dir": str(run.path),
        "agent": run.config.agent,
        "env": run.config.env,
        **({} if run.finished else {"unfinished": True, "step": run.summary["total_steps"]}),
        **({"snapshot_step": args.step} if args.step is not None else {}),
        "episodes": int(returns.size),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "returns": [float(r) for r in returns],
    }
    name = "evaluation.json" if args.step is None else f"evaluation_step_{args.step}.json"
    io.write_json(Path(args.run_dir) / name, result)
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}, indent=2))
    return 0


def _compare(args: argparse.Namespace) -> int:
    from qbins.analysis.published import mujoco_report

    for d in (args.study_dir, *args.also):
        if not Path(d).is_dir():
            raise QbinsError(f"study directory {d!r} does not exist")
    text = mujoco_report(args.study_dir, args.step, figure=args.figure, markdown=args.markdown, also=args.also)
    if args.markdown:
        from qbins import io

        io.write_text(args.markdown, text)
    print(text)
    return 0


def _verdict(args: argparse.Namespace) -> int:
    from qbins.analysis.verdict import verdict, verdict_markdown

    if not Path(args.study_dir).is_dir():
        raise QbinsError(f"study directory {args.study_dir!r} does not exist")
    result = verdict(args.study_dir)
    if args.json:
        print(json.dumps(result, indent=1, allow_nan=True))
    else:
        print(verdict_markdown(result, args.comparison), end="")
    return 0


def _docs(args: argparse.Namespace) -> int:
    from qbins.analysis.docblocks import default_pages, update

    pages = [Path(p) for p in args.pages] or default_pages(Path.cwd())
    missing = [str(p) for p in pages if not p.is_file()]
    if missing:
        raise QbinsError(f"no such page {missing[0]!r}: give Markdown files (default: README.md and docs/**/*.md here)")
    if not pages:
        raise QbinsError("no page here holds a '<!-- qbins:verdict DIR -->' block: run from the repository root")
    differ = update(pages, write=args.write)
    if args.write:
        print(f"qbins docs: {len(differ)} blocks rewritten in {len(pages)} pages")
        return 0
    if differ:
        print(f"qbins docs: {differ[0]} differs from what `qbins verdict` prints now (`qbins docs --write` rewrites it)"
              + (f"; {len(differ) - 1} more" if len(differ) > 1 else ""), file=sys.stderr)  # fmt: skip
        return 1
    print(f"qbins docs: every block of {len(pages)} pages is what the engine prints")
    return 0


def _plan_check(specs, out: str, outside: bool) -> None:
    """A study directory with a plan refuses runs on seeds none of its roles declares for that task."""
    from qbins.analysis.plan import PLAN_FILE, load_plan
    from qbins.envs import task_name

    if outside or not (Path(out) / PLAN_FILE).is_file():
        return
    plan = load_plan(Path(out) / PLAN_FILE)
    for s in specs:
        task = task_name(s.env)
        if s.seed not in plan.declared(task):
            declared = sorted(plan.declared(task))
            raise QbinsError(
                f"run {s.name} uses seed {s.seed}, which no role of {Path(out) / PLAN_FILE} declares on {task} "
                f"(declared: {declared or 'none'}): add it to the plan first, or pass --outside-plan"
            )


def _study(args: argparse.Namespace) -> int:
    from qbins.config import parse_sets
    from qbins.study import expand, parse_seeds, run_study

    specs = expand(
        study=args.study,
        preset=args.preset,
        envs=args.envs,
        agents=args.agents,
        seeds=parse_seeds(args.seeds) if args.seeds else None,
        steps=args.steps,
        sets=parse_sets(args.set),
        labels=getattr(args, "labels", None),
    )
    out = args.out or f"runs/study-{args.preset or 'custom'}" + ("" if args.study == "main" else f"-{args.study}")
    _plan_check(specs, out, getattr(args, "outside_plan", False))
    if args.dry_run:
        for s in specs:
            print(s.name)
        print(f"{len(specs)} runs -> {out}")
        return 0
    t0 = time.perf_counter()
    result = run_study(
        specs,
        out,
        executor=args.executor,
        workers=args.workers,
        address=args.address,
        rerun_changed=getattr(args, "rerun_changed", False),
        population=getattr(args, "population", 1),
        study=args.study,
        keep_resume=getattr(args, "keep_resume", False),
    )
    print(
        f"study: {len(specs)} runs in {out} ({time.perf_counter() - t0:.0f}s this invocation); index: {out}/results.csv"
    )
    if result.failed:
        print(
            f"qbins: {len(result.failed)} runs failed (rerun to retry them): {', '.join(result.failed)}",
            file=sys.stderr,
        )
        return 1
    return 0


def _report(args: argparse.Namespace) -> int:
    from qbins.analysis.report import make_report

    also = tuple(getattr(args, "also", None) or ())
    for d in (args.study_dir, *also):
        if not Path(d).is_dir():
            raise QbinsError(f"study directory {d!r} does not exist")
    out = args.out or str(Path(args.study_dir) / "report")
    kw = {"title": args.title} if getattr(args, "title", None) else {}
    md = make_report(args.study_dir, out, markdown_copy=getattr(args, "markdown", None), also=also, **kw)
    print(f"report: {md} and {Path(out) / 'report.html'}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    study_out = args.out or f"runs/reproduce-{args.preset}"
    args_study = argparse.Namespace(
        study="main",
        preset=args.preset,
        envs=None,
        agents=None,
        seeds=None,
        steps=None,
        set=args.set,
        out=study_out,
        executor=args.executor,
        workers=args.workers,
        address=None,
        dry_run=False,
        rerun_changed=False,
        population=args.population,
    )
    rc = _study(args_study)
    report_out = args.report_out or str(Path(study_out) / "report")
    _report(argparse.Namespace(study_dir=study_out, out=report_out, markdown=args.markdown))
    return rc


def _bench(args: argparse.Namespace) -> int:
    from qbins.bench import DEFAULT_VARIANTS, run_bench, to_markdown

    for name in ("steps", "repeats", "warmup"):
        if getattr(args, name) <= 0:
            raise QbinsError(f"--{name} {getattr(args, name)} is invalid: must be a positive integer")
    table = run_bench(
        args.agents or DEFAULT_VARIANTS,
        steps=args.steps,
        warmup=args.warmup,
        repeats=args.repeats,
        threads=args.threads,
        out=args.out,
        peers=not args.no_peers,
        envs=args.envs,
    )
    md = to_markdown(table, "qbins bench " + " ".join(sys.argv[2:]))
    print(md)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(md)
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors as one line (``qbins <command>: error: ...``) and exit 2: the usage
    block argparse prints first is left to ``--help``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from qbins import __version__

    p = _Parser(prog="qbins", description="Classification critics for continuous-control RL.")
    from qbins.evaluation import package_versions

    stack = ", ".join(f"{k} {v or '-'}" for k, v in package_versions().items())
    p.add_argument("--version", action="version", version=f"qbins {__version__} ({stack})")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_train, _add_evaluate, _add_export, _add_study, _add_analysis, _add_bench):
        add(sub)
    return p


def _add_train(sub) -> None:
    from qbins.agents import AGENTS
    from qbins.config import field_help

    keys = "\n".join(f"  {k:18s} {h}" for k, h in field_help().items())
    t = sub.add_parser(
        "train",
        help="train one agent on one task",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"--set keys:\n{keys}",
    )
    t.add_argument(
        "--agent",
        default=None,
        help=f"one of: {', '.join(AGENTS)} (default ce, the paper's; README's 'What to pick' says which to use where)",
    )
    t.add_argument("--env", default=None, help="Gymnasium id with a Box action space (default Pendulum-v1)")
    t.add_argument("--seed", type=int, default=None, help="random seed (default 1)")
    t.add_argument("--steps", type=steps_arg, default=None, help="env steps (default: the task preset's budget)")
    t.add_argument("--out", default=None, help="run directory to write (required unless --dry-run or --resume)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field (repeatable)")
    t.add_argument("--no-eval", action="store_true", help="skip periodic and final evaluation (for timing)")
    c = t.add_mutually_exclusive_group()
    c.add_argument(
        "--compile",
        dest="compile",
        action="store_const",
        const=True,
        default=None,
        help="always compile the update (default: auto, compiled for runs of >= 10,000 updates)",
    )
    c.add_argument("--no-compile", dest="compile", action="store_const", const=False, help="never compile")
    t.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda (default cpu)")
    t.add_argument("--dry-run", action="store_true", help="print the networks and parameter counts, do not train")
    t.add_argument("--force", action="store_true", help="overwrite a run already in --out")
    t.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue a killed run from its last checkpoint; with --steps N, extend a run (finished or not) to N "
        "steps in all",
    )
    t.add_argument("--config", default=None, help="start from a config.json (then --agent, --env, --set override it)")
    t.set_defaults(func=_train)


def _export(args: argparse.Namespace) -> int:
    from qbins import api

    run = api.load(args.run_dir, env=args.env)
    if not run.finished:
        print(f"qbins: {args.run_dir} is unfinished: exporting its policy at step {run.summary['total_steps']:,}",
              file=sys.stderr)  # fmt: skip
    path = run.export(args.out)
    print(
        f"policy: {path} (obs (B, {run.agent.obs_dim}) float32 -> actions (B, {run.agent.act_dim}) in the env's bounds)"
    )
    return 0


def _add_export(sub) -> None:
    e = sub.add_parser("export", help="write a run's policy as a standalone torch.export program (.pt2) or ONNX file")
    e.add_argument("run_dir")
    e.add_argument(
        "--out", required=True, help="file to write: a name ending in .pt2 (torch.export.load) or .onnx (onnxruntime)"
    )
    e.add_argument("--env", default=None, help="the task, for a run trained on an env factory or instance")
    e.set_defaults(func=_export)


def _add_evaluate(sub) -> None:
    e = sub.add_parser("evaluate", help="run deterministic test episodes of a trained run")
    e.add_argument("run_dir")
    e.add_argument("--episodes", type=count_arg("episodes"), default=100, help="test episodes (default: %(default)s)")
    e.add_argument(
        "--seed", type=int, default=None, help="seed of the first test episode (default: the run's own test seeds)"
    )
    e.add_argument(
        "--threads", type=int, default=1, help="torch threads (default: %(default)s; one is fastest for one policy)"
    )
    e.add_argument(
        "--step", type=steps_arg, default=None,
        help="evaluate the policy as it was at this periodic evaluation (a run trained with keep_snapshots=true); "
        "writes evaluation_step_N.json",
    )  # fmt: skip
    e.add_argument(
        "--env",
        default=None,
        help="the task to evaluate on (an id or module:EnvId): needed for a run trained on an env factory or instance",
    )
    e.set_defaults(func=_evaluate)


def _add_study(sub) -> None:
    from qbins.agents import AGENTS
    from qbins.study import PRESETS, STUDIES

    st = sub.add_parser("study", help="run a grid of (task, agent, seed) runs, resumable")
    st.add_argument("--preset", choices=list(PRESETS), default=None, help="scale of the grid")
    st.add_argument(
        "--study",
        choices=list(STUDIES),
        default="main",
        help="main (agents as given), ablation (ce / sac+lower bound / ce+lower bound), batch_size, "
        "critic (each critic option alone), losses (ce agents also with the Wasserstein and Hellinger losses), "
        "timing (the paper's methods on its tasks, a fixed 3,000 learning steps each, one worker: the study "
        "that judges the report's time claims)",
    )
    st.add_argument("--envs", nargs="+", default=None, help="task ids (replace the preset's)")
    st.add_argument("--agents", nargs="+", default=None, help=f"agents (replace the preset's): {', '.join(AGENTS)}")
    st.add_argument(
        "--labels",
        nargs="+",
        default=None,
        help="only these of the study's run labels (e.g. --study recipe --labels sac_ce sac_matched); default all",
    )
    st.add_argument("--seeds", default=None, help="e.g. 1-30 or 1,2,5-7")
    st.add_argument("--steps", type=steps_arg, default=None, help="steps per run (default: preset / task budget)")
    st.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field in every run")
    st.add_argument("--out", default=None, help="study directory (default runs/study-PRESET)")
    st.add_argument("--executor", choices=["local", "ray"], default="local")
    st.add_argument("--workers", type=int, default=None, help="local processes (default: number of cores)")
    st.add_argument(
        "--population",
        type=int,
        default=1,
        metavar="S",
        help="train up to S seeds of one (task, agent) in one process, their updates batched (default 1)",
    )
    st.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    st.add_argument("--dry-run", action="store_true", help="list the runs, do not train")
    st.add_argument(
        "--outside-plan", action="store_true",
        help="run seeds that the study's plan (OUT/plan.toml) declares for no role "
        "(`qbins verdict` shows them apart, never pooled)",
    )  # fmt: skip
    st.add_argument(
        "--rerun-changed",
        action="store_true",
        help="redo finished runs whose config.json differs from the grid's (default: refuse)",
    )
    st.add_argument(
        "--keep-resume",
        action="store_true",
        help="keep each finished run's resume.pt (its replay buffer), so that runs can be extended "
        "(qbins train --resume RUN --steps N); default: deleted when the run finishes, and from the "
        "finished runs already in --out",
    )
    st.set_defaults(func=_study)


def _add_analysis(sub) -> None:
    from qbins.study import PRESETS

    rp = sub.add_parser("report", help="figures, tables, statistics and claim verdicts from a study directory")
    rp.add_argument("study_dir")
    rp.add_argument("--out", default=None, help="report directory (default STUDY_DIR/report)")
    rp.add_argument("--markdown", default=None, help="also write the Markdown here (e.g. docs/reproduction.md)")
    rp.add_argument("--title", default=None, help="the report's title")
    rp.add_argument(
        "--also",
        action="append",
        metavar="DIR",
        default=None,
        help="another study directory: a claim STUDY_DIR cannot measure is judged on the first --also study "
        "that can (repeatable; e.g. a loss-cost study timed on one machine)",
    )
    rp.set_defaults(func=_report)

    rr = sub.add_parser("reproduce", help="run a study preset, then its report")
    rr.add_argument("--preset", choices=list(PRESETS), default="quick")
    rr.add_argument("--out", default=None, help="study directory (default runs/reproduce-PRESET)")
    rr.add_argument("--report-out", default=None, help="report directory (default STUDY/report)")
    rr.add_argument("--markdown", default=None, help="also write the Markdown here (e.g. docs/reproduction.md)")
    rr.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field in every run")
    rr.add_argument("--executor", choices=["local", "ray"], default="local")
    rr.add_argument("--workers", type=int, default=None)
    rr.add_argument("--population", type=int, default=1, metavar="S", help="seeds per process (see study)")
    rr.set_defaults(func=_reproduce)

    cp = sub.add_parser(
        "compare", help="a MuJoCo study beside the published SAC, TD3 and SimbaV2 curves (tables, rliable aggregates)"
    )
    cp.add_argument("study_dir")
    cp.add_argument("--step", type=int, default=100_000, help="the budget compared (default: %(default)s)")
    cp.add_argument("--markdown", default=None, help="also write the tables to this Markdown file")
    cp.add_argument(
        "--figure", default=None, help="write the rliable performance profiles to this PNG (linked from --markdown)"
    )
    cp.add_argument(
        "--also",
        nargs="+",
        default=[],
        metavar="STUDY_DIR",
        help="studies whose runs join the comparison under their own labels (e.g. the committed sac beside new agents)",
    )
    cp.set_defaults(func=_compare)

    v = sub.add_parser(
        "verdict", help="read a study by its plan (DIR/plan.toml): each comparison's seeds, statistics, word"
    )
    v.add_argument("study_dir")
    v.add_argument("--json", action="store_true", help="print the verdict as JSON")
    v.add_argument("--comparison", default=None, metavar="ID", help="print only this comparison")
    v.set_defaults(func=_verdict)

    dc = sub.add_parser("docs", help="rewrite or check the '<!-- qbins:verdict DIR -->' blocks of Markdown pages")
    g = dc.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", action="store_true", help="rewrite every block with what the engine prints now")
    g.add_argument("--check", action="store_true", help="exit 1 naming the first block that differs")
    dc.add_argument("pages", nargs="*", help="Markdown files (default: README.md and docs/**/*.md that hold blocks)")
    dc.set_defaults(func=_docs)


def _add_bench(sub) -> None:
    b = sub.add_parser("bench", help="time qbins agents and SB3 / sbx peers side by side on this machine")
    b.add_argument(
        "--agents",
        nargs="+",
        default=None,
        help="qbins variants: an agent with optional +compile / +bf16 (default: all, and compiled ce/sac)",
    )
    b.add_argument(
        "--envs", nargs="+", default=["Pendulum-v1"], help="tasks to time every contender on (e.g. HalfCheetah-v4)"
    )
    b.add_argument("--steps", type=steps_arg, default=2000, help="timed env steps after the warm-up")
    b.add_argument("--warmup", type=int, default=1000)
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    b.add_argument("--out", default="runs/bench", help="where bench.csv / bench.json go")
    b.add_argument("--no-peers", action="store_true", help="time qbins variants only (no SB3 / sbx)")
    b.add_argument("--markdown", default=None, help="also write the table as Markdown (docs/performance.md)")
    b.set_defaults(func=_bench)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A qbins warning is one line, ``qbins: warning: ...``; others keep Python's format."""
    from qbins.errors import QbinsWarning

    if issubclass(category, QbinsWarning):
        print(f"qbins: warning: {message}", file=sys.stderr)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line).rstrip(), file=sys.stderr)


def _sigterm(signum, frame) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """The ``qbins`` command; its messages name settings as the CLI takes them (``--set KEY=VALUE``)."""
    from qbins import config

    before, config.SYNTAX["style"] = config.SYNTAX["style"], "cli"
    try:
        return _main(argv)
    finally:
        config.SYNTAX["style"] = before


def _main(argv: list[str] | None = None) -> int:
    import os

    if os.getcwd() not in sys.path:  # `--env my_module:MyEnv-v0` finds my_module.py here, as `python -m` would
        sys.path.append(os.getcwd())
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.simplefilter("default")
    # Box2D's SWIG bindings, imported by Gymnasium, warn about their own types on Python >= 3.12: not ours to fix
    warnings.filterwarnings("ignore", r"builtin type (SwigPy\w+|swigvarlink) has no __module__", DeprecationWarning)
    # torch.compile's inductor imports torch.fx.experimental.optimization, which imports torch.utils.mkldnn,
    # whose classes use the deprecated torch.jit.script_method: torch's own import, not a call of ours
    warnings.filterwarnings("ignore", r"`torch\.jit\.script_method` is deprecated", DeprecationWarning, r"torch\.jit")
    warnings.showwarning = _show_warning
    if threading.current_thread() is threading.main_thread():  # SIGTERM stops as Ctrl-C does: saved, resumable
        signal.signal(signal.SIGTERM, _sigterm)
    try:
        return args.func(args)
    except QbinsError as e:
        print(f"qbins: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        from qbins.training import Interrupted

        if isinstance(e, Interrupted):
            print(f"qbins: interrupted: {e}", file=sys.stderr)
            return 128 + e.signum
        print(
            "qbins: interrupted (a study: runs in flight wrote resume.pt; rerun the same command to continue)",
            file=sys.stderr,
        )
        return 130
    except OSError as e:  # e.g. a full disk: files are written atomically, so a rerun resumes
        print(f"qbins: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
