"""The run directory: which files make a run, refusing or clearing a directory that holds one,
writing a finished run's files, and the checkpoint of an agent."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from qbins import io
from qbins.config import Config
from qbins.errors import QbinsError

RESUME_FILE = "resume.pt"
METRIC_COLUMNS = ["split", "step", "episode", "wall_time_s", "metric", "value"]


# a finished run's summary while an extension of it is under way (summary.json's absence means unfinished)
PREVIOUS_SUMMARY = "previous_summary.json"
SNAPSHOTS = "snapshots"  # keep_snapshots: the policy at each periodic evaluation, snapshots/step_<N>.pt
RUN_FILES = (
    "config.json", "summary.json", "metrics.csv", "checkpoint.pt", RESUME_FILE, "tb", "wandb", "error.json",
    PREVIOUS_SUMMARY, SNAPSHOTS,
)  # fmt: skip


def prepare_run_dir(out: Path, overwrite: bool) -> None:
    """Refuse a directory that already holds a run (unless ``overwrite``: then remove its run files),
    and one that cannot be created or written (one line naming it, before anything is written)."""
    if out.exists() and not out.is_dir():
        raise QbinsError(f"--out {str(out)!r} is a file: give a directory")
    _check_writable(out)
    io.remove_stale_temps(out)
    found = [name for name in RUN_FILES if (out / name).exists()]
    if found and not overwrite:
        raise QbinsError(
            f"{str(out)!r} already holds a run ({', '.join(found)}): pass --force to overwrite it, "
            f"--resume {str(out)!r} to continue it, or choose another --out"
        )
    for name in found:
        p = out / name
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def _check_writable(out: Path) -> None:
    """Create ``out`` and write (then remove) an empty file in it; QbinsError naming it where the
    system refuses (no such parent, read-only or immutable, /proc, ...)."""
    probe = out / f".qbins-write-check-{os.getpid()}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        why = e.strerror or type(e).__name__
        raise QbinsError(
            f"--out {str(out)!r} cannot be written ({why}): give a directory qbins can create and write in"
        ) from None


def write_run(
    out: Path, rows: list[dict[str, Any]], summary: dict[str, Any], ckpt: dict[str, Any], keep_resume: bool = False
) -> None:
    """The run's files; summary.json last (its presence means the run finished). ``keep_resume``:
    keep ``resume.pt`` (written at the final step, so the run can be extended); else delete it."""
    io.write_csv(out / "metrics.csv", pd.DataFrame(rows, columns=METRIC_COLUMNS))
    io.write_torch(out / "checkpoint.pt", ckpt)
    io.write_json(out / "summary.json", summary)
    (out / PREVIOUS_SUMMARY).unlink(missing_ok=True)
    if not keep_resume:
        (out / RESUME_FILE).unlink(missing_ok=True)


def reopen_finished_run(out: Path) -> None:
    """Make a finished run an unfinished one again, to extend it from its kept ``resume.pt``: its
    summary.json becomes ``previous_summary.json`` (summary.json's absence means unfinished); its
    checkpoint.pt and metrics.csv stay until the extension writes its own, so that an interrupted
    extension still holds an evaluable policy (``qbins.load`` takes the newer one, in resume.pt)."""
    if (out / "summary.json").is_file():
        (out / "summary.json").replace(out / PREVIOUS_SUMMARY)


def own_copy(obj):
    """Tensors cloned (a population's tensors are views of stacks: saved as they are, every seed's
    file would hold the whole stack)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: own_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(own_copy(v) for v in obj)
    return obj


def checkpoint(agent, cfg: Config) -> dict[str, Any]:
    return {
        "config": cfg.to_dict(),
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "state_dict": own_copy(agent.state_dict()),
        "extra_state": own_copy(agent.extra_state()),
    }


def snapshot_path(out: Path, step: int) -> Path:
    return Path(out) / SNAPSHOTS / f"step_{step}.pt"


def write_snapshot(out: Path, agent, cfg: Config, step: int) -> None:
    """The policy at ``step`` (a checkpoint without the optimisers' states: all ``load`` needs to act)."""
    ckpt = checkpoint(agent, cfg)
    ckpt["extra_state"] = {k: v for k, v in ckpt["extra_state"].items() if not k.endswith("_opt")}
    ckpt["step"] = step
    io.write_torch(snapshot_path(out, step), ckpt)


def snapshot_steps(out: Path) -> list[int]:
    """The steps of the snapshots a run kept, in order."""
    return sorted(int(p.stem[len("step_") :]) for p in (Path(out) / SNAPSHOTS).glob("step_*.pt"))


def load_into(agent, ckpt: dict[str, Any]) -> None:
    """Load a ``checkpoint`` dict into a freshly built agent (and rebuild its compiled update,
    which holds the optimizers' state tensors)."""
    agent.load_state_dict(ckpt["state_dict"])
    agent.load_extra_state(ckpt["extra_state"])
    if getattr(agent, "compiled", None) is not None:
        agent.enable_compile()
