"""When two runs' times may be compared: the CPU they ran on, how busy the machine was, and the
conditions they were timed in (a pure function of a study's runs table each)."""

from __future__ import annotations

import numpy as np
import pandas as pd


def machine(runs: pd.DataFrame) -> pd.Series:
    """The CPU each run was timed on (``cpu`` in its summary; "unrecorded" where it has none)."""
    if "cpu" not in runs:
        return pd.Series("unrecorded", index=runs.index)
    return runs.cpu.where(runs.cpu.notna(), "unrecorded").astype(str)


BUSY_LOAD = 0.5  # a mean load average above the run's own threads + this: the machine was busy


def machine_state(runs: pd.DataFrame) -> pd.Series:
    """'quiet', 'busy' or 'load unrecorded' per run: busy when the mean 1-minute load average over its
    episode ends (``load_avg``) exceeds its torch threads by more than ``BUSY_LOAD``, i.e. another job
    wanted a CPU about half the time or more. (``runnable_avg``, the snapshot of runnable tasks, is
    recorded but not used: it counts the run's own threads, and TensorBoard's writer wakes at every
    episode end, when it is sampled: the timing study's runs, alone on the machine, read 1.0-2.0.)"""
    if "load_avg" not in runs:
        return pd.Series("load unrecorded", index=runs.index)
    threads = runs.torch_threads.fillna(1) if "torch_threads" in runs else 1
    busy = runs.load_avg > threads + BUSY_LOAD
    state = pd.Series(np.where(busy, "busy", "quiet"), index=runs.index)
    return state.where(runs.load_avg.notna(), "load unrecorded")


def timing_group(runs: pd.DataFrame) -> pd.Series:
    """The conditions each run was timed in, as one label: CPU model and flags, the device, compiled or
    eager, torch threads, precision, population size, the torch and qbins versions and whether the
    machine was busy. Times are compared only within one group (``qbins.analysis.claims._pair_runs``)."""

    def col(name: str) -> pd.Series:
        if name not in runs:
            return pd.Series("?", index=runs.index)
        return runs[name].astype(object).where(runs[name].notna(), "?").astype(str)

    cpu = machine(runs)
    flags = col("cpu_flags").replace({"": "no listed flags", "?": "flags unrecorded"})
    compiled = col("compiled").map({"True": "compiled", "False": "eager", "1": "compiled", "0": "eager"}).fillna("?")
    threads = col("torch_threads").str.replace(r"\.0$", "", regex=True)
    size = col("population_size").replace({"?": "1"}).str.replace(r"\.0$", "", regex=True)
    device = col("device").replace({"?": "device unrecorded"})
    return (
        cpu + " [" + flags + "], " + device + ", " + compiled + ", " + threads + " thread(s), "
        + col("precision_used") + ", population " + size + ", torch " + col("torch_version")
        + ", qbins " + col("qbins_version") + ", " + machine_state(runs)
    )  # fmt: skip
