"""Run a study's grid: skip finished runs, record failures, keep ``OUT/results.csv`` current.

What a study guarantees:
- A run is finished when its ``summary.json`` is valid (written last, atomically) *and* its
  ``config.json`` equals the config the grid asks for now (a key added to qbins later counts as
  its default). A finished run with other settings is refused with one line naming the run and
  the key, before anything is touched, unless ``rerun_changed`` (``--rerun-changed``) redoes it.
- A killed run continues from its last periodic checkpoint (``resume.pt``) when its settings
  match; otherwise it starts again from scratch. A run that raises, diverges (non-finite values)
  or whose worker dies (e.g. SIGKILL) is recorded as failed (``error.json``, with the reason and
  the signal), the other runs go on, and a rerun retries only those.
- Each local run is its own process, which dies with the study (``PR_SET_PDEATHSIG`` on Linux,
  a parent watchdog elsewhere). ``OUT/study.lock`` keeps a second study out of a directory in use.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait as mp_wait
from pathlib import Path
from typing import Any

import pandas as pd

from qbins import io
from qbins.config import config_defaults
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


def _normal(v: Any) -> Any:
    return json.loads(json.dumps(io.finite(v)))


def effective_config(spec: RunSpec):
    """The config a run of the grid trains with (one torch thread per study worker)."""
    cfg = spec.config()
    return cfg.replace(threads=1) if cfg.threads == 0 else cfg


def config_difference(stored: dict[str, Any], wanted) -> tuple[str, Any, Any] | None:
    """First (key, stored value, wanted value) where a stored config.json differs from ``wanted``;
    None when they agree. A key missing from ``stored`` (added to qbins later) counts as its default."""
    defaults = config_defaults()
    want = _normal(wanted.to_dict())
    for key, value in want.items():
        have = _normal(stored[key]) if key in stored else _normal(defaults[key])
        if have != value:
            return key, have, value
    return None


def _stored_config(path: Path) -> dict[str, Any] | None:
    try:
        d = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def _failure(e: BaseException) -> str:
    from qbins.loop import DivergedError

    return "diverged" if isinstance(e, DivergedError) else "error"


def _error(e: BaseException, tb: str | None = None) -> dict[str, Any]:
    return {
        "status": "failed",
        "failure": _failure(e),
        "error": f"{type(e).__name__}: {e}",
        "traceback": tb if tb is not None else "".join(traceback.format_exception(e)),
    }


def _record_failure(path: Path, err: dict[str, Any]) -> dict[str, Any]:
    try:
        io.write_json(path / "error.json", err)
    except OSError:  # e.g. a full disk: the parent records it in results.csv
        pass
    return err


def run_one(spec: RunSpec, out: str) -> dict[str, Any]:
    """Train one run of the grid into its directory; never raises (errors are recorded)."""
    return run_population([spec], out)[0]


def run_population(specs: list[RunSpec], out: str) -> list[dict[str, Any]]:
    """Train the unfinished runs of ``specs`` (seeds of one (task, label)) as one population
    (``qbins.loop.train_population``); never raises (errors are recorded per run).

    They resume from their ``resume.pt`` when every unfinished run has one, written with the
    grid's settings at the same step; otherwise they start again from scratch."""
    from qbins.loop import RESUME_FILE, train_population

    results: list[dict[str, Any] | None] = [None] * len(specs)
    todo: list[tuple[int, RunSpec, Any, Path]] = []
    for i, spec in enumerate(specs):
        path = spec.path(out)
        try:
            cfg = effective_config(spec)
            if is_done(path) and config_difference(_stored_config(path) or {}, cfg) is None:
                results[i] = {"status": "ok", **json.loads((path / "summary.json").read_text())}
            else:
                todo.append((i, spec, cfg, path))
        except Exception as e:  # e.g. a bad override: this run fails, the others go on
            results[i] = _record_failure(path, _error(e))
    if todo:
        cfgs, paths = [t[2] for t in todo], [t[3] for t in todo]
        outcome, resumed = None, False
        try:
            resumable = all(
                (p / RESUME_FILE).is_file() and config_difference(_stored_config(p) or {}, c) is None
                for c, p in zip(cfgs, paths)
            )
            if resumable:
                for p in paths:
                    (p / "error.json").unlink(missing_ok=True)
                try:
                    outcome, resumed = train_population(cfgs, paths, progress=False, resume=True), True
                except QbinsError as e:  # an unreadable checkpoint, or checkpoints at different steps
                    if "cannot load" not in str(e) and "cannot resume" not in str(e):
                        raise
            if outcome is None:
                for p in paths:
                    if p.exists():
                        shutil.rmtree(p)  # leftover of a killed or failed run: restart from scratch
                outcome = train_population(cfgs, paths, progress=False)
        except Exception as e:  # the whole population failed (e.g. its update): every run records it
            tb = traceback.format_exc()
            for i, _spec, _cfg, path in todo:
                results[i] = _record_failure(path, _error(e, tb))
            return [r for r in results if r is not None]
        for (i, _spec, _cfg, path), (result, _agent) in zip(todo, outcome):
            if isinstance(result, BaseException):
                results[i] = _record_failure(path, _error(result))
            else:
                results[i] = {"status": "ok", **({"resumed": True} if resumed else {}), **result}
    return [r for r in results if r is not None]


def group_populations(specs: list[RunSpec], population: int) -> list[list[RunSpec]]:
    """Split the runs into populations of at most ``population`` seeds of one (task, label, settings)."""
    if population < 1:
        raise QbinsError(f"--population {population} is invalid: must be a positive integer")
    groups: dict[tuple, list[RunSpec]] = {}
    for spec in specs:
        groups.setdefault((spec.env, spec.label, spec.agent, spec.overrides), []).append(spec)
    return [g[k : k + population] for g in groups.values() for k in range(0, len(g), population)]


def _die_with_parent(parent: int) -> None:
    """End this worker when the study process dies, however it dies (SIGKILL included)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) != 0:  # PR_SET_PDEATHSIG
            raise OSError
    except (OSError, AttributeError):  # not Linux: watch the parent from a thread

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


STOP_GRACE_S = 120.0  # how long an interrupted study waits for its workers to save their resume.pt


def _worker(specs: list[RunSpec], out: str, conn, parent: int) -> None:
    from qbins.loop import Interrupted

    _die_with_parent(parent)
    try:
        conn.send(run_population(specs, out))
    except Interrupted:  # its runs wrote resume.pt; the study's rerun continues them
        os._exit(130)
    conn.close()


def _killed(spec: RunSpec, out: Path, exitcode: int | None) -> dict[str, Any]:
    """Record a worker that died without a result (e.g. SIGKILL, out of memory)."""
    if exitcode is not None and exitcode < 0:
        how = f"killed by signal {signal.Signals(-exitcode).name}"
    else:
        how = f"exited with code {exitcode} without a result"
    err = {"status": "failed", "failure": "killed", "error": f"worker died: {how}", "exitcode": exitcode}
    try:
        io.write_json(spec.path(out) / "error.json", err)
    except OSError:
        pass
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


def _write_study_json(out: Path, specs: list[RunSpec], executor: str, study: str = "main") -> None:
    """``study.json``: every run this directory's invocations asked for (later ones win per run) and
    the named studies they ran (``studies``: the report judges time claims only on a timing study)."""
    runs: dict[str, dict[str, Any]] = {}
    studies: list[str] = []
    try:
        previous = io.read_json(out / "study.json")
        studies = [str(x) for x in previous.get("studies", [])]
        for r in previous.get("runs", []):
            runs[RunSpec(r["env"], r["label"], r["agent"], r["seed"]).name] = r
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    for s in specs:
        runs[s.name] = asdict(s)
    index = {"runs": list(runs.values()), "executor": executor, "studies": list(dict.fromkeys([*studies, study]))}
    io.write_json(out / "study.json", index)


def _local(todo: list[list[RunSpec]], out: Path, workers: int):
    """Yield (spec, result, running) with at most ``workers`` populations in flight, one spawned
    process per population (one run, by default): a worker that dies takes only its own runs."""
    ctx = mp.get_context("spawn")
    queue, running = list(todo), {}  # sentinel -> (process, connection, specs)

    def start() -> None:
        while queue and len(running) < workers:
            specs = queue.pop(0)
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_worker, args=(specs, str(out), send, os.getpid()), daemon=True)
            proc.start()
            send.close()
            running[proc.sentinel] = (proc, recv, specs)

    def in_flight() -> list[RunSpec]:
        return [s for r in running.values() for s in r[2]]

    try:
        start()
        yield None, None, in_flight()
        while running:
            ready = mp_wait([*running, *(r[1] for r in running.values())])
            finished = []
            for sentinel, (proc, recv, specs) in list(running.items()):
                if sentinel not in ready and recv not in ready:
                    continue
                try:
                    results = recv.recv() if recv.poll() else None
                except (EOFError, OSError):
                    results = None
                proc.join()
                recv.close()
                del running[sentinel]
                if results is None:
                    results = [_killed(spec, out, proc.exitcode) for spec in specs]
                finished += list(zip(specs, results))
            start()  # top up first, so the display shows what runs now
            for spec, result in finished:
                yield spec, result, in_flight()
    finally:  # interrupted: no run outlives its study, but each in flight first saves its resume.pt
        for proc, _recv, _ in running.values():
            if proc.is_alive():
                proc.terminate()  # SIGTERM: the worker's loop writes resume.pt at its step, then exits
        deadline = time.monotonic() + STOP_GRACE_S
        for proc, _recv, _ in running.values():
            proc.join(max(deadline - time.monotonic(), 0.0))
            if proc.is_alive():
                proc.kill()
                proc.join()


def _ray(todo: list[list[RunSpec]], out: Path, workers: int, address: str | None):
    """One Ray task per population (one run, by default), on the cluster at ``address`` or a local Ray instance."""
    try:
        import ray
    except ImportError:
        raise QbinsError("--executor ray needs Ray: pip install 'qbins[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(run_population)
        pending = {task.remote(specs, str(out)): specs for specs in todo}
        yield None, None, [s for g in pending.values() for s in g]
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            specs = pending.pop(ready[0])
            results = ray.get(ready[0])
            for i, (spec, result) in enumerate(zip(specs, results)):
                last = i == len(specs) - 1
                yield spec, result, [s for g in pending.values() for s in g] + ([] if last else specs[i + 1 :])
    finally:
        if started:
            ray.shutdown()


@contextlib.contextmanager
def study_lock(out: Path):
    """Hold ``out/study.lock`` while a study runs in ``out``; a second study there is refused."""
    fh = open(out / "study.lock", "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        pid = fh.read().strip() or "?"
        fh.close()
        raise QbinsError(
            f"study directory {str(out)!r} is in use by another qbins study (pid {pid}): wait for it, or stop it"
        ) from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def check_settings(specs: list[RunSpec], out: Path, rerun_changed: bool) -> list[RunSpec]:
    """Runs in ``out`` (finished, or with a resume checkpoint) whose config.json differs from the grid's.

    Raises QbinsError naming the first such run and key unless ``rerun_changed``; then returns them."""
    from qbins.loop import RESUME_FILE

    changed = []
    for spec in specs:
        path = spec.path(out)
        if not (is_done(path) or (path / RESUME_FILE).is_file()):
            continue
        stored = _stored_config(path)
        diff = config_difference(stored or {}, effective_config(spec)) if stored is not None else ("config.json",) * 3
        if diff is None:
            continue
        if not rerun_changed:
            key, have, want = diff
            raise QbinsError(
                f"{spec.name} was run with {key}={have!r} but the grid asks {key}={want!r}: pass --rerun-changed "
                f"to redo such runs, or choose another --out"
            )
        changed.append(spec)
    return changed


def run_study(
    specs: list[RunSpec],
    out: str | Path,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool | None = None,
    rerun_changed: bool = False,
    population: int = 1,
    study: str = "main",
) -> StudyResult:
    """Run every spec not yet finished; write ``out/study.json`` and ``out/results.csv``.

    ``population`` > 1 trains up to that many seeds of one (task, label) in one process
    (``qbins.loop.train_population``; one worker or Ray task per population). Finished runs made
    with other settings are refused (QbinsError) unless ``rerun_changed``."""
    if executor not in EXECUTORS:
        raise QbinsError(f"unknown executor {executor!r}: allowed {', '.join(EXECUTORS)}")
    workers = workers or (1 if study == "timing" else mp.cpu_count())
    group_populations([], population)  # checks the size
    if workers < 1:
        raise QbinsError(f"--workers {workers} is invalid: must be a positive integer")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise QbinsError(f"study directory {str(out)!r} is a file: give a directory")
    changed = check_settings(specs, out, rerun_changed) if out.is_dir() else []
    out.mkdir(parents=True, exist_ok=True)
    if study == "timing" and (workers != 1 or population != 1):
        got = f"--workers {workers}" if workers != 1 else f"--population {population}"
        raise QbinsError(f"the timing study times one run at a time on an otherwise idle machine: {got} is not allowed")
    with study_lock(out):
        for spec in changed:
            shutil.rmtree(spec.path(out))
        return _run_locked(specs, out, executor, workers, address, progress, population, study)


def _run_locked(
    specs, out: Path, executor: str, workers: int, address, progress, population=1, study: str = "main"
) -> StudyResult:
    _write_study_json(out, specs, executor, study)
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
    tasks = group_populations(todo, population)
    stream = _local(tasks, out, workers) if executor == "local" else _ray(tasks, out, workers, address)
    try:
        for spec, result, running in stream if todo else ():
            if spec is not None:
                rows[spec.name] = _row(spec, out, result)
                _write_index(out, rows, specs, previous)
            display.update(spec, result["status"] if result else None, running)
    finally:
        display.close()
    return StudyResult(out, [rows[s.name] for s in specs])
