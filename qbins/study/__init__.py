"""Studies: grids of (task, agent, seed) runs, resumable, on local processes or a Ray cluster."""

from qbins.study.grid import PRESETS, STUDIES, RunSpec, expand, parse_seeds
from qbins.study.runner import StudyResult, is_done, run_study

__all__ = ["PRESETS", "STUDIES", "RunSpec", "StudyResult", "expand", "is_done", "parse_seeds", "run_study"]
