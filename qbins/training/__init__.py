"""The run lifecycle: how one run (or a population of seeds) trains, from its first env step to its
run directory. One loop serves every agent; each module has one reason to change:

- ``loop``: the loop itself (``train``, ``train_population``), signals and the step of every seed;
- ``members``: a population's members (one seed each) and how they are built or resumed;
- ``episodes``: collection (``collect``), the update (``update``), evaluation (``evaluate``), episodes;
- ``state``: the loop's counters, its clock, the RNG streams and the resume point (``resume.pt``);
- ``recording``: progress, metric rows, TensorBoard, the machine's load and the summary (``summarise``);
- ``rundir``: the run directory's files and an agent's checkpoint.

The public parts take public types only (``Config``, ``LoopState``, ``Clock``, an agent, a Gymnasium
env, ``ReplayBuffer``), so a custom loop can reuse them.
"""

from qbins.training.episodes import (
    EVAL_SEED_OFFSET,
    DivergedError,
    Episode,
    check_can_update,
    collect,
    evaluate,
    set_auto_support,
    step_bound,
    update,
)
from qbins.training.loop import Interrupted, train, train_population
from qbins.training.recording import Q_SEED_OFFSET, TEST_SEED_OFFSET, episode_stats, load_summary, summarise
from qbins.training.rundir import METRIC_COLUMNS, RESUME_FILE, RUN_FILES, checkpoint, load_into, prepare_run_dir
from qbins.training.state import Clock, LoopState, load_torch, seed_everything

__all__ = [
    "EVAL_SEED_OFFSET",
    "METRIC_COLUMNS",
    "Q_SEED_OFFSET",
    "RESUME_FILE",
    "RUN_FILES",
    "TEST_SEED_OFFSET",
    "Clock",
    "DivergedError",
    "Episode",
    "Interrupted",
    "LoopState",
    "check_can_update",
    "checkpoint",
    "collect",
    "episode_stats",
    "evaluate",
    "load_into",
    "load_summary",
    "load_torch",
    "prepare_run_dir",
    "seed_everything",
    "set_auto_support",
    "step_bound",
    "summarise",
    "train",
    "train_population",
    "update",
]
