"""qbins: classification critics for continuous-control RL (Kim 2025), with SAC, TD3, CTD4 baselines."""

from qbins.api import Run, load, make_config, resume, train, train_population
from qbins.config import Config
from qbins.errors import QbinsError
from qbins.training.callbacks import CallbackError, CallbackInfo

__all__ = [
    "CallbackError",
    "CallbackInfo",
    "Config",
    "QbinsError",
    "Run",
    "load",
    "make_config",
    "resume",
    "train",
    "train_population",
]
__version__ = "0.1.0"
