"""Trapper Keeper transfer (Munoz de Cote, Garcia & Morales 2016) and its baselines.

Modules, one concept each:

* :mod:`~tk_casadi.transfer.artifact` -- the source artefact (save / load / checks);
* :mod:`~tk_casadi.transfer.filters` -- the naive filter and Lazaric's filter;
* :mod:`~tk_casadi.transfer.prototypes` -- prototype generation (Algorithm 2, two readings);
* :mod:`~tk_casadi.transfer.algorithms` -- the registry of algorithms as Learner hooks;
* :mod:`~tk_casadi.transfer.metrics` -- R, P and T (paper eqs. 4-6) on a task's reward scale, and L;
* :mod:`~tk_casadi.transfer.runner` -- source runs and target runs of any algorithm.

The plant is always passed in; nothing here imports :mod:`models`.
"""

from tk_casadi.transfer.algorithms import ALGORITHMS, PAPER_ROWS, Algorithm, get_algorithm
from tk_casadi.transfer.artifact import (
    ArtifactChecksumError,
    ArtifactError,
    ArtifactFormatError,
    ArtifactMissingError,
    SourceArtifact,
    load_source,
    save_source,
    shipped_source,
)
from tk_casadi.transfer.filters import LazaricScores, lazaric_filter, lazaric_scores, naive_filter
from tk_casadi.transfer.metrics import RPT, learned_episode, rpt, task_scale
from tk_casadi.transfer.prototypes import Prototypes, fit_source_model, generate_prototypes
from tk_casadi.transfer.runner import TransferRun, run_source, run_transfer

__all__ = [
    "ALGORITHMS",
    "PAPER_ROWS",
    "RPT",
    "Algorithm",
    "ArtifactChecksumError",
    "ArtifactError",
    "ArtifactFormatError",
    "ArtifactMissingError",
    "LazaricScores",
    "Prototypes",
    "SourceArtifact",
    "TransferRun",
    "fit_source_model",
    "generate_prototypes",
    "get_algorithm",
    "lazaric_filter",
    "lazaric_scores",
    "learned_episode",
    "load_source",
    "naive_filter",
    "rpt",
    "run_source",
    "run_transfer",
    "save_source",
    "shipped_source",
    "task_scale",
]
