"""A study's outputs: tables in the paper's layout, learning curves and ``report.md``.

* ``table.md``: R, P, T and L per algorithm (rows) and target (column groups), R, P and
  T as mean ± std over the seeds (std with ddof 0), T marked ``†`` for the seeds that
  settled at a failure (:attr:`~tk_casadi.transfer.runner.TransferRun.settled_at_failure`),
  L as the seeds that learned (of those whose L is
  known) with the 95 % Wilson interval and the median L of those; the best of each
  column in bold: the highest mean R and P, the lowest mean T among the cells where
  every seed converged and none at a failure, the most seeds learned;
* ``table.csv``: the same layout with numbers (``<target>_R_mean``, ``_R_std``, ...,
  ``_T_nc`` the number of seeds that did not converge, ``_T_marked``,
  ``_learned``, ``_L_known``, ``_learned_low``, ``_learned_high``, ``_L_median``,
  ``_seeds``);
* ``runs.csv``: one row per run (R, P, T, whether P is below the success level and
  whether T settled at a failure, L, wall time, the rewards, the per-episode success
  flags);
* ``paired.csv``: every row's runs beside PILCO's on the same target and seed (R, L, L
  censored at the budget, the differences, whether both started from the seed's common
  initial states); ``paired_summary.csv``: per target, row and measure (R, L) the mean
  paired difference to PILCO, its 95 % percentile bootstrap interval, the exact sign-flip
  p-value and the verdict (:class:`PairedDifference`);
* ``multi_source.csv`` (a study with multi-source rows): each multi-source row's R
  against the best single-source row in hindsight, the average single source and the same
  rule on fewer sources, paired by seed (:func:`multi_source_comparisons`);
* ``curves.png``: per target, the mean reward per episode of each algorithm (top) and its
  standard deviation over the seeds (bottom), like the paper's Figures 2-4;
* ``report.md``: every setting, our table, the paper's, both side by side per target, the
  paired comparison with PILCO (per target: the differences with their verdicts, then the
  per-seed table), the curves and the wall times.
"""

from __future__ import annotations

import csv
import io
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.results import create_temporary, versions
from tk_casadi.study.progress import format_seconds
from tk_casadi.transfer.algorithms import ALGORITHMS
from tk_casadi.transfer.metrics import wilson_interval
from tk_casadi.transfer.report import MARK, MEASURES_NOTE

__all__ = ["BASELINE", "Cell", "ESTABLISHED_NOTE", "LearnedCell", "PairedDifference",
           "PairedSeed", "best_cells", "censored_L", "established_mark", "markdown_table",
           "multi_source_comparisons", "paired_seeds", "paired_summary", "paper_table",
           "read_table_csv", "side_by_side", "summarise", "write_outputs"]


@dataclass(frozen=True)
class Cell:
    """Mean, standard deviation (ddof 0) and count of one measure over seeds.

    ``nc`` counts the seeds without a value (T not converged); ``marked`` the seeds whose
    value is marked (T only: converged to a failure, shown as ``†``).
    """

    mean: float | None
    std: float | None
    n: int
    nc: int = 0
    marked: int = 0

    @classmethod
    def of(cls, values, marked: int = 0) -> Cell:
        nums = [float(v) for v in values if v is not None]
        nc = len(values) - len(nums)
        if not nums:
            return cls(None, None, 0, nc)
        return cls(float(np.mean(nums)), float(np.std(nums)), len(nums), nc, marked)

    def text(self, digits: int = 2) -> str:
        if self.mean is None:
            return "NC" if self.nc else "-"
        if self.n == 1:
            body = (f"{self.mean:.0f}" if digits < 2 and float(self.mean).is_integer()
                    else f"{self.mean:.{digits}f}")
        else:
            body = f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"
        notes = ([f"{self.nc} NC"] if self.nc else []) + (
            [f"{self.marked} {MARK}"] if self.marked else [])
        return body + (f" ({', '.join(notes)})" if notes else "")


@dataclass(frozen=True)
class LearnedCell:
    """L over seeds: ``learned`` of the ``known`` seeds whose L is known have one, with the
    95 % Wilson interval of that fraction and the median L of those that learned;
    ``unknown`` seeds ran before episodes recorded success."""

    learned: int
    known: int
    unknown: int = 0
    median: float | None = None

    @classmethod
    def of(cls, runs) -> LearnedCell:
        ls = [r.L for r in runs if r.L_known]
        done = [v for v in ls if v is not None]
        return cls(len(done), len(ls), len(runs) - len(ls),
                   float(np.median(done)) if done else None)

    @property
    def interval(self) -> tuple[float, float] | None:
        return wilson_interval(self.learned, self.known) if self.known else None

    @property
    def fraction(self) -> float | None:
        return self.learned / self.known if self.known else None

    def text(self) -> str:
        if not self.known:
            return f"? ({self.unknown} unknown)" if self.unknown else "-"
        lo, hi = self.interval
        body = f"{self.learned}/{self.known} ({lo:.2f}-{hi:.2f})"
        if self.median is not None:
            body += f", median {self.median:g}"
        return body + (f" ({self.unknown} ?)" if self.unknown else "")


def summarise(result) -> dict:
    """``{(target, algorithm): {"R": Cell, "P": Cell, "T": Cell, "L": LearnedCell,
    "seeds": n}}`` of the runs on disk."""
    out = {}
    for t in result.config.targets:
        for a in result.config.algorithms:
            runs = [result.runs[(t.name, a, s)] for s in result.config.seeds
                    if (t.name, a, s) in result.runs]
            if not runs:
                continue
            marked = sum(r.settled_at_failure for r in runs)
            out[(t.name, a)] = {"R": Cell.of([r.rpt.R for r in runs]),
                                "P": Cell.of([r.rpt.P for r in runs]),
                                "T": Cell.of([r.rpt.T for r in runs], marked),
                                "L": LearnedCell.of(runs), "seeds": len(runs)}
    return out


def best_cells(stats: dict, targets, algorithms) -> set:
    """``{(target, algorithm, measure)}`` of the best cells (see the module docstring)."""
    best = set()
    for t in targets:
        for m, pick in (("R", max), ("P", max), ("T", min)):
            cand = {a: stats[(t, a)][m] for a in algorithms if (t, a) in stats}
            cand = {a: c for a, c in cand.items() if c.mean is not None
                    and (m != "T" or (c.nc == 0 and c.marked == 0))}
            if not cand:
                continue
            v = pick(c.mean for c in cand.values())
            best |= {(t, a, m) for a, c in cand.items() if c.mean == v}
        cand = {a: stats[(t, a)]["L"] for a in algorithms if (t, a) in stats}
        cand = {a: c for a, c in cand.items() if c.known and c.learned}
        if cand:
            v = max(c.fraction for c in cand.values())
            best |= {(t, a, "L") for a, c in cand.items() if c.fraction == v}
    return best


#: The comparison row of the paired statistics: PILCO from scratch.
BASELINE = "pilco"
#: Bootstrap resamples of each paired interval and the seed of their generator (a fresh
#: generator per interval, so an interval depends only on its own differences).
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 23
#: Below this many paired seeds no interval is printed ("too few seeds").
MIN_PAIRED_SEEDS = 5
#: The sign-flip test enumerates all 2**n flips up to this many seeds (exact; SciPy takes
#: 0.35 s at 14 seeds, 1.7 s at 16); beyond, it draws 2**EXACT_SEEDS of them (seeded).
EXACT_SEEDS = 14
#: Level of the interval and of the test.
ALPHA = 0.05


def censored_L(run) -> int | None:
    """L for a paired difference: the run's L, "never" counted as one past the budget
    (its number of target episodes + 1); None where L is not known (old records)."""
    if not run.L_known:
        return None
    return len(run.success) + 1 if run.L is None else run.L


def _mean_difference(x, y, axis=-1):
    return np.mean(np.asarray(x) - np.asarray(y), axis=axis)


@dataclass(frozen=True)
class PairedDifference:
    """Mean of the per-seed differences (row − PILCO) of one measure, with a percentile
    bootstrap interval over seeds (:data:`BOOTSTRAP_RESAMPLES`, generator seeded
    :data:`BOOTSTRAP_SEED`, ``scipy.stats.bootstrap`` with ``paired=True``) and the
    two-sided p-value of the paired sign-flip test of a zero mean difference
    (``scipy.stats.permutation_test``, ``permutation_type="samples"``: exact over all
    ``2**n`` flips for ``n <= EXACT_SEEDS``). ``mean``, ``low``, ``high`` and ``p`` are None
    below :data:`MIN_PAIRED_SEEDS` seeds.

    ``established`` holds when the interval excludes 0 *and* ``p < ALPHA``; the sign-flip
    test cannot reach ``p < 0.05`` below 6 seeds (its least two-sided p is ``2 / 2**n``).
    """

    measure: str
    diffs: tuple[float, ...]
    mean: float | None = None
    low: float | None = None
    high: float | None = None
    p: float | None = None
    exact: bool = True

    @classmethod
    def of(cls, measure: str, row, base) -> PairedDifference:
        """From the paired values of the row and of PILCO (same order of seeds)."""
        x = np.asarray(row, dtype=float)
        y = np.asarray(base, dtype=float)
        if x.shape != y.shape or x.ndim != 1:
            raise DataError(f"paired {measure}: {x.shape} row values against {y.shape} of "
                            f"{BASELINE}")
        diffs = tuple(float(v) for v in x - y)
        n = len(diffs)
        if n < MIN_PAIRED_SEEDS:
            return cls(measure, diffs)
        from scipy import stats

        boot = stats.bootstrap((x, y), _mean_difference, paired=True, vectorized=True,
                               method="percentile", confidence_level=1 - ALPHA,
                               n_resamples=BOOTSTRAP_RESAMPLES,
                               rng=np.random.default_rng(BOOTSTRAP_SEED))
        test = stats.permutation_test((x, y), _mean_difference, vectorized=True,
                                      permutation_type="samples", n_resamples=2 ** EXACT_SEEDS,
                                      alternative="two-sided",
                                      rng=np.random.default_rng(BOOTSTRAP_SEED))
        ci = boot.confidence_interval
        return cls(measure, diffs, float(np.mean(x - y)), float(ci.low), float(ci.high),
                   float(test.pvalue), n <= EXACT_SEEDS)

    @property
    def n(self) -> int:
        return len(self.diffs)

    @property
    def excludes_zero(self) -> bool:
        return self.low is not None and (self.low > 0 or self.high < 0)

    @property
    def established(self) -> bool:
        return self.excludes_zero and self.p < ALPHA

    def verdict(self) -> str:
        """What the numbers establish, in words: R higher/lower, L earlier/later."""
        if self.mean is None:
            return f"too few seeds ({self.n} paired, {MIN_PAIRED_SEEDS} needed)"
        if not self.excludes_zero:
            return "not established (interval includes 0)"
        if not self.established:
            return f"not established (interval excludes 0, but p ≥ {ALPHA:g})"
        up = self.mean > 0
        word = ("higher" if up else "lower") if self.measure == "R" else (
            "later" if up else "earlier")
        return f"{word}: established (interval excludes 0, p < {ALPHA:g})"

    def text(self, digits: int = 1) -> str:
        """E.g. ``+38.2 [95 % CI +12.1, +61.0], 10 seeds, p = 0.002: higher: established
        (...)``."""
        if self.mean is None:
            return self.verdict()
        p = ("p < 0.001" if self.p < 0.001 else f"p = {self.p:.3f}") + (
            "" if self.exact else " (sampled)")
        return (f"{self.mean:+.{digits}f} [{100 * (1 - ALPHA):g} % CI {self.low:+.{digits}f}, "
                f"{self.high:+.{digits}f}], {self.n} seeds, {p}: {self.verdict()}")


@dataclass(frozen=True)
class PairedSeed:
    """One seed of one row beside PILCO's run on that seed and target: R, L censored at
    the budget (:func:`censored_L`; None for both where either is not known), whether
    each learned, and whether both started from the seed's common initial states."""

    target: str
    algorithm: str
    seed: int
    R: float
    R_base: float
    L: int | None
    L_base: int | None
    L_known: bool
    common_starts: bool
    learned: bool = False
    learned_base: bool = False

    @property
    def R_diff(self) -> float:
        return self.R - self.R_base

    @property
    def L_diff(self) -> int | None:
        return None if self.L is None or self.L_base is None else self.L - self.L_base


def _starts(run):
    return run.config.get("initial_state_seed") if isinstance(run.config, dict) else None


def paired_seeds(result) -> list[PairedSeed]:
    """Every row's runs paired with PILCO's of the same target and seed: only seeds where
    both runs exist and ran the same number of episodes (R sums the same budget)."""
    cfg = result.config
    out = []
    for t in cfg.targets:
        for a in cfg.algorithms:
            if a == BASELINE:
                continue
            for s in cfg.seeds:
                run, base = result.runs.get((t.name, a, s)), result.runs.get(
                    (t.name, BASELINE, s))
                if run is None or base is None or len(run.rewards) != len(base.rewards):
                    continue
                L, Lb = censored_L(run), censored_L(base)
                known = L is not None and Lb is not None
                starts = _starts(run)
                out.append(PairedSeed(t.name, a, s, float(run.rpt.R), float(base.rpt.R),
                                      L if known else None, Lb if known else None, known,
                                      starts is not None and starts == _starts(base),
                                      known and run.L is not None,
                                      known and base.L is not None))
    return out


def paired_summary(result, pairs: list[PairedSeed] | None = None) -> dict:
    """``{(target, algorithm): {"R": PairedDifference, "L": PairedDifference, "seeds": n,
    "common_starts": k, "L_unknown": u, "learned": (both, row only, PILCO only,
    neither)}}`` for every row with at least one seed paired with PILCO."""
    pairs = paired_seeds(result) if pairs is None else pairs
    out = {}
    for t in result.config.targets:
        for a in result.config.algorithms:
            ps = [p for p in pairs if (p.target, p.algorithm) == (t.name, a)]
            if not ps:
                continue
            lk = [p for p in ps if p.L_known]
            out[(t.name, a)] = {
                "R": PairedDifference.of("R", [p.R for p in ps], [p.R_base for p in ps]),
                "L": PairedDifference.of("L", [p.L for p in lk], [p.L_base for p in lk]),
                "seeds": len(ps), "common_starts": sum(p.common_starts for p in ps),
                "L_unknown": len(ps) - len(lk),
                "learned": (sum(p.learned and p.learned_base for p in lk),
                            sum(p.learned and not p.learned_base for p in lk),
                            sum(p.learned_base and not p.learned for p in lk),
                            sum(not (p.learned or p.learned_base) for p in lk))}
    return out


def _source_rows(config) -> tuple[list[str], list[str]]:
    """The single-source Trapper Keeper rows and the multi-source rows of a study with
    :attr:`~tk_casadi.study.config.StudyConfig.rows` (both empty without them)."""
    names = set(config.algorithms)
    single = [r.name for r in config.rows if r.name in names and r.algorithm != BASELINE
              and len(r.sources) == 1]
    multi = [r.name for r in config.rows if r.name in names and len(r.sources) > 1]
    return single, multi


def multi_source_comparisons(result) -> dict:
    """Each multi-source row against the single-source rows, seed by seed, per target.

    ``{(target, row): {"seeds": [...], "single_means": {single row: mean R},
    "best_single": name, "vs_best_single": PairedDifference, "vs_average_single":
    PairedDifference, "vs_fewer_sources": {other multi row: PairedDifference}}}``.

    Seeds: those where the row and *every* single-source row have a run with the same
    number of episodes. The best single source is chosen in hindsight, per target: the
    single-source row with the highest mean R over those seeds. The average single source
    is, per seed, the mean R of the single-source rows. ``vs_fewer_sources`` pairs the
    row with every multi-source row of the same algorithm on a strict subset of its
    sources (row − that row: what adding the other sources does), on the seeds both
    have. Empty for a study without multi-source rows.
    """
    cfg = result.config
    single, multi = _source_rows(cfg)
    out: dict = {}
    if not single or not multi:
        return out
    for t in cfg.targets:
        def run(a, s, t=t):
            return result.runs.get((t.name, a, s))

        def common_seeds(m, others):
            """Seeds where ``m`` and every row of ``others`` ran the same episodes."""
            return [s for s in cfg.seeds if run(m, s) is not None and all(
                run(a, s) is not None and len(run(a, s).rewards) == len(run(m, s).rewards)
                for a in others)]

        for m in multi:
            seeds = common_seeds(m, single)
            if not seeds:
                continue
            R = {a: np.array([run(a, s).rpt.R for s in seeds], dtype=float)
                 for a in [m, *single]}
            means = {a: float(R[a].mean()) for a in single}
            best = max(single, key=lambda a: means[a])
            row = cfg.row(m)
            fewer = {}
            for o in multi:
                other = cfg.row(o)
                if o == m or other.algorithm != row.algorithm or not (
                        set(other.sources) < set(row.sources)):
                    continue
                both = common_seeds(m, [o])
                fewer[o] = PairedDifference.of("R", [run(m, s).rpt.R for s in both],
                                               [run(o, s).rpt.R for s in both])
            out[(t.name, m)] = {
                "seeds": seeds, "single_means": means, "best_single": best,
                "vs_best_single": PairedDifference.of("R", R[m], R[best]),
                "vs_average_single": PairedDifference.of(
                    "R", R[m], np.mean([R[a] for a in single], axis=0)),
                "vs_fewer_sources": fewer}
    return out


def multi_source_csv(comparisons: dict) -> str:
    """One row per (target, multi-source row, comparison): the mean R difference, its
    interval, p and the verdict (empty numbers: too few seeds)."""
    rows = [["target", "row", "against", "seeds", "mean_diff", "low", "high", "p",
             "established", "verdict"]]
    for (t, m), c in comparisons.items():
        items = [(f"best single source in hindsight ({c['best_single']})",
                  c["vs_best_single"]), ("average single source", c["vs_average_single"])]
        items += [(o, d) for o, d in c["vs_fewer_sources"].items()]
        for against, d in items:
            rows.append([t, m, against, d.n] + ["" if v is None else repr(v)
                                                for v in (d.mean, d.low, d.high, d.p)]
                        + [int(d.established), d.verdict()])
    return _csv_text(rows)


def multi_source_tables(result, comparisons: dict, target) -> list[str]:
    """Markdown for one target: every multi-source row against the best single source in
    hindsight, the average single source and its own rows with fewer sources."""
    mine = {m: c for (t, m), c in comparisons.items() if t == target.name}
    if not mine:
        return ["No multi-source row has a seed beside every single-source row here."]
    lines = ["| Multi-source row | seeds | R − best single source (in hindsight) | "
             "R − average single source | R − the same rule with fewer sources |",
             "| --- | --- | --- | --- | --- |"]
    cfg = result.config
    for m, c in mine.items():
        fewer = "; ".join(f"− {_label(o, cfg)}: {d.text(1)}"
                          for o, d in c["vs_fewer_sources"].items())
        lines.append(f"| {_label(m, cfg)} | {len(c['seeds'])} | "
                     f"{_label(c['best_single'], cfg)}: {c['vs_best_single'].text(1)} | "
                     f"{c['vs_average_single'].text(1)} | {fewer or '-'} |")
    first = next(iter(mine.values()))
    lines += ["", "Mean R of the single-source rows on those seeds: " + ", ".join(
        f"{_label(a, cfg)} {v:.1f}" for a, v in first["single_means"].items()) + "."]
    used = [f"{_label(m, cfg)}: {text}" for m, c in mine.items()
            if (text := sources_used(result, target.name, m, c["seeds"]))]
    if used:
        lines += ["", "Where the multi-source rows' prototypes came from (over those seeds "
                  "and every episode with prototypes): " + "; ".join(used) + "."]
    return lines


def sources_used(result, target: str, row: str, seeds) -> str:
    """What a multi-source row took from each of its sources over ``seeds``: prototypes
    per source (summed over the episodes' draws) for the rules that make one set, the
    episodes whose policy was searched on each source's candidate for ``"optimistic"``;
    "" when the run files record neither."""
    cfg = result.config
    names = cfg.row(row).sources
    counts = np.zeros(len(names), dtype=np.int64)
    episodes = np.zeros(len(names), dtype=np.int64)
    for s in seeds:
        run = result.runs.get((target, row, s))
        if run is None:
            continue
        for h in run.prototypes or []:
            if len(h.get("counts", ())) == len(names):
                counts += np.asarray(h["counts"], dtype=np.int64)
        for e in run.episodes or []:
            if len(e.get("candidate_returns") or ()) == len(names):
                episodes[int(e["candidate"])] += 1
    if episodes.any():
        return "episodes run on each source's candidate " + ", ".join(
            f"{n} {c}" for n, c in zip(names, episodes, strict=True))
    if counts.any():
        return "prototypes " + ", ".join(f"{n} {c}" for n, c in zip(names, counts, strict=True))
    return ""


def _L_text(value: int | None, learned: bool, known: bool) -> str:
    return "?" if not known else (str(value) if learned else "never")


def paired_csv(result, pairs: list[PairedSeed]) -> str:
    """One row per paired seed: R, L (empty: never, ``?``: not known) and the censored L
    (:func:`censored_L`) of the row and of PILCO, and their differences."""
    rows = [["target", "algorithm", "seed", "R", f"R_{BASELINE}", "R_diff", "L",
             f"L_{BASELINE}", "L_censored", f"L_{BASELINE}_censored", "L_diff",
             "common_initial_states"]]
    for p in pairs:
        raw = ["?", "?"] if not p.L_known else [p.L if p.learned else "",
                                                 p.L_base if p.learned_base else ""]
        rows.append([p.target, p.algorithm, p.seed, repr(p.R), repr(p.R_base),
                     repr(p.R_diff), *raw, "" if p.L is None else p.L,
                     "" if p.L_base is None else p.L_base,
                     "" if p.L_diff is None else p.L_diff, int(p.common_starts)])
    return _csv_text(rows)


def paired_summary_csv(result, summary: dict) -> str:
    """One row per (target, row, measure): the mean paired difference to PILCO, its
    interval, the sign-flip p-value and the verdict (empty numbers: too few seeds)."""
    rows = [["target", "algorithm", "measure", "seeds", "mean_diff", "low", "high", "p",
             "exact", "established", "verdict", "learned_both", "learned_row_only",
             f"learned_{BASELINE}_only", "learned_neither", "L_unknown",
             "common_initial_states"]]
    for (t, a), s in summary.items():
        for m in ("R", "L"):
            d = s[m]
            rows.append([t, a, m, d.n] + ["" if v is None else repr(v)
                                          for v in (d.mean, d.low, d.high, d.p)]
                        + ["" if d.p is None else int(d.exact), int(d.established),
                           d.verdict(), *s["learned"],
                           s["L_unknown"], s["common_starts"]])
    return _csv_text(rows)


def paired_tables(result, summary: dict, pairs: list[PairedSeed], target) -> list[str]:
    """Markdown for one target: the paired summary and the per-seed table."""
    cfg = result.config
    algos = [a for a in cfg.algorithms if (target.name, a) in summary]
    if not algos:
        return [f"No row has a seed paired with {_label(BASELINE)} on this target."]
    lines = [f"| Row | paired seeds | R − {_label(BASELINE)} | L − {_label(BASELINE)} "
             "(never = episodes + 1) | learned: both / row only / "
             f"{_label(BASELINE)} only / neither |", "| --- | --- | --- | --- | --- |"]
    for a in algos:
        s = summary[(target.name, a)]
        k = s["L_unknown"]
        unknown = f" (L not known on {k} seed{'s' if k > 1 else ''}, left out)" if k else ""
        lines.append(f"| {_label(a, cfg)} | {s['seeds']} | {s['R'].text(1)} | "
                     f"{s['L'].text(2)}{unknown} | {' / '.join(map(str, s['learned']))} |")
    mine = [p for p in pairs if p.target == target.name]
    seeds = sorted({p.seed for p in mine})
    base = {s: result.runs[(target.name, BASELINE, s)] for s in seeds}
    lines += ["", "Per seed: R and L, in brackets the difference to "
              f"{_label(BASELINE)} on the same seed (L: never counted as episodes + 1).", "",
              "| Row | " + " | ".join(f"seed {s}" for s in seeds) + " |",
              "| --- |" + " --- |" * len(seeds)]
    lines.append(f"| {_label(BASELINE)} | " + " | ".join(
        f"R {base[s].rpt.R:.1f}, L {_L_text(base[s].L, base[s].L is not None, base[s].L_known)}"
        for s in seeds) + " |")
    for a in algos:
        by_seed = {p.seed: p for p in mine if p.algorithm == a}
        cells = []
        for s in seeds:
            p = by_seed.get(s)
            if p is None:
                cells.append("-")
                continue
            dl = "" if p.L_diff is None else f" ({p.L_diff:+d})"
            cells.append(f"R {p.R:.1f} ({p.R_diff:+.1f}), "
                         f"L {_L_text(p.L, p.learned, p.L_known)}{dl}")
        lines.append(f"| {_label(a, cfg)} | " + " | ".join(cells) + " |")
    return lines


def _paired_method(summary: dict) -> list[str]:
    starts = sum(s["common_starts"] for s in summary.values())
    seeds = sum(s["seeds"] for s in summary.values())
    return [
        f"Every row against {_label(BASELINE)} from scratch, seed by seed: only seeds "
        f"where both runs exist (with the same number of episodes). The differences are "
        f"row − {_label(BASELINE)}: a positive R difference is a higher total reward, a "
        "negative L difference a task learned earlier. For L, a run that never learned "
        "counts as the number of target episodes + 1 (censored at the budget), so that the "
        "seeds where one run learned and the other did not stay in the comparison; such a "
        "difference understates the gap (the run that never learned might have needed "
        "more), and a seed where neither learned counts 0. Seeds whose L is not known "
        "(runs recorded before success flags) are left out of L only.",
        "",
        f"Interval: 95 % percentile bootstrap over seeds ({BOOTSTRAP_RESAMPLES} "
        f"resamples of the paired seeds, generator seeded {BOOTSTRAP_SEED}; "
        "`scipy.stats.bootstrap`, `paired=True`). p: two-sided paired sign-flip test "
        "of a zero mean difference (`scipy.stats.permutation_test`, "
        f"`permutation_type='samples'`), exact over all 2^n sign flips up to {EXACT_SEEDS} "
        f"seeds, from 2^{EXACT_SEEDS} seeded random flips beyond (marked sampled). "
        f"**Established** means both: the interval excludes 0 and p < {ALPHA:g}; the "
        "sign-flip test cannot reach that below 6 seeds. Below "
        f"{MIN_PAIRED_SEEDS} paired seeds no interval is given (too few seeds).",
        "",
        f"{starts} of {seeds} pairs started from the seed's common initial states (the "
        "runs' `initial_state_seed`); the others were recorded before rows shared them.",
    ]


def _label(name: str, config=None) -> str:
    """A row's heading: its :class:`~tk_casadi.study.config.Row` label in ``config``'s rows
    if it has one, else the algorithm's label, else the name itself."""
    label = config.row(name).label if getattr(config, "rows", ()) else ""
    return label or (ALGORITHMS[name].label if name in ALGORITHMS else name)


def _reference_label(config) -> str:
    return "LQR autopilot (reference)" if config.reference == "autopilot" else "reference"


def established_mark(paired: dict, target: str, algorithm: str, measure: str) -> str:
    """`` (> PILCO)``, `` (< PILCO)`` (R) or `` (earlier)``, `` (later)`` (L) where the
    paired difference to PILCO is established (:attr:`PairedDifference.established`),
    else ``""``."""
    d = paired.get((target, algorithm), {}).get(measure)
    if d is None or not d.established:
        return ""
    if measure == "R":
        return f" (> {_label(BASELINE)})" if d.mean > 0 else f" (< {_label(BASELINE)})"
    return " (later)" if d.mean > 0 else " (earlier)"


ESTABLISHED_NOTE = (f"(> {_label(BASELINE)}), (< {_label(BASELINE)}) after R, (earlier), "
                    f"(later) after L: the paired difference to {_label(BASELINE)} from "
                    "scratch on the same seeds is established (its 95 % interval "
                    "excludes 0 and the sign-flip p < 0.05; see the paired comparison); a "
                    "cell without one is not established or has too few paired seeds")


def markdown_table(result, stats: dict | None = None, paired: dict | None = None) -> str:
    """Our R, P, T and L in the paper's layout (Markdown); R and L marked where their
    paired difference to PILCO is established (:func:`established_mark`)."""
    cfg = result.config
    stats = summarise(result) if stats is None else stats
    paired = paired_summary(result) if paired is None else paired
    best = best_cells(stats, [t.name for t in cfg.targets], cfg.algorithms)
    head = "| Algorithm | " + " | ".join(f"{t.label} {m}" for t in cfg.targets
                                         for m in "RPTL") + " |"
    lines = [head, "| --- |" + " --- |" * (4 * len(cfg.targets))]
    if cfg.reference and result.reference:
        cells = []
        for t in cfg.targets:
            ref = result.reference.get(t.name)
            cells += ["-", Cell.of(ref).text() if ref else "-", "-", "-"]
        lines.append(f"| {_reference_label(cfg)} | " + " | ".join(cells) + " |")
    for a in cfg.algorithms:
        cells = []
        for t in cfg.targets:
            s = stats.get((t.name, a))
            for m, digits in (("R", 2), ("P", 2), ("T", 1), ("L", 0)):
                text = "-" if s is None else (s[m].text() if m == "L" else s[m].text(digits))
                text = f"**{text}**" if (t.name, a, m) in best else text
                cells.append(text + ("" if s is None else established_mark(paired, t.name, a,
                                                                           m)))
        lines.append(f"| {_label(a, cfg)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_table(config) -> str:
    """The paper's numbers for this study's targets and algorithms, as printed."""
    if not config.paper:
        return ""
    head = "| Algorithm | " + " | ".join(f"{t.label} {m}" for t in config.targets
                                         for m in "RPT") + " |"
    lines = [head, "| --- |" + " --- |" * (3 * len(config.targets))]
    rows = (["reference"] if config.reference else []) + list(config.algorithms)
    for a in rows:
        cells = []
        for t in config.targets:
            cells += list(config.paper.get(t.name, {}).get(a, ("-", "-", "-")))
        label = _reference_label(config) if a == "reference" else _label(a, config)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def side_by_side(result, stats: dict, target) -> str:
    """Ours beside the paper's for one target."""
    cfg = result.config
    paper = cfg.paper.get(target.name, {})
    lines = ["| Algorithm | seeds | R | paper R | P | paper P | T | paper T | L |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    if cfg.reference:
        ref = result.reference.get(target.name)
        pr = paper.get("reference", ("-", "-", "-"))
        lines.append(f"| {_reference_label(cfg)} | {len(ref) if ref else 0} | - | {pr[0]} | "
                     f"{Cell.of(ref).text() if ref else '-'} | {pr[1]} | - | {pr[2]} | - |")
    for a in cfg.algorithms:
        s = stats.get((target.name, a))
        pr = paper.get(a, ("-", "-", "-"))
        if s is None:
            lines.append(f"| {_label(a, result.config)} | 0 | - | {pr[0]} | - | {pr[1]} | - "
                         f"| {pr[2]} | - |")
            continue
        lines.append(f"| {_label(a, result.config)} | {s['seeds']} | {s['R'].text()} | {pr[0]} | "
                     f"{s['P'].text()} | {pr[1]} | {s['T'].text(1)} | {pr[2]} | "
                     f"{s['L'].text()} |")
    return "\n".join(lines)


def _csv_text(rows: list[list]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def table_csv(result, stats: dict) -> str:
    cfg = result.config
    head = ["algorithm", "label"]
    for t in cfg.targets:
        head += [f"{t.name}_{m}_{k}" for m in "RPT" for k in ("mean", "std")]
        head += [f"{t.name}_T_nc", f"{t.name}_T_marked", f"{t.name}_learned",
                 f"{t.name}_L_known", f"{t.name}_learned_low", f"{t.name}_learned_high",
                 f"{t.name}_L_median", f"{t.name}_seeds"]
    rows = [head]
    for a in cfg.algorithms:
        row = [a, _label(a, result.config)]
        for t in cfg.targets:
            s = stats.get((t.name, a))
            for m in "RPT":
                c = None if s is None else s[m]
                row += ["" if c is None or c.mean is None else repr(c.mean),
                        "" if c is None or c.std is None else repr(c.std)]
            lc = None if s is None else s["L"]
            iv = None if lc is None else lc.interval
            row += [0 if s is None else s["T"].nc, 0 if s is None else s["T"].marked,
                    0 if lc is None else lc.learned, 0 if lc is None else lc.known,
                    "" if iv is None else repr(iv[0]), "" if iv is None else repr(iv[1]),
                    "" if lc is None or lc.median is None else repr(lc.median),
                    0 if s is None else s["seeds"]]
        rows.append(row)
    return _csv_text(rows)


def runs_csv(result) -> str:
    rows = [["target", "algorithm", "seed", "R", "P", "T", "P_below_success", "T_marked",
             "L", "wall_seconds", "rewards", "success"]]
    for (t, a, s), run in sorted(result.runs.items(), key=lambda kv: (
            [x.name for x in result.config.targets].index(kv[0][0]),
            list(result.config.algorithms).index(kv[0][1]), kv[0][2])):
        R, P, T = run.rpt
        below = run.rpt.below_success
        rows.append([t, a, s, repr(R), repr(P), "" if T is None else T,
                     "" if below is None else int(below), int(run.settled_at_failure),
                     "?" if not run.L_known else ("" if run.L is None else run.L),
                     f"{run.wall_seconds:.3f}", " ".join(repr(r) for r in run.rewards),
                     "?" if run.success is None else " ".join(
                         "?" if f is None else str(int(f)) for f in run.success)])
    return _csv_text(rows)


def plot_curves(result, path) -> None:
    """Mean (top) and std (bottom) of the reward per target episode, one column per target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = result.config
    n = len(cfg.targets)
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 5.6), squeeze=False,
                             sharex="col", gridspec_kw={"height_ratios": [2, 1]})
    for j, t in enumerate(cfg.targets):
        top, bottom = axes[0, j], axes[1, j]
        for a in cfg.algorithms:
            runs = [result.runs[(t.name, a, s)] for s in cfg.seeds
                    if (t.name, a, s) in result.runs]
            if not runs:
                continue
            k = min(len(r.rewards) for r in runs)
            Y = np.array([r.rewards[:k] for r in runs])
            x = np.arange(1, k + 1)
            line, = top.plot(x, Y.mean(0), "o-", ms=3, label=_label(a, cfg))
            bottom.plot(x, Y.std(0), "o-", ms=3, color=line.get_color())
        ref = result.reference.get(t.name)
        if ref:
            top.axhline(float(np.mean(ref)), color="k", ls="--", lw=1,
                        label=_reference_label(cfg))
        top.set_title(f"{cfg.name}: {t.label}")
        top.set_ylabel("mean episode reward")
        bottom.set_ylabel("std over seeds")
        bottom.set_xlabel("target episode")
        bottom.xaxis.get_major_locator().set_params(integer=True)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, with the mode of an ordinary new file
    (``0666 & ~umask``, as the result files: :func:`tk_casadi.results.create_temporary`)."""
    fd, tmp = create_temporary(path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _settings(result, opts) -> list[str]:
    cfg = result.config
    src = result.source_info
    lines = [f"- source plant: `{cfg.plant}`"]
    if type(cfg.source).__name__ == "StoredSource":
        what = (f"the artefact shipped as `{cfg.source.shipped}`" if cfg.source.shipped
                else f"the stored artefact `{cfg.source.path}`")
        lines.append(f"- source: {what}")
    else:
        s = cfg.source
        lines.append(f"- source: learned first by PILCO from scratch (seed {s.seed}, "
                     f"{s.random_episodes} random + {s.episodes} controlled episodes, "
                     f"{s.n_basis} RBFs, {s.max_iter} IPOPT iterations per search, horizon "
                     f"{s.horizon or 'the episode'}, parameters {s.params or 'the defaults'});"
                     " cached in `source/`")
    if src:
        lines.append(f"- source rows used m = {src['m']} (of {src['rows_available']}); source "
                     "rewards per episode: "
                     + ", ".join(f"{r:.1f}" for r in src["episode_rewards"]))
        lines.append(f"- source artefact manifest SHA-256 `{src['manifest_sha256'][:16]}...`")
    lines.append("- targets: " + "; ".join(
        f"{t.label} = `{t.plant}` {t.params or '(default parameters)'}" for t in cfg.targets))
    lines.append("- algorithms: " + ", ".join(f"{_label(a, cfg)} (`{a}`)" for a in cfg.algorithms))
    lines.append(f"- seeds: {list(cfg.seeds)} (each seeds the target's initial states, the "
                 "random actions and the filters' draws)")
    lines.append(f"- target episodes: {cfg.episodes + 1} (the first runs the source policy, "
                 f"or random actions for PILCO, then {cfg.episodes} learned ones)")
    lines.append(f"- budgets: {opts.search.max_iter} IPOPT iterations per policy search (no "
                 f"wall-clock stop), planning horizon {opts.horizon or 'the episode'}, "
                 + (f"{opts.episode_steps} steps per episode" if opts.episode_steps
                    else "the plant's episode length") + ", policy "
                 f"{opts.policy} with {opts.n_basis} basis functions, GP fit "
                 f"{opts.gp.max_iter} iterations")
    if cfg.reference:
        lines.append(f"- reference row: {_reference_label(cfg)}, one episode per seed")
    lines.append("- " + MEASURES_NOTE + " Mean ± std over seeds with ddof 0, T over the "
                 "converged seeds with the NC and " + MARK + " counts, L as the seeds that "
                 "learned of those whose L is known, the Wilson interval and their median L "
                 "(tk_casadi.transfer.metrics)")
    lines += _success_lines(result)
    lines.append("- best in bold: highest mean R and P, lowest mean T among the cells where "
                 "every seed converged and none at a failure, highest fraction of seeds "
                 "learned")
    if BASELINE in cfg.algorithms and len(cfg.algorithms) > 1:
        lines.append("- " + ESTABLISHED_NOTE)
    for note in cfg.notes:
        lines.append(f"- {note}")
    return lines


def _success_lines(result) -> list[str]:
    """Each target's success criterion and levels, from its runs' records."""
    lines = []
    for t in result.config.targets:
        runs = [r for (tn, _, _), r in result.runs.items() if tn == t.name]
        scales = {(r.scale or {}).get("max_reward"): (r.scale or {}).get("success_reward")
                  for r in runs if r.scale}
        crit = next((r.config.get("success_criterion") for r in runs
                     if r.config.get("success_criterion")), None)
        if not scales:
            continue
        levels = "; ".join(f"maximum episode reward {m:g}, success level "
                           + ("none" if v is None else f"{v:.2f}") for m, v in scales.items())
        lines.append(f"- {t.label}: success when {crit or 'the plant states no criterion'}; "
                     f"{levels}")
    return lines


def write_outputs(result, opts) -> dict:
    """Write ``table.md``, ``table.csv``, ``runs.csv``, ``paired.csv`` and
    ``paired_summary.csv`` (if the study has PILCO and another row), ``multi_source.csv``
    (if it has multi-source and single-source rows), ``curves.png`` and ``report.md`` into
    the study folder; return their paths by name."""
    out = Path(result.out)
    cfg = result.config
    stats = summarise(result)
    files = {}
    pairs = paired_seeds(result)
    paired = paired_summary(result, pairs)
    table = markdown_table(result, stats, paired)
    texts = [("table.md", table + "\n"), ("table.csv", table_csv(result, stats)),
             ("runs.csv", runs_csv(result))]
    if BASELINE in cfg.algorithms and len(cfg.algorithms) > 1:
        texts += [("paired.csv", paired_csv(result, pairs)),
                  ("paired_summary.csv", paired_summary_csv(result, paired))]
    several = multi_source_comparisons(result)
    if several:
        texts.append(("multi_source.csv", multi_source_csv(several)))
    for name, text in texts:
        _write_text(out / name, text)
        files[name.replace(".", "_")] = out / name
    curves = None
    if result.runs:
        try:
            plot_curves(result, out / "curves.png")
            curves = out / "curves.png"
            files["curves"] = curves
        except ImportError:
            curves = None
    walls = [r.wall_seconds for r in result.runs.values()]
    total = len(cfg.targets) * len(cfg.algorithms) * len(cfg.seeds)
    v = versions()
    lines = [f"# Study `{cfg.name}`", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M')} by tk_casadi {v['tk_casadi']} "
             f"(CasADi {v['casadi']}, NumPy {v['numpy']}, SciPy {v['scipy']}, Python "
             f"{v['python']}). {len(result.runs)} of {total} runs on disk.", ""]
    if result.missing:
        lines += [f"Missing runs ({len(result.missing)}): "
                  + ", ".join(f"`{k}`" for k in result.missing[:40])
                  + (" ..." if len(result.missing) > 40 else ""), ""]
    if result.failed:
        lines += ["Failed in the last session:", ""]
        lines += [f"- `{k}`: {msg}" for k, msg in result.failed.items()] + [""]
    lines += ["## Settings", ""] + _settings(result, opts) + [""]
    lines += ["## Our results", "", table, ""]
    if cfg.paper:
        lines += [f"## The paper's numbers ({cfg.paper_table})", "", paper_table(cfg), ""]
        lines += ["## Ours beside the paper's, per target", ""]
        for t in cfg.targets:
            lines += [f"### {t.label}", "", side_by_side(result, stats, t), ""]
    if BASELINE in cfg.algorithms and len(cfg.algorithms) > 1:
        lines += [f"## Paired against {_label(BASELINE)} from scratch", ""]
        lines += _paired_method(paired) + [""]
        for t in cfg.targets:
            lines += [f"### {t.label}", ""] + paired_tables(result, paired, pairs, t) + [""]
    if several:
        lines += ["## Several sources against one", "",
                  "Each multi-source row, seed by seed, against the single-source rows on the "
                  "seeds where all of them have a run: the best single source is the "
                  "single-source row with the highest mean R there, chosen in hindsight "
                  "(per target); the average single source is, per seed, the mean R of the "
                  "single-source rows; the last column pairs the row with the same rule on "
                  "a strict subset of its sources (row − that row: what the sources it adds "
                  "do). Intervals and tests as in the paired comparison above.", ""]
        for t in cfg.targets:
            lines += [f"### {t.label}", ""] + multi_source_tables(result, several, t) + [""]
    if curves is not None:
        lines += ["## Learning curves", "",
                  "Mean reward per target episode (top) and its standard deviation over "
                  "the seeds (bottom), one column per target.", "", "![curves](curves.png)",
                  ""]
    if walls:
        per_algo = []
        for a in cfg.algorithms:
            w = [r.wall_seconds for (t, al, s), r in result.runs.items() if al == a]
            if w:
                per_algo.append(f"{_label(a, cfg)} {format_seconds(float(np.mean(w)))}")
        lines += ["## Wall time", "",
                  f"Runs on disk: {format_seconds(sum(walls))} of run time in all (sum over "
                  f"runs, each on one core), mean per run by algorithm: "
                  + ", ".join(per_algo) + ".",
                  f"This session: {len(result.computed)} computed, {len(result.reused)} "
                  f"reused, {len(result.redone)} redone, in "
                  f"{format_seconds(result.wall_seconds)} wall time.", ""]
    _write_text(out / "report.md", "\n".join(lines))
    files["report"] = out / "report.md"
    return files


def read_table_csv(path) -> list[dict]:
    """``table.csv`` back as dicts of floats (empty cells None), for checks and plots."""
    rows = []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            rows.append({k: (v if k in ("algorithm", "label") else
                             (None if v == "" else float(v))) for k, v in row.items()})
    return rows

