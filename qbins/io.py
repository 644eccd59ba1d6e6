"""Atomic file writes: write to a temporary name in the same folder, then rename."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd
import torch


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_umask()  # what open() would give a new file (mkstemp's 0600 would not honour the umask)


def _atomic(path: Path, write) -> None:
    """Write ``path`` through a temporary file ``.NAME.*.tmp`` beside it: written, fsynced, then
    renamed over ``path``, so a reader sees the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _MODE)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_atomic(path, write) -> None:
    """``write(tmp_path)`` fills a temporary file that then replaces ``path`` atomically."""
    _atomic(Path(path), write)


def remove_stale_temps(folder: Path) -> list[Path]:
    """Remove the ``.NAME.*.tmp`` files an atomic write killed mid-way (SIGKILL) left in ``folder``."""
    stale = sorted(Path(folder).glob(".*.tmp")) if Path(folder).is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def finite(obj: Any) -> Any:
    """NaN and infinities become null: the file stays strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def write_json(path, obj: Any) -> None:
    def w(tmp):
        with open(tmp, "w") as fh:
            json.dump(finite(obj), fh, indent=2, allow_nan=False)
            fh.write("\n")

    _atomic(Path(path), w)


def write_text(path, text: str) -> None:
    def w(tmp):
        with open(tmp, "w") as fh:
            fh.write(text)

    _atomic(Path(path), w)


def write_csv(path, df: pd.DataFrame) -> None:
    _atomic(Path(path), lambda tmp: df.to_csv(tmp, index=False))


def write_torch(path, obj: Any) -> None:
    _atomic(Path(path), lambda tmp: torch.save(obj, tmp))


def read_json(path) -> Any:
    with open(path) as fh:
        return json.load(fh)
