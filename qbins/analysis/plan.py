"""A study's plan: ``docs/studies/<name>/plan.toml``, written before the runs it reads.

The plan names the seeds of each role (screening, verdict, held out, ...), per task; the comparisons
(X against Y on a role's seeds, per task by Welch's t-test and pooled by P(X > Y) with a stratified
bootstrap CI); the word each outcome gets; conclusions that follow from the comparisons' outcomes;
and the published curves shown beside. ``qbins.analysis.verdict`` reads a plan and the runs; nothing
else decides a word. Every field is checked once here, with an error naming the file, the field, the
bad value and what is allowed.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qbins.errors import QbinsError

PLAN_FILE = "plan.toml"
TESTS = ("welch", "paired")  # per task: Welch's t-test, or the paired t-test (seed k with seed k)
NORMALISERS = ("none", "mujoco-published")  # mujoco-published: random play 0, published SAC at 1M 1
TASK_WORDS = ("ahead", "behind", "level")
POOLED_WORDS = ("above", "below", "level")
DEFAULT_TASK_WORDS = {"ahead": "ahead", "behind": "behind", "level": "not shown"}
DEFAULT_POOLED_WORDS = {"above": "ahead", "below": "behind", "level": "not shown"}


@dataclass(frozen=True)
class Comparison:
    """X against Y on the seeds of role ``seeds``, on ``tasks`` (default: every task of the role)."""

    id: str
    x: str  # a label (or a key of the plan's [labels])
    y: str
    seeds: str  # a role of [seeds]
    tasks: tuple[str, ...]
    per_task: bool = True  # a test per task
    test: str = "welch"  # which: welch, or paired (seed k of X with seed k of Y)
    pooled: bool = True  # P(X > Y) over the tasks (and each label's IQM)
    alpha: float = 0.05
    words: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_TASK_WORDS))
    pooled_words: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_POOLED_WORDS))
    note: str = ""  # what the comparison asks, one line


@dataclass(frozen=True)
class Table:
    """Several labels side by side per task on a role's seeds (no test: a summary beside the comparisons)."""

    id: str
    labels: tuple[str, ...]
    seeds: str
    tasks: tuple[str, ...]


@dataclass(frozen=True)
class Conclusion:
    """``text`` holds when every condition of ``when`` does: ``"ID.pooled = WORD"`` (a pooled word
    before its mapping: above / below / level) or ``"ID.TASK = WORD"`` (ahead / behind / level)."""

    id: str
    text: str
    when: tuple[tuple[str, str, str], ...]  # (comparison id, "pooled" or a task, outcome)


@dataclass(frozen=True)
class Plan:
    path: Path  # the plan file
    name: str
    what: str
    step: int | None  # the env step read; None: each run's final test, at its own end (episode budgets)
    studies: tuple[Path, ...]  # the study directories whose runs it reads (the plan's own first)
    normalise: str
    labels: dict[str, str]  # short name -> label
    seeds: dict[str, dict[str, tuple[int, ...]]]  # role -> task -> seeds
    comparisons: tuple[Comparison, ...]
    conclusions: tuple[Conclusion, ...]
    tables: tuple[Table, ...]
    beside: tuple[str, ...]  # published algorithms shown beside each task (never deciding)
    references: tuple[str, ...] = ("mujoco-published",)  # the qbins/references curve sets they come from

    def label(self, name: str) -> str:
        return self.labels.get(name, name)

    def declared(self, task: str) -> set[int]:
        """Every seed some role declares on ``task``."""
        return {s for role in self.seeds.values() for s in role.get(task, ())}

    def comparison(self, cid: str) -> Comparison:
        for c in self.comparisons:
            if c.id == cid:
                return c
        raise QbinsError(
            f"{self.path}: no comparison {cid!r}: the plan has {', '.join(c.id for c in self.comparisons)}"
        )


def parse_seed_spec(value: Any, where: str) -> tuple[int, ...]:
    """``"4-10"``, ``"1,3,5"``, ``[1, 2]`` or one int -> sorted unique seeds."""
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,)
    if isinstance(value, list) and value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        return tuple(sorted(set(value)))
    if isinstance(value, str) and value.strip():
        out: set[int] = set()
        try:
            for part in value.split(","):
                a, _, b = part.strip().partition("-")
                lo, hi = int(a), int(b or a)
                if hi < lo:
                    raise ValueError
                out.update(range(lo, hi + 1))
        except ValueError:
            out = set()
        if out:
            return tuple(sorted(out))
    raise QbinsError(f'{where} = {value!r} is not a seed list: give e.g. "4-10", "1,3" or [1, 2]')


def _get(d: dict, key: str, kind, where: str, default=None, required: bool = False):
    if key not in d:
        if required:
            raise QbinsError(f"{where}: missing field {key!r}")
        return default
    v = d[key]
    if not isinstance(v, kind) or (kind is not bool and isinstance(v, bool)):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise QbinsError(f"{where}.{key} = {v!r} is invalid: must be a {names}")
    return v


def _words(d: dict, allowed: tuple[str, ...], default: dict[str, str], where: str) -> dict[str, str]:
    bad = sorted(set(d) - set(allowed))
    if bad:
        raise QbinsError(f"{where} has unknown outcomes {bad}: allowed {', '.join(allowed)}")
    return {**default, **{k: str(v) for k, v in d.items()}}


def load_plan(path: str | Path) -> Plan:
    """The plan in ``path`` (a plan.toml, or a study directory holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / PLAN_FILE
    try:
        raw = tomllib.loads(path.read_text())
    except OSError:
        raise QbinsError(f"no study plan at {str(path)!r}: write {PLAN_FILE} in the study directory") from None
    except tomllib.TOMLDecodeError as e:
        raise QbinsError(f"{path}: not valid TOML: {e}") from None
    where = str(path)
    known = {
        "name",
        "what",
        "step",
        "also",
        "normalise",
        "labels",
        "seeds",
        "comparison",
        "conclusion",
        "table",
        "beside",
        "references",
    }
    unknown = sorted(set(raw) - known)
    if unknown:
        raise QbinsError(f"{where}: unknown fields {unknown}: allowed {', '.join(sorted(known))}")
    normalise = _get(raw, "normalise", str, where, "none")
    if normalise not in NORMALISERS:
        raise QbinsError(f"{where}: normalise = {normalise!r} is invalid: allowed {', '.join(NORMALISERS)}")
    step = _get(raw, "step", (int, str), where, 100_000)
    if (isinstance(step, str) and step != "final") or (isinstance(step, int) and step < 1):
        raise QbinsError(f'{where}: step = {step!r} is invalid: a positive integer, or "final" (each run\'s own end)')
    step = None if step == "final" else step
    also = [path.parent / str(a) for a in _get(raw, "also", list, where, [])]
    labels = {str(k): str(v) for k, v in _get(raw, "labels", dict, where, {}).items()}
    seeds: dict[str, dict[str, tuple[int, ...]]] = {}
    for role, tasks in _get(raw, "seeds", dict, where, {}, required=True).items():
        if not isinstance(tasks, dict) or not tasks:
            raise QbinsError(f"{where}: seeds.{role} = {tasks!r} is invalid: give a table of task = seeds")
        seeds[role] = {str(t): parse_seed_spec(s, f"{where}: seeds.{role}.{t}") for t, s in tasks.items()}
    comparisons = tuple(_comparison(c, i, seeds, where) for i, c in enumerate(_get(raw, "comparison", list, where, [])))
    ids = [c.id for c in comparisons]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise QbinsError(f"{where}: comparison ids {dup} appear twice: each must be unique")
    conclusions = tuple(
        _conclusion(c, i, {c.id: c for c in comparisons}, where)
        for i, c in enumerate(_get(raw, "conclusion", list, where, []))
    )
    tables = tuple(_table(t, i, seeds, where) for i, t in enumerate(_get(raw, "table", list, where, [])))
    ids += [t.id for t in tables]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise QbinsError(f"{where}: ids {dup} appear twice among comparisons and tables: each must be unique")
    return Plan(
        path=path,
        name=_get(raw, "name", str, where, path.parent.name),
        what=_get(raw, "what", str, where, ""),
        step=step,
        studies=(path.parent, *also),
        normalise=normalise,
        labels=labels,
        seeds=seeds,
        comparisons=comparisons,
        conclusions=conclusions,
        tables=tables,
        beside=tuple(str(b) for b in _get(raw, "beside", list, where, [])),
        references=tuple(str(r) for r in _get(raw, "references", list, where, ["mujoco-published"])),
    )


def _role_tasks(d: dict, role: str, seeds: dict, w: str) -> tuple[str, ...]:
    if role not in seeds:
        raise QbinsError(f"{w}.seeds = {role!r} is not a role of [seeds]: the plan has {', '.join(seeds)}")
    tasks = tuple(str(t) for t in _get(d, "tasks", list, w, list(seeds[role])))
    missing = [t for t in tasks if t not in seeds[role]]
    if missing or not tasks:
        declared = ", ".join(seeds[role])
        raise QbinsError(f"{w}.tasks {missing or list(tasks)} have no seeds in role {role!r}: it declares {declared}")
    return tasks


def _table(t: Any, i: int, seeds: dict, where: str) -> Table:
    w = f"{where}: table[{i}]"
    if not isinstance(t, dict):
        raise QbinsError(f"{w} = {t!r} is invalid: must be a table")
    unknown = sorted(set(t) - {"id", "labels", "seeds", "tasks"})
    if unknown:
        raise QbinsError(f"{w} has unknown fields {unknown}: allowed id, labels, seeds, tasks")
    role = _get(t, "seeds", str, w, required=True)
    labels = tuple(str(x) for x in _get(t, "labels", list, w, required=True))
    if not labels:
        raise QbinsError(f"{w}.labels is empty: name at least one label")
    return Table(
        id=_get(t, "id", str, w, required=True), labels=labels, seeds=role, tasks=_role_tasks(t, role, seeds, w)
    )


def _comparison(c: Any, i: int, seeds: dict, where: str) -> Comparison:
    w = f"{where}: comparison[{i}]"
    if not isinstance(c, dict):
        raise QbinsError(f"{w} = {c!r} is invalid: must be a table")
    known = {"id", "x", "y", "seeds", "tasks", "per_task", "pooled", "alpha", "test", "words", "pooled_words", "note"}
    unknown = sorted(set(c) - known)
    if unknown:
        raise QbinsError(f"{w} has unknown fields {unknown}: allowed {', '.join(sorted(known))}")
    role = _get(c, "seeds", str, w, required=True)
    tasks = _role_tasks(c, role, seeds, w)
    test = _get(c, "test", str, w, "welch")
    if test not in TESTS:
        raise QbinsError(f"{w}.test = {test!r} is invalid: allowed {', '.join(TESTS)}")
    alpha = float(_get(c, "alpha", (int, float), w, 0.05))
    if not 0 < alpha < 1:
        raise QbinsError(f"{w}.alpha = {alpha} is invalid: must be in (0, 1)")
    return Comparison(
        id=_get(c, "id", str, w, required=True),
        x=_get(c, "x", str, w, required=True),
        y=_get(c, "y", str, w, required=True),
        seeds=role,
        tasks=tasks,
        per_task=_get(c, "per_task", bool, w, True),
        test=test,
        pooled=_get(c, "pooled", bool, w, len(tasks) > 1),
        alpha=alpha,
        words=_words(_get(c, "words", dict, w, {}), TASK_WORDS, DEFAULT_TASK_WORDS, f"{w}.words"),
        pooled_words=_words(
            _get(c, "pooled_words", dict, w, {}), POOLED_WORDS, DEFAULT_POOLED_WORDS, f"{w}.pooled_words"
        ),
        note=_get(c, "note", str, w, ""),
    )


def _conclusion(c: Any, i: int, comparisons: dict[str, Comparison], where: str) -> Conclusion:
    w = f"{where}: conclusion[{i}]"
    if not isinstance(c, dict):
        raise QbinsError(f"{w} = {c!r} is invalid: must be a table")
    conds = []
    for cond in _get(c, "when", list, w, required=True):
        lhs, eq, word = str(cond).partition("=")
        cid, dot, part = lhs.strip().rpartition(".")
        word = word.strip()
        if not eq or not dot or cid not in comparisons:
            raise QbinsError(
                f'{w}.when {cond!r} is invalid: write "ID.pooled = WORD" or "ID.TASK = WORD" with ID a comparison\'s id'
            )
        cmp = comparisons[cid]
        allowed = POOLED_WORDS if part == "pooled" else TASK_WORDS
        if part != "pooled" and part not in cmp.tasks:
            raise QbinsError(
                f"{w}.when {cond!r}: {part!r} is neither 'pooled' nor a task of {cid} ({', '.join(cmp.tasks)})"
            )
        if word not in allowed:
            raise QbinsError(f"{w}.when {cond!r}: outcome {word!r} is invalid: allowed {', '.join(allowed)}")
        conds.append((cid, part, word))
    return Conclusion(
        id=_get(c, "id", str, w, required=True), text=_get(c, "text", str, w, required=True), when=tuple(conds)
    )
