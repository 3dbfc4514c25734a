"""Prototype generation (paper Algorithm 2) in two readings.

``reading="paper"`` follows Algorithm 2 as printed:

1. ``f_source`` is a GP fitted on the source rows, ``f_target`` one fitted on the target
   rows;
2. a filter picks ``k`` source inputs ``X_tau``;
3. ``Y_d = f_source(X_tau) - f_target(X_tau)`` (posterior means), and ``f_tau`` is a GP
   fitted on ``(X_tau, Y_d)``;
4. the prototypes are ``(X_tau, f_source(X_tau) - f_tau(X_tau))``.

Because ``f_tau`` is fitted on the very points where it is then evaluated, step 4 returns
(a smoothed) ``f_target(X_tau)``. Far from the target data ``f_target`` reverts to its
prior mean 0, so there the prototypes say "the state does not change" whatever the source
knows (``docs/transfer.md`` shows it measured on a synthetic pair).

``reading="residual"`` fits ``f_tau`` on the *target* rows' residuals
``f_source(X_t) - Y_t`` instead; the prototypes are again
``f_source(X_tau) - f_tau(X_tau)``. Far from the target data ``f_tau`` reverts to 0 and
the prototypes revert to the source model, near it they follow the target data.

Everything is vectorised: GP means are batch predictions, no loop over samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tk_casadi.errors import DataError, OptionError, OptionTypeError
from tk_casadi.gp import GPFitOptions, GPModel, fit_gp, initial_log_hyp
from tk_casadi.transfer.filters import check_count, check_pair, lazaric_filter, naive_filter

__all__ = ["FILTERS", "READINGS", "Prototypes", "fit_difference_model", "fit_source_model",
           "generate_prototypes"]

FILTERS = ("naive", "lazaric", "all")
READINGS = ("paper", "residual")


@dataclass(frozen=True, eq=False)
class Prototypes:
    """Synthetic target transitions made from source rows.

    Attributes
    ----------
    inputs : (k, d) the chosen source inputs
    targets : (k, E) the synthetic state deltas
    source_indices : (k,) int64, rows of the source data the prototypes come from
    f_source : GPModel fitted on the source rows
    f_target : GPModel fitted on the target rows
    f_tau : GPModel of the difference, or None when ``k = 0``
    filter : str, reading : str
    variances : (k, E) how uncertain each prototype is: the latent predictive variances of
        ``f_source`` and ``f_tau`` at its input, summed (the two models are independent
        GPs; the prototype is the difference of their means). Under the residual reading
        it grows to ``f_tau``'s signal variance far from the target data, where the
        prototype is the source model alone. The ``*_weighted`` rows give them to the
        target GP as the rows' extra noise (:class:`~tk_casadi.learner.TrainingData`).
    """

    inputs: np.ndarray
    targets: np.ndarray
    source_indices: np.ndarray
    f_source: GPModel
    f_target: GPModel
    f_tau: GPModel | None
    filter: str
    reading: str
    variances: np.ndarray | None = None

    @property
    def k(self) -> int:
        return int(self.inputs.shape[0])


def difference_init(inputs: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Starting hyper-parameters for a GP of the difference between two tasks.

    PILCO's initialisation (:func:`tk_casadi.gp.initial_log_hyp`) takes the target's std as
    the signal std. A difference between similar tasks is often close to a constant (e.g.
    a heavier pole adds an offset to some deltas), whose std is tiny while the zero-mean
    GP needs a signal of the size of the constant to represent it. So the signal std here
    is the root mean square of each output (at least its std), and the noise a tenth of it.

    Returns
    -------
    (d+2, E) array
    """
    H = initial_log_hyp(inputs, targets)
    Y = np.asarray(targets, dtype=float)
    rms = np.sqrt(np.mean(Y**2, axis=0))
    log_sig = np.maximum(H[-2], np.log(np.where(rms > 0, rms, 1.0)))
    H[-2], H[-1] = log_sig, log_sig - np.log(10.0)
    return H


def fit_source_model(source_inputs, source_targets, gp_options: GPFitOptions | None = None,
                     init_log_hyp=None) -> GPModel:
    """``f_source``: a GP on the source rows (fit it once per run and pass it on).

    Parameters
    ----------
    source_inputs : (m, d), source_targets : (m, E)
    gp_options : GPFitOptions
    init_log_hyp : optional (d+2, E) starting point, e.g. the source run's hyper-parameters
    """
    return fit_gp(source_inputs, source_targets, gp_options, init_log_hyp=init_log_hyp)


def fit_difference_model(f_source: GPModel, target_inputs: np.ndarray,
                         target_targets: np.ndarray,
                         gp_options: GPFitOptions | None = None) -> GPModel:
    """``f_tau`` of the residual reading: a GP on the target rows' residuals
    ``f_source(X_t) - Y_t`` (inputs already checked; at least two rows), started from
    :func:`difference_init`. The prototypes are then ``f_source(X) - f_tau(X)``."""
    Y_r = _mean(f_source, target_inputs) - target_targets
    return fit_gp(target_inputs, Y_r, gp_options,
                  init_log_hyp=difference_init(target_inputs, Y_r))


def _mean(model: GPModel, X: np.ndarray) -> np.ndarray:
    if X.shape[0] == 0:
        return np.zeros((0, model.output_dim))
    return model.predict(X)[0]


def _mean_var(model: GPModel, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batch latent mean and variance (N, E) each (variances clipped at 0: rounding can
    make ``alpha^2 - k^T iK k`` a hair negative at a training input)."""
    mean, var = model.predict(X)
    return mean, np.maximum(var, 0.0)


def check_fit_settings(T: np.ndarray, filter: str, rng, gp_options, model: str) -> None:
    """The checks every prototype generator makes before fitting: at least two target
    rows for ``model`` (the GP fitted on them), an ``rng`` for Lazaric's filter, and
    ``gp_options`` of the right type."""
    if T.shape[0] < 2:
        raise DataError(f"the target set has {T.shape[0]} row; {model} needs at least 2")
    if filter == "lazaric" and not isinstance(rng, np.random.Generator):
        raise OptionError("filter='lazaric' needs rng, a numpy.random.Generator")
    if gp_options is not None and not isinstance(gp_options, GPFitOptions):
        raise OptionTypeError(f"gp_options must be a GPFitOptions, got {type(gp_options).__name__}")


def generate_prototypes(source_inputs, source_targets, target_inputs, target_targets,
                        k: int | None, filter: str = "naive",
                        rng: np.random.Generator | None = None,
                        gp_options: GPFitOptions | None = None, *, reading: str = "paper",
                        f_source: GPModel | None = None, scale=None,
                        lazaric_options: dict | None = None) -> Prototypes:
    """Generate ``k`` prototypes for the target task (paper Algorithm 2).

    Parameters
    ----------
    source_inputs : (m, d), source_targets : (m, E)
    target_inputs : (n, d), target_targets : (n, E), n >= 2 (``f_target`` is fitted)
    k : int in [0, m]; for ``filter="all"`` None or m
    filter : ``"naive"`` (Algorithm 3), ``"lazaric"`` (Algorithm 4) or ``"all"``
    rng : numpy Generator, required by the Lazaric filter
    gp_options : GPFitOptions of the ``f_target`` and ``f_tau`` fits (and of ``f_source``
        when it is not given)
    reading : ``"paper"`` (Algorithm 2 as printed) or ``"residual"`` (module docstring)
    f_source : a GP already fitted on these source rows (it does not change within a run)
    scale : column scale of the naive filter (None: the inputs as given)
    lazaric_options : keyword arguments of :func:`~tk_casadi.transfer.filters.lazaric_filter`

    Returns
    -------
    Prototypes

    Raises
    ------
    DataError
        Different widths, NaN/Inf rows, an empty or one-row target set, mismatched rows.
    ValueError
        ``k`` outside ``[0, m]``, an unknown filter or reading, a missing ``rng``.
    Nothing is fitted before all inputs are checked; the arrays passed in are not modified.
    """
    S, T, YS, YT = check_pair(source_inputs, target_inputs, source_targets, target_targets)
    m = S.shape[0]
    if filter not in FILTERS:
        raise OptionError(f"filter must be one of {FILTERS}, got {filter!r}")
    if reading not in READINGS:
        raise OptionError(f"reading must be one of {READINGS}, got {reading!r}")
    if filter == "all":
        if k is not None and k != m:
            raise OptionError(f"filter='all' uses every source row: k must be None or m = {m}, "
                             f"got {k!r}")
        k = m
    k = check_count(k, m)
    check_fit_settings(T, filter, rng, gp_options, "f_target")
    if f_source is not None and (f_source.input_dim != S.shape[1]
                                 or f_source.output_dim != YS.shape[1]):
        raise DataError(f"f_source maps {f_source.input_dim} -> {f_source.output_dim} columns; "
                         f"the data have {S.shape[1]} -> {YS.shape[1]}")

    if filter == "naive":
        idx = naive_filter(S, T, k, scale=scale)
    elif filter == "lazaric":
        idx = lazaric_filter(S, YS, T, YT, k, rng, **(lazaric_options or {}))
    else:
        idx = np.arange(m, dtype=np.int64)
    X_tau = S[idx]

    fs = f_source if f_source is not None else fit_source_model(S, YS, gp_options)
    ft = fit_gp(T, YT, gp_options)
    if len(idx) == 0:
        return Prototypes(inputs=X_tau, targets=np.zeros((0, YS.shape[1])),
                          source_indices=idx, f_source=fs, f_target=ft, f_tau=None,
                          filter=filter, reading=reading,
                          variances=np.zeros((0, YS.shape[1])))
    ms_tau, vs_tau = _mean_var(fs, X_tau)
    if reading == "paper":
        Y_d = ms_tau - _mean(ft, X_tau)
        if len(idx) >= 2:
            f_tau = fit_gp(X_tau, Y_d, gp_options, init_log_hyp=difference_init(X_tau, Y_d))
        else:  # hyper-parameters cannot be fitted on one row: take the target model's
            f_tau = GPModel.from_data(X_tau, Y_d, ft.log_hyp)
    else:
        f_tau = fit_difference_model(fs, T, YT, gp_options)
    mt_tau, vt_tau = _mean_var(f_tau, X_tau)
    return Prototypes(inputs=X_tau, targets=ms_tau - mt_tau, source_indices=idx,
                      f_source=fs, f_target=ft, f_tau=f_tau, filter=filter, reading=reading,
                      variances=vs_tau + vt_tau)
