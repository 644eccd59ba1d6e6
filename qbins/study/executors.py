"""Where a study's runs execute: one spawned local process per population (``local``), or one Ray task
per population (``ray_executor``); each yields ``(spec, result, running)`` as runs finish. A run
that raises, diverges or whose worker dies is recorded as failed; the others go on."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import threading
import time
import traceback
from multiprocessing.connection import wait as mp_wait
from pathlib import Path
from typing import Any

from qbins import io
from qbins.errors import QbinsError
from qbins.study.grid import RunSpec
from qbins.study.settings import POPULATION_FILE, config_difference, effective_config, is_done, stored_config


def _failure(e: BaseException) -> str:
    from qbins.training import DivergedError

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
    (``qbins.training.train_population``); never raises (errors are recorded per run).

    They resume from their ``resume.pt`` when every unfinished run has one, written with the
    grid's settings at the same step; otherwise they start again from scratch."""
    from qbins.training import RESUME_FILE, train_population

    results: list[dict[str, Any] | None] = [None] * len(specs)
    todo: list[tuple[int, RunSpec, Any, Path]] = []
    for i, spec in enumerate(specs):
        path = spec.path(out)
        try:
            cfg = effective_config(spec)
            if is_done(path) and config_difference(stored_config(path) or {}, cfg) is None:
                results[i] = {"status": "ok", **json.loads((path / "summary.json").read_text())}
            else:
                todo.append((i, spec, cfg, path))
        except Exception as e:  # e.g. a bad override: this run fails, the others go on
            results[i] = _record_failure(path, _error(e))
    if todo:
        cfgs, paths = [t[2] for t in todo], [t[3] for t in todo]
        group = Path(out).resolve().name  # each run its own W&B run, the study's runs one group (wandb=PROJECT)
        outcome, resumed = None, False
        try:
            resumable = all(
                (p / RESUME_FILE).is_file() and config_difference(stored_config(p) or {}, c) is None
                for c, p in zip(cfgs, paths)
            )
            if resumable:
                for p in paths:
                    (p / "error.json").unlink(missing_ok=True)
                try:
                    outcome = train_population(cfgs, paths, progress=False, resume=True, wandb_group=group)
                    resumed = True
                except QbinsError as e:  # an unreadable checkpoint, or checkpoints at different steps
                    if "cannot load" not in str(e) and "cannot resume" not in str(e):
                        raise
            if outcome is None:
                seeds = {"seeds": [c.seed for c in cfgs]}
                for p in paths:
                    if p.exists():
                        shutil.rmtree(p)  # leftover of a killed or failed run: restart from scratch
                    io.write_json(p / POPULATION_FILE, seeds)  # a rerun trains the seeds together again
                outcome = train_population(cfgs, paths, progress=False, wandb_group=group)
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
    from qbins.training import Interrupted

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


def local(todo: list[list[RunSpec]], out: Path, workers: int):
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


RAY_TOKEN_FILE = ".qbins-ray-token"  # the driver's proof that a node sees its study directory
RAY_SHARED_ENV = "QBINS_RAY_SHARED"  # "0" on a node: treat the study directory as not shared
RETURNED_FILES = ("config.json", "metrics.csv", "checkpoint.pt", "error.json", POPULATION_FILE, "summary.json")


def _sees_study_dir(out: str, token: str) -> bool:
    """Whether this node writes into the driver's study directory itself (a shared disk): it holds the
    token the driver wrote for this invocation, and the node is not told otherwise."""
    if os.environ.get(RAY_SHARED_ENV, "") == "0":
        return False
    try:
        return (Path(out) / RAY_TOKEN_FILE).read_text() == token
    except OSError:
        return False


def ray_population(specs: list[RunSpec], out: str, token: str) -> tuple[list[dict[str, Any]], dict | None]:
    """A Ray task: the population's results, and its runs' files where this node does not see the
    driver's study directory (trained in a node-local folder, then returned: config, metrics,
    checkpoint, summary or error; resume.pt and TensorBoard files stay behind)."""
    if _sees_study_dir(out, token):
        return run_population(specs, out), None
    import tempfile

    local = Path(tempfile.mkdtemp(prefix="qbins-ray-"))
    try:
        results = run_population(specs, str(local))
        files = {}
        for spec in specs:
            run = spec.path(local)
            for name in RETURNED_FILES:
                if (run / name).is_file():
                    files[str((run / name).relative_to(local))] = (run / name).read_bytes()
        return results, files
    finally:
        shutil.rmtree(local, ignore_errors=True)


def _write_returned(out: Path, files: dict[str, bytes]) -> None:
    """A remote node's run files into the study directory, each atomically, summary.json last (its
    presence is what marks a run finished)."""
    for rel in sorted(files, key=lambda r: r.endswith("summary.json")):
        io.write_atomic(out / rel, lambda tmp, data=files[rel]: Path(tmp).write_bytes(data))


def ray_executor(todo: list[list[RunSpec]], out: Path, workers: int, address: str | None):
    """One Ray task per population (one run, by default), on the cluster at ``address`` or a local Ray
    instance. A node that does not see the study directory (no shared disk) trains in a folder of its
    own and returns the run's files, which the driver writes into the study directory; a node that
    dies mid-run has its task retried elsewhere by Ray, from the start."""
    try:
        import ray
    except ImportError:
        raise QbinsError("--executor ray needs Ray: pip install 'qbins[ray]'") from None
    import secrets

    token = secrets.token_hex(16)
    io.write_text(out / RAY_TOKEN_FILE, token)
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=3)(ray_population)
        pending = {task.remote(specs, str(out), token): specs for specs in todo}
        yield None, None, [s for g in pending.values() for s in g]
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            specs = pending.pop(ready[0])
            try:
                results, files = ray.get(ready[0])
            except Exception as e:  # the task failed past its retries (e.g. every node it ran on died)
                err = _error(e)
                results, files = [_record_failure(s.path(out), err) for s in specs], None
            if files:
                _write_returned(out, files)
            for i, (spec, result) in enumerate(zip(specs, results)):
                last = i == len(specs) - 1
                yield spec, result, [s for g in pending.values() for s in g] + ([] if last else specs[i + 1 :])
    finally:
        (out / RAY_TOKEN_FILE).unlink(missing_ok=True)
        if started:
            ray.shutdown()
