"""The training loop's public names, where scripts written for qbins <= 0.1 import them from.

The loop lives in ``qbins.training`` (one module per part of a run's lifecycle); this module
re-exports its public API unchanged: ``train``, ``train_population``, ``collect``, ``update``,
``evaluate``, ``summarise`` and the rest of ``qbins.training.__all__``.
"""

from qbins.training import *  # noqa: F403
from qbins.training import __all__  # noqa: F401
