"""How a run stops on SIGINT / SIGTERM: ``Signals`` notes the signal (the loop saves ``resume.pt`` at
the step's end), ``Interrupted`` is what the loop then raises, naming the command that continues."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Any


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the run; each unfinished seed wrote ``resume.pt`` at the step it was at."""

    def __init__(self, signum: int, step: int, outs: list[Path]):
        self.signum, self.step, self.outs = signum, step, outs
        name = signal.Signals(signum).name
        if outs:
            how = "; ".join(f"qbins train --resume {str(o)!r}" for o in outs[:3]) + (" ..." if len(outs) > 3 else "")
            msg = f"{name} at step {step}: resume.pt written; continue with {how}"
        else:
            msg = f"{name} at step {step}: the run had no output directory, nothing was saved"
        super().__init__(msg)


class Signals:
    """SIGINT / SIGTERM set ``signum`` (the loop then saves and stops at the step's end); a second
    one stops at once. Installed only in the main thread (elsewhere Python cannot). A SIGINT the
    process was started ignoring (a script's background job, ``cmd &``) stays ignored, as Python
    itself leaves it and as a study's parent then does: only SIGTERM stops such a run."""

    def __init__(self):
        self.signum: int | None = None
        self.old: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                if sig == signal.SIGINT and signal.getsignal(sig) == signal.SIG_IGN:
                    continue
                self.old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            if signum == signal.SIGINT:  # a second Ctrl-C: stop now, unsaved
                raise KeyboardInterrupt
            return  # a SIGTERM while saving (e.g. from the study that got the same Ctrl-C) changes nothing
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self.old.items():
            signal.signal(sig, handler)
