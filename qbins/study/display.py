"""A study's progress display: runs done / total, ETA, what each worker is running."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable

from qbins.study.grid import RunSpec
from qbins.training.recording import format_duration


class Display:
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
            left = (time.perf_counter() - self.t0) / new * (self.total - self.done) if new else float("nan")
            eta = format_duration(left)
            last = f"; {finished.name}: {status}" if finished else ""
            print(
                f"study {self.done}/{self.total} done, {self.failed} failed, ETA {eta}{last}; running: {names}",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
