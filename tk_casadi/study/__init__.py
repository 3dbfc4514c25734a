"""Studies: every algorithm x every target x several seeds, resumable, local or on Dask.

Modules, top first:

* :mod:`~tk_casadi.study.catalog` -- the paper's studies (``cartpole``, ``mountain_car``,
  ``helicopter``) as configurations, with the paper's Tables 1-3;
* :mod:`~tk_casadi.study.runner` -- :func:`run_study`: the grid of runs, one result file
  per run, resume, refusal of another study's folder;
* :mod:`~tk_casadi.study.report` -- tables (Markdown, CSV), learning curves, ``report.md``;
* :mod:`~tk_casadi.study.executors` -- local worker processes and Dask distributed;
* :mod:`~tk_casadi.study.progress` -- progress bar or log lines;
* :mod:`~tk_casadi.study.worker` -- what a worker runs (plants are built there by name);
* :mod:`~tk_casadi.study.config` -- :class:`StudyConfig` and its parts.

This is the layer (with the command line) where plants are chosen by name.
"""

from tk_casadi.study.catalog import STUDIES, get_study
from tk_casadi.study.config import Budgets, LearnedSource, StoredSource, StudyConfig, Target
from tk_casadi.study.executors import DaskExecutor, LocalExecutor
from tk_casadi.study.runner import StudyResult, make_executor, run_study

__all__ = [
    "STUDIES",
    "Budgets",
    "DaskExecutor",
    "LearnedSource",
    "LocalExecutor",
    "StoredSource",
    "StudyConfig",
    "StudyResult",
    "Target",
    "get_study",
    "make_executor",
    "run_study",
]
