"""Prototypes from several source tasks at once (beyond the paper: its closing next step).

Every source ``s`` keeps its own model pair, in the residual reading of Algorithm 2
(:mod:`~tk_casadi.transfer.prototypes`):

* ``f_source_s``, a GP on source ``s``'s rows (fitted once per run);
* ``f_tau_s``, a GP on the target rows' residuals ``f_source_s(X_t) - Y_t`` (refitted
  whenever the target data grow);

so source ``s`` predicts the target's delta at an input ``x`` as
``f_source_s(x) - f_tau_s(x)``. A *selection rule* says which source each of the ``k``
prototypes comes from:

``"proportional"``
    every source contributes in proportion to its number of rows (largest remainders,
    ties to the earlier source); each source's filter picks its share among its own rows.
``"certainty"``
    the filter picks ``k`` inputs among the pooled rows of all sources; at each, the
    prototype is that of the source whose ``f_tau`` is most certain there: the smallest
    predictive variance, summed over the outputs, each divided by the variance of the
    target rows' deltas in that output (so that no output's units dominate).
``"best_fit"`` (the default, :data:`DEFAULT_RULE`)
    all ``k`` prototypes from the one source whose model ``f_source_s - f_tau_s`` predicts
    the target rows best *held out*: the leave-one-out error of ``f_tau_s`` on the target
    rows (in closed form, ``beta_i / [K^-1]_ii`` per output, hyper-parameters fixed),
    normalised per output by the target deltas' std and averaged (the units of the
    prototype-error study in ``docs/transfer.md``). In-sample errors would not do:
    ``f_tau_s`` is fitted on those very rows.

``"optimistic"``
    one candidate set per source (:func:`generate_prototypes_each`: source ``s``'s own
    ``k`` prototypes, as its single-source row would have them); the learner searches a
    policy on each candidate and runs the one whose model promises the highest return.
    A source that over-promises is corrected by the episode its policy produces (real
    rows where it was wrong). It costs one fit and one search per source per episode
    while prototypes are due.

Why ``best_fit`` by default: it is the only rule that judges a source by data the source
model has not seen, so a source that does not fit the target loses to one that does as
soon as the target rows tell them apart, however many rows or however confident a
difference model it has; with one source it is exactly the single-source residual row.
``certainty`` trusts a fitted variance (a statement of each model about itself) and
``proportional`` always gives a poor source its share. ``docs/transfer.md`` has the
measurement.

Only the residual reading: in the paper's reading the prototypes are a smoothed
``f_target`` at source inputs, the same whichever source is used, so there is nothing to
select.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tk_casadi.errors import DataError, OptionError
from tk_casadi.gp import GPFitOptions, GPModel
from tk_casadi.transfer.filters import check_count, check_pair, lazaric_filter, naive_filter
from tk_casadi.transfer.prototypes import (
    check_fit_settings,
    fit_difference_model,
    fit_source_model,
)

__all__ = ["DEFAULT_RULE", "MULTI_FILTERS", "RULES", "SET_RULES", "MultiPrototypes",
           "generate_prototypes_each", "generate_prototypes_multi", "loo_errors",
           "proportional_shares"]

RULES = ("proportional", "certainty", "best_fit", "optimistic")
#: the rules that make one prototype set (``"optimistic"`` makes one per source)
SET_RULES = ("proportional", "certainty", "best_fit")
#: the rule of the default multi-source row (see the module docstring for the reason)
DEFAULT_RULE = "best_fit"
MULTI_FILTERS = ("naive", "lazaric")


@dataclass(frozen=True, eq=False)
class MultiPrototypes:
    """Synthetic target transitions made from several sources.

    Attributes
    ----------
    inputs : (k, d) the prototypes' inputs (source rows)
    targets : (k, E) the synthetic state deltas
    input_source : (k,) int64, the source whose row gives each input
    input_index : (k,) int64, that row's index in its source
    value_source : (k,) int64, the source whose model ``f_source - f_tau`` gives each delta
        (equal to ``input_source`` except under the ``"certainty"`` rule)
    counts : (S,) int64, prototypes whose delta comes from each source
    loo_error : (S,) the held-out error of each source's model on the target rows
        (normalised RMSE, see the module docstring)
    f_sources, f_taus : tuple of GPModel, one per source
    rule, filter : str
    """

    inputs: np.ndarray
    targets: np.ndarray
    input_source: np.ndarray
    input_index: np.ndarray
    value_source: np.ndarray
    counts: np.ndarray
    loo_error: np.ndarray
    f_sources: tuple
    f_taus: tuple
    rule: str
    filter: str

    @property
    def k(self) -> int:
        return int(self.inputs.shape[0])


def proportional_shares(k: int, sizes: Sequence[int]) -> np.ndarray:
    """``k`` split in proportion to ``sizes`` (largest remainders, ties to the earlier)."""
    sizes = np.asarray(sizes, dtype=np.int64)
    quota = k * sizes / sizes.sum()
    share = np.floor(quota).astype(np.int64)
    rest = quota - share
    order = sorted(range(len(sizes)), key=lambda i: (-rest[i], i))
    for i in order[: k - int(share.sum())]:
        share[i] += 1
    return share


def _target_scale(YT: np.ndarray) -> np.ndarray:
    sd = YT.std(axis=0)
    return np.where(sd > 0, sd, 1.0)


def loo_errors(f_tau: GPModel, scale: np.ndarray) -> float:
    """Normalised leave-one-out RMSE of ``f_source - f_tau`` on ``f_tau``'s training rows.

    For a GP with fixed hyper-parameters the held-out residual of row ``i`` is
    ``beta_i / [(K + s^2 I)^-1]_ii``; it is also the held-out error of the prototype
    model there (``f_source`` is fixed, so only ``f_tau``'s prediction changes).
    """
    post = f_tau.posterior
    E = f_tau.output_dim
    res = np.stack([post.beta[:, a] / np.diag(post.iK[a]) for a in range(E)], axis=1)
    return float(np.mean(np.sqrt(np.mean(res**2, axis=0)) / scale))


def _pick(filter, X, Y, T, YT, k, rng, scale, lazaric_options) -> np.ndarray:
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    if filter == "naive":
        return naive_filter(X, T, k, scale=scale)
    return lazaric_filter(X, Y, T, YT, k, rng, **(lazaric_options or {}))


def _mean_var(model: GPModel, X: np.ndarray):
    if X.shape[0] == 0:
        return np.zeros((0, model.output_dim)), np.zeros((0, model.output_dim))
    return model.predict(X)


def _checked(sources, target_inputs, target_targets, k, filter, rng, gp_options,
             f_sources):
    """The checks shared by the entry points: (data, sizes, k, T, YT)."""
    if isinstance(sources, (str, bytes)) or not isinstance(sources, Sequence) or not sources:
        raise DataError("sources must be a non-empty sequence of (inputs, targets) pairs")
    data = []
    for s, pair in enumerate(sources):
        if not isinstance(pair, Sequence) or len(pair) != 2:
            raise DataError(f"sources[{s}] must be an (inputs, targets) pair")
        try:
            S, T, YS, YT = check_pair(pair[0], target_inputs, pair[1], target_targets)
        except DataError as exc:
            raise DataError(f"sources[{s}]: {exc}") from None
        data.append((S, YS))
    if filter not in MULTI_FILTERS:
        raise OptionError(f"filter must be one of {MULTI_FILTERS}, got {filter!r}")
    sizes = [S.shape[0] for S, _ in data]
    k = check_count(k, min(sizes))
    check_fit_settings(T, filter, rng, gp_options, "f_tau")
    if f_sources is not None:
        if len(f_sources) != len(data):
            raise DataError(f"f_sources has {len(f_sources)} models for {len(data)} sources")
        for s, (fs, (S, YS)) in enumerate(zip(f_sources, data, strict=True)):
            if fs.input_dim != S.shape[1] or fs.output_dim != YS.shape[1]:
                raise DataError(f"f_sources[{s}] maps {fs.input_dim} -> {fs.output_dim} "
                                f"columns; the data have {S.shape[1]} -> {YS.shape[1]}")
    return data, sizes, k, T, YT


@dataclass(frozen=True, eq=False)
class _Fits:
    """Every source's model pair on the target rows so far, and their held-out errors."""

    fss: tuple
    ftaus: tuple
    tscale: np.ndarray
    loo: np.ndarray


def _fit_all(data, T, YT, gp_options, f_sources) -> _Fits:
    fss = tuple(f_sources) if f_sources is not None else tuple(
        fit_source_model(S, YS, gp_options) for S, YS in data)
    ftaus = tuple(fit_difference_model(fs, T, YT, gp_options) for fs in fss)
    tscale = _target_scale(YT)
    return _Fits(fss, ftaus, tscale, np.array([loo_errors(ft, tscale) for ft in ftaus]))


def _assemble(fits: _Fits, X, in_src, in_idx, val_src, E: int, rule: str,
              filter: str) -> MultiPrototypes:
    """The prototypes at inputs ``X``, each valued by the model of its ``val_src``."""
    Y = np.zeros((len(X), E))
    for s in np.unique(val_src):
        rows = val_src == s
        Y[rows] = _mean_var(fits.fss[s], X[rows])[0] - _mean_var(fits.ftaus[s], X[rows])[0]
    counts = np.bincount(val_src, minlength=len(fits.fss)).astype(np.int64)
    return MultiPrototypes(inputs=X, targets=Y, input_source=in_src, input_index=in_idx,
                           value_source=val_src, counts=counts, loo_error=fits.loo,
                           f_sources=fits.fss, f_taus=fits.ftaus, rule=rule, filter=filter)


def _from_shares(fits: _Fits, data, shares, T, YT, rng, scale, lazaric_options, rule: str,
                 filter: str) -> MultiPrototypes:
    """``shares[s]`` prototypes from source ``s``'s own rows, by its filter."""
    picks = [_pick(filter, S, YS, T, YT, int(c), rng, scale, lazaric_options)
             for (S, YS), c in zip(data, shares, strict=True)]
    X = np.vstack([data[s][0][p] for s, p in enumerate(picks)]).reshape(-1, T.shape[1])
    in_src = np.concatenate([np.full(len(p), s, dtype=np.int64) for s, p in enumerate(picks)])
    in_idx = np.concatenate(picks).astype(np.int64)
    return _assemble(fits, X, in_src, in_idx, in_src.copy(), YT.shape[1], rule, filter)


def generate_prototypes_multi(sources, target_inputs, target_targets, k: int,
                              rule: str = DEFAULT_RULE, filter: str = "naive",
                              rng: np.random.Generator | None = None,
                              gp_options: GPFitOptions | None = None, *,
                              f_sources: Sequence[GPModel] | None = None, scale=None,
                              lazaric_options: dict | None = None) -> MultiPrototypes:
    """``k`` prototypes for the target task drawn from several sources by a rule.

    Parameters
    ----------
    sources : sequence of ``(inputs (m_s, d), targets (m_s, E))`` pairs, at least one
    target_inputs : (n, d), target_targets : (n, E), n >= 2
    k : int in ``[0, min_s m_s]`` (every rule can then draw ``k`` rows)
    rule : ``"proportional"``, ``"certainty"`` or ``"best_fit"`` (module docstring)
    filter : ``"naive"`` or ``"lazaric"``: how rows are picked within a source (or within
        the pooled rows, for ``"certainty"``)
    rng : numpy Generator, required by the Lazaric filter
    gp_options : GPFitOptions of the ``f_tau`` fits (and of ``f_source`` when not given)
    f_sources : one GP per source already fitted on its rows (they do not change in a run)
    scale : column scale of the naive filter (None: the inputs as given)
    lazaric_options : keyword arguments of :func:`~tk_casadi.transfer.filters.lazaric_filter`

    Returns
    -------
    MultiPrototypes

    Raises
    ------
    DataError
        No source, sources or target of different widths (naming the sources), NaN/Inf
        rows, fewer than two target rows, an ``f_sources`` entry of another shape.
    OptionError
        An unknown rule or filter, ``k`` outside ``[0, min m_s]``, a missing ``rng``.
    Nothing is fitted before all inputs are checked; the arrays passed in are not modified.
    """
    if rule not in SET_RULES:
        raise OptionError(f"rule must be one of {SET_RULES}, got {rule!r}"
                          + (" (the 'optimistic' rule makes one set per source: "
                             "generate_prototypes_each)" if rule == "optimistic" else ""))
    data, sizes, k, T, YT = _checked(sources, target_inputs, target_targets, k, filter, rng,
                                     gp_options, f_sources)
    fits = _fit_all(data, T, YT, gp_options, f_sources)
    if rule == "certainty":
        pool = np.vstack([S for S, _ in data])
        pool_y = np.vstack([YS for _, YS in data])
        origin = np.concatenate([np.full(m, s, dtype=np.int64) for s, m in enumerate(sizes)])
        offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        idx = _pick(filter, pool, pool_y, T, YT, k, rng, scale, lazaric_options)
        X = pool[idx]
        in_src = origin[idx]
        in_idx = idx - offset[in_src]
        var = np.stack([(_mean_var(ft, X)[1] / fits.tscale**2).sum(axis=1)
                        for ft in fits.ftaus])
        val_src = np.argmin(var, axis=0).astype(np.int64)  # ties: the earlier source
        return _assemble(fits, X, in_src, in_idx, val_src, YT.shape[1], rule, filter)
    if rule == "proportional":
        shares = proportional_shares(k, sizes)
    else:
        shares = np.zeros(len(data), dtype=np.int64)
        shares[int(np.argmin(fits.loo))] = k  # ties: the earlier source
    return _from_shares(fits, data, shares, T, YT, rng, scale, lazaric_options, rule, filter)


def generate_prototypes_each(sources, target_inputs, target_targets, k: int,
                             filter: str = "naive", rng: np.random.Generator | None = None,
                             gp_options: GPFitOptions | None = None, *,
                             f_sources: Sequence[GPModel] | None = None, scale=None,
                             lazaric_options: dict | None = None) -> tuple[MultiPrototypes, ...]:
    """One set of ``k`` prototypes per source, from one fit of every ``f_tau_s``.

    Set ``s`` is what the single-source residual row on source ``s`` uses: its filter's
    ``k`` rows of source ``s``, valued by ``f_source_s - f_tau_s``; every set records all
    sources' held-out errors and has ``rule == "optimistic"``. These are the candidates of
    the ``"optimistic"`` rule (the learner searches a policy on each and runs the one whose
    model promises the highest return, :class:`~tk_casadi.transfer.algorithms.MultiPrototypeSet`).
    The filter's draws are made from ``rng`` in source order. Arguments, checks and
    errors as :func:`generate_prototypes_multi`, without ``rule``.
    """
    data, _, k, T, YT = _checked(sources, target_inputs, target_targets, k, filter, rng,
                                 gp_options, f_sources)
    fits = _fit_all(data, T, YT, gp_options, f_sources)
    sets = []
    for s in range(len(data)):
        shares = np.zeros(len(data), dtype=np.int64)
        shares[s] = k
        sets.append(_from_shares(fits, data, shares, T, YT, rng, scale, lazaric_options,
                                 "optimistic", filter))
    return tuple(sets)
