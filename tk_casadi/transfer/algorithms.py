"""One registry of the transfer algorithms and baselines, as ``training_set`` hooks.

Every algorithm runs on the same :class:`~tk_casadi.learner.Learner` loop with the same
learner settings, seed and episode budget; they differ only in

* the first target episode: the source policy (``theta0``) for every transfer method,
  uniformly random actions for PILCO from scratch;
* the data the dynamics GP is fitted on each episode (the ``training_set`` hook), and,
  for QTL, where the hyper-parameter fit starts.

With ``m`` source rows and ``n_real`` real target rows gathered so far (``n_real = t n``
after ``t`` target episodes of ``n`` steps):

==================  ====================================================================
name                training set of an episode
==================  ====================================================================
pilco               real rows only (first episode random)
qtl                 real rows only; hyper-parameter fit starts from the source model's
transfer_all        real rows + all ``m`` source rows as they are
simple_filter       real rows + ``max(m - n_real, 0)`` source rows chosen by the naive
                    filter, untransformed
lazaric_filter      the same with Lazaric's filter
tk_all              real rows + all ``m`` source rows turned into prototypes
tk_simple           real rows + ``max(m - n_real, 0)`` prototypes, naive filter
tk_laza             real rows + ``max(m - n_real, 0)`` prototypes, Lazaric's filter
tk_*_residual       as ``tk_*`` with the residual reading of Algorithm 2
tk_*_weighted       as ``tk_*_residual``, each prototype row with its own extra noise
                    variance (:attr:`Prototypes.variances`) in the target GP, so that a
                    prototype far from the target data weighs less than a real row
tk_multi_*          real rows + ``max(m - n_real, 0)`` prototypes from several sources
                    (:mod:`~tk_casadi.transfer.multi`; ``m`` the smallest source's rows),
                    Lazaric's filter, residual reading, one row per selection rule
==================  ====================================================================

The ``tk_*`` rows use Algorithm 2 as printed (``reading="paper"``). Every row but the
``tk_multi_*`` ones takes one source; those take one or more, and their first target
episode runs the first source's policy.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tk_casadi.errors import OptionError
from tk_casadi.gp import GPFitOptions, GPModel
from tk_casadi.learner import TrainingData
from tk_casadi.transfer.filters import lazaric_filter, naive_filter
from tk_casadi.transfer.multi import generate_prototypes_each, generate_prototypes_multi
from tk_casadi.transfer.prototypes import fit_source_model, generate_prototypes

__all__ = [
    "ALGORITHMS",
    "PAPER_ROWS",
    "Algorithm",
    "FilteredSourceSet",
    "MULTI_ROWS",
    "MultiPrototypeSet",
    "PrototypeSet",
    "QTLSet",
    "SourceRowsSet",
    "as_sources",
    "get_algorithm",
    "prototype_count",
]


def prototype_count(m: int, n_real: int) -> int:
    """Synthetic rows kept beside ``n_real`` real ones so that ``m`` rows are used in all:
    ``max(m - n_real, 0)`` (``m - t n`` at episode ``t``, none once ``t n >= m``)."""
    if m < 0 or n_real < 0:
        raise OptionError(f"m and n_real must be >= 0, got {m} and {n_real}")
    return max(int(m) - int(n_real), 0)


def _stack(real_x, real_y, extra_x, extra_y, extra_noise=None) -> TrainingData:
    """Real rows first, then the extra ones; ``extra_noise`` (k, E): the extra rows' own
    noise variances (the real rows get 0), or None for an ordinary GP."""
    row_noise = None
    if extra_noise is not None:
        row_noise = np.vstack([np.zeros((len(real_x), np.shape(real_y)[1])), extra_noise])
    return TrainingData(np.vstack([real_x, extra_x]), np.vstack([real_y, extra_y]),
                        n_prototypes=int(len(extra_x)), row_noise=row_noise)


class QTLSet:
    """QTL: real rows only, the GP fit starting from the source hyper-parameters."""

    def __init__(self, source_log_hyp: np.ndarray) -> None:
        self.log_hyp = np.array(source_log_hyp, dtype=float)

    def __call__(self, inputs, targets, episode) -> TrainingData:
        return TrainingData(inputs, targets, init_log_hyp=self.log_hyp)


class SourceRowsSet:
    """Transfer-all: real rows plus every source row, untransformed."""

    def __init__(self, source_inputs: np.ndarray, source_targets: np.ndarray) -> None:
        self.X, self.Y = np.asarray(source_inputs, float), np.asarray(source_targets, float)

    def __call__(self, inputs, targets, episode) -> TrainingData:
        return _stack(inputs, targets, self.X, self.Y)


class FilteredSourceSet:
    """The filters alone: ``m - n_real`` filtered source rows, untransformed."""

    def __init__(self, source_inputs, source_targets, filter: str, rng: np.random.Generator,
                 scale=None, lazaric_options: dict | None = None) -> None:
        if filter not in ("naive", "lazaric"):
            raise OptionError(f"filter must be 'naive' or 'lazaric', got {filter!r}")
        self.X, self.Y = np.asarray(source_inputs, float), np.asarray(source_targets, float)
        self.filter, self.rng, self.scale = filter, rng, scale
        self.lazaric_options = lazaric_options or {}

    def __call__(self, inputs, targets, episode) -> TrainingData:
        k = prototype_count(len(self.X), len(inputs))
        if k == 0:
            return TrainingData(inputs, targets)
        if self.filter == "naive":
            idx = naive_filter(self.X, inputs, k, scale=self.scale)
        else:
            idx = lazaric_filter(self.X, self.Y, inputs, targets, k, self.rng,
                                 **self.lazaric_options)
        return _stack(inputs, targets, self.X[idx], self.Y[idx])


class PrototypeSet:
    """Trapper Keeper (Algorithm 1): real rows plus prototypes regenerated every episode.

    ``f_source`` is fitted once, on the first call (from ``source_log_hyp`` when given),
    and reused: the source data do not change within a run. ``weighted``: the prototype
    rows carry their :attr:`~tk_casadi.transfer.Prototypes.variances` as extra noise in
    the target GP (a heteroscedastic fit), instead of counting as real rows.
    """

    def __init__(self, source_inputs, source_targets, filter: str, reading: str,
                 rng: np.random.Generator, gp_options: GPFitOptions | None = None,
                 source_log_hyp=None, scale=None, lazaric_options: dict | None = None,
                 weighted: bool = False) -> None:
        self.X, self.Y = np.asarray(source_inputs, float), np.asarray(source_targets, float)
        self.filter, self.reading, self.rng = filter, reading, rng
        self.weighted = bool(weighted)
        self.gp_options, self.scale = gp_options, scale
        self.source_log_hyp = source_log_hyp
        self.lazaric_options = lazaric_options
        self.f_source: GPModel | None = None
        self.history: list[dict] = []  # per call: episode, k, seconds

    def __call__(self, inputs, targets, episode) -> TrainingData:
        t0 = time.perf_counter()
        m = len(self.X)
        k = m if self.filter == "all" else prototype_count(m, len(inputs))
        if k == 0:
            self.history.append({"episode": int(episode), "k": 0, "seconds": 0.0})
            return TrainingData(inputs, targets)
        if self.f_source is None:
            self.f_source = fit_source_model(self.X, self.Y, self.gp_options,
                                             init_log_hyp=self.source_log_hyp)
        protos = generate_prototypes(self.X, self.Y, inputs, targets,
                                     None if self.filter == "all" else k, filter=self.filter,
                                     rng=self.rng, gp_options=self.gp_options,
                                     reading=self.reading, f_source=self.f_source,
                                     scale=self.scale, lazaric_options=self.lazaric_options)
        entry = {"episode": int(episode), "k": protos.k, "seconds": time.perf_counter() - t0}
        if self.weighted:
            sd = np.sqrt(protos.variances)
            entry["prototype_std"] = {"median": np.median(sd, axis=0).tolist(),
                                      "max": sd.max(axis=0).tolist()}
        self.history.append(entry)
        return _stack(inputs, targets, protos.inputs, protos.targets,
                      protos.variances if self.weighted else None)


class MultiPrototypeSet:
    """Trapper Keeper from several sources: real rows plus ``max(m - n_real, 0)``
    prototypes drawn by a selection rule (:func:`generate_prototypes_multi`), ``m`` the
    smallest source's row count (so every rule can fill the set, and the training set
    is no larger than a single-source row's). Each ``f_source`` is fitted once, on the
    first call (from its source's hyper-parameters), and reused."""

    def __init__(self, sources, filter: str, rule: str, rng: np.random.Generator,
                 gp_options: GPFitOptions | None = None, source_log_hyps=None,
                 scale=None, lazaric_options: dict | None = None) -> None:
        self.sources = [(np.asarray(X, float), np.asarray(Y, float)) for X, Y in sources]
        self.filter, self.rule, self.rng = filter, rule, rng
        self.gp_options, self.scale = gp_options, scale
        self.source_log_hyps = (list(source_log_hyps) if source_log_hyps is not None
                                else [None] * len(self.sources))
        self.lazaric_options = lazaric_options
        self.f_sources: list[GPModel] | None = None
        self.history: list[dict] = []  # per call: episode, k, counts, loo_error, seconds

    @property
    def m(self) -> int:
        return min(len(X) for X, _ in self.sources)

    def __call__(self, inputs, targets, episode) -> TrainingData | tuple[TrainingData, ...]:
        """The training set of this episode; under the ``"optimistic"`` rule one candidate
        per source (while prototypes are due), of which the learner runs the policy that
        its search predicts best (:class:`~tk_casadi.learner.Learner`)."""
        t0 = time.perf_counter()
        k = prototype_count(self.m, len(inputs))
        if k == 0:
            self.history.append({"episode": int(episode), "k": 0, "seconds": 0.0})
            return TrainingData(inputs, targets)
        if self.f_sources is None:
            self.f_sources = [fit_source_model(X, Y, self.gp_options, init_log_hyp=h)
                              for (X, Y), h in zip(self.sources, self.source_log_hyps,
                                                   strict=True)]
        if self.rule == "optimistic":
            sets = generate_prototypes_each(self.sources, inputs, targets, k,
                                            filter=self.filter, rng=self.rng,
                                            gp_options=self.gp_options,
                                            f_sources=self.f_sources, scale=self.scale,
                                            lazaric_options=self.lazaric_options)
            # the learner searches each and runs the best; its record says which
            self.history.append({"episode": int(episode), "k": k, "candidates": len(sets),
                                 "loo_error": sets[0].loo_error.tolist(),
                                 "seconds": time.perf_counter() - t0})
            return tuple(_stack(inputs, targets, p.inputs, p.targets) for p in sets)
        protos = generate_prototypes_multi(self.sources, inputs, targets, k,
                                           rule=self.rule, filter=self.filter, rng=self.rng,
                                           gp_options=self.gp_options,
                                           f_sources=self.f_sources, scale=self.scale,
                                           lazaric_options=self.lazaric_options)
        self.history.append({"episode": int(episode), "k": protos.k,
                             "counts": protos.counts.tolist(),
                             "loo_error": protos.loo_error.tolist(),
                             "seconds": time.perf_counter() - t0})
        return _stack(inputs, targets, protos.inputs, protos.targets)


def as_sources(source) -> tuple:
    """One source artefact or a sequence of them, as a tuple."""
    if isinstance(source, (list, tuple)):
        return tuple(source)
    return (source,)


@dataclass(frozen=True)
class Algorithm:
    """One row of the comparison.

    Attributes
    ----------
    name : registry key
    label : the paper's name for the row
    source_policy : whether the first target episode runs the source policy
    kind : ``"pilco"``, ``"qtl"``, ``"source_rows"``, ``"filtered"``, ``"prototypes"``
        or ``"multi"`` (several sources)
    filter : ``"naive"``, ``"lazaric"``, ``"all"`` or None
    reading : ``"paper"``, ``"residual"`` or None
    rule : the selection rule of a ``"multi"`` row, else None
    weighted : whether the prototype rows carry their own noise variances in the target
        GP (``"prototypes"`` rows only)
    """

    name: str
    label: str
    source_policy: bool
    kind: str
    filter: str | None = None
    reading: str | None = None
    rule: str | None = None
    weighted: bool = False

    @property
    def multi_source(self) -> bool:
        """Whether the row takes several sources."""
        return self.kind == "multi"

    def training_set(self, source, rng: np.random.Generator,
                     gp_options: GPFitOptions | None = None,
                     scale=None) -> Callable | None:
        """The Learner hook of this algorithm for a source artefact, or for a sequence of
        them for a multi-source row (None for PILCO). OptionError when a single-source
        row is given several sources."""
        sources = as_sources(source)
        if self.kind == "multi":
            return MultiPrototypeSet([(s.inputs, s.targets) for s in sources], self.filter,
                                     self.rule, rng, gp_options=gp_options,
                                     source_log_hyps=[s.log_hyp for s in sources],
                                     scale=scale)
        if len(sources) != 1:
            raise OptionError(f"algorithm {self.name!r} takes one source, got "
                              f"{len(sources)}; the multi-source rows are {list(MULTI_ROWS)}")
        source = sources[0]
        if self.kind == "pilco":
            return None
        if self.kind == "qtl":
            return QTLSet(source.log_hyp)
        if self.kind == "source_rows":
            return SourceRowsSet(source.inputs, source.targets)
        if self.kind == "filtered":
            return FilteredSourceSet(source.inputs, source.targets, self.filter, rng,
                                     scale=scale)
        return PrototypeSet(source.inputs, source.targets, self.filter, self.reading, rng,
                            gp_options=gp_options, source_log_hyp=source.log_hyp,
                            scale=scale, weighted=self.weighted)


_ROWS = [
    Algorithm("pilco", "PILCO", False, "pilco"),
    Algorithm("qtl", "QTL", True, "qtl"),
    Algorithm("transfer_all", "Transfer all", True, "source_rows"),
    Algorithm("simple_filter", "Simple filter", True, "filtered", "naive"),
    Algorithm("lazaric_filter", "Lazaric's filter", True, "filtered", "lazaric"),
    Algorithm("tk_all", "TK_all", True, "prototypes", "all", "paper"),
    Algorithm("tk_simple", "TK_simple", True, "prototypes", "naive", "paper"),
    Algorithm("tk_laza", "TK_laza", True, "prototypes", "lazaric", "paper"),
    Algorithm("tk_all_residual", "TK_all (residual)", True, "prototypes", "all", "residual"),
    Algorithm("tk_simple_residual", "TK_simple (residual)", True, "prototypes", "naive",
              "residual"),
    Algorithm("tk_laza_residual", "TK_laza (residual)", True, "prototypes", "lazaric",
              "residual"),
    Algorithm("tk_simple_weighted", "TK_simple (weighted)", True, "prototypes", "naive",
              "residual", weighted=True),
    Algorithm("tk_laza_weighted", "TK_laza (weighted)", True, "prototypes", "lazaric",
              "residual", weighted=True),
    Algorithm("tk_multi_proportional", "TK multi (proportional)", True, "multi", "lazaric",
              "residual", "proportional"),
    Algorithm("tk_multi_certainty", "TK multi (certainty)", True, "multi", "lazaric",
              "residual", "certainty"),
    Algorithm("tk_multi_best_fit", "TK multi (best fit)", True, "multi", "lazaric",
              "residual", "best_fit"),
    Algorithm("tk_multi_optimistic", "TK multi (optimistic)", True, "multi", "lazaric",
              "residual", "optimistic"),
]

#: every algorithm by name, in table order
ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in _ROWS}
#: the rows that take several sources; the first is the default one (``DEFAULT_RULE``)
MULTI_ROWS = ("tk_multi_best_fit", "tk_multi_proportional", "tk_multi_certainty",
              "tk_multi_optimistic")
#: the eight rows of the paper's Table 1
PAPER_ROWS = ("pilco", "qtl", "transfer_all", "simple_filter", "lazaric_filter", "tk_all",
              "tk_simple", "tk_laza")


def get_algorithm(name: str) -> Algorithm:
    """The registered algorithm ``name`` (OptionError listing the names otherwise)."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise OptionError(f"unknown algorithm {name!r}; registered: {list(ALGORITHMS)}") from None
