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

import json
import multiprocessing as mp
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from qbins import io
from qbins.errors import QbinsError
from qbins.evaluation import package_versions
from qbins.study.display import Display
from qbins.study.executors import local, ray_executor, run_one, run_population  # noqa: F401 (run_one: public)
from qbins.study.grid import RunSpec
from qbins.study.settings import (  # noqa: F401 (is_done, POPULATION_FILE: public)
    POPULATION_FILE,
    check_settings,
    is_done,
    recorded_population,
    study_lock,
)
from qbins.training.rundir import RESUME_FILE

EXECUTORS = ("local", "ray")


def group_populations(
    specs: list[RunSpec], population: int, workers: int = 1, out: str | Path | None = None
) -> list[list[RunSpec]]:
    """Split the runs into populations of at most ``population`` seeds of one (task, label, settings).

    The layout never leaves a worker idle that single-seed runs would use: while there are fewer
    populations than ``workers``, the populations are made smaller (8 seeds, ``--population 8``, 2
    workers: two populations of 4, one per core), down to one seed each. The populations of one
    group have one size wherever a size of at least half the largest, and at least 2, divides its
    seed count (8 seeds, ``--population 3``: four of 2, not 3 + 3 + 2), since a seed's numbers depend on its
    population's size (matmul rounding); ``unequal_populations`` names the groups where they cannot.

    With ``out``, an unfinished run that a study started in a population (its ``population.json``)
    is trained again with the unfinished seeds of that population, whatever ``population`` and
    ``workers`` are now: so that a rerun resumes it as it ran and an interrupted study equals an
    uninterrupted one."""
    if population < 1:
        raise QbinsError(f"--population {population} is invalid: must be a positive integer")
    fixed: dict[tuple, list[RunSpec]] = {}
    groups: dict[tuple, list[RunSpec]] = {}
    for spec in specs:
        key = (spec.env, spec.label, spec.agent, spec.overrides)
        seeds = recorded_population(spec.path(out)) if out is not None else None
        if seeds is not None:
            fixed.setdefault((*key, tuple(seeds)), []).append(spec)
        else:
            groups.setdefault(key, []).append(spec)
    kept = list(fixed.values())

    def split(size: int) -> list[list[RunSpec]]:
        out = []
        for g in groups.values():
            n = -(-len(g) // size)  # populations of this group
            even = -(-len(g) // n)  # as even as they can be: 8 seeds in 2 are 4 + 4, not 7 + 1
            equal = next((s for s in range(even, max(1, (even - 1) // 2), -1) if len(g) % s == 0), even)
            out += [g[k : k + equal] for k in range(0, len(g), equal)]
        return out

    size = population
    while size > 1 and len(kept) + len(split(size)) < workers:
        size -= 1
    return kept + split(size)


def unequal_populations(tasks: list[list[RunSpec]]) -> list[str]:
    """One line per (task, label) whose populations differ in size (its seeds' numbers then depend on
    which population they were in: rounding of differently shaped matmuls)."""
    sizes: dict[str, list[int]] = {}
    for g in tasks:
        sizes.setdefault(f"{g[0].env}/{g[0].label}", []).append(len(g))
    return [
        f"{name}: populations of {', '.join(map(str, sorted(s, reverse=True)))} seeds (a seed's numbers depend on its "
        "population's size, up to matmul rounding; a --population that divides the seed count makes them equal)"
        for name, s in sizes.items()
        if len(set(s)) > 1
    ]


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
    if isinstance(result.get("versions"), dict):  # one CSV cell: the JSON of summary.json's record
        result["versions"] = json.dumps(result["versions"], sort_keys=True)
    return {**meta, **result}


def _previous_index(out: Path, specs: list[RunSpec]) -> list[dict[str, Any]]:
    """Rows of ``out/results.csv`` for runs outside this invocation's grid whose directory still
    holds a result: several invocations (e.g. one per task) can share one study directory."""
    try:
        # round_trip: the default parser can be one ulp off, so each invocation would move earlier rows
        table = pd.read_csv(out / "results.csv", float_precision="round_trip")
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
    index = {
        "runs": list(runs.values()),
        "executor": executor,
        "studies": list(dict.fromkeys([*studies, study])),
        "versions": package_versions(),  # of the invocation that wrote it; each run's own are in its summary
    }
    io.write_json(out / "study.json", index)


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
    keep_resume: bool = False,
) -> StudyResult:
    """Run every spec not yet finished; write ``out/study.json`` and ``out/results.csv``.

    ``population`` > 1 trains up to that many seeds of one (task, label) in one process
    (``qbins.training.train_population``; one worker or Ray task per population). Finished runs made
    with other settings are refused (QbinsError) unless ``rerun_changed``. A finished run's
    ``resume.pt`` (its replay buffer: a grid of long runs would fill a disk) is deleted unless
    ``keep_resume`` (then each run can be extended, ``qbins.resume(run_dir, steps=N)``), also that
    of a finished run found in ``out`` (a study killed as a run finished leaves one)."""
    if executor not in EXECUTORS:
        raise QbinsError(f"unknown executor {executor!r}: allowed {', '.join(EXECUTORS)}")
    workers = workers or (1 if study == "timing" else mp.cpu_count())
    group_populations([], population)  # checks the size
    if workers < 1:
        raise QbinsError(f"--workers {workers} is invalid: must be a positive integer")
    if study == "timing" and (workers != 1 or population != 1):
        got = f"--workers {workers}" if workers != 1 else f"--population {population}"
        raise QbinsError(f"the timing study times one run at a time on an otherwise idle machine: {got} is not allowed")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise QbinsError(f"study directory {str(out)!r} is a file: give a directory")
    changed = check_settings(specs, out, rerun_changed) if out.is_dir() else []
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise QbinsError(
            f"--out {str(out)!r} cannot be created ({e.strerror or type(e).__name__}): give a writable directory"
        ) from None
    with study_lock(out):
        for spec in changed:
            shutil.rmtree(spec.path(out))
        return _run_locked(specs, out, executor, workers, address, progress, population, study, keep_resume)


def _run_locked(
    specs,
    out: Path,
    executor: str,
    workers: int,
    address,
    progress,
    population=1,
    study: str = "main",
    keep_resume: bool = False,
) -> StudyResult:
    _write_study_json(out, specs, executor, study)
    previous = _previous_index(out, specs)
    rows: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        if is_done(spec.path(out)):
            rows[spec.name] = _row(spec, out, {"status": "ok", **io.read_json(spec.path(out) / "summary.json")})
            if not keep_resume:  # a study killed between a run's summary.json and this deletion left it
                (spec.path(out) / RESUME_FILE).unlink(missing_ok=True)
        else:
            todo.append(spec)
    _write_index(out, rows, specs, previous)
    display = Display(len(specs), len(specs) - len(todo), progress)
    tasks = group_populations(todo, population, workers, out)
    if progress is not False:
        for line in unequal_populations(tasks):
            print(f"qbins: note: {line}", file=sys.stderr, flush=True)
    stream = local(tasks, out, workers) if executor == "local" else ray_executor(tasks, out, workers, address)
    try:
        for spec, result, running in stream if todo else ():
            if spec is not None:
                rows[spec.name] = _row(spec, out, result)
                if result.get("status") == "ok" and not keep_resume:
                    (spec.path(out) / RESUME_FILE).unlink(missing_ok=True)
                _write_index(out, rows, specs, previous)
            display.update(spec, result["status"] if result else None, running)
    finally:
        display.close()
    return StudyResult(out, [rows[s.name] for s in specs])
