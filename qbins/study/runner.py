"""Run a study's grid: skip finished runs, record failures, keep ``OUT/results.csv`` current.

A run is finished when its ``summary.json`` is valid (it is written last, atomically). Any
other run directory is a leftover of a killed or failed run and is started again from scratch.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import sys
import time
import traceback
from collections.abc import Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from qbins import io
from qbins.errors import QbinsError
from qbins.study.grid import RunSpec

REQUIRED = (
    "agent",
    "env",
    "seed",
    "total_steps",
    "wall_time_s",
    "train_steps_per_s",
    "params_actor",
    "params_critic",
    "eval_return_mean",
    "eval_return_std",
    "eval_episodes",
)
EXECUTORS = ("local", "ray")


def is_done(path: Path) -> bool:
    """True when ``path/summary.json`` parses and has every required key."""
    try:
        summary = json.loads((Path(path) / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and all(k in summary for k in REQUIRED)


def run_one(spec: RunSpec, out: str) -> dict[str, Any]:
    """Train one run of the grid into its directory; never raises (errors are recorded)."""
    from qbins.loop import train

    path = spec.path(out)
    if is_done(path):
        return {"status": "ok", **json.loads((path / "summary.json").read_text())}
    if path.exists():
        shutil.rmtree(path)  # leftover of a killed or failed run: restart from scratch
    try:
        cfg = spec.config()
        if cfg.threads == 0:
            cfg = cfg.replace(threads=1)  # one torch thread per study worker: runs don't fight
        summary, _ = train(cfg, path, progress=False)
        return {"status": "ok", **summary}
    except Exception as e:  # one failing run must not stop the others
        err = {"status": "failed", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
        io.write_json(path / "error.json", err)
        return err


@dataclass
class StudyResult:
    out: Path
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def failed(self) -> list[str]:
        return [r["run"] for r in self.rows if r["status"] != "ok"]


def _row(spec: RunSpec, out: Path, result: dict[str, Any]) -> dict[str, Any]:
    meta = {
        "run": spec.name,
        "env": spec.env,
        "label": spec.label,
        "agent": spec.agent,
        "seed": spec.seed,
        "path": str(spec.path(out).relative_to(out)),
        "overrides": json.dumps(dict(spec.overrides)),
    }
    result = {k: v for k, v in result.items() if k not in ("traceback", "agent", "env", "seed")}
    return {**meta, **result}


class _Display:
    """Study progress: runs done / total, ETA, what each worker is running."""

    def __init__(self, total: int, already: int, enabled: bool | None):
        self.total, self.done, self.failed = total, already, 0
        self.t0, self.started = time.perf_counter(), already
        self.enabled = True if enabled is None else enabled
        self.bar = None
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=already, desc="study", unit="run", dynamic_ncols=True)

    def update(self, finished: RunSpec | None, status: str | None, running: Iterable[RunSpec]) -> None:
        if finished is not None:
            self.done += 1
            self.failed += status != "ok"
        names = ", ".join(r.name for r in running) or "-"
        if self.bar is not None:
            self.bar.n = self.done
            self.bar.set_postfix_str(f"failed {self.failed} | running {names}")
            self.bar.refresh()
        elif self.enabled and (finished is not None or self.done == self.started):
            new = self.done - self.started
            eta = f"{(time.perf_counter() - self.t0) / new * (self.total - self.done):.0f}s" if new else "n/a"
            last = f"; {finished.name}: {status}" if finished else ""
            print(
                f"study {self.done}/{self.total} done, {self.failed} failed, ETA {eta}{last}; running: {names}",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _previous_index(out: Path, specs: list[RunSpec]) -> list[dict[str, Any]]:
    """Rows of ``out/results.csv`` for runs outside this invocation's grid whose directory still
    holds a result: several invocations (e.g. one per task) can share one study directory."""
    try:
        table = pd.read_csv(out / "results.csv")
    except (OSError, ValueError):
        return []
    names = {s.name for s in specs}
    keep = [
        r
        for r in table.to_dict("records")
        if r.get("run") not in names
        and isinstance(r.get("path"), str)
        and ((out / r["path"] / "summary.json").is_file() or (out / r["path"] / "error.json").is_file())
    ]
    return keep


def _write_index(out: Path, rows: dict[str, dict[str, Any]], order: list[RunSpec], previous=()) -> None:
    table = pd.DataFrame([*previous, *(rows[s.name] for s in order if s.name in rows)])
    io.write_csv(out / "results.csv", table)


def _write_study_json(out: Path, specs: list[RunSpec], executor: str) -> None:
    """``study.json``: every run this directory's invocations asked for (later ones win per run)."""
    runs: dict[str, dict[str, Any]] = {}
    try:
        for r in io.read_json(out / "study.json").get("runs", []):
            runs[RunSpec(r["env"], r["label"], r["agent"], r["seed"]).name] = r
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    for s in specs:
        runs[s.name] = asdict(s)
    io.write_json(out / "study.json", {"runs": list(runs.values()), "executor": executor})


def _local(todo: list[RunSpec], out: Path, workers: int):
    """Yield (spec, result, running) with at most ``workers`` runs in flight (spawned processes)."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        queue, running = list(todo), {}
        while queue or running:
            while queue and len(running) < workers:
                spec = queue.pop(0)
                running[pool.submit(run_one, spec, str(out))] = spec
            yield None, None, list(running.values())
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            finished = [(running.pop(fut), fut.result()) for fut in done]
            while queue and len(running) < workers:  # top up first, so the display shows what runs now
                spec = queue.pop(0)
                running[pool.submit(run_one, spec, str(out))] = spec
            for spec, result in finished:
                yield spec, result, list(running.values())


def _ray(todo: list[RunSpec], out: Path, workers: int, address: str | None):
    """One Ray task per run, on the cluster at ``address`` or a local Ray instance."""
    try:
        import ray
    except ImportError:
        raise QbinsError("--executor ray needs Ray: pip install 'qbins[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(run_one)
        pending = {task.remote(spec, str(out)): spec for spec in todo}
        yield None, None, list(pending.values())
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            spec = pending.pop(ready[0])
            yield spec, ray.get(ready[0]), list(pending.values())
    finally:
        if started:
            ray.shutdown()


def run_study(
    specs: list[RunSpec],
    out: str | Path,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool | None = None,
) -> StudyResult:
    """Run every spec not yet finished; write ``out/study.json`` and ``out/results.csv``."""
    if executor not in EXECUTORS:
        raise QbinsError(f"unknown executor {executor!r}: allowed {', '.join(EXECUTORS)}")
    workers = workers or mp.cpu_count()
    if workers < 1:
        raise QbinsError(f"--workers {workers} is invalid: must be a positive integer")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _write_study_json(out, specs, executor)
    previous = _previous_index(out, specs)
    rows: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        if is_done(spec.path(out)):
            rows[spec.name] = _row(spec, out, {"status": "ok", **io.read_json(spec.path(out) / "summary.json")})
        else:
            todo.append(spec)
    _write_index(out, rows, specs, previous)
    display = _Display(len(specs), len(specs) - len(todo), progress)
    stream = _local(todo, out, workers) if executor == "local" else _ray(todo, out, workers, address)
    try:
        for spec, result, running in stream if todo else ():
            if spec is not None:
                rows[spec.name] = _row(spec, out, result)
                _write_index(out, rows, specs, previous)
            display.update(spec, result["status"] if result else None, running)
    finally:
        display.close()
    return StudyResult(out, [rows[s.name] for s in specs])
