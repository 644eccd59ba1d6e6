"""Whether a run of a study is finished and made with the grid's settings, and the lock that keeps a
second study out of a directory in use."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from pathlib import Path
from typing import Any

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


def stored_config(path: Path) -> dict[str, Any] | None:
    try:
        d = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def check_settings(specs: list[RunSpec], out: Path, rerun_changed: bool) -> list[RunSpec]:
    """Runs in ``out`` (finished, or with a resume checkpoint) whose config.json differs from the grid's.

    Raises QbinsError naming the first such run and key unless ``rerun_changed``; then returns them."""
    from qbins.training import RESUME_FILE

    changed = []
    for spec in specs:
        path = spec.path(out)
        if not (is_done(path) or (path / RESUME_FILE).is_file()):
            continue
        stored = stored_config(path)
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


POPULATION_FILE = "population.json"  # the seeds a run was started with in one population, written by the study


def recorded_population(path: Path) -> list[int] | None:
    """The seeds the unfinished run at ``path`` was started with (``population.json``), None where
    none is recorded or the run is finished."""
    try:
        if is_done(path):
            return None
        return [int(s) for s in io.read_json(path / POPULATION_FILE)["seeds"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None
