"""Read a study directory: the index, each run's config and long-format metrics."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from qbins.config import config_defaults
from qbins.errors import QbinsError


@dataclass
class Study:
    path: Path
    runs: pd.DataFrame  # one row per finished run (results.csv, status ok)
    configs: pd.DataFrame  # one row per finished run: its resolved config
    metrics: pd.DataFrame  # long: env, label, seed + metrics.csv columns
    failed: pd.DataFrame
    studies: tuple[str, ...] = ()  # the named studies (``qbins study --study``) that made it, from study.json
    derived: bool = False  # ``qbins.analysis.tables.add_derived`` has run (it must run once: it divides)


def load_study(path: str | Path) -> Study:
    path = Path(path)
    index = path / "results.csv"
    if not index.is_file():
        raise QbinsError(f"{str(path)!r} is not a study directory: no results.csv (run `qbins study` first)")
    table = pd.read_csv(index, float_precision="round_trip")  # the summaries' floats exactly
    ok, failed = table[table.status == "ok"].copy(), table[table.status != "ok"].copy()
    if ok.empty:
        raise QbinsError(f"study {str(path)!r} has no finished runs")
    # a key added to qbins after a run was made counts as its default (as the study's resume check does)
    defaults = config_defaults()
    configs, metrics = [], []
    for row in ok.itertuples():
        run_dir = path / row.path
        cfg = json.loads((run_dir / "config.json").read_text())
        configs.append({**defaults, "env": row.env, "label": row.label, "seed": row.seed, **cfg})
        m = pd.read_csv(run_dir / "metrics.csv")
        m.insert(0, "seed", row.seed)
        m.insert(0, "label", row.label)
        m.insert(0, "env", row.env)
        metrics.append(m)
    studies: tuple[str, ...] = ()
    try:
        studies = tuple(json.loads((path / "study.json").read_text()).get("studies", ()))
    except (OSError, ValueError, AttributeError):
        pass
    return Study(path, ok, pd.DataFrame(configs), pd.concat(metrics, ignore_index=True), failed, studies)
