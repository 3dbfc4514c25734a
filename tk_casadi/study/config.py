"""A study's configuration: plant, source, targets, algorithms, seeds and budgets.

A :class:`StudyConfig` is everything that determines a study's numbers; the grid of runs
(target x algorithm x seed) and each run's result file follow from it. Frozen dataclasses
validated with :class:`tk_casadi.validation.Fields`; plant names and parameter names are
checked against the plant registry (:mod:`models`), so a misspelt name fails when the
configuration is made, not hours into a study.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from tk_casadi.errors import OptionError, OptionTypeError
from tk_casadi.transfer.algorithms import ALGORITHMS, PAPER_ROWS
from tk_casadi.validation import Fields, check_int

__all__ = ["Budgets", "LearnedSource", "Row", "StoredSource", "StudyConfig", "Target",
           "check_plant"]


def check_plant(name: str, params: Mapping[str, float], owner: str) -> None:
    """OptionError unless ``name`` is a registered plant and ``params`` are its fields."""
    import models

    if name not in models.registered():
        raise OptionError(f"{owner}: no plant named {name!r}; registered plants: "
                          f"{list(models.registered())}")
    fields = {f.name for f in dataclasses.fields(models.default_params(name))}
    unknown = sorted(set(params) - fields)
    if unknown:
        raise OptionError(f"{owner}: plant {name!r} has no parameter(s) {unknown}; its "
                          f"parameters are {sorted(fields)}")


def _params(f: Fields, name: str) -> None:
    value = getattr(f.obj, name)
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise OptionTypeError(f"{f.qualified(name)} must be a mapping of parameter names to "
                              f"values, got {value!r}")
    object.__setattr__(f.obj, name, dict(value))


@dataclass(frozen=True)
class StoredSource:
    """A source artefact that exists already.

    Attributes
    ----------
    shipped : str or None
        Name of an artefact shipped in the package (``tk_casadi/data/<name>``), e.g.
        ``"cartpole_source"`` (see :func:`tk_casadi.transfer.artifact.shipped_source`).
    path : str or None
        Directory of a stored artefact (exactly one of ``shipped`` and ``path``).
    """

    shipped: str | None = None
    path: str | None = None

    def __post_init__(self) -> None:
        f = Fields(self)
        f.require((self.shipped is None) != (self.path is None),
                  f"needs exactly one of shipped and path, got shipped={self.shipped!r}, "
                  f"path={self.path!r}")
        for name in ("shipped", "path"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise OptionTypeError(f"{f.qualified(name)} must be a non-empty string, "
                                      f"got {v!r}")


@dataclass(frozen=True)
class LearnedSource:
    """Learn the source first (PILCO from scratch), as the first run of the study.

    The artefact is cached in the study folder (``source/``) with a result file
    (``source.json``) holding these settings, so a rerun reuses it. Settings are those of
    :func:`tk_casadi.transfer.runner.source_options` (iteration budgets only, so that the
    source is reproducible from its seed).

    Attributes
    ----------
    params : dict, parameter overrides of the source plant (``StudyConfig.plant``)
    seed : int, seed of the source run
    episodes : int, controlled source episodes (>= 1)
    random_episodes : int, random-action episodes first (>= 1)
    n_basis : int, RBF basis functions of the policy (the targets use the same policy)
    max_iter : int, IPOPT iterations per policy search
    horizon : int or None, planning horizon (default: the plant's episode)
    episode_steps : int or None, steps per episode (default: the plant's)
    gp_max_iter : int or None, iterations of each GP hyper-parameter fit (None: the
        default of :class:`~tk_casadi.gp.GPFitOptions`); the targets inherit it
    policy : ``"rbf"`` (paper eq. 8) or ``"linear"`` (PILCO's ``conlin``); the targets
        use the same policy class
    init : ``"random"`` (PILCO: random actions first) or ``"autopilot"`` (the first
        policy is a clone of the LQR autopilot of :mod:`models.autopilot`, see
        :meth:`~tk_casadi.learner.Learner.imitate`; aircraft only; ``random_episodes``
        is then unused)
    n_inducing : int or None, inducing inputs of the sparse GP above 300 training rows
        (None: :class:`~tk_casadi.learner.LearnerOptions`' default, 300); the targets
        inherit it
    """

    params: dict = field(default_factory=dict)
    seed: int = 0
    episodes: int = 6
    random_episodes: int = 1
    n_basis: int = 50
    max_iter: int = 100
    horizon: int | None = None
    episode_steps: int | None = None
    gp_max_iter: int | None = None
    policy: str = "rbf"
    init: str = "random"
    n_inducing: int | None = None

    def __post_init__(self) -> None:
        f = Fields(self)
        _params(f, "params")
        f.integer("seed", minimum=0)
        f.integer("episodes", "random_episodes", "n_basis", "max_iter", minimum=1)
        f.integer("horizon", "episode_steps", "gp_max_iter", "n_inducing", minimum=1,
                  optional=True)
        f.require(self.policy in ("rbf", "linear"),
                  f"must be 'rbf' or 'linear', got {self.policy!r}", field="policy")
        f.require(self.init in ("random", "autopilot"),
                  f"must be 'random' or 'autopilot', got {self.init!r}", field="init")

    def options_kwargs(self) -> dict:
        """Keyword arguments of :func:`~tk_casadi.transfer.runner.source_options`, and
        ``gp_max_iter`` and ``init``."""
        return {"episodes": self.episodes, "random_episodes": self.random_episodes,
                "n_basis": self.n_basis, "max_iter": self.max_iter, "horizon": self.horizon,
                "episode_steps": self.episode_steps, "gp_max_iter": self.gp_max_iter,
                "policy": self.policy, "n_inducing": self.n_inducing, "init": self.init}


@dataclass(frozen=True)
class Target:
    """One target task (a column group of the paper's tables).

    Attributes
    ----------
    name : str, short label used in tables and file names (letters, digits, ``._-``)
    plant : str, registered plant name
    params : dict, parameter overrides; when ``plant`` is the source's plant they apply on
        top of the source's parameters (so only the changed ones are given)
    label : str, column heading (default ``name``)
    """

    name: str
    plant: str
    params: dict = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        f = Fields(self)
        f.require(isinstance(self.name, str) and self.name != ""
                  and all(c.isalnum() or c in "._-" for c in self.name),
                  f"must be a non-empty name of letters, digits and ._-, got {self.name!r}",
                  field="name")
        _params(f, "params")
        if not self.label:
            object.__setattr__(self, "label", self.name)


def _file_name(value) -> bool:
    return isinstance(value, str) and value != "" and all(
        c.isalnum() or c in "._-" for c in value)


@dataclass(frozen=True)
class Row:
    """A row of a study with several sources: an algorithm on a named set of sources.

    Attributes
    ----------
    name : str, the row's name in tables and result files (letters, digits, ``._-``)
    algorithm : str, a name of :data:`tk_casadi.transfer.algorithms.ALGORITHMS`
    sources : tuple of str, names in :attr:`StudyConfig.sources` (empty: the study's
        ``source``); several only for a multi-source algorithm, whose first target
        episode runs the first one's policy
    label : str, the row's heading (default ``name``)
    """

    name: str
    algorithm: str
    sources: tuple[str, ...] = ()
    label: str = ""

    def __post_init__(self) -> None:
        f = Fields(self)
        f.require(_file_name(self.name), f"must be a non-empty name of letters, digits and "
                  f"._-, got {self.name!r}", field="name")
        f.require(self.algorithm in ALGORITHMS, f"unknown algorithm {self.algorithm!r}; "
                  f"registered: {list(ALGORITHMS)}", field="algorithm")
        if isinstance(self.sources, str) or not all(isinstance(x, str) for x in self.sources):
            raise OptionTypeError(f"{f.qualified('sources')} must be a sequence of source "
                                  f"names, got {self.sources!r}")
        object.__setattr__(self, "sources", tuple(self.sources))
        f.require(len(self.sources) <= 1 or ALGORITHMS[self.algorithm].multi_source,
                  f"algorithm {self.algorithm!r} takes one source, got {list(self.sources)}",
                  field="sources")
        if not self.label:
            object.__setattr__(self, "label", self.name)


@dataclass(frozen=True)
class Budgets:
    """The target runs' budgets, overriding the source run's settings.

    Attributes
    ----------
    max_iter : int or None, IPOPT iterations per policy search (None: the source's)
    horizon : int or None, planning horizon (None: the source's)
    episode_steps : int or None, steps per target episode (None: the source's)
    gp_max_iter : int or None, iterations of each GP hyper-parameter fit (None: the source's)
    """

    max_iter: int | None = None
    horizon: int | None = None
    episode_steps: int | None = None
    gp_max_iter: int | None = None

    def __post_init__(self) -> None:
        Fields(self).integer("max_iter", "horizon", "episode_steps", "gp_max_iter", minimum=1,
                             optional=True)


@dataclass(frozen=True)
class StudyConfig:
    """A study: every algorithm on every target, several seeds each.

    Attributes
    ----------
    name : str, the study's name (report title, default folder)
    plant : str, the source plant
    source : StoredSource or LearnedSource
    targets : tuple of Target
    algorithms : tuple of str, names of :data:`tk_casadi.transfer.algorithms.ALGORITHMS`
        (default: the paper's eight rows)
    seeds : tuple of int, one run per seed, algorithm and target (default 0..4)
    episodes : int, controlled target episodes after the first (``episodes + 1`` in all)
    m : int or None, source rows used (the first ``m`` in source-episode order; None: all)
    budgets : Budgets
    reference : str or None, a reference row computed on each target: ``"autopilot"``
        (the LQR autopilot of :mod:`models.autopilot`, one episode per seed)
    paper : dict, the paper's numbers, ``{target: {algorithm or "reference": [R, P, T]}}``
        as printed (strings; ``"-"`` and ``"NC"`` kept)
    paper_table : str, where ``paper`` comes from (e.g. "Table 1")
    notes : tuple of str, settings chosen where the paper is silent (printed in the report)
    sources : dict, further named sources, ``{name: StoredSource}`` (a study of several
        sources; ``source`` stays the one whose parameters the targets start from and
        whose settings the target runs take)
    rows : tuple of Row; when given, the study's rows are these (``algorithms`` becomes
        their names), each an algorithm on its own sources
    """

    name: str
    plant: str
    source: StoredSource | LearnedSource
    targets: tuple[Target, ...]
    algorithms: tuple[str, ...] = PAPER_ROWS
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    episodes: int = 8
    m: int | None = None
    budgets: Budgets = field(default_factory=Budgets)
    reference: str | None = None
    paper: dict = field(default_factory=dict)
    paper_table: str = ""
    notes: tuple[str, ...] = ()
    sources: dict = field(default_factory=dict)
    rows: tuple[Row, ...] = ()

    def __post_init__(self) -> None:
        f = Fields(self)
        self._check_rows(f)
        f.require(isinstance(self.name, str) and self.name != "", "must be a non-empty "
                  f"string, got {self.name!r}", field="name")
        if not isinstance(self.source, (StoredSource, LearnedSource)):
            raise OptionTypeError(f"{f.qualified('source')} must be a StoredSource or a "
                                  f"LearnedSource, got {type(self.source).__name__}")
        for name, cls in (("targets", Target), ("algorithms", str), ("notes", str)):
            v = getattr(self, name)
            if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) or not all(
                    isinstance(x, cls) for x in v):
                raise OptionTypeError(f"{f.qualified(name)} must be a sequence of "
                                      f"{cls.__name__}, got {v!r}")
            object.__setattr__(self, name, tuple(v))
        f.require(len(self.targets) > 0, "must name at least one target", field="targets")
        names = [t.name for t in self.targets]
        f.require(len(set(names)) == len(names), f"has repeated names {names}",
                  field="targets")
        f.require(len(self.algorithms) > 0, "must name at least one algorithm",
                  field="algorithms")
        unknown = [a for a in self.algorithms if a not in ALGORITHMS
                   and a not in {r.name for r in self.rows}]
        f.require(not unknown, f"has unknown name(s) {unknown}; registered: "
                  f"{list(ALGORITHMS)}", field="algorithms")
        f.require(len(set(self.algorithms)) == len(self.algorithms),
                  f"has repeated names {list(self.algorithms)}", field="algorithms")
        if isinstance(self.seeds, (str, bytes)) or not isinstance(self.seeds, Sequence):
            raise OptionTypeError(f"{f.qualified('seeds')} must be a sequence of integers, "
                                  f"got {self.seeds!r}")
        seeds = tuple(check_int(s, f"{f.qualified('seeds')}[{i}]", minimum=0)
                      for i, s in enumerate(self.seeds))
        object.__setattr__(self, "seeds", seeds)
        f.require(len(seeds) > 0 and len(set(seeds)) == len(seeds),
                  f"must be distinct and at least one, got {list(seeds)}", field="seeds")
        f.integer("episodes", minimum=1)
        f.integer("m", minimum=2, optional=True)
        f.instance("budgets", Budgets)
        f.require(self.reference in (None, "autopilot"),
                  f"must be None or 'autopilot', got {self.reference!r}", field="reference")
        if not isinstance(self.paper, Mapping):
            raise OptionTypeError(f"{f.qualified('paper')} must be a mapping, got "
                                  f"{self.paper!r}")
        check_plant(self.plant, getattr(self.source, "params", {}), f.qualified("source"))
        for t in self.targets:
            check_plant(t.plant, t.params, f"{f.qualified('targets')}[{t.name!r}]")

    def _check_rows(self, f: Fields) -> None:
        """Validate ``sources`` and ``rows``; with rows, ``algorithms`` is their names."""
        if not isinstance(self.sources, Mapping) or not all(
                _file_name(k) and isinstance(v, StoredSource)
                for k, v in self.sources.items()):
            raise OptionTypeError(f"{f.qualified('sources')} must map names (letters, "
                                  f"digits, ._-) to StoredSource, got {self.sources!r}")
        object.__setattr__(self, "sources", dict(self.sources))
        if isinstance(self.rows, (str, bytes)) or not isinstance(self.rows, Sequence) or \
                not all(isinstance(r, Row) for r in self.rows):
            raise OptionTypeError(f"{f.qualified('rows')} must be a sequence of Row, got "
                                  f"{self.rows!r}")
        object.__setattr__(self, "rows", tuple(self.rows))
        for r in self.rows:
            unknown = [n for n in r.sources if n not in self.sources]
            f.require(not unknown, f"row {r.name!r} names unknown source(s) {unknown}; "
                      f"sources: {list(self.sources)}", field="rows")
        if self.rows:
            object.__setattr__(self, "algorithms", tuple(r.name for r in self.rows))

    def row(self, name: str) -> Row:
        """The row ``name``: a :class:`Row` of ``rows``, or the algorithm of that name on
        the study's ``source``."""
        for r in self.rows:
            if r.name == name:
                return r
        return Row(name, name)

    def select(self, seeds: Sequence[int] | None = None,
               algorithms: Sequence[str] | None = None,
               targets: Sequence[str] | None = None) -> StudyConfig:
        """A copy on a part of the grid (None keeps an axis); unknown names raise."""
        changes: dict = {}
        if seeds is not None:
            changes["seeds"] = tuple(seeds)
        if algorithms is not None:
            changes["algorithms"] = tuple(algorithms)
            if self.rows:
                known = {r.name: r for r in self.rows}
                unknown = [a for a in algorithms if a not in known]
                if unknown:
                    raise OptionError(f"study {self.name!r} has no row(s) {unknown}; its "
                                      f"rows are {list(known)}")
                changes["rows"] = tuple(known[a] for a in algorithms)
        if targets is not None:
            by_name = {t.name: t for t in self.targets}
            unknown = [t for t in targets if t not in by_name]
            if unknown:
                raise OptionError(f"study {self.name!r} has no target(s) {unknown}; its "
                                  f"targets are {list(by_name)}")
            changes["targets"] = tuple(by_name[t] for t in targets)
        return dataclasses.replace(self, **changes)

    def with_episodes(self, episodes: int) -> StudyConfig:
        """A copy with ``episodes`` controlled target episodes per run (after the first),
        and a note saying so (the study's own notes state its default count). The runs'
        configurations include the count, so a folder's runs of another count are not
        reused."""
        if episodes == self.episodes:
            return self
        note = (f"target episodes set to 1 + {episodes} per run (the study's default is "
                f"1 + {self.episodes})")
        return dataclasses.replace(self, episodes=episodes, notes=self.notes + (note,))

    def to_dict(self) -> dict:
        """The configuration as plain JSON-able data (the source's kind included)."""
        d = dataclasses.asdict(self)
        d["source"] = {"kind": type(self.source).__name__, **d["source"]}
        for key in ("sources", "rows"):   # only studies of several sources have them
            if not d[key]:
                del d[key]
        return d
