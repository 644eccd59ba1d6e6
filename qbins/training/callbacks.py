"""Callbacks of the Python API (``qbins.train(..., callbacks=[...])``), in the spirit of SB3's.

A callback is any callable taking one ``CallbackInfo``. It is called at every training episode end
(``event="episode"``) and every periodic evaluation (``event="eval"``) of every seed, with the run's
state. Returning something false (``False``, a NumPy ``False``; ``None`` does not count) stops that
seed, which then ends as a normal finished run (final test, summary, checkpoint). An exception in a
callback stops the seed with an error naming the callback; nothing of the run is half-written (its
summary.json is never written).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from qbins.errors import QbinsError


@dataclass(frozen=True)
class CallbackInfo:
    """What a callback sees: the event, where the run is, that event's metrics, the agent and config."""

    event: str  # "episode" (a training episode ended) or "eval" (a periodic evaluation)
    step: int  # env steps so far
    episode: int  # training episodes finished so far
    metrics: dict[str, float]  # the episode's row (return, length, losses...) or the evaluation's
    agent: Any  # the live agent (act with ``agent.act(obs)``; do not modify it)
    config: Any  # the run's Config
    out: Path | None  # the run directory


class CallbackError(QbinsError):
    """A callback raised: the run is stopped, with the callback named."""


def callback_name(cb: Callable) -> str:
    return getattr(cb, "__qualname__", None) or getattr(cb, "__name__", None) or type(cb).__name__


def check_callbacks(callbacks: Sequence[Callable] | None) -> tuple[Callable, ...]:
    """The callbacks as a tuple; anything not callable is one clear error."""
    out = tuple(callbacks or ())
    for cb in out:
        if not callable(cb):
            raise QbinsError(f"callbacks: {cb!r} is not callable: give functions taking a qbins.CallbackInfo")
    return out


def run_callbacks(callbacks: Sequence[Callable], info: CallbackInfo) -> str | None:
    """Call every callback; the name of the first that asks to stop (returns a false value other
    than None), or None. Raises CallbackError naming a callback that raised."""
    stop = None
    for cb in callbacks:
        try:
            answer = cb(info)
        except Exception as e:
            raise CallbackError(
                f"callback {callback_name(cb)} raised {type(e).__name__}: {e} (at step {info.step:,}, "
                f"{info.event}): the run is stopped"
            ) from e
        if answer is not None and not bool(answer) and stop is None:  # None (no return value) goes on
            stop = callback_name(cb)
    return stop
